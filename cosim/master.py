"""The co-simulation master: sample, call the controller, hold its input (ZOH), disturb, record.

Time is an integer count of ticks (t_n = t_start + n * tick, no float drift). The master knows nothing
of MPC: any object with `input_names`, `measurement_names`, `reset()` and `control(k, t, y)` will do.
`run_closed_loop` assembles a run from parts, as libcosim's execution is cut (docs/master.md): the run loop
(cosim.execution), an algorithm that steps the plant (cosim.algorithms), the timing mode's part (cosim.timing),
manipulators that change variables at t_k (cosim.manipulators) and observers that see every sample
(cosim.observers), over the run's tables (cosim.record).
"""
from __future__ import annotations

import math
import time as wallclock
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from cosim.checkpoint import CHECKPOINT, Checkpoint, RunCheckpoints, check_resumable, identity, is_finished, \
    open_checkpoint, restore_plant
from cosim.disturbances import Realization
from cosim.errors import OptionError, TerminationRequested, VariableError
from cosim.execution import Execution
from cosim.manipulators import Manipulator, disturbance_manipulators
from cosim.observers import Observer, ProgressReport, ResultFiles
from cosim.plants.base import Plant, SampledPlant
from cosim.record import RunTables
from cosim.results import Result
from cosim.timing import BackgroundController, Timing
from cosim.variables import check_names


@runtime_checkable
class Controller(Protocol):
    """A sampled-data controller: at t_k it reads `measurement_names` and returns the inputs u_k.

    `control` returns u_k (shape (len(input_names),)) or (u_k, diagnostics) with scalar values and
    arrays under keys starting with "pred_". An optional `manifest` attribute (a dict of its settings, as
    `controllers.mpc.MPC` has) is recorded as the run manifest's `controller_settings`.
    """

    input_names: Sequence[str]
    measurement_names: Sequence[str]

    def reset(self) -> None:
        """Forget the previous run (warm starts, memories) before t_0."""

    def control(self, k: int, t: float, y: np.ndarray) -> Any:
        """u_k, or (u_k, diagnostics), from the measurement y_k at t_k (step k)."""


@runtime_checkable
class OpenLoop(Protocol):
    """A controller whose inputs depend on time alone: the master asks for all of them at once and, on a
    plant with `advance_sampled`, steps each run of equal inputs in one call (no per-step Python above it)."""

    input_names: Sequence[str]

    def schedule(self, times: np.ndarray) -> np.ndarray:
        """The inputs applied from each of `times` (one row per time, in `input_names` order)."""


@dataclass
class ConstantInput:
    """Holds fixed input values: the open-loop 'controller' (and the overhead benchmark's)."""

    values: Mapping[str, float]
    measurement_names: Sequence[str] = ()

    @property
    def input_names(self) -> tuple[str, ...]:
        """The names of the held inputs, as the mapping gave them."""
        return tuple(self.values)

    def reset(self) -> None:
        """Nothing to reset."""

    def checkpoint(self) -> dict[str, float]:
        """Nothing carries from one sample to the next (cosim.checkpoint.Resumable)."""
        return {}

    def restore(self, state: Mapping[str, Any]) -> None:
        """Nothing to bring back."""

    def control(self, k: int, t: float, y: np.ndarray) -> np.ndarray:
        """The same input at every step."""
        return np.fromiter(self.values.values(), dtype=float, count=len(self.values))

    def schedule(self, times: np.ndarray) -> np.ndarray:
        """The same input at every sampling instant of `times`, one row each."""
        return np.tile(self.control(0, 0.0, np.zeros(0)), (len(times), 1))


