"""`System`: a `Plant` made of plants (its components) wired output -> input, stepped by a master algorithm.

Variables of a system are named `COMPONENT.VARIABLE`: every component output is a system output, every component
input that no connection drives is a system input, every component parameter a system parameter. A connection
carries `end = factor * convert(start) + offset` (the SSP LinearTransformation, after the unit conversion that
the FMI unit definitions give; SSP 1.0, 5.3.2.1). Master algorithms, at communication points `t0 + k h`:

- `jacobi`: every component steps from the values of the last communication point (outputs read right after
  each doStep, inputs set just before the next: libcosim's fixed-step algorithm and fmpy.ssp's convention);
- `gauss-seidel`: components step one after another in the topological order of the connection graph, each from
  the newest outputs of those before it. In a cycle of connections the component declared first among those
  left steps first, from the others' outputs at the last communication point.
- `strong` (Model Exchange FMUPlants only): the components' continuous states in one CVODE, the connected inputs
  set from the outputs at every right-hand-side evaluation and the events of every component handled
  (cosim.plants.strong); the communication points are where the system's outputs are read.

An algebraic loop is a cycle of connections and direct feedthrough (an output that depends on an input of the
same component at the same instant: FMI ModelStructure <Outputs> dependencies). It is refused at construction
with an error naming it, or, with `algebraic_loops="iterate"`, solved at each communication point (states
fixed) by fixed-point iteration until no loop input changes by more than `loop_tolerance * max(1, |u|)`, in at
most `loop_max_iterations` sweeps.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from typing import Any, Callable, Literal, Mapping, Sequence

import numpy as np
from fmpy import read_model_description
from fmpy.model_description import BaseUnit

from cosim.errors import (CosimError, FMUFileError, OptionError, SimulationError, TerminationRequested,
                          ValueRangeError, VariableError)
from cosim.plants.base import Plant
from cosim.plants.fmu import FMUPlant
from cosim.plants.isolated import IsolatedPlant
from cosim.plants.steppers import ModelExchangeStepper
from cosim.plants.strong import StrongCoupling
from cosim.variables import suggest

Algorithm = Literal["jacobi", "gauss-seidel", "strong"]
LoopPolicy = Literal["refuse", "iterate"]
ALGORITHMS = ("jacobi", "gauss-seidel", "strong")
LOOP_POLICIES = ("refuse", "iterate")
TYPE_GROUPS = {"Real": "Real", "Float64": "Real", "Float32": "Real", "Boolean": "Boolean", "Integer": "Integer",
               "Enumeration": "Integer", **{t: "Integer" for t in ("Int8", "UInt8", "Int16", "UInt16", "Int32",
                                                                   "UInt32", "Int64", "UInt64")}}
_EXPONENTS = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")


@dataclass(frozen=True)
class Connection:
    """A wire from `start` ("COMPONENT.OUTPUT") to `end` ("COMPONENT.INPUT"): end = factor * convert(start) +
    offset, convert being the unit conversion (skipped with `suppress_unit_conversion`, SSP's attribute)."""

    start: str
    end: str
    factor: float = 1.0
    offset: float = 0.0
    suppress_unit_conversion: bool = False

    def __str__(self) -> str:
        return f"{self.start} -> {self.end}"


@dataclass(frozen=True)
class Interface:
    """What a system needs to know of a component beyond the `Plant` protocol, by variable name.

    types: FMI type ("Real" when absent). units: unit name ("" or absent: none). unit_definitions: unit name ->
    fmpy BaseUnit (SI exponents, factor, offset: SI value = factor * value + offset). feedthrough: output -> the
    inputs it depends on at the same instant; None declares nothing, so every output is taken to depend on every
    input (as FMI does for an <Unknown> without `dependencies`).
    """

    types: Mapping[str, str] = field(default_factory=dict)
    units: Mapping[str, str] = field(default_factory=dict)
    unit_definitions: Mapping[str, BaseUnit] = field(default_factory=dict)
    feedthrough: Mapping[str, frozenset[str]] | None = None

    @classmethod
    def of_fmu(cls, path: str | os.PathLike) -> Interface:
        """Types, units, unit definitions and direct feedthrough from an FMU's model description (fmpy)."""
        try:
            md = read_model_description(path, validate=False)
        except Exception as e:  # lxml and zipfile errors: the file is named, the cause kept
            raise FMUFileError(f"{path}: cannot read modelDescription.xml: {' '.join(str(e).split())}") from e
        inputs = frozenset(v.name for v in md.modelVariables if v.causality == "input")
        feedthrough = {u.variable.name: inputs if u.dependencies is None
                       else frozenset(d.name for d in u.dependencies if d.name in inputs) for u in md.outputs}
        units = {v.name: v.unit or (v.declaredType.unit if v.declaredType is not None else None) or ""
                 for v in md.modelVariables}
        return cls(types={v.name: v.type for v in md.modelVariables}, units=units,
                   unit_definitions={u.name: u.baseUnit for u in md.unitDefinitions if u.baseUnit is not None},
                   feedthrough=feedthrough)

    @classmethod
    def of_plant(cls, plant: Plant) -> Interface:
        """What a plant declares itself: its `units`, `types`, `unit_definitions` and `feedthrough` if any."""
        declared = getattr(plant, "feedthrough", None)
        return cls(types=dict(getattr(plant, "types", {}) or {}), units=dict(getattr(plant, "units", {}) or {}),
                   unit_definitions=dict(getattr(plant, "unit_definitions", {}) or {}),
                   feedthrough=None if declared is None else {k: frozenset(v) for k, v in declared.items()})

    def depends(self, output: str, inputs: Sequence[str]) -> frozenset[str]:
        """The inputs `output` depends on directly."""
        if self.feedthrough is None:
            return frozenset(inputs)
        return self.feedthrough.get(output, frozenset())


def unit_conversion(start_unit: str, end_unit: str, definitions: Mapping[str, BaseUnit],
                    where: str) -> tuple[float, float]:
    """(scale, shift) with value_in_end_unit = scale * value_in_start_unit + shift; VariableError naming `where`
    when the units differ and do not convert (no definition, or other SI base-unit exponents)."""
    if start_unit == end_unit or not start_unit or not end_unit:
        return 1.0, 0.0
    a, b = definitions.get(start_unit), definitions.get(end_unit)
    if a is None or b is None:
        missing = start_unit if a is None else end_unit
        raise VariableError(f"connection {where}: units {start_unit!r} and {end_unit!r} differ and {missing!r} has "
                            f"no unit definition (BaseUnit) to convert with; declare it, use the same unit, or set "
                            f"suppressUnitConversion")
    if any(getattr(a, e) != getattr(b, e) for e in _EXPONENTS):
        dims = {u: " ".join(f"{e}^{getattr(d, e)}" for e in _EXPONENTS if getattr(d, e)) or "1"
                for u, d in ((start_unit, a), (end_unit, b))}
        raise VariableError(f"connection {where}: unit {start_unit!r} ({dims[start_unit]}) does not convert to "
                            f"{end_unit!r} ({dims[end_unit]}); connect variables of the same dimension")
    return a.factor / b.factor, (a.offset - b.offset) / b.factor


@dataclass(frozen=True)
class _Wire:
    """A checked connection: target input `end` of its component, source `start` (COMPONENT.OUTPUT) at
    (component index, output index), and end = gain * source + bias (unit conversion and transformation)."""

    start: str
    end: str
    source: int
    output: int
    gain: float
    bias: float

    def value(self, outputs: Sequence[Sequence[float]]) -> float:
        """The input this wire sets, from the outputs of every component (`outputs[component][output]`)."""
        return self.gain * outputs[self.source][self.output] + self.bias


class System:
    """A `Plant` of named component plants and connections between them (see the module docstring).

    components: name -> Plant (names without '.'). connections: Connection or (start, end) pairs.
    interfaces: name -> Interface for components whose types, units and feedthrough the plant does not declare
        itself (`System.from_fmus` reads them from each FMU). algorithm: "jacobi", "gauss-seidel" or "strong"
        (every component a Model Exchange FMUPlant; CVODE at the smallest rtol, atol and max_step of theirs).
    step_size: communication step in the model's time unit (None: one step per `advance`); the points are
        start_time + k * step_size, k an integer, with a shorter step to an `advance` target off that grid.
    step_sizes: component -> its own step, an integer multiple m of step_size: it steps at every m-th point
        (Jacobi: from the outputs at its step's start; Gauss-Seidel: from the newest at its step's end), its
        outputs held in between, as libcosim's decimation factors; `advance` targets must then be grid points.
    algebraic_loops: "refuse" (VariableError at construction, naming the loop) or "iterate" (fixed point).
    loop_tolerance, loop_max_iterations: the fixed-point iteration's stopping rule (module docstring).
    """

    def __init__(self, components: Mapping[str, Plant], connections: Sequence[Connection | tuple[str, str]] = (),
                 *, interfaces: Mapping[str, Interface] | None = None, algorithm: Algorithm = "jacobi",
                 step_size: float | None = None, step_sizes: Mapping[str, float] | None = None,
                 algebraic_loops: LoopPolicy = "refuse",
                 loop_tolerance: float = 1e-10, loop_max_iterations: int = 100) -> None:
        _check_options(algorithm, step_size, algebraic_loops, loop_tolerance, loop_max_iterations)
        self.names: tuple[str, ...] = tuple(components)
        self.components: dict[str, Plant] = dict(components)
        _check_component_names(self.names)
        self.algorithm, self.step_size, self.algebraic_loops = algorithm, step_size, algebraic_loops
        self.loop_tolerance, self.loop_max_iterations = float(loop_tolerance), int(loop_max_iterations)
        given = interfaces or {}
        self.interfaces = {n: given.get(n) or Interface.of_plant(p) for n, p in self.components.items()}
        self.connections: tuple[Connection, ...] = tuple(c if isinstance(c, Connection) else Connection(*c)
                                                         for c in connections)
        self._index = {n: i for i, n in enumerate(self.names)}
        self._wires: list[list[_Wire]] = [[] for _ in self.names]  # per target component
        for connection in self.connections:
            self._add_wire(connection)
        self._declare_names()
        self.loops: list[list[str]] = _cycles(self._feedthrough_graph())
        self._loop_components = sorted({self._index[v.split(".", 1)[0]] for loop in self.loops for v in loop})
        self._order = _gauss_seidel_order(self.names, self._wires)
        self._all = list(range(len(self.names)))
        self._every = self._decimation(step_sizes or {})   # component steps, in units of step_size
        self._multirate = any(m > 1 for m in self._every)
        self._jacobi = algorithm == "jacobi"
        self._check_loops()
        self._links = [(n, self.components[n], tuple(self._wires[i])) for i, n in enumerate(self.names)]
        self._outputs: list[list[float]] = [[0.0] * len(p.output_names) for p in self.components.values()]
        self._stale = True   # component outputs may have changed since they were read
        self._held_connected: dict[int, dict[str, float]] = {}  # per component: the connected inputs last set
        self._coupling: StrongCoupling | None = self._strong_coupling() if algorithm == "strong" else None
        self._y: np.ndarray | None = None   # all outputs as one array, built on demand from _outputs
        self._t0 = 0.0
        self.time = 0.0
        try:
            self.reset()
        except BaseException:
            if self._coupling is not None:  # the components step alone again
                self._coupling.close()
            raise

    @classmethod
    def from_fmus(cls, fmus: Mapping[str, str | os.PathLike], connections: Sequence[Connection | tuple[str, str]]
                  = (), *, start_values: Mapping[str, float] | None = None, isolated: bool = False,
                  plant_options: Mapping[str, Any] | None = None, **options: Any) -> System:
        """A system of FMUPlants (instance names = component names), interfaces read from each FMU with fmpy.

        start_values: COMPONENT.VARIABLE -> value, each FMUPlant's own start values (applied at every reset).
        isolated: each FMU in a worker process of its own (IsolatedPlant), so a native crash ends only the run.
        plant_options: further FMUPlant (or IsolatedPlant) keyword arguments, the same for every component.
        """
        kind = IsolatedPlant if isolated else FMUPlant
        per_component: dict[str, dict[str, float]] = {}
        for name, value in (start_values or {}).items():
            component, dot, variable = name.partition(".")
            if component not in fmus or not dot:
                raise VariableError(f"start value {name!r}: no component {component!r}{suggest(component, fmus)};"
                                    f" names are COMPONENT.VARIABLE with COMPONENT one of {', '.join(fmus)}")
            per_component.setdefault(component, {})[variable] = value
        plants: dict[str, Plant] = {}
        try:
            for name, path in fmus.items():
                with _named(name, "instantiating its FMU", 0.0):
                    plants[name] = kind(path, instance_name=name, start_values=per_component.get(name),
                                        **(plant_options or {}))
            return cls(plants, connections, interfaces={n: Interface.of_fmu(p) for n, p in fmus.items()}, **options)
        except BaseException:
            for plant in plants.values():
                plant.close()
            raise

    # -- construction ------------------------------------------------------------------------------------

    def _split(self, name: str, where: str) -> tuple[str, str]:
        """(component, variable) of "COMPONENT.VARIABLE"; VariableError naming `where` and the valid components."""
        component, dot, variable = name.partition(".")
        if not dot or component not in self.components:
            raise VariableError(f"{where} {name!r}: no component {component!r}{suggest(component, self.names)}; "
                                f"names are COMPONENT.VARIABLE with COMPONENT one of {', '.join(self.names)}")
        return component, variable

    def _endpoint(self, name: str, causality: str, where: str) -> tuple[str, str]:
        """The component and variable of a connection end, which must be an output (start) or an input (end)."""
        component, variable = self._split(name, where)
        plant = self.components[component]
        valid = plant.output_names if causality == "output" else plant.input_names
        if variable in valid:
            return component, variable
        other = "input" if causality == "output" else "output"
        if variable in (plant.input_names if causality == "output" else plant.output_names):
            raise VariableError(f"{where}: {name!r} is an {other}; a connection goes from an output to an input "
                                f"(outputs of {component}: {', '.join(plant.output_names) or 'none'}; inputs: "
                                f"{', '.join(plant.input_names) or 'none'})")
        raise VariableError(f"{where}: component {component!r} has no {causality} {variable!r}"
                            f"{suggest(variable, valid)}; its {causality}s: {', '.join(valid) or 'none'}")

    def _check_loops(self) -> None:
        """Refuse an algebraic loop (policy "refuse"), or one with a component on a longer step, naming it."""
        if not self.loops:
            return
        loop = self.loops[0]
        if self.algebraic_loops == "refuse":
            raise VariableError(f"algebraic loop (a cycle of direct feedthrough): {' -> '.join(loop + loop[:1])}; "
                                f"break it with a component that has no direct feedthrough, or pass "
                                f"algebraic_loops='iterate' to solve it by fixed-point iteration")
        if any(self._every[i] > 1 for i in self._loop_components):
            raise OptionError(f"algebraic loop {' -> '.join(loop + loop[:1])} has a component on a longer step "
                              f"(step_sizes): not supported with algebraic_loops='iterate'; give the loop's "
                              f"components the system's step_size")

    def _decimation(self, step_sizes: Mapping[str, float]) -> list[int]:
        """Each component's step as an integer multiple of the system's step_size (1 when not given)."""
        every = [1] * len(self.names)
        for name, size in step_sizes.items():
            if name not in self._index:
                raise VariableError(f"step_sizes: no component {name!r}{suggest(name, self.names)}; components: "
                                    f"{', '.join(self.names)}")
            ratio = size / self.step_size if self.step_size and size > 0 else math.nan
            if not (math.isfinite(ratio) and ratio >= 1 and abs(ratio - round(ratio)) <= 1e-9 * ratio):
                raise OptionError(f"step_sizes[{name!r}]={size!r}: a component's step must be a positive integer "
                                  f"multiple of the system's step_size={self.step_size!r}")
            every[self._index[name]] = round(ratio)
        return every

    def _add_wire(self, connection: Connection) -> None:
        where = f"{connection.start} -> {connection.end}"
        source, output = self._endpoint(connection.start, "output", f"connection {where}: start")
        target, end = self._endpoint(connection.end, "input", f"connection {where}: end")
        wires = self._wires[self._index[target]]
        for earlier in wires:
            if earlier.end == end:
                raise VariableError(f"input {connection.end!r} is connected twice: from {earlier.start!r} and from "
                                    f"{connection.start!r}; an input takes one connection")
        a, b = self.interfaces[source], self.interfaces[target]
        types = a.types.get(output, "Real"), b.types.get(end, "Real")
        groups = TYPE_GROUPS.get(types[0], types[0]), TYPE_GROUPS.get(types[1], types[1])
        if groups[0] != groups[1] and groups != ("Integer", "Real"):
            raise VariableError(f"connection {where}: type {types[0]} does not connect to {types[1]}; connect "
                                f"variables of the same type (an Integer output may drive a Real input)")
        scale, shift = 1.0, 0.0
        if not connection.suppress_unit_conversion:
            scale, shift = unit_conversion(a.units.get(output, ""), b.units.get(end, ""),
                                           {**a.unit_definitions, **b.unit_definitions}, where)
        if not all(math.isfinite(v) for v in (connection.factor, connection.offset)):
            raise ValueRangeError(f"connection {where}: factor={connection.factor!r} offset={connection.offset!r};"
                                  f" both must be finite")
        position = self.components[source].output_names.index(output)
        wires.append(_Wire(connection.start, end, self._index[source], position, connection.factor * scale,
                           connection.factor * shift + connection.offset))

    def _declare_names(self) -> None:
        """The system's own variable names (COMPONENT.VARIABLE) and the lookups behind them."""
        driven = [{w.end for w in wires} for wires in self._wires]
        self._free_inputs: dict[str, tuple[str, str]] = {
            f"{n}.{v}": (n, v) for i, n in enumerate(self.names) for v in self.components[n].input_names
            if v not in driven[i]}
        self.input_names = tuple(self._free_inputs)
        self.output_names = tuple(f"{n}.{v}" for n in self.names for v in self.components[n].output_names)
        self.parameter_names = tuple(f"{n}.{v}" for n in self.names for v in self.components[n].parameter_names)
        self.state_names = tuple(f"{n}.{v}" for n in self.names for v in self.components[n].state_names)
        self._output_position = {name: i for i, name in enumerate(self.output_names)}

    def _feedthrough_graph(self) -> dict[str, set[str]]:
        """Edges output -> input (connections) and input -> output (direct feedthrough), as COMPONENT.VARIABLE."""
        graph: dict[str, set[str]] = {}
        for i, wires in enumerate(self._wires):
            for w in wires:
                graph.setdefault(w.start, set()).add(f"{self.names[i]}.{w.end}")
        for n, plant in self.components.items():
            for y in plant.output_names:
                for u in self.interfaces[n].depends(y, plant.input_names):
                    graph.setdefault(f"{n}.{u}", set()).add(f"{n}.{y}")
        return graph

    # -- what a system declares as a component of another system ----------------------------------------

    @property
    def types(self) -> dict[str, str]:
        """FMI type of each system input and output that its component declares."""
        names = {*self.input_names, *self.output_names}
        return {f"{n}.{v}": t for n, itf in self.interfaces.items() for v, t in itf.types.items()
                if f"{n}.{v}" in names}

    @property
    def units(self) -> dict[str, str]:
        """Unit of each system input, output, parameter and state whose component declares one."""
        names = {*self.input_names, *self.output_names, *self.parameter_names, *self.state_names}
        return {f"{n}.{v}": u for n, itf in self.interfaces.items() for v, u in itf.units.items()
                if u and f"{n}.{v}" in names}

    @property
    def unit_definitions(self) -> dict[str, BaseUnit]:
        """Every component's unit definitions together."""
        return {u: d for itf in self.interfaces.values() for u, d in itf.unit_definitions.items()}

    @property
    def feedthrough(self) -> dict[str, frozenset[str]]:
        """System output -> the system inputs it depends on at the same instant (through components and wires)."""
        graph, free = self._feedthrough_graph(), set(self.input_names)
        reach: dict[str, set[str]] = {y: set() for y in self.output_names}
        for u in self.input_names:
            seen, todo = {u}, [u]
            while todo:
                for nxt in graph.get(todo.pop(), ()):
                    if nxt not in seen:
                        seen.add(nxt)
                        todo.append(nxt)
            for y in seen & reach.keys():
                reach[y].add(u)
        return {y: frozenset(us & free) for y, us in reach.items()}

    @property
    def sha256(self) -> str:
        """A digest of the components (their sha256 where they have one) and the connections, for manifests."""
        parts = {"components": {n: getattr(p, "sha256", type(p).__name__) for n, p in self.components.items()},
                 "connections": [[c.start, c.end, c.factor, c.offset, c.suppress_unit_conversion]
                                 for c in self.connections], "algorithm": self.algorithm}
        return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()

    # -- the Plant protocol ------------------------------------------------------------------------------

    def reset(self, start_values: Mapping[str, float] | None = None, start_time: float = 0.0) -> None:
        """Reset every component (start values by COMPONENT.VARIABLE) and exchange the initial values: each
        component's connected inputs set from the outputs at `start_time`, in direct-feedthrough order."""
        by_component = self._by_component(start_values or {}, None, "start value")
        for n, plant in self.components.items():
            with _named(n, "reset", start_time):
                plant.reset(by_component.get(n), start_time=start_time)
        self.time = self._t0 = float(start_time)
        self._stale = True
        self._held_connected.clear()
        self._read_outputs()
        for i in self._order:
            self._exchange(i)
        self._solve_loops()

    def set_inputs(self, values: Mapping[str, float]) -> None:
        """Set system inputs (unconnected component inputs, COMPONENT.VARIABLE); held until changed."""
        for n, sub in self._by_component(values, self._free_inputs, "input").items():
            with _named(n, "set_inputs", self.time):
                self.components[n].set_inputs(sub)
            self._stale = True

    def set_parameters(self, values: Mapping[str, float]) -> None:
        """Change component parameters (COMPONENT.VARIABLE) between communication points."""
        for n, sub in self._by_component(values, self.parameter_names, "parameter").items():
            with _named(n, "set_parameters", self.time):
                self.components[n].set_parameters(sub)
            self._stale = True

    def advance(self, t_next: float) -> None:
        """Step the system from `self.time` to `t_next` through the communication points (class docstring)."""
        t_next = float(t_next)
        if not t_next >= self.time:
            raise ValueRangeError(f"advance(t_next={t_next!r}) of a system: t_next must not be before the system "
                                  f"time {self.time!r}")
        h = self.step_size
        self._y = None
        while self.time < t_next:
            t, starting, ending = t_next, self._all, self._all
            if h is not None:
                k = math.floor((self.time - self._t0) / h + 1e-9)   # the last grid point at or before time
                grid = self._t0 + (k + 1) * h
                t = t_next if grid >= t_next - 1e-9 * h else grid
                if self._multirate:
                    starting, ending = self._due(k, t, t_next)
            if self._stale:
                self._read_outputs()
            if self._coupling is not None:
                self._strong_step(t)
            else:
                if self._loop_components:
                    self._solve_loops()
                if self._jacobi:
                    self._jacobi_step(t, starting, ending)
                else:
                    self._gauss_seidel_step(t, ending)
            self.time = t

    def _due(self, k: int, t: float, t_next: float) -> tuple[list[int], list[int]]:
        """The components whose own step starts at grid point k, and those whose step ends at t (point k+1)."""
        if abs(t - (self._t0 + (k + 1) * self.step_size)) > 1e-9 * self.step_size:
            raise ValueRangeError(f"advance(t_next={t_next!r}): with component step_sizes the system advances to "
                                  f"points of its grid start_time + k * {self.step_size!r} only")
        return ([i for i, m in enumerate(self._every) if k % m == 0],
                [i for i, m in enumerate(self._every) if (k + 1) % m == 0])

    def get_outputs(self, names: Sequence[str] | None = None) -> np.ndarray:
        """System outputs by name (all `output_names` when None), as read right after the last step."""
        self._read_outputs()
        y = self._y
        if y is None:
            y = self._y = np.array([v for values in self._outputs for v in values], dtype=float)
        if names is None:
            return y.copy()
        try:
            return y[[self._output_position[n] for n in names]]
        except KeyError:
            bad = next(n for n in names if n not in self._output_position)
            raise VariableError(f"system output {bad!r} does not exist{suggest(bad, self.output_names)}; outputs "
                                f"are COMPONENT.VARIABLE: {', '.join(self.output_names[:12])}") from None

    def get_state(self) -> np.ndarray:
        """The components' continuous states, concatenated in the order of `state_names`."""
        parts = [np.asarray(p.get_state(), dtype=float).reshape(-1) for p in self.components.values()
                 if p.state_names]
        return np.concatenate(parts) if parts else np.zeros(0)

    def set_state(self, x: np.ndarray) -> None:
        """Overwrite the components' continuous states (ordered as `state_names`)."""
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != (len(self.state_names),):
            raise ValueRangeError(f"set_state of a system: expected {len(self.state_names)} values "
                                  f"{self.state_names}, got shape {x.shape}")
        k = 0
        for n, plant in self.components.items():
            m = len(plant.state_names)
            if m:
                with _named(n, "set_state", self.time):
                    plant.set_state(x[k:k + m])
                k += m
        self._stale = True

    def close(self) -> None:
        """Close every component (idempotent as the components are)."""
        if self._coupling is not None:
            self._coupling.close()
        for plant in self.components.values():
            plant.close()

    def __enter__(self) -> System:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"System({', '.join(self.names)}; {len(self.connections)} connections, {self.algorithm})"

    # -- master algorithms -------------------------------------------------------------------------------

    def _jacobi_step(self, t: float, starting: Sequence[int], ending: Sequence[int]) -> None:
        """Components from the outputs of the last communication point (inputs set as their own step starts),
        then the outputs of those whose step ends at t read."""
        links, outputs, name, what = self._links, self._outputs, "", "set_inputs"
        try:
            for i in starting:
                name, plant, wires = links[i]
                if wires:
                    plant.set_inputs({w.end: w.gain * outputs[w.source][w.output] + w.bias for w in wires})
            what = "advance"
            for i in ending:
                name, plant, _ = links[i]
                plant.advance(t)
            what = "get_outputs"
            for i in ending:
                name, plant, _ = links[i]
                outputs[i] = plant.get_outputs().tolist()
        except Exception as e:
            raise _failure(name, what, self.time, e) from e

    def _gauss_seidel_step(self, t: float, ending: Sequence[int]) -> None:
        """Components in connection order, each from the newest outputs of those stepped before it."""
        links, outputs, name = self._links, self._outputs, ""
        try:
            for i in self._order:
                if ending is not self._all and i not in ending:
                    continue
                name, plant, wires = links[i]
                if wires:
                    plant.set_inputs({w.end: w.gain * outputs[w.source][w.output] + w.bias for w in wires})
                plant.advance(t)
                outputs[i] = plant.get_outputs().tolist()
        except Exception as e:
            raise _failure(name, "step", self.time, e) from e

    def _strong_step(self, t: float) -> None:
        """The coupled CVODE to t, then each component's own advance (its time, outputs and checks) to t."""
        try:
            self._coupling.advance(t)
        except TerminationRequested as e:
            name = next((n for n, p in self.components.items() if p.terminated is not None), self.names[0])
            raise _failure(name, "advance", self.time, e) from e
        links, outputs, name = self._links, self._outputs, ""
        try:
            for i in self._all:
                name, plant, _ = links[i]
                plant.advance(t)
                outputs[i] = plant.get_outputs().tolist()
        except Exception as e:
            raise _failure(name, "advance", self.time, e) from e

    def _strong_coupling(self) -> StrongCoupling:
        """The one CVODE over the components' states (all Model Exchange FMUPlants), exchanging in the order of
        the connections whose source output feeds through from a connected input of its component."""
        steppers = []
        for n, plant in self.components.items():
            stepper = getattr(plant, "stepper", None)
            if not isinstance(stepper, ModelExchangeStepper):
                kind = f"{type(plant).__name__}, {getattr(plant, 'interface', 'no FMU interface')}"
                raise OptionError(f"algorithm='strong' integrates in-process Model Exchange FMUPlants together; "
                                  f"component {n!r} ({kind}) is not one: open it with interface='ModelExchange' "
                                  f"and isolated=False, or use algorithm='jacobi' or 'gauss-seidel'")
            steppers.append(stepper)
        if self._multirate:
            raise OptionError("step_sizes: with algorithm='strong' the components share one integrator; give none")
        for n, wires in zip(self.names, self._wires):
            for w in wires:
                if self.components[n].variables[w.end].variability != "continuous":
                    raise OptionError(f"connection {w.start} -> {n}.{w.end}: a discrete input changes in Event Mode "
                                      f"only, and algorithm='strong' sets connected inputs at every right-hand side;"
                                      f" connect continuous inputs, or use algorithm='jacobi' or 'gauss-seidel'")

        def feeds(w: _Wire) -> bool:
            source = self.names[w.source]
            driven = [x.end for x in self._wires[w.source]]
            return bool(self.interfaces[source].depends(w.start.split(".", 1)[1], driven) & set(driven))
        order = _gauss_seidel_order(self.names, [[w for w in ws if feeds(w)] for ws in self._wires])
        plants = list(self.components.values())
        steps = [p.max_step for p in plants if p.max_step is not None]
        return StrongCoupling(self.names, steppers, [p.output_names for p in plants], self._wires, order,
                              self._solve_loops, self.loop_tolerance, min(p.rtol for p in plants),
                              min(p.atol for p in plants), min(steps, default=None))

    def _solve_loops(self, exchange: Callable[[int], float] | None = None) -> None:
        """Fixed-point iteration on the algebraic loops at the current time (states fixed); see the module doc.

        exchange(i): sets component i's connected inputs, reads its outputs, returns the largest relative input
        change (this system's `_exchange` through the plants, or a strong coupling's inside its CVODE)."""
        if not self._loop_components:
            return
        exchange = exchange or self._exchange
        change = math.inf
        for _ in range(self.loop_max_iterations):
            change = max(exchange(i) for i in self._loop_components)
            if change <= self.loop_tolerance:
                return
        loop = self.loops[0]
        raise SimulationError(f"algebraic loop {' -> '.join(loop + loop[:1])} did not converge at t={self.time}: "
                              f"a loop input still changed by {change:.3g} (relative to max(1, |u|)) after "
                              f"{self.loop_max_iterations} fixed-point iterations (loop_tolerance="
                              f"{self.loop_tolerance:g}); is the loop gain below 1?")

    def _exchange(self, i: int) -> float:
        """Set component i's connected inputs from the current outputs and read its outputs again; the largest
        change of an input relative to max(1, |u|) (inf on the first exchange)."""
        name, plant, wires = self._links[i]
        outputs, held = self._outputs, self._held_connected.get(i, {})
        values = {w.end: w.value(outputs) for w in wires}
        with _named(name, "set_inputs", self.time):
            if values:
                plant.set_inputs(values)
            outputs[i] = plant.get_outputs().tolist()
        self._held_connected[i] = values
        self._y = None
        return max((abs(v - held.get(k, math.inf)) / max(1.0, abs(v)) for k, v in values.items()), default=0.0)

    def _read_outputs(self) -> None:
        """Re-read every component's outputs if an input, parameter or state changed since the last read."""
        if self._stale:
            for i, (name, plant, _) in enumerate(self._links):
                with _named(name, "get_outputs", self.time):
                    self._outputs[i] = plant.get_outputs().tolist()
            self._stale = False
            self._y = None

    def _by_component(self, values: Mapping[str, float], valid: Mapping[str, Any] | Sequence[str] | None,
                      kind: str) -> dict[str, dict[str, float]]:
        """{component: {variable: value}} of COMPONENT.VARIABLE names, each checked against `valid`."""
        out: dict[str, dict[str, float]] = {}
        for name, value in values.items():
            if valid is not None and name not in valid:
                listed = list(valid)
                hint = " (it is driven by a connection)" if kind == "input" and name in self._driven_names() else ""
                raise VariableError(f"unknown system {kind} {name!r}{hint}{suggest(name, listed)}; valid: "
                                    f"{', '.join(listed[:12]) or 'none'}{', ...' if len(listed) > 12 else ''}")
            component, variable = self._split(name, f"system {kind}")
            out.setdefault(component, {})[variable] = value
        return out

    def _driven_names(self) -> set[str]:
        return {f"{self.names[i]}.{w.end}" for i, wires in enumerate(self._wires) for w in wires}


class _named:
    """Context manager: an exception from component `name` re-raised as one naming it, the call and the time."""

    __slots__ = ("name", "what", "time")

    def __init__(self, name: str, what: str, time: float) -> None:
        self.name, self.what, self.time = name, what, time

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind: type | None, e: BaseException | None, tb: object) -> None:
        if isinstance(e, Exception):
            raise _failure(self.name, self.what, self.time, e) from e


