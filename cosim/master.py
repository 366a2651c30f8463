"""The co-simulation master: sample, call the controller, hold its input (ZOH), disturb, record.

Time is an integer count of ticks (t_n = t_start + n * tick, no float drift). The master knows nothing
of MPC: any object with `input_names`, `measurement_names`, `reset()` and `control(k, t, y)` will do.
"""
from __future__ import annotations

import math
import time as wallclock
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from cosim.disturbances import Realization
from cosim.errors import ControllerError, OptionError, TerminationRequested, VariableError
from cosim.plants.base import Plant, SampledPlant
from cosim.results import Result, ResultWriter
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

    def reset(self) -> None: ...

    def control(self, k: int, t: float, y: np.ndarray) -> Any: ...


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
        return tuple(self.values)

    def reset(self) -> None:
        """Nothing to reset."""

    def control(self, k: int, t: float, y: np.ndarray) -> np.ndarray:
        return np.fromiter(self.values.values(), dtype=float, count=len(self.values))

    def schedule(self, times: np.ndarray) -> np.ndarray:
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
        return self._names

    def reset(self) -> None:
        """Nothing to reset."""

    def control(self, k: int, t: float, y: np.ndarray) -> np.ndarray:
        return self.schedule(np.array([t]))[0]

    def schedule(self, times: np.ndarray) -> np.ndarray:
        t = np.asarray(times, dtype=float)
        i = np.searchsorted(self._times, t + 1e-9 * np.maximum(1.0, np.abs(t)), side="right") - 1
        return self._values[np.maximum(i, 0)]


class PerStep:
    """`inner` without its `schedule`: the master steps it one sample at a time, the loop a feedback controller
    takes (to time that loop, or to check the open-loop path against it)."""

    def __init__(self, inner: Controller) -> None:
        self.inner, self.input_names, self.measurement_names = inner, inner.input_names, inner.measurement_names

    def reset(self) -> None:
        self.inner.reset()

    def control(self, k: int, t: float, y: np.ndarray) -> Any:
        return self.inner.control(k, t, y)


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
        return (self.input,)

    @property
    def measurement_names(self) -> tuple[str, ...]:
        return (self.measurement,)

    def reset(self) -> None:
        """Back to u0 and zero error history."""
        self._u, self._e = self.u0, None

    def control(self, k: int, t: float, y: np.ndarray) -> tuple[np.ndarray, dict]:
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

    @property
    def tick(self) -> float:
        return self.sample_time / self.substeps

    def at(self, n: int) -> float:
        """Time of tick n."""
        return self.start_time + n * self.tick


ProgressCallback = Callable[[int, int], None]


