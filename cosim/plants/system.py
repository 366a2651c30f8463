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
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Literal, Mapping, Sequence

import numpy as np
from fmpy.model_description import BaseUnit, ModelDescription

from cosim.errors import OptionError, TerminationRequested, ValueRangeError, VariableError
from cosim.plants.base import Plant
from cosim.plants.connections import TYPE_GROUPS, Connection, Interface, resolve, split_name, unit_conversion
from cosim.plants.fmu import FMUPlant
from cosim.plants.graph import cycles, feedthrough_graph, gauss_seidel_order, reachable
from cosim.plants.isolated import IsolatedPlant
from cosim.plants.masters import Link, Master, component_error, named
from cosim.plants.strong import StrongCoupling, strong_coupling
from cosim.tempdirs import one_orphan_scan
from cosim.variables import suggest

__all__ = ["ALGORITHMS", "Algorithm", "Connection", "Interface", "LOOP_POLICIES", "LoopPolicy", "System",
           "TYPE_GROUPS", "unit_conversion"]

Algorithm = Literal["jacobi", "gauss-seidel", "strong"]
LoopPolicy = Literal["refuse", "iterate"]
ALGORITHMS = ("jacobi", "gauss-seidel", "strong")
LOOP_POLICIES = ("refuse", "iterate")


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
    parallel: Jacobi only: the components step at once, on a thread pool of one thread per component (ctypes
        releases the GIL in each FMI call, so components whose doStep takes long step side by side; the same
        numbers). It pays when a doStep takes much longer than the hand-over (tens of microseconds); the
        components' FMUs must allow instances of theirs to be called from other threads.
    """

    def __init__(self, components: Mapping[str, Plant], connections: Sequence[Connection | tuple[str, str]] = (),
                 *, interfaces: Mapping[str, Interface] | None = None, algorithm: Algorithm = "jacobi",
                 step_size: float | None = None, step_sizes: Mapping[str, float] | None = None,
                 algebraic_loops: LoopPolicy = "refuse",
                 loop_tolerance: float = 1e-10, loop_max_iterations: int = 100, parallel: bool = False) -> None:
        _check_options(algorithm, step_size, algebraic_loops, loop_tolerance, loop_max_iterations)
        if parallel and algorithm != "jacobi":
            raise OptionError(f"parallel=True steps the components at once, which only algorithm='jacobi' does "
                              f"(got algorithm={algorithm!r})")
        self.names: tuple[str, ...] = tuple(components)
        self.components: dict[str, Plant] = dict(components)
        _check_component_names(self.names)
        self.algorithm, self.step_size, self.algebraic_loops = algorithm, step_size, algebraic_loops
        self._jacobi = algorithm == "jacobi"
        self.loop_tolerance, self.loop_max_iterations = float(loop_tolerance), int(loop_max_iterations)
        given = interfaces or {}
        self.interfaces = {n: given.get(n) or Interface.of_plant(p) for n, p in self.components.items()}
        self.connections: tuple[Connection, ...] = tuple(c if isinstance(c, Connection) else Connection(*c)
                                                         for c in connections)
        self._wires = resolve(self.connections, self.components, self.interfaces)   # per target component
        self._declare_names()
        self.loops: list[list[str]] = cycles(feedthrough_graph(self.components, self.interfaces, self._wires))
        index = {n: i for i, n in enumerate(self.names)}
        loop_components = sorted({index[v.split(".", 1)[0]] for loop in self.loops for v in loop})
        self._every = self._decimation(step_sizes or {})   # component steps, in units of step_size
        self._multirate = any(m > 1 for m in self._every)
        self._check_loops(loop_components)
        links = [Link(n, self.components[n], self._wires[i]) for i, n in enumerate(self.names)]
        self.parallel = bool(parallel)
        self._pool = ThreadPoolExecutor(len(links), "cosim-system") if parallel and len(links) > 1 else None
        self._master = Master(links, gauss_seidel_order(self._wires), self.loops, loop_components,
                              self.loop_tolerance, self.loop_max_iterations, self._pool)
        self._coupling: StrongCoupling | None = None
        if algorithm == "strong":
            if self._multirate:
                raise OptionError("step_sizes: with algorithm='strong' the components share one integrator; "
                                  "give none")
            self._coupling = strong_coupling(self.components, self.interfaces, self._wires, self._solve_loops,
                                             self.loop_tolerance)
        self._t0 = 0.0
        self.time = 0.0
        try:
            self.reset()
        except BaseException:
            if self._coupling is not None:  # the components step alone again
                self._coupling.close()
            if self._pool is not None:
                self._pool.shutdown()
            raise

    @classmethod
    def from_fmus(cls, fmus: Mapping[str, str | os.PathLike], connections: Sequence[Connection | tuple[str, str]]
                  = (), *, start_values: Mapping[str, float] | None = None, isolated: bool = False,
                  plant_options: Mapping[str, Any] | None = None, interfaces: Mapping[str, Interface] | None = None,
                  descriptions: Mapping[str, ModelDescription] | None = None, **options: Any) -> System:
        """A system of FMUPlants (instance names = component names), interfaces read from each FMU with fmpy.

        start_values: COMPONENT.VARIABLE -> value, each FMUPlant's own start values (applied at every reset).
        isolated: each FMU in a worker process of its own (IsolatedPlant), so a native crash ends only the run.
        plant_options: further FMUPlant (or IsolatedPlant) keyword arguments, the same for every component.
        interfaces: name -> Interface where the caller has read it already (else from the plant's model
            description, or the file). descriptions: name -> its FMU's model description where the caller has
            read it already with cosim.plants.archive.read_description (FMUPlant's model_description).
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
            with one_orphan_scan():  # each component's extraction folder: one scan of the temp root for all
                for name, path in fmus.items():
                    read = {"model_description": descriptions[name]} if descriptions and not isolated else {}
                    with named(name, "instantiating its FMU", 0.0):
                        plants[name] = kind(path, instance_name=name, start_values=per_component.get(name),
                                            **(plant_options or {}), **read)
            known = dict(interfaces or {})
            for n, plant in plants.items():
                if n not in known:
                    known[n] = Interface.of_description(plant.model_description) if isinstance(plant, FMUPlant) \
                        else Interface.of_fmu(fmus[n])
            return cls(plants, connections, interfaces=known, **options)
        except BaseException:
            for plant in plants.values():
                plant.close()
            raise

    # -- construction ------------------------------------------------------------------------------------

    def _check_loops(self, loop_components: Sequence[int]) -> None:
        """Refuse an algebraic loop (policy "refuse"), or one with a component on a longer step, naming it."""
        if not self.loops:
            return
        loop = self.loops[0]
        if self.algebraic_loops == "refuse":
            raise VariableError(f"algebraic loop (a cycle of direct feedthrough): {' -> '.join(loop + loop[:1])}; "
                                f"break it with a component that has no direct feedthrough, or pass "
                                f"algebraic_loops='iterate' to solve it by fixed-point iteration")
        if any(self._every[i] > 1 for i in loop_components):
            raise OptionError(f"algebraic loop {' -> '.join(loop + loop[:1])} has a component on a longer step "
                              f"(step_sizes): not supported with algebraic_loops='iterate'; give the loop's "
                              f"components the system's step_size")

    def _decimation(self, step_sizes: Mapping[str, float]) -> list[int]:
        """Each component's step as an integer multiple of the system's step_size (1 when not given)."""
        every = [1] * len(self.names)
        for name, size in step_sizes.items():
            if name not in self.components:
                raise VariableError(f"step_sizes: no component {name!r}{suggest(name, self.names)}; components: "
                                    f"{', '.join(self.names)}")
            ratio = size / self.step_size if self.step_size and size > 0 else math.nan
            if not (math.isfinite(ratio) and ratio >= 1 and abs(ratio - round(ratio)) <= 1e-9 * ratio):
                raise OptionError(f"step_sizes[{name!r}]={size!r}: a component's step must be a positive integer "
                                  f"multiple of the system's step_size={self.step_size!r}")
            every[self.names.index(name)] = round(ratio)
        return every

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
        graph, free = feedthrough_graph(self.components, self.interfaces, self._wires), set(self.input_names)
        reach: dict[str, set[str]] = {y: set() for y in self.output_names}
        for u in self.input_names:
            for y in reachable(graph, u) & reach.keys():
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
            with named(n, "reset", start_time):
                plant.reset(by_component.get(n), start_time=start_time)
        self.time = self._t0 = float(start_time)
        self._master.invalidate(forget_inputs=True)
        self._master.initial_exchange(self.time)

    def set_inputs(self, values: Mapping[str, float]) -> None:
        """Set system inputs (unconnected component inputs, COMPONENT.VARIABLE); held until changed."""
        for n, sub in self._by_component(values, self._free_inputs, "input").items():
            with named(n, "set_inputs", self.time):
                self.components[n].set_inputs(sub)
            self._master.invalidate()

    def set_parameters(self, values: Mapping[str, float]) -> None:
        """Change component parameters (COMPONENT.VARIABLE) between communication points."""
        for n, sub in self._by_component(values, self.parameter_names, "parameter").items():
            with named(n, "set_parameters", self.time):
                self.components[n].set_parameters(sub)
            self._master.invalidate()

    def advance(self, t_next: float) -> None:
        """Step the system from `self.time` to `t_next` through the communication points (class docstring)."""
        t_next = float(t_next)
        if not t_next >= self.time:
            raise ValueRangeError(f"advance(t_next={t_next!r}) of a system: t_next must not be before the system "
                                  f"time {self.time!r}")
        h, t0, master, time = self.step_size, self._t0, self._master, self.time
        while time < t_next:
            t, starting, ending = t_next, None, None
            if h is not None:
                k = math.floor((time - t0) / h + 1e-9)   # the last grid point at or before time
                grid = t0 + (k + 1) * h
                t = t_next if grid >= t_next - 1e-9 * h else grid
                if self._multirate:
                    starting, ending = self._due(k, t, t_next)
            master.read_outputs(time)
            if self._coupling is not None:
                self._strong_step(t)
            else:
                if self.loops:
                    master.solve_loops(time)
                if self._jacobi:
                    master.jacobi(t, time, starting, ending)
                else:
                    master.gauss_seidel(t, time, ending)
            self.time = time = t

    def _due(self, k: int, t: float, t_next: float) -> tuple[list[int], list[int]]:
        """The components whose own step starts at grid point k, and those whose step ends at t (point k+1)."""
        if abs(t - (self._t0 + (k + 1) * self.step_size)) > 1e-9 * self.step_size:
            raise ValueRangeError(f"advance(t_next={t_next!r}): with component step_sizes the system advances to "
                                  f"points of its grid start_time + k * {self.step_size!r} only")
        return ([i for i, m in enumerate(self._every) if k % m == 0],
                [i for i, m in enumerate(self._every) if (k + 1) % m == 0])

    def get_outputs(self, names: Sequence[str] | None = None) -> np.ndarray:
        """System outputs by name (all `output_names` when None), as read right after the last step."""
        if names is None:
            return self._master.new_y(self.time)
        y = self._master.y(self.time)
        try:
            return y[[self._output_position[n] for n in names]]
        except KeyError:
            bad = next(n for n in names if n not in self._output_position)
            raise VariableError(f"system output {bad!r} does not exist{suggest(bad, self.output_names)}; outputs "
                                f"are COMPONENT.VARIABLE: {', '.join(self.output_names[:12])}") from None

    @property
    def resume_refusal(self) -> str | None:
        """Why a run on this system cannot be resumed from a file (cosim.checkpoint), None when it can: a component's
        own reason (e.g. a Co-Simulation FMU), and a Jacobi master, which holds each connected input over a
        communication step at a value from the outputs of the last point: state that `get_state` (the components'
        continuous states) does not cover, where `set_state` at t_K exchanges the outputs of t_K. Gauss-Seidel and
        the strong coupling exchange at t_K what `set_state` does (the outputs of the states at t_K, in
        direct-feedthrough order), so their state is `get_state`."""
        for name, plant in self.components.items():
            reason = getattr(plant, "resume_refusal", f"{type(plant).__name__} does not say that get_state() holds "
                                                      f"all of its state")
            if reason:
                return f"component {name!r} of the system: {reason}"
        if self.algorithm == "jacobi":
            return ("the system's jacobi master holds each connected input over a communication step at a value from "
                    "the outputs of the last communication point: state that get_state() (the components' continuous "
                    "states) does not cover, so a resumed run would start its step at t_K from other inputs; use "
                    "algorithm='gauss-seidel' or 'strong' to resume")
        return None

    def get_state(self) -> np.ndarray:
        """The components' continuous states, concatenated in the order of `state_names`."""
        parts = [np.asarray(p.get_state(), dtype=float).reshape(-1) for p in self.components.values()
                 if p.state_names]
        return np.concatenate(parts) if parts else np.zeros(0)

    def set_state(self, x: np.ndarray) -> None:
        """Overwrite the components' continuous states (ordered as `state_names`), then exchange the connected values
        as `reset` does (from the outputs at the new states, in direct-feedthrough order, the loops solved): a
        connected input fed straight through to an output must not keep the value of the states before."""
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != (len(self.state_names),):
            raise ValueRangeError(f"set_state of a system: expected {len(self.state_names)} values "
                                  f"{self.state_names}, got shape {x.shape}")
        k = 0
        for n, plant in self.components.items():
            m = len(plant.state_names)
            if m:
                with named(n, "set_state", self.time):
                    plant.set_state(x[k:k + m])
                k += m
        self._master.invalidate()
        self._master.initial_exchange(self.time)

    def close(self) -> None:
        """Close every component (idempotent as the components are)."""
        if self._pool is not None:
            self._pool.shutdown()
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

    # -- the strong coupling and name lookups ------------------------------------------------------------

    def _strong_step(self, t: float) -> None:
        """The coupled CVODE to t, then each component's own advance (its time, outputs and checks) to t."""
        try:
            self._coupling.advance(t)
        except TerminationRequested as e:
            name = next((n for n, p in self.components.items() if p.terminated is not None), self.names[0])
            raise component_error(name, "advance", self.time, e) from e
        self._master.step_all(t, self.time)

    def _solve_loops(self, exchange: Callable[[int], float]) -> None:
        """The fixed-point iteration on the algebraic loops, with a strong coupling's exchange (inside CVODE)."""
        self._master.solve_loops(self.time, exchange)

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
            component, variable = split_name(name, self.names, f"system {kind}")
            out.setdefault(component, {})[variable] = value
        return out

    def _driven_names(self) -> set[str]:
        return {f"{self.names[i]}.{w.end}" for i, wires in enumerate(self._wires) for w in wires}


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
