"""The run loop: the clock, the sampling instants and the controller protocol, and nothing else.

At each t_k = start + k * substeps * tick (integer ticks, no float drift) it measures, lets the manipulators
change the measurement, calls the controller, asks the timing part when u_k reaches the plant, lets the
manipulators change the inputs, has the algorithm advance the plant, lets the manipulators change the plant,
makes a background controller's second call, records the sample in the tables and shows it to the observers.
"""
from __future__ import annotations

import math
import time as wallclock
from typing import Any, Mapping, Sequence

import numpy as np

from cosim.algorithms import OpenLoopBlocks, PerSample
from cosim.errors import ControllerError
from cosim.manipulators import Manipulator, hooks
from cosim.observers import Observer
from cosim.plants.base import Plant
from cosim.record import RunTables
from cosim.timing import IdealTiming


class Execution:
    """One run of `controller` on `plant` over the samples of `tables` (module docstring): `run_samples()` or
    `run_blocks()` fills them."""

    def __init__(self, plant: Plant, controller: Any, tables: RunTables, *, start: float, tick: float,
                 substeps: int, timing: IdealTiming, background: bool, manipulators: Sequence[Manipulator],
                 observers: Sequence[Observer], first: int = 0) -> None:
        self.plant, self.controller, self.tables, self.timing = plant, controller, tables, timing
        self.first = first  # the first sample to run: > 0 for a resumed run (cosim.checkpoint), its rows restored
        self.start, self.tick, self.substeps, self.background = start, tick, substeps, background
        self.manipulators, self.observers = list(manipulators), list(observers)
        self.u_names = tuple(controller.input_names)
        self.y_names = tuple(getattr(controller, "measurement_names", ()))

    def run_samples(self) -> None:
        """The per-sample loop (`PerSample` algorithm): every controller and timing mode, from sample `first`."""
        plant, tables, timing, n_steps, tick = self.plant, self.tables, self.timing, self.tables.n_steps, self.tick
        times, outs, applied, deadline_met = tables.time, tables.outputs, tables.inputs, tables.deadline_met
        latencies, delays, plant_times = (tables.timing[c] for c in ("online_latency", "applied_delay", "plant_time"))
        measures, applies, changes = (hooks(self.manipulators, name) for name in ("measure", "apply", "advanced"))
        observes = [o.observe for o in self.observers]
        u_names, y_names, applied_names = self.u_names, self.y_names, tables.input_names
        advance = PerSample(plant, self.start, tick, self.substeps, applied_names[len(u_names):]).advance
        control, get_outputs, add_diagnostics = self.controller.control, plant.get_outputs, tables.add_diagnostics
        background = self._background if self.background else None
        no_measurement, start, substeps = np.zeros(0), self.start, self.substeps
        perf_counter = wallclock.perf_counter  # looked up per run: a test's fake clock replaces it
        for k in range(self.first, n_steps + 1):
            t_k = start + k * substeps * tick
            times[k], outs[k] = t_k, get_outputs()
            tables.measured = k + 1
            if k == n_steps:
                break
            y = get_outputs(y_names) if y_names else no_measurement
            for measure in measures:
                y = measure(k, y)
            t0 = perf_counter()
            u, diag = _normalize(control(k, t_k, y), u_names, k, t_k)
            latency = perf_counter() - t0
            delay = timing.delay(k, latency)
            inputs = dict(zip(u_names, u))
            for apply in applies:
                apply(k, inputs, plant)
            t1 = perf_counter()
            advance(k, delay, inputs)
            for change in changes:
                change(k, plant)
            plant_time = perf_counter() - t1
            background_diag, met = background(k, t_k, latency) if background else (None, None)
            applied[k] = [inputs[n] for n in applied_names]
            latencies[k], delays[k], plant_times[k] = latency, delay * tick, plant_time
            if deadline_met is not None:  # a clock: the online call's deadline, or the background call's
                deadline_met[k] = bool(met if background else timing.deadline(k, latency, None, None, False))
            tables.done = k + 1
            if diag:
                add_diagnostics(diag, k)
            if background_diag:
                add_diagnostics(background_diag, k)
            for observe in observes:
                observe(k, k + 1, tables)

    def _background(self, k: int, t_k: float, latency: float) -> tuple[Mapping[str, Any] | None, bool | None]:
        """A BackgroundController's call after u_k is applied, with the budget the timing part gives; a call
        past its budget is dropped. Returns its diagnostics and whether step k met its deadline."""
        final = k == self.tables.n_steps - 1
        budget = self.timing.budget(k, latency, final)
        t2 = wallclock.perf_counter()
        diag = self.controller.background(k, t_k, final, budget)
        background_time = wallclock.perf_counter() - t2
        met = self.timing.deadline(k, latency, background_time, budget, final)
        if budget is not None and not met:
            self.controller.drop_background()
        self.tables.timing["background_time"][k] = background_time
        self.tables.timing["background_budget"][k] = math.nan if budget is None else budget
        return diag, met

    def run_blocks(self) -> None:
        """The open-loop path (`OpenLoopBlocks`): the controller's whole schedule at once, the manipulators'
        `schedule` on it, then a block of equal inputs per plant call; online_latency is the schedule's time
        divided by the steps."""
        tables, n_steps, observers = self.tables, self.tables.n_steps, self.observers
        grid = self.start + np.arange(n_steps + 1) * self.tick
        tables.time[:] = grid
        tables.outputs[0] = self.plant.get_outputs()
        tables.measured = 1
        t0 = wallclock.perf_counter()
        u = _checked_schedule(self.controller.schedule(grid[:-1]), self.u_names, grid)
        latency = (wallclock.perf_counter() - t0) / max(n_steps, 1)
        tables.inputs[:, :len(self.u_names)] = u
        for m in self.manipulators:
            m.schedule(tables.inputs, tables.input_names)  # type: ignore[attr-defined]
        algorithm = OpenLoopBlocks(self.plant, tables, grid)
        for k0, k1 in algorithm.blocks():
            try:
                algorithm.advance(k0, k1, latency)
            finally:  # on an error or a termination request too: the steps the plant completed
                if tables.done > k0:
                    for observer in observers:
                        observer.observe(k0, tables.done, tables)