@dataclass
class InputSequence:
    """Piecewise-constant inputs from a table of (time, {name: value}) rows, each held until the next.

    A row may set only some inputs (the others keep their values); the first row's values also apply before
    its time. Looked up by bisection, so a long table costs O(log rows) per step.
    """

    table: Sequence[tuple[float, Mapping[str, float]]]
    measurement_names: Sequence[str] = ()

    def __post_init__(self) -> None:
        if not self.table:
            raise OptionError("InputSequence: the table is empty; give at least one (time, {name: value}) row")
        self.table = sorted(self.table, key=lambda row: row[0])
        names = {n for _, row in self.table for n in row}
        first = set(self.table[0][1]) if self.table else set()
        if names != first:
            raise OptionError(f"InputSequence: the first row must set every input ({sorted(names)}), "
                              f"it sets {sorted(first)}")
        self._names = tuple(self.table[0][1])
        self._times = np.array([float(t) for t, _ in self.table])
        current: dict[str, float] = {}
        values = []
        for _, row in self.table:
            current.update(row)
            values.append([float(current[n]) for n in self._names])
        self._values = np.array(values, dtype=float).reshape(len(values), len(self._names))

    @property
    def input_names(self) -> tuple[str, ...]:
        """The names of the sequence's columns."""
        return self._names

    def reset(self) -> None:
        """Nothing to reset."""

    def checkpoint(self) -> dict[str, float]:
        """Nothing carries from one sample to the next (cosim.checkpoint.Resumable)."""
        return {}

    def restore(self, state: Mapping[str, Any]) -> None:
        """Nothing to bring back."""

    def control(self, k: int, t: float, y: np.ndarray) -> np.ndarray:
        """The row in force at t (the first row before its time, the last row after the table ends)."""
        return self.schedule(np.array([t]))[0]

    def schedule(self, times: np.ndarray) -> np.ndarray:
        """The rows for the sampling instants `times`, as `control` would give them."""
        t = np.asarray(times, dtype=float)
        i = np.searchsorted(self._times, t + 1e-9 * np.maximum(1.0, np.abs(t)), side="right") - 1
        return self._values[np.maximum(i, 0)]


class PerStep:
    """`inner` without its `schedule`: the master steps it one sample at a time, the loop a feedback controller
    takes (to time that loop, or to check the open-loop path against it)."""

    def __init__(self, inner: Controller) -> None:
        self.inner, self.input_names, self.measurement_names = inner, inner.input_names, inner.measurement_names

    def reset(self) -> None:
        """Reset the wrapped controller."""
        self.inner.reset()

    def control(self, k: int, t: float, y: np.ndarray) -> Any:
        """The wrapped controller's answer at step k."""
        return self.inner.control(k, t, y)

    def checkpoint(self) -> dict[str, Any]:
        """The wrapped controller's (cosim.checkpoint.Resumable; OptionError when it has none)."""
        if not callable(getattr(self.inner, "checkpoint", None)):
            raise OptionError(f"resume=True: {type(self.inner).__name__} has no checkpoint()/restore()")
        return self.inner.checkpoint()  # type: ignore[attr-defined]

    def restore(self, state: Mapping[str, Any]) -> None:
        """Bring back the wrapped controller's."""
        self.inner.restore(state)  # type: ignore[attr-defined]


@dataclass
class PIController:
    """Discrete PI (velocity form, so anti-windup is a clip): u_k = u_{k-1} + Kp (e_k - e_{k-1}) + Kp h/Ti e_k."""

    input: str
    measurement: str
    setpoint: float
    Kp: float
    Ti: float
    sample_time: float
    u0: float
    u_min: float = -np.inf
    u_max: float = np.inf

    def __post_init__(self) -> None:
        self.reset()

    @property
    def input_names(self) -> tuple[str, ...]:
        """The one manipulated input."""
        return (self.input,)

    @property
    def measurement_names(self) -> tuple[str, ...]:
        """The one measured output."""
        return (self.measurement,)

    def reset(self) -> None:
        """Back to u0 and zero error history."""
        self._u, self._e = self.u0, None

    def checkpoint(self) -> dict[str, float]:
        """The last input and error (left out before the first step)."""
        return {"u": self._u, **({"e": self._e} if self._e is not None else {})}

    def restore(self, state: Mapping[str, Any]) -> None:
        """Bring back a `checkpoint()`."""
        self._u, self._e = float(state["u"]), (float(state["e"]) if "e" in state else None)

    def control(self, k: int, t: float, y: np.ndarray) -> tuple[np.ndarray, dict]:
        """u_k by the velocity-form PI law on e_k = setpoint - y_k, clipped to [u_min, u_max]; diagnostics: the error."""
        e = self.setpoint - float(y[0])
        de = 0.0 if self._e is None else e - self._e
        self._u = float(np.clip(self._u + self.Kp * (de + self.sample_time / self.Ti * e),
                                self.u_min, self.u_max))
        self._e = e
        return np.array([self._u]), {"error": e}


