"""The master algorithms of a system (cosim.plants.system) over its components, each prepared once as a `Link`.

A Link resolves the wires into its component to (source, output, gain, bias) terms; an FMUPlant's connected
inputs become one `InputPort` (`FMUPlant.set_port`: no name lookups, one batched fmi*Set per type, the values
still checked) and its step `FMUPlant.advance_outputs` (doStep or CVODE, the outputs read once and checked). Any
other Plant is reached by name through the Plant protocol. `Master` keeps the outputs of every component as of
the last communication point and moves them: Jacobi, Gauss-Seidel, the exchange of one component, and the
fixed-point iteration of algebraic loops. A component's failure is re-raised naming it, the call and the time.
"""
from __future__ import annotations

import math
from functools import partial
from itertools import chain
from typing import Callable, Protocol, Sequence, runtime_checkable

import numpy as np

from cosim.errors import CosimError, SimulationError, TerminationRequested
from cosim.plants.base import Plant
from cosim.plants.connections import Wire

Exchange = Callable[[int], float]


@runtime_checkable
class PreparedPlant(Protocol):
    """A plant that takes a fixed tuple of inputs prepared once, and steps returning its outputs (FMUPlant)."""

    def input_port(self, names: Sequence[str]) -> object:
        """These inputs, checked once, for `set_port`."""

    def set_port(self, port: object, values: list[float]) -> None:
        """Set the inputs of `port` to `values`, in its order."""

    def advance_outputs(self, t_next: float) -> list[float]:
        """Advance to t_next and return every output as a list."""


class Link:
    """One component as the master algorithms reach it: `inputs(outputs)` its connected inputs, `set_inputs`
    sets them (in the order of the wires), `step(t)` advances it and returns its outputs, `read()` reads them."""

    __slots__ = ("name", "plant", "wires", "ends", "terms", "set_inputs", "step")

    def __init__(self, name: str, plant: Plant, wires: Sequence[Wire]) -> None:
        self.name, self.plant, self.wires = name, plant, tuple(wires)
        self.ends = tuple(w.end for w in self.wires)
        self.terms = tuple((w.source, w.output, w.gain, w.bias) for w in self.wires)
        self.set_inputs: Callable[[list[float]], None] = self._set_by_name
        self.step: Callable[[float], list[float]] = self._step_by_name
        if isinstance(plant, PreparedPlant):
            if self.wires:
                self.set_inputs = partial(plant.set_port, plant.input_port(self.ends))
            self.step = plant.advance_outputs

    def inputs(self, outputs: Sequence[Sequence[float]]) -> list[float]:
        """The connected inputs from the outputs of every component: end = gain * source + bias."""
        return [g * outputs[s][k] + b for s, k, g, b in self.terms]

    def read(self) -> list[float]:
        """The component's outputs, as a list."""
        return self.plant.get_outputs().tolist()

    def _set_by_name(self, values: list[float]) -> None:
        self.plant.set_inputs(dict(zip(self.ends, values)))

    def _step_by_name(self, t: float) -> list[float]:
        self.plant.advance(t)
        return self.plant.get_outputs().tolist()