def _checked_schedule(u: Any, names: tuple[str, ...], grid: np.ndarray) -> np.ndarray:
    """An OpenLoop schedule as a (steps, inputs) float array of its own, checked for shape and finiteness."""
    try:
        u = np.array(u, dtype=float)
    except (TypeError, ValueError) as e:
        raise ControllerError(f"controller's schedule returned non-numeric inputs: {e}") from None
    if u.shape != (len(grid) - 1, len(names)):
        raise ControllerError(f"controller's schedule returned an array of shape {u.shape}, expected "
                              f"({len(grid) - 1}, {len(names)}) for {list(names)}")
    bad = np.argwhere(~np.isfinite(u))
    if len(bad):
        k, i = bad[0]
        raise ControllerError(f"controller returned non-finite values at k={k} (t={grid[k]:g}) for {names[i]}: "
                              f"{u[k].tolist()}; nothing was applied to the plant")
    return u


def _normalize(out: Any, names: tuple[str, ...], k: int, t: float) -> tuple[list[float], Mapping[str, Any]]:
    """Split a controller's return into (u as a list, diagnostics) and check u's shape and finiteness."""
    u, diag = (out if isinstance(out, tuple) else (out, _NO_DIAGNOSTICS))
    try:
        u = np.asarray(u, dtype=float).reshape(-1)
    except (TypeError, ValueError) as e:
        raise ControllerError(f"controller returned a non-numeric input at k={k} (t={t:g}): {e}") from None
    if u.shape != (len(names),):
        raise ControllerError(f"controller returned {u.size} input values at k={k} (t={t:g}), expected "
                              f"{len(names)} for {list(names)}")
    values = u.tolist()
    if not all(map(math.isfinite, values)):
        bad = [n for n, v in zip(names, values) if not math.isfinite(v)]
        raise ControllerError(f"controller returned non-finite values at k={k} (t={t:g}) for "
                              f"{', '.join(bad)}: {values}; nothing was applied to the plant")
    return values, diag


_NO_DIAGNOSTICS: Mapping[str, Any] = {}