@dataclass(frozen=True)
class TimeBase:
    """Integer tick time base: the sampling period is `substeps` communication steps of one tick each."""

    sample_time: float
    substeps: int = 1
    start_time: float = 0.0

    def __post_init__(self) -> None:
        if not (isinstance(self.sample_time, (int, float)) and self.sample_time > 0):
            raise OptionError(f"sample_time must be a number > 0, got {self.sample_time!r}")
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise OptionError(f"substeps must be an integer >= 1, got {self.substeps!r}")
        if isinstance(self.start_time, bool) or not (isinstance(self.start_time, (int, float))
                                                     and math.isfinite(self.start_time)):
            raise OptionError(f"start_time must be a finite number, got {self.start_time!r}")

    @property
    def tick(self) -> float:
        """The master's time step [model time]: sample_time / substeps."""
        return self.sample_time / self.substeps

    def at(self, n: int) -> float:
        """Time of tick n."""
        return self.start_time + n * self.tick


ProgressCallback = Callable[[int, int], None]


def run_closed_loop(plant: Plant, controller: Controller, *, sample_time: float, n_steps: int,
                    disturbances: Realization | None = None, substeps: int = 1,
                    start_values: Mapping[str, float] | None = None, reset: bool = True,
                    out_dir: str | Path | None = None, manifest: Mapping[str, Any] | None = None,
                    progress: ProgressCallback | None = None, timing: Timing | str | None = None,
                    observers: Sequence[Observer] = (), manipulators: Sequence[Manipulator] = (),
                    resume: bool = False, start_time: float = 0.0) -> Result:
    """Run K = n_steps sampling intervals of `plant` under `controller` from t_0 = `start_time` and return the Result.

    At t_k: measure y_k, u_k = controller(y_k), apply u_k (+ input disturbance) from t_k + its delay (`timing`,
    cosim.timing) until t_{k+1}, then add the state disturbance w_k. A controller with a background call
    (BackgroundController) is prepared before t_0 and gets its background call after each u_k is applied.
    Per step: online_latency, background_time and, in advanced-step timing, the background_budget the call was
    given [wall s], applied_delay [model time] and, unless ideal, deadline_met. With `out_dir`, rows are written
    as the run goes (see ResultWriter). `manipulators` (cosim.manipulators) act after the disturbances' own,
    `observers` (cosim.observers) see every sample after the files and the progress callback (docs/master.md).
    `resume` (with `out_dir`): a checkpoint after every sample (cosim.checkpoint); a run of the same options
    stopped there continues from its last finished sample, one that ended is read back from its files (docs/master.md
    "Resuming a run"); a checkpoint of other options is an OptionError naming what differs.
    When the plant raises TerminationRequested the run ends there: the Result holds the completed steps and
    its manifest has status "terminated" and `terminated_at`. Another error propagates with the completed
    steps as its `partial_result`.
    """
    timebase, timing = TimeBase(float(sample_time), substeps, start_time), Timing.of(timing)
    background = isinstance(controller, BackgroundController)
    _check_options(n_steps, timing, controller, resume, out_dir)
    w = disturbances if disturbances is not None else Realization.none(n_steps)
    _check_wiring(plant, controller, w, n_steps, manipulators)
    parts = disturbance_manipulators(w, plant, controller.measurement_names) + list(manipulators)
    meta = _manifest(manifest, timebase, n_steps, timing, w, plant, controller, start_values)
    part = timing.part(timebase.tick, substeps, timebase.sample_time, getattr(controller, "lookahead", 1))
    tables = _tables(plant, controller, n_steps, parts, background, part.real_time, meta)
    stored = open_checkpoint(Path(out_dir), identity(meta), tables, background) if resume else None
    if stored is not None and is_finished(Path(out_dir), stored, n_steps):
        return Result.from_npz(Path(out_dir) / "result.npz")  # the run ended: read back, not run again
    if resume:
        check_resumable(plant, controller)
    if stored is not None:
        _restore(plant, controller, part, tables, stored, start_values, parts)
    else:
        _start(plant, controller, timebase.start_time, start_values, reset, background, meta)
    watchers = _watchers(out_dir, meta, tables, stored, progress, observers, n_steps)
    if resume:  # first: a sample's checkpoint is written before an observer after it can end the run
        watchers.insert(0, RunCheckpoints(watchers[0].writer.partial, plant, controller, part,
                                          _run_record(meta, tables, stored)))
    execution = Execution(plant, controller, tables, start=timebase.start_time, tick=timebase.tick,
                          substeps=substeps, timing=part, background=background, manipulators=parts,
                          observers=watchers, first=tables.done)
    blocks = (isinstance(controller, OpenLoop) and isinstance(plant, SampledPlant) and timing.mode == "ideal"
              and not background and substeps == 1 and all(hasattr(m, "schedule") for m in parts) and not resume)
    return _execute(execution.run_blocks if blocks else execution.run_samples, tables, watchers)