def run_closed_loop(plant: Plant, controller: Controller, *, sample_time: float, n_steps: int,
                    disturbances: Realization | None = None, substeps: int = 1,
                    start_values: Mapping[str, float] | None = None, reset: bool = True,
                    out_dir: str | Path | None = None, manifest: Mapping[str, Any] | None = None,
                    progress: ProgressCallback | None = None, timing: Timing | str | None = None) -> Result:
    """Run K = n_steps sampling intervals of `plant` under `controller` and return the Result.

    At t_k: measure y_k, u_k = controller(y_k), apply u_k (+ input disturbance) from t_k + its delay (`timing`,
    cosim.timing) until t_{k+1}, then add the state disturbance w_k. A controller with a background call
    (BackgroundController) is prepared before t_0 and gets its background call after each u_k is applied.
    Per step: online_latency, background_time and, in advanced-step timing, the background_budget the call was
    given [wall s], applied_delay [model time] and, unless ideal, deadline_met. With `out_dir`, rows are written
    as the run goes (see ResultWriter).
    When the plant raises TerminationRequested the run ends there: the Result holds the completed steps and
    its manifest has status "terminated" and `terminated_at`. Another error propagates with the completed
    steps as its `partial_result`.
    """
    if not isinstance(n_steps, int) or n_steps < 0:
        raise OptionError(f"n_steps must be an integer >= 0, got {n_steps!r}")
    timebase = TimeBase(float(sample_time), substeps)
    timing = Timing.of(timing)
    background = isinstance(controller, BackgroundController)
    if timing.mode == "advanced-step" and not background:
        raise OptionError(f"timing 'advanced-step' needs a controller with prepare/background/drop_background "
                          f"(e.g. controllers.advanced_step.AdvancedStepMPC); {type(controller).__name__} has none")
    w = disturbances if disturbances is not None else Realization.none(n_steps)
    _check_wiring(plant, controller, w, n_steps)
    u_names = tuple(controller.input_names)
    y_names = tuple(controller.measurement_names)
    d_inputs = tuple(n for n in w.inputs if n not in w.additive_inputs)
    applied_names = u_names + d_inputs
    dist_names = (tuple(f"w:{n}" for n in w.states) + tuple(f"d:{n}" for n in w.additive_inputs)
                  + tuple(f"p:{n}" for n in w.parameters))

    if reset:
        plant.reset(start_values, start_time=timebase.start_time)
    controller.reset()
    prepare_time = None
    if background:  # the first solve, made before the plant starts
        t0 = wallclock.perf_counter()
        controller.prepare(timebase.start_time, plant.get_outputs(y_names) if y_names else np.zeros(0))
        prepare_time = wallclock.perf_counter() - t0
    meta = dict(manifest or {}, sample_time=timebase.sample_time, n_steps=n_steps, substeps=substeps,
                timing=asdict(timing), prepare_time=prepare_time,
                start_time=timebase.start_time, seed=w.seed, disturbance_digest=w.digest(),
                fmu_sha256=getattr(plant, "sha256", None), plant=type(plant).__name__,
                controller=type(controller).__name__, controller_settings=getattr(controller, "manifest", None),
                start_values=dict(start_values or {}), units=dict(getattr(plant, "units", {})))
    writer = ResultWriter(out_dir, meta) if out_dir is not None else None

    # the run's tables, allocated once and filled a row per step (O(1) each): `measured` rows of time and
    # outputs, `done` rows of applied inputs, disturbances and diagnostics
    times, outs = np.empty(n_steps + 1), np.empty((n_steps + 1, len(plant.output_names)))
    applied, dists = np.empty((n_steps, len(applied_names))), np.empty((n_steps, len(dist_names)))
    measured = done = 0
    real_time = timing.mode != "ideal"
    core = _CoreDiagnostics(n_steps, background, real_time)
    diags: dict[str, np.ndarray] = {}
    preds: dict[str, list] = {}

    def result(measured: int, done: int) -> Result:
        return Result(time=times[:measured].copy(), output_names=plant.output_names, outputs=outs[:measured].copy(),
                      input_names=applied_names, inputs=applied[:done].copy(),
                      disturbance_names=dist_names, disturbances=dists[:done].copy(),
                      diagnostics={**{key: _column(v[:done]) for key, v in diags.items()}, **core.arrays(done)},
                      predictions={key: np.stack(v) for key, v in preds.items()}, manifest=meta)

    # everything that does not change from step to step, looked up once
    additive = [(i, w.inputs[name]) for i, name in enumerate(u_names) if name in w.additive_inputs]
    wall_sample = timebase.sample_time * timing.time_unit  # [s] from t_k to t_k+1 on the wall clock
    lookahead = getattr(controller, "lookahead", 1)  # samples a background call's result may take
    overrun = [0.0] * lookahead  # [s] past its deadline t_k+M that the last background of each processor ran

    def background_budget(k: int, latency: float) -> float:
        """Wall seconds from the start of step k's background call to its deadline t_{k+M}: it starts when the
        online call is done and the processor's previous background (step k - M, due at t_k) has finished."""
        return lookahead * wall_sample - max(latency, overrun[k % lookahead])
    d_input_cols = [w.inputs[n] for n in d_inputs]
    d_cols = [w.states[n] for n in w.states] + [w.inputs[n] for n in w.additive_inputs] + list(w.parameters.values())
    parameter_cols = list(w.parameters.items())
    state_cols = [(plant.state_names.index(name), wk) for name, wk in w.states.items()]
    no_measurement = np.zeros(0)
    start, tick = timebase.start_time, timebase.tick  # t_n = start + n * tick, as TimeBase.at
    perf_counter = wallclock.perf_counter
    control, set_inputs, advance, get_outputs = controller.control, plant.set_inputs, plant.advance, plant.get_outputs

    def run_blocks() -> None:
        """The open-loop path: the same tables and rows as the per-step loop below, filled a run of equal
        inputs at a time by the plant's `advance_sampled`; per step, online_latency and plant_time are the
        schedule's and the block's time divided by its steps."""
        nonlocal measured, done
        grid = start + np.arange(n_steps + 1) * tick
        times[:] = grid
        outs[0] = get_outputs()
        measured = 1
        t0 = perf_counter()
        u = _checked_schedule(controller.schedule(grid[:-1]), u_names, grid)
        latency = (perf_counter() - t0) / max(n_steps, 1)
        for i, wi in additive:
            u[:, i] += wi[:n_steps]
        applied[:, :len(u_names)] = u
        for j, col in enumerate(d_input_cols):
            applied[:, len(u_names) + j] = col[:n_steps]
        if d_cols:
            dists[:] = np.column_stack([col[:n_steps] for col in d_cols])
        for k0, k1 in _equal_runs(applied, OPEN_LOOP_BLOCK):
            set_inputs(dict(zip(applied_names, applied[k0].tolist())))
            t1, reached = perf_counter(), k0
            try:
                plant.advance_sampled(grid[k0 + 1:k1 + 1], outs[k0 + 1:k1 + 1])
                reached = k1
            except BaseException as e:
                reached = k0 + getattr(e, "samples_done", 0)
                raise
            finally:  # on an error or a termination request too: the steps the plant completed
                step = {"online_latency": latency, "applied_delay": 0.0,
                        "plant_time": (perf_counter() - t1) / (k1 - k0)}
                core.extend(reached - k0, step)
                measured, done = reached + 1, reached
                if writer:
                    for k in range(k0, reached):
                        writer.write_row({"time": grid[k], **dict(zip(plant.output_names, outs[k].tolist())),
                                          **{f"u:{n}": v for n, v in zip(applied_names, applied[k].tolist())},
                                          **dict(zip(dist_names, dists[k].tolist())), **step})
            if progress:
                progress(done, n_steps)
        if writer:
            writer.write_row({"time": grid[-1], **dict(zip(plant.output_names, outs[n_steps].tolist()))})

    try:
        if (isinstance(controller, OpenLoop) and isinstance(plant, SampledPlant) and timing.mode == "ideal"
                and not background and substeps == 1 and not state_cols and not parameter_cols):
            run_blocks()  # same tables, a block of steps per plant call
        else:
            for k in range(n_steps + 1):
                t_k = start + k * substeps * tick
                y_all = get_outputs()
                times[k], outs[k] = t_k, y_all
                measured += 1
                row: dict[str, Any] = {"time": t_k, **dict(zip(plant.output_names, y_all))} if writer else {}
                if k == n_steps:
                    if writer:
                        writer.write_row(row)
                    break
                y = get_outputs(y_names) if y_names else no_measurement
                t0 = perf_counter()
                u_applied, diag = _normalize(control(k, t_k, y), u_names, k, t_k)
                latency = perf_counter() - t0
                delay = timing.delay_ticks(latency, tick, substeps) if k and real_time else 0
                for i, wi in additive:
                    u_applied[i] += float(wi[k])
                values = dict(zip(u_names, u_applied))
                if d_input_cols:
                    values.update({n: float(col[k]) for n, col in zip(d_inputs, d_input_cols)})
                    applied_row = [values[n] for n in applied_names]
                else:
                    applied_row = u_applied
                t1 = perf_counter()
                if parameter_cols:
                    plant.set_parameters({n: float(v[k]) for n, v in parameter_cols})
                first = k * substeps + 1
                if delay:  # u_{k-1} is held until the controller's input arrives; disturbances act from t_k
                    if d_input_cols:
                        set_inputs({n: values[n] for n in d_inputs})
                    for n in range(first, first + delay):
                        advance(start + n * tick)
                set_inputs(values)
                for n in range(first + delay, (k + 1) * substeps + 1):
                    advance(start + n * tick)
                if state_cols:
                    x = plant.get_state()
                    for i, wk in state_cols:
                        x[i] += wk[k]
                    plant.set_state(x)
                plant_time = perf_counter() - t1
                background_diag, background_time, deadline_met, budget = None, None, None, None
                if background:
                    t2, final = perf_counter(), k == n_steps - 1
                    if timing.mode == "advanced-step" and not final:  # the final call has no deadline
                        budget = background_budget(k, latency)
                    background_diag = controller.background(k, t_k, final, budget)
                    background_time = perf_counter() - t2
                    if budget is not None:
                        deadline_met = background_time <= budget
                        overrun[k % lookahead] = max(0.0, background_time - budget)
                        if not deadline_met:
                            controller.drop_background()
                    elif real_time:
                        deadline_met = final or background_time <= lookahead * wall_sample - latency
                elif real_time:
                    deadline_met = latency <= wall_sample
                d_row = [col[k] for col in d_cols]
                applied[k], dists[k] = applied_row, d_row
                done += 1
                step = core.append(latency, delay * tick, plant_time, background_time, deadline_met, budget)
                if diag:
                    _append_diagnostics(diags, preds, diag, k)
                if background_diag:
                    _append_diagnostics(diags, preds, background_diag, k)
                if writer:
                    row.update({f"u:{n}": values[n] for n in applied_names})
                    row.update(dict(zip(dist_names, d_row)))
                    row.update({key: v for key, v in diag.items() if not key.startswith("pred_")})
                    row.update({key: v for key, v in (background_diag or {}).items() if not key.startswith("pred_")})
                    row.update(step)
                    writer.write_row(row)
                if progress:
                    progress(k + 1, n_steps)
    except TerminationRequested as stop:  # the FMU ended the run: keep the completed steps, not a failure
        meta.update(status="terminated", terminated_at=stop.time, termination=str(stop))
        res = _trim(result(measured, done))
        if writer:
            if len(res.time) > len(res.inputs):  # the last instant's row (no input was applied from it)
                writer.write_row({"time": float(res.time[-1]), **dict(zip(plant.output_names, res.outputs[-1]))})
            writer.finish(res, stop)
        return res
    except BaseException as error:
        partial = _trim(result(measured, done))
        if writer:
            writer.finish(partial, error)
        if isinstance(error, Exception):
            error.partial_result = partial  # for callers that write what was done (cosim simulate)
        raise
    res = result(measured, done)
    if writer:
        writer.finish(res)
    return res


