"""`IsolatedPlant`: an `FMUPlant` in a worker process of its own, so a native fault in the FMU (a segfault,
an abort, a stack overflow) ends that process and becomes a `SimulationError` here, instead of ending ours.

Every `Plant` call is forwarded over a `multiprocessing` Pipe to the worker (started with "spawn", so nothing
of this process is inherited) and answered there by an ordinary `FMUPlant`; its errors come back as the same
exception classes with the same messages. The FMU's log messages are forwarded as they are written, so the
last ones before a crash are in the error. Costs one pipe round trip per call (tens of microseconds); outputs
come back with `advance`, so reading them after a step needs none, and unchanged inputs are not sent.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import signal
import sys
import tempfile
import traceback
import warnings
import weakref
from collections import deque
from functools import cached_property
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from fmpy.util import sha256_checksum

from cosim.errors import CosimError, OptionError, SimulationError
from cosim.plants.fmu import LOG_LENGTH, FMUPlant, Logger
from cosim.tempdirs import WorkDir

CLOSE_TIMEOUT = 10.0   # seconds the worker gets to free the FMU and exit before it is killed


class RemoteFMUState:
    """Stands for a Co-Simulation FMU state handle that lives in the worker (from `IsolatedPlant.get_state`)."""

    def __init__(self, token: int, time: float) -> None:
        self.token, self.time = token, time

    def __repr__(self) -> str:
        return f"RemoteFMUState(token={self.token}, time={self.time!r})"


class IsolatedPlant:
    """The `Plant` of an FMU run by an `FMUPlant` in a separate process (see the module docstring).

    When the worker dies, the call in progress raises SimulationError naming the signal (e.g. SIGSEGV), the
    call and the plant time; the plant is then closed (a new IsolatedPlant starts a fresh worker).
    """

    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    parameter_names: tuple[str, ...]
    fixed_parameter_names: tuple[str, ...]
    state_names: tuple[str, ...]
    time: float

    def __init__(self, path: str | os.PathLike, *, timeout: float | None = None, logger: Logger | None = None,
                 **options: Any) -> None:
        """Start the worker and open the FMU at `path` there with `FMUPlant(path, **options)`.

        timeout: seconds any one call (opening included) may take before the worker is killed and the call
            raises SimulationError (None: wait forever). logger: receives every FMU log message, as with
            FMUPlant (it stays in this process; the worker forwards the messages).
        Options are FMUPlant's (interface, rtol, atol, start_values, instance_name, max_step, validate,
        allow_nonfinite).
        """
        if timeout is not None and not timeout > 0:
            raise OptionError(f"timeout={timeout!r}; it must be a positive number of seconds or None")
        self.path = Path(path)
        self.timeout = timeout
        self._logger = logger
        self._log: deque[str] = deque(maxlen=LOG_LENGTH)
        self._y: np.ndarray | None = None            # outputs returned by the last advance, until a change
        self._output_index: dict[tuple[str, ...], np.ndarray] = {}
        self._sent: dict[str, float] = {}            # inputs the worker holds, to skip unchanged ones
        self._closed = False
        self.time = 0.0
        # the worker extracts the FMU under a folder of ours, removed here even when the worker could not
        self._workdir = WorkDir(prefix=f"isolated-{self.path.stem}-")
        self._tempdir = str(self._workdir.path)
        self._rows = _SampledRows(self._workdir.path / "sampled-rows.f64")  # advance_sampled's rows, shared
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, str(self.path), options, logger is not None,
                                                      self._tempdir),
                                 name=f"IsolatedPlant-{self.path.stem}", daemon=True)
        try:
            self._proc.start()
        except AssertionError as e:  # multiprocessing: "daemonic processes are not allowed to have children"
            self._conn.close()
            self._workdir.remove()
            raise OptionError(f"IsolatedPlant({self.path.name}) cannot start its worker process from here: {e}. "
                              f"Run it in the main process or in cosim.sweep.run_sweep's workers") from None
        finally:
            child.close()
        self._finalizer = weakref.finalize(self, _shutdown, self._conn, self._proc, self._workdir)
        try:
            info = self._call("opening the FMU (instantiate and initialize)", "open")
        except BaseException:
            self.close()
            raise
        for name, value in info.items():
            setattr(self, name, value)

    # -- the Plant protocol ------------------------------------------------------------------------------

    @property
    def log(self) -> tuple[str, ...]:
        """The last FMU log messages, as forwarded by the worker (they survive its death)."""
        return tuple(self._log)

    @cached_property
    def sha256(self) -> str:
        """sha256 of the .fmu file, for result manifests."""
        return sha256_checksum(self.path)

    @property
    def pid(self) -> int | None:
        """The worker's process id."""
        return self._proc.pid

    @property
    def closed(self) -> bool:
        """True once the worker has been stopped (close, a crash or a timeout)."""
        return self._closed

    @property
    def events(self) -> list[tuple[float, str]]:
        """The Model Exchange events the worker's plant met (see FMUPlant.events)."""
        return self._call("reading events", "getattr", "events")

    @property
    def nonfinite_steps(self) -> int:
        """Steps after which an output was non-finite, recorded as NaN (FMUPlant's allow_nonfinite)."""
        return self._call("reading nonfinite_steps", "getattr", "nonfinite_steps")

    @property
    def resume_refusal(self) -> str | None:
        """Why a run on this plant cannot be resumed from a file (FMUPlant.resume_refusal, read by the worker)."""
        return self._call("reading resume_refusal", "getattr", "resume_refusal")

    @property
    def model_description(self) -> Any:
        """The FMU's model description (fmpy's ModelDescription), read by the worker."""
        return self._call("reading the model description", "getattr", "model_description")

    def reset(self, start_values: Mapping[str, float] | None = None, start_time: float = 0.0) -> None:
        """FMUPlant.reset in the worker."""
        self._y = None
        self._sent.clear()
        self._call(f"reset(start_time={start_time!r})", "reset", dict(start_values or {}), start_time)

    def set_inputs(self, values: Mapping[str, float]) -> None:
        """FMUPlant.set_inputs in the worker; values equal to those last sent are not sent again."""
        sent = self._sent
        try:
            if all(sent[n] == v for n, v in values.items()):
                return
        except (KeyError, TypeError, ValueError):
            pass
        values = dict(values)
        self._y = None
        self._call("set_inputs(" + ", ".join(values) + ")", "set_inputs", values)
        sent.update(values)

    def set_parameters(self, values: Mapping[str, float]) -> None:
        """FMUPlant.set_parameters in the worker."""
        values = dict(values)
        self._y = None
        self._call("set_parameters(" + ", ".join(values) + ")", "set_parameters", values)

    def advance(self, t_next: float) -> None:
        """FMUPlant.advance in the worker; the outputs come back with it."""
        self._y = None
        self._y = self._call(f"advance(t_next={t_next!r})", "advance", t_next)

    def advance_sampled(self, times: np.ndarray, outputs: np.ndarray) -> None:
        """`advance` to each of `times`, all outputs after each into the rows of `outputs`, in one round trip (the
        master's open-loop path). The worker writes each row and the count done into a file both map
        (`_SampledRows`), so the rows before an error, or before the worker died, are kept (`samples_done`)."""
        self._y = None
        times = np.asarray(times, dtype=float)
        rows = self._rows.shape(times, len(self.output_names))
        what = f"advance_sampled(to t={float(times[-1])!r})" if times.size else "advance_sampled"
        try:
            error = self._call(what, "advance_sampled", times, str(rows.path), rows.n_values)
        except BaseException as e:
            e.samples_done = rows.done()
            outputs[:e.samples_done] = rows.values[:e.samples_done]
            raise
        finally:
            rows.times = None
        done = rows.done()
        outputs[:done] = rows.values[:done]
        if error is not None:
            error.samples_done = done
            raise error
        if done:
            self._y = outputs[done - 1].copy()

    def get_outputs(self, names: Sequence[str] | None = None) -> np.ndarray:
        """Outputs by name (all when None); after `advance` answered here, without asking the worker."""
        y = self._y
        if y is not None:
            if names is None:
                return y.copy()
            key = names if type(names) is tuple else tuple(names)
            index = self._output_index.get(key)
            if index is None and set(key) <= set(self.output_names):
                index = self._output_index[key] = np.array([self.output_names.index(n) for n in key], dtype=np.intp)
            if index is not None:
                return y[index]
        return self._call("get_outputs", "get_outputs", None if names is None else list(names))

    def get_state(self) -> np.ndarray | RemoteFMUState:
        """ME: the continuous states. CS: a `RemoteFMUState` standing for the handle kept in the worker."""
        return self._call("get_state", "get_state")

    def set_state(self, x: np.ndarray | RemoteFMUState) -> None:
        """ME: overwrite the continuous states. CS: roll back to a `RemoteFMUState` from `get_state`."""
        self._y = None
        if isinstance(x, RemoteFMUState):
            self._sent.clear()
        else:
            x = np.asarray(x, dtype=float)
        self._call("set_state", "set_state", x)

    def add_to_state(self, w: np.ndarray) -> None:
        """FMUPlant.add_to_state in the worker."""
        self._y = None
        self._call("add_to_state", "add_to_state", np.asarray(w, dtype=float))

    def close(self) -> None:
        """Close the FMUPlant in the worker and end the worker (idempotent; a dead worker is just reaped)."""
        self._closed = True
        self._y = None
        self._finalizer()

    def __enter__(self) -> IsolatedPlant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"IsolatedPlant({str(self.path)!r}, pid={self.pid}, time={self.time!r}, closed={self._closed})"

    # -- the pipe ----------------------------------------------------------------------------------------

    def _call(self, what: str, method: str, *args: Any) -> Any:
        """Send one request and wait for its answer, passing forwarded log messages on as they arrive."""
        if self._closed:
            raise CosimError(f"{self.path.name}: the IsolatedPlant is closed; {what} is not possible")
        conn = self._conn
        try:
            conn.send((method, args))
            while True:
                if self.timeout is not None and not conn.poll(self.timeout):
                    raise self._lost(what, f"did not answer within timeout={self.timeout!r} s and was killed")
                kind, value, t = conn.recv()
                if kind == "warning":  # e.g. a ModelDescriptionWarning: raised here, where the caller sees it
                    warnings.warn(value[0], value[1], stacklevel=3)
                    continue
                if kind != "log":
                    break
                self._log.append(value)
                if self._logger is not None:
                    self._logger(value)
        except (EOFError, OSError):  # the worker is gone (OSError covers BrokenPipeError and ConnectionReset)
            raise self._lost(what, None) from None
        except BaseException:  # e.g. KeyboardInterrupt mid-call: the answer would arrive out of turn later
            self._kill()
            raise
        if t is not None:
            self.time = t
        if kind == "error":
            raise value
        return value

    def _lost(self, what: str, why: str | None) -> SimulationError:
        """The error for a worker that died (or hung), after making sure it is gone; closes the plant."""
        pid = self._proc.pid
        self.time = self._rows.time_reached(self.time)
        if why is None:
            self._proc.join(CLOSE_TIMEOUT)
            why = _cause_of_death(self._proc.exitcode)
        self._kill()
        log = "; FMU log:\n  " + "\n  ".join(self._log) if self._log else ""
        return SimulationError(f"{self.path.name}: the FMU worker process (pid {pid}) {why} during {what} at "
                               f"t={self.time!r}; this IsolatedPlant is closed (open a new one to go on){log}")

    def _kill(self) -> None:
        self._closed = True
        self._y = None
        if self._proc.is_alive():
            self._proc.kill()
        self._proc.join(CLOSE_TIMEOUT)
        self._finalizer()