class Master:
    """The outputs of a system's components at the last communication point and the algorithms that move them.

    links: the components. order: the Gauss-Seidel order (cosim.plants.graph). loops: the algebraic loops (as
    cycles of COMPONENT.VARIABLE) and loop_components the components on them; tolerance and max_iterations: the
    fixed-point iteration's stopping rule (cosim.plants.system's module docstring).
    """

    def __init__(self, links: Sequence[Link], order: Sequence[int], loops: Sequence[Sequence[str]],
                 loop_components: Sequence[int], tolerance: float, max_iterations: int) -> None:
        self.links = tuple(links)
        self.order = list(order)
        self.loops, self.loop_components = [list(c) for c in loops], list(loop_components)
        self.tolerance, self.max_iterations = tolerance, max_iterations
        self.outputs: list[list[float]] = [[0.0] * len(link.plant.output_names) for link in self.links]
        self._held: dict[int, list[float]] = {}   # per component: the connected inputs `exchange` last set
        self._stale = True                        # outputs may have changed since they were read
        self._y: np.ndarray | None = None         # all outputs as one array, built on demand

    def invalidate(self, forget_inputs: bool = False) -> None:
        """An input, parameter or state changed outside the algorithms: re-read the outputs before using them
        (and, with forget_inputs, count the next exchange of every component as a first one: after a reset)."""
        self._stale = True
        if forget_inputs:
            self._held.clear()

    def y(self, time: float) -> np.ndarray:
        """Every component's outputs, concatenated (read again first if they may have changed); do not modify."""
        if self._stale:
            self.read_outputs(time)
        y = self._y
        if y is None:
            y = self._y = np.array(list(chain.from_iterable(self.outputs)), dtype=float)
        return y

    def read_outputs(self, time: float) -> None:
        """Re-read every component's outputs if an input, parameter or state changed since the last read."""
        if self._stale:
            for i, link in enumerate(self.links):
                with named(link.name, "get_outputs", time):
                    self.outputs[i] = link.read()
            self._stale = False
            self._y = None

    def jacobi(self, t: float, time: float, starting: Sequence[int] | None = None,
               ending: Sequence[int] | None = None) -> None:
        """Components from the outputs of the last communication point: the inputs of those whose own step
        starts now set, then those whose step ends at t stepped there and their outputs read (None: all)."""
        links, outputs, link, what = self.links, self.outputs, None, "set_inputs"
        try:
            for link in links if starting is None else (links[i] for i in starting):
                if link.terms:
                    link.set_inputs(link.inputs(outputs))
            what = "advance"
            for i in range(len(links)) if ending is None else ending:
                link = links[i]
                outputs[i] = link.step(t)
        except Exception as e:
            raise component_error(link.name, what, time, e) from e
        self._y = None

    def gauss_seidel(self, t: float, time: float, ending: Sequence[int] | None = None) -> None:
        """Components in the Gauss-Seidel order, each from the newest outputs of those stepped before it (only
        those whose own step ends at t; None: all)."""
        links, outputs, link = self.links, self.outputs, None
        try:
            for i in self.order:
                if ending is not None and i not in ending:
                    continue
                link = links[i]
                if link.terms:
                    link.set_inputs(link.inputs(outputs))
                outputs[i] = link.step(t)
        except Exception as e:
            raise component_error(link.name, "step", time, e) from e
        self._y = None

    def step_all(self, t: float, time: float) -> None:
        """Every component's own step to t, its inputs as they are (a strong coupling has set them)."""
        link = None
        try:
            for i, link in enumerate(self.links):
                self.outputs[i] = link.step(t)
        except Exception as e:
            raise component_error(link.name, "advance", time, e) from e
        self._y = None

    def exchange(self, i: int, time: float) -> float:
        """Set component i's connected inputs from the current outputs and read its outputs again; the largest
        change of an input relative to max(1, |u|) (inf on the first exchange)."""
        link, outputs = self.links[i], self.outputs
        values = link.inputs(outputs)
        with named(link.name, "set_inputs", time):
            if values:
                link.set_inputs(values)
            outputs[i] = link.read()
        held = self._held.get(i)
        self._held[i] = values
        self._y = None
        if held is None:
            return math.inf if values else 0.0
        return max((abs(v - h) / max(1.0, abs(v)) for v, h in zip(values, held)), default=0.0)

    def initial_exchange(self, time: float) -> None:
        """After a reset: each component's connected inputs set in the Gauss-Seidel order, the loops solved."""
        self.read_outputs(time)
        for i in self.order:
            self.exchange(i, time)
        self.solve_loops(time)

    def solve_loops(self, time: float, exchange: Exchange | None = None) -> None:
        """Fixed-point iteration on the algebraic loops at `time` (states fixed); exchange(i): sets component i's
        connected inputs, reads its outputs, returns the largest relative input change (`Master.exchange` by
        default, or a strong coupling's inside its CVODE)."""
        if not self.loop_components:
            return
        exchange = exchange or partial(_exchange_at, self, time)
        change = math.inf
        for _ in range(self.max_iterations):
            change = max(exchange(i) for i in self.loop_components)
            if change <= self.tolerance:
                return
        loop = self.loops[0]
        raise SimulationError(f"algebraic loop {' -> '.join(loop + loop[:1])} did not converge at t={time}: "
                              f"a loop input still changed by {change:.3g} (relative to max(1, |u|)) after "
                              f"{self.max_iterations} fixed-point iterations (loop_tolerance="
                              f"{self.tolerance:g}); is the loop gain below 1?")


def _exchange_at(master: Master, time: float, i: int) -> float:
    return master.exchange(i, time)


class named:
    """Context manager: an exception from component `name` re-raised as one naming it, the call and the time."""

    __slots__ = ("name", "what", "time")

    def __init__(self, name: str, what: str, time: float) -> None:
        self.name, self.what, self.time = name, what, time

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind: type | None, e: BaseException | None, tb: object) -> None:
        if isinstance(e, Exception):
            raise component_error(self.name, self.what, self.time, e) from e


def component_error(name: str, what: str, time: float, e: Exception) -> Exception:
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