def _failure(name: str, what: str, time: float, e: Exception) -> Exception:
    """The exception `e` of component `name` as one whose message names the component (class kept where ours)."""
    message = f"component {name!r} ({what} at t={time:g}): {e}"
    if isinstance(e, TerminationRequested):
        return TerminationRequested(message, e.time)
    if isinstance(e, CosimError):
        try:
            return type(e)(message)
        except TypeError:
            pass
    return SimulationError(message)


def _check_options(algorithm: str, step_size: float | None, loops: str, tolerance: float, iterations: int) -> None:
    if algorithm not in ALGORITHMS:
        raise OptionError(f"algorithm={algorithm!r}{suggest(str(algorithm), ALGORITHMS)}; valid: "
                          f"{', '.join(ALGORITHMS)}")
    if step_size is not None and not (isinstance(step_size, (int, float)) and math.isfinite(step_size)
                                      and step_size > 0):
        raise OptionError(f"step_size={step_size!r}; it must be a positive finite number or None")
    if loops not in LOOP_POLICIES:
        raise OptionError(f"algebraic_loops={loops!r}; valid: {', '.join(LOOP_POLICIES)}")
    if not (math.isfinite(tolerance) and tolerance > 0):
        raise OptionError(f"loop_tolerance={tolerance!r}; it must be a positive finite number")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise OptionError(f"loop_max_iterations={iterations!r}; it must be a positive integer")