class _SampledRows:
    """The rows of one advance_sampled call in a file that the parent and the worker both map: value 0 counts
    the rows done, then the rows; the times of the call, to tell the time reached. In the worker's folder,
    which is removed with it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.n_values = 0
        self.times: np.ndarray | None = None  # of the call in progress
        self.values = np.empty((0, 0))
        self._map: np.ndarray | None = None

    def shape(self, times: np.ndarray, ny: int) -> _SampledRows:
        """Ready for a row of ny values at each of `times` (the file grown when it must be), the count at 0."""
        self.times, n = times, len(times)
        self.n_values = 1 + n * ny
        if self._map is None or self._map.size < self.n_values:
            self._map = np.memmap(self.path, dtype=float, mode="w+", shape=(self.n_values,))
        self._map[0] = 0.0
        self.values = self._map[1:self.n_values].reshape(n, ny)
        return self

    def done(self) -> int:
        return int(self._map[0]) if self._map is not None else 0

    def time_reached(self, time: float) -> float:
        """The time of the last row done while a call is in progress (else `time`)."""
        done = self.done() if self.times is not None else 0
        return float(self.times[done - 1]) if done else time


def _worker_rows(path: Path, n_values: int, ny: int) -> tuple[np.ndarray, np.ndarray]:
    """The worker's view of `_SampledRows`: (count, rows), plain arrays over the map (a np.memmap view costs 5 us
    a written row against 1 us: benchmarks/isolated_step.py)."""
    values = np.asarray(np.memmap(path, dtype=float, mode="r+", shape=(n_values,)))
    return values[:1], values[1:].reshape(-1, ny)


def _cause_of_death(exitcode: int | None) -> str:
    if exitcode is None:
        return "stopped answering"
    if exitcode < 0:
        try:
            sig = signal.Signals(-exitcode)
        except ValueError:
            return f"was killed by signal {-exitcode}"
        return f"was killed by {sig.name} ({signal.strsignal(sig)}, signal {-exitcode})"
    return f"exited with code {exitcode}"


def _shutdown(conn: Connection, proc: mp.process.BaseProcess, workdir: WorkDir) -> None:
    """Ask the worker to close its plant and exit; kill it if it does not; remove what it extracted."""
    try:
        if proc.is_alive():
            conn.send(("close", ()))
            if conn.poll(CLOSE_TIMEOUT):
                while conn.recv()[0] in ("log", "warning"):
                    pass
    except (EOFError, OSError):
        pass
    finally:
        conn.close()
        proc.join(CLOSE_TIMEOUT)
        if proc.is_alive():
            proc.kill()
            proc.join()
        workdir.remove()


# -- the worker ------------------------------------------------------------------------------------------

def _serve(conn: Connection, path: str, options: dict[str, Any], logging_on: bool, tempdir: str) -> None:
    """Worker main: open the FMUPlant, then answer (method, args) requests until "close" or a closed pipe."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle (it kills this process)
    tempfile.tempdir = tempdir  # FMUPlant extracts here; the parent removes the folder whatever happens
    warnings.showwarning = lambda message, category, *_, **__: conn.send(("warning", (str(message), category),
                                                                          None))
    plant: FMUPlant | None = None
    states: dict[int, Any] = {}
    try:
        method, _ = conn.recv()
        assert method == "open"
        try:
            plant = FMUPlant(path, logger=(lambda text: None) if logging_on else None, **options)
        except Exception as e:
            conn.send(("error", _portable(e), None))
            return
        plant.add_log_observer(lambda text: conn.send(("log", text, None)))
        for text in plant.log:  # what the FMU said while it was instantiated, before the tap was on
            conn.send(("log", text, None))
        conn.send(("ok", _static(plant), plant.time))
        while True:
            method, args = conn.recv()
            if method == "close":
                plant.close()
                conn.send(("ok", None, plant.time))
                return
            try:
                conn.send(("ok", _dispatch(plant, states, method, args), plant.time))
            except Exception as e:  # the FMUPlant's own errors: sent back to be raised in the parent
                conn.send(("error", _portable(e), plant.time))
    except (EOFError, OSError):  # the parent went away
        return
    finally:
        if plant is not None:
            plant.close()
        # End without exit handlers and library destructors: the FMU is freed and the parent has its answer,
        # and some FMUs' destructors fault at exit (pythonfmu's read freed memory), which would only blur the
        # exit code. A bug here still prints its traceback first (sys.excepthook is not needed for that).
        _quit(0 if sys.exc_info()[0] is None else 1)