OPEN_LOOP_BLOCK = 1024  # steps per advance_sampled call at most: rows and progress stream at this granularity


def _equal_runs(applied: np.ndarray, longest: int) -> Iterator[tuple[int, int]]:
    """(k0, k1) of the runs of equal rows of `applied`, cut to at most `longest` steps each."""
    n = len(applied)
    changes = np.flatnonzero(np.any(applied[1:] != applied[:-1], axis=1)) + 1 if n else np.zeros(0, int)
    bounds = [0, *changes.tolist(), n]
    for a, b in zip(bounds[:-1], bounds[1:]):
        for k0 in range(a, b, longest):
            yield k0, min(k0 + longest, b)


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


def _check_wiring(plant: Plant, controller: Controller, w: Realization, n_steps: int) -> None:
    """Validate every name the run will use against the plant before the first step."""
    check_names(controller.input_names, plant.input_names, "controller input")
    check_names(controller.measurement_names, plant.output_names, "controller measurement")
    check_names(list(w.states), plant.state_names, "disturbed state")
    check_names(list(w.inputs), plant.input_names, "disturbed input")
    check_names(list(w.parameters), plant.parameter_names, "disturbed parameter")
    for name in w.additive_inputs:
        if name not in controller.input_names:
            raise VariableError(f"input disturbance on '{name}' has no nominal value and '{name}' is not "
                                f"set by the controller (controller inputs: {list(controller.input_names)}); "
                                f"give InputDisturbance(nominal=...)")
    if w.n_steps < n_steps:
        raise OptionError(f"the disturbance realization covers {w.n_steps} steps, the run needs {n_steps}")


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


