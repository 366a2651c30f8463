"""Algorithms: how the plant is stepped between the sampling instants (libcosim's term).

`PerSample`: one sample at a time, `substeps` communication steps of one tick each, u_{k-1} held for the delay
the timing part gives. `OpenLoopBlocks`: a run of equal inputs in one `SampledPlant.advance_sampled` call, for an
open-loop schedule (no per-step Python above the plant).
"""
from __future__ import annotations

import time as wallclock
from typing import Iterator, Mapping

import numpy as np

from cosim.plants.base import Plant, SampledPlant
from cosim.record import RunTables

OPEN_LOOP_BLOCK = 1024  # steps per advance_sampled call at most: rows and progress stream at this granularity


class PerSample:
    """Advances the plant from t_k to t_{k+1} = t_k + substeps * tick (t_n = start + n * tick, as TimeBase.at)."""

    def __init__(self, plant: Plant, start: float, tick: float, substeps: int, added_inputs: tuple[str, ...]):
        self.plant, self.start, self.tick, self.substeps = plant, start, tick, substeps
        self.added_inputs = added_inputs  # set from t_k even while the controller's u_{k-1} is held

    def advance(self, k: int, delay: int, inputs: Mapping[str, float]) -> None:
        """Hold u_{k-1} for `delay` ticks (the manipulators' added inputs act from t_k), then apply `inputs`."""
        set_inputs, advance, start, tick = self.plant.set_inputs, self.plant.advance, self.start, self.tick
        first = k * self.substeps + 1
        if delay:
            if self.added_inputs:
                set_inputs({n: inputs[n] for n in self.added_inputs})
            for n in range(first, first + delay):
                advance(start + n * tick)
        set_inputs(inputs)
        for n in range(first + delay, (k + 1) * self.substeps + 1):
            advance(start + n * tick)


class OpenLoopBlocks:
    """Steps the samples k0..k1-1 of equal inputs in one `advance_sampled` call, writing the outputs straight into
    the run's tables; per step, plant_time is the block's time divided by its steps."""

    def __init__(self, plant: SampledPlant, tables: RunTables, grid: np.ndarray) -> None:
        self.plant, self.tables, self.grid = plant, tables, grid

    def blocks(self) -> Iterator[tuple[int, int]]:
        """(k0, k1) of the runs of equal applied inputs, cut to at most OPEN_LOOP_BLOCK steps each."""
        return equal_runs(self.tables.inputs, OPEN_LOOP_BLOCK)

    def advance(self, k0: int, k1: int, latency: float) -> None:
        """Samples k0..k1-1; on an error or a termination request too, the tables hold the samples completed."""
        tables, names = self.tables, self.tables.input_names
        self.plant.set_inputs(dict(zip(names, tables.inputs[k0].tolist())))
        t1, reached = wallclock.perf_counter(), k0
        try:
            self.plant.advance_sampled(self.grid[k0 + 1:k1 + 1], tables.outputs[k0 + 1:k1 + 1])
            reached = k1
        except BaseException as e:
            reached = k0 + getattr(e, "samples_done", 0)
            raise
        finally:
            columns = tables.timing
            columns["online_latency"][k0:reached] = latency
            columns["applied_delay"][k0:reached] = 0.0
            columns["plant_time"][k0:reached] = (wallclock.perf_counter() - t1) / (k1 - k0)
            tables.measured, tables.done = reached + 1, reached


def equal_runs(applied: np.ndarray, longest: int) -> Iterator[tuple[int, int]]:
    """(k0, k1) of the runs of equal rows of `applied`, cut to at most `longest` steps each."""
    n = len(applied)
    changes = np.flatnonzero(np.any(applied[1:] != applied[:-1], axis=1)) + 1 if n else np.zeros(0, int)
    bounds = [0, *changes.tolist(), n]
    for a, b in zip(bounds[:-1], bounds[1:]):
        for k0 in range(a, b, longest):
            yield k0, min(k0 + longest, b)