def _quit(code: int) -> None:
    if code:
        traceback.print_exc()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _static(plant: FMUPlant) -> dict[str, Any]:
    """The attributes the parent mirrors once: names, interface, options."""
    keys = ("input_names", "output_names", "parameter_names", "fixed_parameter_names", "state_names",
            "interface", "fmi_version", "rtol", "atol", "max_step", "instance_name", "variables", "units",
            "validate", "allow_nonfinite")
    out = {k: getattr(plant, k) for k in keys}
    out["variables"] = dict(out["variables"])
    return out


def _dispatch(plant: FMUPlant, states: dict[int, Any], method: str, args: tuple) -> Any:
    if method == "advance":
        plant.advance(*args)
        return plant.get_outputs()
    if method == "advance_sampled":  # FMUPlant.advance_sampled, each row and the count in the shared file
        times, path, n_values = args
        count, rows = _worker_rows(Path(path), n_values, len(plant.output_names))
        try:
            plant.advance_sampled(times, rows, count)
        except Exception as e:  # the rows before it are kept; the parent sets samples_done
            return _portable(e)
        return None
    if method == "get_state":
        x = plant.get_state()
        if isinstance(x, np.ndarray):
            return x
        token = len(states) + 1
        states[token] = x
        return RemoteFMUState(token, plant.time)
    if method == "set_state":
        (x,) = args
        if isinstance(x, RemoteFMUState):
            if x.token not in states:
                raise CosimError(f"set_state of {plant.path.name}: {x!r} was not returned by this plant's get_state")
            x = states[x.token]
        return plant.set_state(x)
    if method == "getattr":
        (name,) = args
        return getattr(plant, name)
    if method in ("reset", "set_inputs", "set_parameters", "get_outputs", "add_to_state"):
        return getattr(plant, method)(*args)
    raise CosimError(f"IsolatedPlant worker: unknown request {method!r}")


def _portable(error: Exception) -> Exception:
    """`error` if it survives pickling (our CosimError classes do), else a SimulationError with its text."""
    try:
        pickle.loads(pickle.dumps(error))
        return error
    except Exception:
        return SimulationError(f"{type(error).__name__} in the FMU worker process: {error}")