class _CoreDiagnostics:
    """The master's own per-step columns (module docstring of run_closed_loop), in float and bool arrays
    allocated once: online_latency, applied_delay, plant_time, and background_time / background_budget /
    deadline_met when they apply."""

    def __init__(self, n_steps: int, background: bool, real_time: bool) -> None:
        self._float = {key: np.full(n_steps, np.nan) for key in
                       ("online_latency", "applied_delay", "plant_time")
                       + (("background_time", "background_budget") if background else ())}
        self._deadline = np.zeros(n_steps, dtype=bool) if real_time else None
        self._n = 0

    def append(self, latency: float, delay: float, plant_time: float, background_time: float | None,
               deadline_met: bool | None, budget: float | None = None) -> dict[str, Any]:
        """Store one step's values; returns them by name (for the streamed CSV row)."""
        k, f = self._n, self._float
        f["online_latency"][k], f["applied_delay"][k], f["plant_time"][k] = latency, delay, plant_time
        step = {"online_latency": latency, "applied_delay": delay, "plant_time": plant_time}
        if background_time is not None:
            f["background_time"][k] = step["background_time"] = background_time
            f["background_budget"][k] = step["background_budget"] = math.nan if budget is None else budget
        if self._deadline is not None:
            self._deadline[k] = step["deadline_met"] = bool(deadline_met)
        self._n += 1
        return step

    def extend(self, n: int, step: Mapping[str, float]) -> None:
        """Store n steps with the same values (an open-loop block: no background, ideal timing)."""
        k, f = self._n, self._float
        for key, value in step.items():
            f[key][k:k + n] = value
        self._n += n

    def arrays(self, done: int) -> dict[str, np.ndarray]:
        """The first `done` steps of every column (copies)."""
        out = {key: v[:done].copy() for key, v in self._float.items()}
        if self._deadline is not None:
            out["deadline_met"] = self._deadline[:done].copy()
        return out