def _check_options(n_steps: int, timing: Timing, controller: Controller, resume: bool,
                   out_dir: str | Path | None) -> None:
    """OptionError naming an n_steps that is no count, advanced-step timing without a BackgroundController, or
    resume without out_dir."""
    if not isinstance(n_steps, int) or n_steps < 0:
        raise OptionError(f"n_steps must be an integer >= 0, got {n_steps!r}")
    if timing.mode == "advanced-step" and not isinstance(controller, BackgroundController):
        raise OptionError(f"timing 'advanced-step' needs a controller with prepare/background/drop_background "
                          f"(e.g. controllers.advanced_step.AdvancedStepMPC); {type(controller).__name__} has none")
    if resume and out_dir is None:
        raise OptionError("resume=True needs out_dir: the run folder its checkpoints are written to and read from")


def _manifest(manifest: Mapping[str, Any] | None, timebase: TimeBase, n_steps: int, timing: Timing, w: Realization,
              plant: Plant, controller: Controller, start_values: Mapping[str, float] | None) -> dict[str, Any]:
    """The run's manifest: the caller's entries, then what decides the numbers (prepare_time set at the start)."""
    return dict(manifest or {}, sample_time=timebase.sample_time, n_steps=n_steps, substeps=timebase.substeps,
                timing=asdict(timing), prepare_time=None,
                start_time=timebase.start_time, seed=w.seed, disturbance_digest=w.digest(),
                measurement_noise=[f"v:{n}" for n in w.measurements],
                fmu_sha256=getattr(plant, "sha256", None), plant=type(plant).__name__,
                controller=type(controller).__name__, controller_settings=getattr(controller, "manifest", None),
                start_values=dict(start_values or {}), units=dict(getattr(plant, "units", {})))


def _start(plant: Plant, controller: Controller, t_0: float, start_values: Mapping[str, float] | None,
           reset: bool, background: bool, meta: dict[str, Any]) -> None:
    """A fresh run's start: the plant reset (unless `reset` is False), the controller reset, a background
    controller's first solve (its wall time as the manifest's prepare_time)."""
    if reset:
        plant.reset(start_values, start_time=t_0)
    controller.reset()
    if background:
        meta["prepare_time"] = _prepare(plant, controller, t_0)  # type: ignore[arg-type]


def _restore(plant: Plant, controller: Controller, part: Any, tables: RunTables, stored: Checkpoint,
             start_values: Mapping[str, float] | None, manipulators: Sequence[Manipulator]) -> None:
    """A resumed run's start at t_K: the plant, what the manipulators hold, the controller, the timing part and the
    tables as the checkpoint has them; the manifest's prepare_time is the stopped run's, resumed_at gains K."""
    restore_plant(plant, stored, start_values, tables.input_names)
    for m in manipulators:
        resume_hook = getattr(m, "resume", None)
        if resume_hook is not None:
            resume_hook(stored.samples, plant)
    controller.reset()
    controller.restore(stored.part("controller"))  # type: ignore[attr-defined]
    part.restore(stored.part("timing"))
    stored.fill(tables)
    previous = stored.meta["manifest"]
    tables.manifest.update(prepare_time=previous.get("prepare_time"),
                           resumed_at=[*(previous.get("resumed_at") or []), stored.samples])


def _watchers(out_dir: str | Path | None, meta: dict[str, Any], tables: RunTables, stored: Checkpoint | None,
              progress: ProgressCallback | None, observers: Sequence[Observer], n_steps: int) -> list[Observer]:
    """The run folder's writer (a resumed run's finished rows written again, its checkpoint kept in the new
    partial folder), the progress report, then the user's observers."""
    watchers: list[Observer] = []
    if out_dir is not None:
        files = ResultFiles(out_dir, meta)
        if stored is not None:
            stored.save(files.writer.partial / CHECKPOINT)
            files.replay(stored.samples, tables, stored.meta["csv_keys"] or ())
        watchers.append(files)
    if progress:
        watchers.append(ProgressReport(progress, n_steps))
        if stored is not None:
            progress(stored.samples, n_steps)
    return watchers + list(observers)


