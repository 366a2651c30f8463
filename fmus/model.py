"""A plant model defined once, from which both the plant FMU and the controllers' internal model derive.

A `ModelDefinition` holds FMI-style variable metadata and the right-hand side dx/dt = f(x, u, p) as a
CasADi expression builder; `fmus.build` exports it as an FMU, `controllers` evaluate it symbolically.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field, replace
from typing import Callable, Mapping

import casadi as ca
import numpy as np

from fmus.errors import VariableError

Rhs = Callable[[ca.SX, ca.SX, ca.SX], ca.SX]  # or MX -> MX for models with external (FMU) calls
OutputMap = Callable[[ca.SX, ca.SX, ca.SX], Mapping[str, ca.SX]]


@dataclass(frozen=True)
class Variable:
    """One scalar model variable: its FMI name, start value, unit and physical bounds.

    Bounds are documentation and validation data (FMI `min`/`max`), not controller constraints.
    """

    name: str
    start: float
    unit: str = ""
    description: str = ""
    min: float = -math.inf
    max: float = math.inf


@dataclass(frozen=True)
class ModelDefinition:
    """An explicit ODE plant: states x, inputs u (FMI causality input), tunable parameters p.

    `rhs(x, u, p)` returns dx/dt as an SX column; `extra_outputs(x, u, p)` returns named output
    expressions beyond the states (every state is also an FMU output).
    """

    name: str
    states: tuple[Variable, ...]
    inputs: tuple[Variable, ...]
    parameters: tuple[Variable, ...]
    rhs: Rhs
    extra_outputs: OutputMap | None = None
    description: str = ""
    time_unit: str = "min"
    symbolic: type = ca.SX  # ca.MX when rhs calls external functions (an imported third-party FMU)
    _cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def state_names(self) -> list[str]:
        """Names of the states x, in the order of rhs and the FMU's continuous states."""
        return [v.name for v in self.states]

    @property
    def input_names(self) -> list[str]:
        """Names of the inputs u (FMI causality input), in the order rhs sees them."""
        return [v.name for v in self.inputs]

    @property
    def parameter_names(self) -> list[str]:
        """Names of the tunable parameters p, in the order rhs sees them."""
        return [v.name for v in self.parameters]

    @property
    def x0(self) -> np.ndarray:
        """Start values of the states, ordered as state_names."""
        return np.array([v.start for v in self.states], dtype=float)

    @property
    def u0(self) -> np.ndarray:
        """Start values of the inputs, ordered as input_names."""
        return np.array([v.start for v in self.inputs], dtype=float)

    @property
    def p0(self) -> np.ndarray:
        """Start (nominal) values of the parameters, ordered as parameter_names."""
        return np.array([v.start for v in self.parameters], dtype=float)

    def symbols(self) -> tuple[ca.SX, ca.SX, ca.SX]:
        """Symbolic x, u, p columns of the model's symbolic type (SX, or MX for external calls)."""
        sym = self.symbolic.sym
        return sym("x", len(self.states)), sym("u", len(self.inputs)), sym("p", len(self.parameters))

    def hold(self, resource: object) -> None:
        """Keep `resource` alive as long as this definition: e.g. the DaeBuilder whose functions call an FMU's binary."""
        self._cache.setdefault("held", []).append(resource)

    def ode_function(self) -> ca.Function:
        """The CasADi Function f(x, u, p) -> dx/dt, built once and cached."""
        if "f" not in self._cache:
            x, u, p = self.symbols()
            xdot = ca.vertcat(self.rhs(x, u, p))
            if xdot.shape != (len(self.states), 1):
                raise ValueError(f"{self.name}: rhs returned shape {xdot.shape}, expected "
                                 f"({len(self.states)}, 1)")
            self._cache["f"] = ca.Function("f", [x, u, p], [xdot], ["x", "u", "p"], ["xdot"])
        return self._cache["f"]

    def output_function(self) -> ca.Function:
        """The CasADi Function g(x, u, p) -> extra outputs (possibly empty), cached."""
        if "g" not in self._cache:
            x, u, p = self.symbols()
            outs = dict(self.extra_outputs(x, u, p)) if self.extra_outputs else {}
            expr = ca.vertcat(*outs.values()) if outs else self.symbolic(0, 1)
            self._cache["g"] = ca.Function("g", [x, u, p], [expr], ["x", "u", "p"], ["y"])
            self._cache["g_names"] = list(outs)
        return self._cache["g"]

    @property
    def extra_output_names(self) -> list[str]:
        """Names of the outputs beyond the states (`extra_outputs`), in the order of output_function."""
        self.output_function()
        return list(self._cache["g_names"])

    def with_parameters(self, values: Mapping[str, float]) -> "ModelDefinition":
        """This model with the named inputs held at `values`: they become its first parameters, in that order.

        The other inputs keep their order; rhs and extra outputs see the original input vector unchanged.
        """
        names = self.input_names
        unknown = [n for n in values if n not in names]
        if unknown:
            raise VariableError(f"{self.name}: cannot hold {unknown}: not inputs; inputs: {', '.join(names)}")
        kept = [v for v in self.inputs if v.name not in values]
        order = [names.index(v.name) for v in kept] + [names.index(n) for n in values]
        perm, n_held = np.argsort(order).tolist(), len(values)

        def original(u, p):
            return ca.vertcat(u, p[:n_held])[perm], p[n_held:]

        outputs = self.extra_outputs
        return ModelDefinition(
            name=self.name, states=self.states, inputs=tuple(kept),
            parameters=tuple(replace(self.inputs[names.index(n)], start=float(x)) for n, x in values.items())
            + self.parameters,
            rhs=lambda x, u, p: self.rhs(x, *original(u, p)),
            extra_outputs=None if outputs is None else (lambda x, u, p: outputs(x, *original(u, p))),
            description=f"{self.description} (held: {', '.join(values)})", time_unit=self.time_unit,
            symbolic=self.symbolic)

    def digest(self) -> str:
        """sha256 of the variable metadata and the serialized equations: the FMU cache key."""
        meta = {"name": self.name, "time_unit": self.time_unit,
                "vars": [[v.name, v.start, v.unit, v.min, v.max]
                         for v in (*self.states, *self.inputs, *self.parameters)],
                "outputs": self.extra_output_names}
        h = hashlib.sha256(json.dumps(meta, sort_keys=True).encode())
        h.update(self.ode_function().serialize().encode())
        h.update(self.output_function().serialize().encode())
        return h.hexdigest()

    def dae_builder(self) -> ca.DaeBuilder:
        """A DaeBuilder with FMI names: states as outputs (initial=approx), inputs, tunable parameters."""
        dae = ca.DaeBuilder(self.name)
        syms: dict[str, ca.MX] = {}
        for v in self.inputs:
            syms[v.name] = dae.add(v.name, "input", _attrs(v))
        for v in self.parameters:
            syms[v.name] = dae.add(v.name, "parameter", "tunable", _attrs(v))
        for v in self.states:
            syms[v.name] = dae.add(v.name, "output", dict(_attrs(v), initial="approx"))
        x = ca.vertcat(*[syms[n] for n in self.state_names])
        u = ca.vertcat(*[syms[n] for n in self.input_names])
        p = ca.vertcat(*[syms[n] for n in self.parameter_names])
        xdot = self.ode_function()(x, u, p)
        for i, name in enumerate(self.state_names):
            dae.eq(dae.der(syms[name]), xdot[i])
        if self.extra_output_names:
            y = self.output_function()(x, u, p)
            for i, name in enumerate(self.extra_output_names):
                dae.eq(dae.add(name, "output"), y[i])
        return dae


def _attrs(v: Variable) -> dict:
    """DaeBuilder attributes of a variable (units are added to the XML by the builder)."""
    attrs: dict = {"start": float(v.start)}
    if v.description:
        attrs["description"] = v.description
    if math.isfinite(v.min):
        attrs["min"] = float(v.min)
    if math.isfinite(v.max):
        attrs["max"] = float(v.max)
    return attrs