def _append_diagnostics(diags: dict[str, np.ndarray], preds: dict[str, list], diag: dict, k: int) -> None:
    """Store step k's diagnostics; a key absent at a step reads None there (columns grow by doubling)."""
    for key, value in diag.items():
        if key.startswith("pred_"):
            value = np.asarray(value, dtype=float)
            if key in preds and preds[key][0].shape != value.shape:
                raise ControllerError(f"diagnostic '{key}' changed shape at k={k}: "
                                      f"{preds[key][0].shape} -> {value.shape}")
            preds.setdefault(key, []).append(value)
            continue
        column = diags.get(key)
        if column is None or k >= len(column):
            grown = np.full(max(16, 2 * k), None, dtype=object)
            if column is not None:
                grown[: len(column)] = column
            column = diags[key] = grown
        column[k] = value


def _column(values: np.ndarray) -> np.ndarray:
    """One diagnostics column: bool, str ('' for missing) or float (nan for missing)."""
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, (bool, np.bool_)) for v in present) and len(present) == len(values):
        return np.array(values.tolist(), dtype=bool)
    if present and all(isinstance(v, str) for v in present):
        return np.array(["" if v is None else v for v in values], dtype=str)
    return np.array([np.nan if v is None else float(v) for v in values], dtype=float)


def _trim(res: Result) -> Result:
    """Drop a measurement row without its applied input (an interrupted step) from a partial result."""
    n = len(res.inputs)
    res.time, res.outputs = res.time[: n + 1], res.outputs[: n + 1]
    res.diagnostics = {k: v[:n] for k, v in res.diagnostics.items()}
    return res