def _run_record(meta: Mapping[str, Any], tables: RunTables, stored: Checkpoint | None) -> dict[str, Any]:
    """What a checkpoint keeps of the run besides its state: the identity, the manifest entries a resumed run
    takes over, the tables' names and the CSV header's diagnostics (cosim.checkpoint.RunCheckpoints)."""
    return {"identity": identity(meta),
            "manifest": {k: meta.get(k) for k in ("prepare_time", "resumed_at", "n_steps")},
            "output_names": list(tables.output_names), "input_names": list(tables.input_names),
            "disturbance_names": list(tables.disturbance_names),
            "csv_keys": stored.meta["csv_keys"] if stored is not None else None}


def _tables(plant: Plant, controller: Controller, n_steps: int, manipulators: Sequence[Manipulator],
            background: bool, real_time: bool, manifest: dict[str, Any]) -> RunTables:
    """The run's tables: the controller's inputs then the manipulators' own, their recorded columns, and the
    timing columns (background ones for a BackgroundController, deadline_met unless ideal)."""
    return RunTables(n_steps, plant.output_names,
                     tuple(controller.input_names) + tuple(n for m in manipulators for n in m.added_inputs),
                     {name: column for m in manipulators for name, column in m.columns.items()},
                     ("online_latency", "applied_delay", "plant_time")
                     + (("background_time", "background_budget") if background else ()), real_time, manifest)


def _prepare(plant: Plant, controller: BackgroundController, t_0: float) -> float:
    """A background controller's first solve, made before the plant starts; its wall time [s]."""
    y_names = tuple(controller.measurement_names)  # type: ignore[attr-defined]
    t0 = wallclock.perf_counter()
    controller.prepare(t_0, plant.get_outputs(y_names) if y_names else np.zeros(0))
    return wallclock.perf_counter() - t0


def _execute(run: Callable[[], None], tables: RunTables, observers: Sequence[Observer]) -> Result:
    """Run the loop and end it: the Result of the completed samples, given to every observer's `finish`.

    A termination request returns the completed steps (status "terminated"); another error propagates with them
    as its `partial_result`."""
    try:
        run()
    except TerminationRequested as stop:  # the FMU ended the run: keep the completed steps, not a failure
        tables.manifest.update(status="terminated", terminated_at=stop.time, termination=str(stop))
        res = tables.result(trim=True)
        for observer in observers:
            observer.finish(res, stop)
        return res
    except BaseException as error:
        partial = tables.result(trim=True)
        for observer in observers:
            observer.finish(partial, error)
        if isinstance(error, Exception):
            error.partial_result = partial  # for callers that write what was done (cosim simulate)
        raise
    res = tables.result()
    for observer in observers:
        observer.finish(res, None)
    return res


def _check_wiring(plant: Plant, controller: Controller, w: Realization, n_steps: int,
                  manipulators: Sequence[Manipulator]) -> None:
    """Validate every name the run will use against the plant before the first step."""
    check_names(controller.input_names, plant.input_names, "controller input")
    check_names(controller.measurement_names, plant.output_names, "controller measurement")
    check_names(list(w.states), plant.state_names, "disturbed state")
    check_names(list(w.inputs), plant.input_names, "disturbed input")
    check_names(list(w.parameters), plant.parameter_names, "disturbed parameter")
    check_names([n for m in manipulators for n in m.added_inputs], plant.input_names, "manipulated input")
    check_names(list(w.measurements), controller.measurement_names, "noisy sensor (a controller measurement)")
    for name in w.additive_inputs:
        if name not in controller.input_names:
            raise VariableError(f"input disturbance on '{name}' has no nominal value and '{name}' is not "
                                f"set by the controller (controller inputs: {list(controller.input_names)}); "
                                f"give InputDisturbance(nominal=...)")
    if w.n_steps < n_steps:
        raise OptionError(f"the disturbance realization covers {w.n_steps} steps, the run needs {n_steps}")