def _check_component_names(names: Sequence[str]) -> None:
    for n in names:
        if not isinstance(n, str) or not n or "." in n or n != n.strip():
            raise VariableError(f"component name {n!r}: it must be a non-empty name without '.' or surrounding "
                                f"blanks (system variables are COMPONENT.VARIABLE)")


def _cycles(graph: Mapping[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of `graph` that contain a cycle, each as one cycle through it."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            scc = []
            while True:
                w = stack.pop()
                on.discard(w)
                scc.append(w)
                if w == v:
                    break
            if len(scc) > 1 or v in graph.get(v, ()):
                found.append(_cycle_in(set(scc), graph))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def _cycle_in(scc: set[str], graph: Mapping[str, set[str]]) -> list[str]:
    """One cycle through the strongly connected `scc`, from its smallest node, following the smallest successor
    inside it until a node repeats."""
    path, seen, v = [], {}, min(scc)
    while v not in seen:
        seen[v] = len(path)
        path.append(v)
        v = min(w for w in graph.get(v, ()) if w in scc)
    return path[seen[v]:]


def _gauss_seidel_order(names: Sequence[str], wires: Sequence[Sequence[_Wire]]) -> list[int]:
    """Topological order of the components by connection; in a cycle the first declared of those left goes
    first (its inputs from the others then hold the last communication point's values)."""
    sources = [{w.source for w in ws if w.source != i} for i, ws in enumerate(wires)]
    order: list[int] = []
    left = list(range(len(names)))
    while left:
        ready = [i for i in left if not (sources[i] & set(left))]
        chosen = ready[0] if ready else left[0]
        order.append(chosen)
        left.remove(chosen)
    return order
