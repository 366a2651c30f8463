"""Sweeps: run a grid of scenario cases in parallel, store each as it finishes, skip finished ones on rerun.

A case is an importable function ("module:function") and a JSON config; it returns a JSON-able dict.
Local runs use worker processes of our own (a crashed worker fails only its case); `dask` is optional.

A case record's status is "completed", "failed" (the case function raised: rerun only with retry_failed; an
exception with a JSON-able dict `partial`, what the case had done, keeps it in the record's "partial") or
"crashed" (its worker process died, e.g. of a segfault or the OOM killer's SIGKILL: rerun on every resume).
A sweep holds a lock on its folder (OUT/.sweep.lock, with its pid) for its lifetime: a second sweep on the same
folder refuses. A sweep has at most MAX_CASES cases (100 000) unless max_cases says otherwise.
"""
from __future__ import annotations

import contextlib
import fcntl
import hashlib
import importlib
import itertools
import json
import math
import multiprocessing as mp
import os
import signal
import time
import traceback
import warnings
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping

from cosim.errors import OptionError
from cosim.paths import check_output_dir
from cosim.results import write_json_atomic

MAX_CASES = 100_000             # cases of one sweep unless max_cases raises it (a grid is counted before it is made)
DASK_TIMEOUT = 10.0             # seconds to wait for a Dask scheduler to answer
STATUSES = ("completed", "failed", "crashed")


@dataclass(frozen=True)
class Case:
    """One scenario run: `function` ("package.module:function") called with **config."""

    function: str
    config: Mapping[str, Any] = field(default_factory=dict)

    @property
    def case_id(self) -> str:
        """A stable id from the function and config (so reruns find finished cases)."""
        text = json.dumps({"f": self.function, "c": self.config}, sort_keys=True, default=str)
        label = "-".join(f"{k}={v}" for k, v in sorted(self.config.items()) if not isinstance(v, (dict, list)))
        safe = "".join(c if c.isalnum() or c in "=.-_" else "_" for c in label)[:80]
        return f"{safe}-{hashlib.sha256(text.encode()).hexdigest()[:10]}" if safe else \
            hashlib.sha256(text.encode()).hexdigest()[:16]


def grid(function: str, /, max_cases: int = MAX_CASES, **axes: Iterable[Any]) -> list[Case]:
    """The cartesian product of the axes as cases, in a deterministic order; an OptionError, before any case
    is made, when there would be more than `max_cases` (so no axis may be named max_cases)."""
    values = {name: list(axis) for name, axis in axes.items()}
    count = math.prod(len(v) for v in values.values())
    if count > max_cases:
        sizes = " x ".join(f"{len(v)} {name}" for name, v in values.items())
        raise OptionError(f"the grid has {count} cases ({sizes}), more than the limit of {max_cases}; split it, "
                          f"or raise the limit (max_cases, cosim sweep --max-cases)")
    names = list(values)
    return [Case(function, dict(zip(names, combo))) for combo in itertools.product(*values.values())]


def resolve(function: str) -> Callable[..., Mapping[str, Any]]:
    """Import "module:function"; an OptionError says which part is missing."""
    module_name, sep, attr = function.partition(":")
    if not sep:
        raise OptionError(f"case function must look like 'module:function', got {function!r}")
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise OptionError(f"cannot import module '{module_name}' of case function {function!r}: {e}") from e
    if not callable(getattr(module, attr, None)):
        raise OptionError(f"module '{module_name}' has no function '{attr}'")
    return getattr(module, attr)


def run_case(case: Case) -> dict[str, Any]:
    """Run one case in this process and return its record (status, result or error, wall time)."""
    t0 = time.perf_counter()
    try:
        result = dict(resolve(case.function)(**case.config))
        record = {"status": "completed", "result": result}
    except (Exception, SystemExit) as e:  # the case's failure is data for the sweep, not the sweep's failure
        record = {"status": "failed", "error": f"{type(e).__name__}: {e}",
                  "traceback": traceback.format_exc(limit=8)}
        partial = getattr(e, "partial", None)
        if isinstance(partial, dict):
            record["partial"] = partial
    record.update(case_id=case.case_id, function=case.function, config=dict(case.config),
                  wall_time=time.perf_counter() - t0)
    return record


class SweepStore:
    """One JSON file per finished case under `out_dir/cases/`, written atomically."""

    def __init__(self, out_dir: str | Path):
        self.dir = Path(out_dir) / "cases"
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OptionError(f"sweep folder {str(out_dir)!r}: cannot create {str(self.dir)!r}: {e.strerror}") from e

    def path(self, case: Case) -> Path:
        """The file that holds (or will hold) the record of `case`: `cases/<case_id>.json`."""
        return self.dir / f"{case.case_id}.json"

    def load(self, case: Case) -> dict[str, Any] | None:
        """The stored record of `case`, or None if it has not finished. A record that is torn, not JSON or of
        the wrong shape counts as missing (so the case runs again), with a warning naming its file."""
        path = self.path(case)
        try:
            text = path.read_text()
        except FileNotFoundError:
            return None
        except OSError as e:
            raise OptionError(f"case record {str(path)!r} cannot be read: {e.strerror}") from e
        try:
            record = json.loads(text)
            problem = _record_problem(record, case)
        except ValueError as e:
            problem = f"not JSON ({e})"
        if problem:
            warnings.warn(f"case record {path}: {problem}; the case is run again", SweepWarning, stacklevel=3)
            return None
        return record

    def save(self, record: Mapping[str, Any]) -> None:
        """Store a finished case's record as `cases/<case_id>.json`, atomically (write_json_atomic)."""
        write_json_atomic(self.dir / f"{record['case_id']}.json", record)


class SweepWarning(UserWarning):
    """A stored case record was unusable and its case is run again."""


def _record_problem(record: Any, case: Case) -> str | None:
    """What is wrong with a stored record of `case` (None when it is a record of this case)."""
    if not isinstance(record, dict):
        return f"a JSON {type(record).__name__}, not a case record (an object)"
    if record.get("status") not in STATUSES:
        return f"status {record.get('status')!r} is not one of {', '.join(STATUSES)}"
    if record.get("case_id") != case.case_id:
        return f"case_id {record.get('case_id')!r} is not {case.case_id!r}"
    if record["status"] == "completed" and not isinstance(record.get("result"), dict):
        return "a completed record without a result object"
    return None


@contextlib.contextmanager
def folder_lock(out_dir: Path) -> Iterator[None]:
    """Hold OUT/.sweep.lock (flock, our pid inside) while the sweep runs; OptionError naming the holder's pid
    when another sweep holds it. The kernel drops the lock when its process dies, however it dies."""
    path = out_dir / ".sweep.lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "unknown"
            raise OptionError(f"sweep folder {str(out_dir)!r} is in use by another sweep (pid {holder}, per "
                              f"{path}); wait for it to end or use another --out") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)


Progress = Callable[[int, int, dict], None]


def run_sweep(cases: Iterable[Case], out_dir: str | Path, *, workers: int | None = None,
              dask: Any = None, retry_failed: bool = False,
              progress: Progress | None = None, max_cases: int = MAX_CASES,
              dask_timeout: float = DASK_TIMEOUT) -> dict[str, dict[str, Any]]:
    """Run every case not already stored in `out_dir`; return all records by case id.

    workers=0 runs serially in this process; workers=None uses every core; `dask` is a scheduler
    address or a `dask.distributed.Client` (an address must answer within `dask_timeout` seconds). Each
    record is stored the moment its case finishes; crashed cases are rerun, failed ones with retry_failed.
    """
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 0):
        raise OptionError(f"workers={workers!r}; it must be an integer >= 1 (0: serially in this process)")
    if not (isinstance(dask_timeout, (int, float)) and math.isfinite(dask_timeout) and dask_timeout > 0):
        raise OptionError(f"dask_timeout={dask_timeout!r}; it must be a positive finite number of seconds")
    cases = list(itertools.islice(cases, max_cases + 1))
    if len(cases) > max_cases:
        raise OptionError(f"the sweep has more than {max_cases} cases (the limit); split it or raise max_cases")
    ids = [c.case_id for c in cases]
    if len(set(ids)) != len(ids):
        raise OptionError("the sweep has duplicate cases (same function and config)")
    out = check_output_dir(out_dir, "sweep folder")
    store = SweepStore(out)
    with folder_lock(out):
        records: dict[str, dict[str, Any]] = {}
        todo = []
        for case in cases:
            record = store.load(case)
            if record is not None and (record["status"] == "completed"
                                       or record["status"] == "failed" and not retry_failed):
                records[case.case_id] = record
            else:
                todo.append(case)
        done = len(records)

        def finished(record: dict[str, Any]) -> None:
            nonlocal done
            store.save(record)
            records[record["case_id"]] = record
            done += 1
            if progress:
                progress(done, len(cases), record)

        if dask is not None:
            _run_dask(todo, dask, finished, dask_timeout)
        elif workers == 0:
            for case in todo:
                finished(run_case(case))
        else:
            _run_pool(todo, workers or os.cpu_count() or 1, finished)
    return {cid: records[cid] for cid in ids}


def write_summary(out_dir: str | Path, records: Mapping[str, Mapping[str, Any]]) -> Path:
    """OUT/summary.json: the counts by status and every record, written atomically."""
    path = Path(out_dir) / "summary.json"
    counts = {status: sum(r["status"] == status for r in records.values()) for status in STATUSES}
    write_json_atomic(path, {"cases": len(records), **counts, "records": dict(records)})
    return path


def _worker(conn: Connection) -> None:
    """Worker process loop: receive a Case, send back its record, until told to stop (None) or orphaned."""
    while True:
        try:
            case = conn.recv()
        except EOFError:  # the sweep process is gone
            return
        if case is None:
            return
        conn.send(run_case(case))


def _run_pool(todo: list[Case], workers: int, finished: Callable[[dict], None]) -> None:
    """Our own process pool: one case per worker at a time; a worker that dies fails only its case."""
    ctx = mp.get_context("spawn")
    queue = list(reversed(todo))
    busy: dict[Connection, tuple[Any, Case]] = {}
    idle: list[tuple[Any, Connection]] = []

    def start() -> tuple[Any, Connection]:
        parent, child = ctx.Pipe()
        # not daemonic, so that a case may start processes of its own (cosim.plants.IsolatedPlant does);
        # the finally clause below ends every worker, and an orphaned worker exits at EOF on its pipe
        proc = ctx.Process(target=_worker, args=(child,), daemon=False)
        proc.start()
        child.close()
        return proc, parent

    try:
        while queue or busy:
            while queue and len(busy) < workers:
                proc, conn = idle.pop() if idle else start()
                case = queue.pop()
                conn.send(case)
                busy[conn] = (proc, case)
            for conn in wait(list(busy)):
                proc, case = busy.pop(conn)
                try:
                    record = conn.recv()
                    idle.append((proc, conn))
                except EOFError:  # the worker died: a native crash in an FMU or solver, or a kill
                    proc.join()
                    record = {"status": "crashed", "case_id": case.case_id, "function": case.function,
                              "config": dict(case.config),
                              "error": f"worker process died with exit code {proc.exitcode} "
                                       f"({_signal_of(proc.exitcode)})"}
                finished(record)
    finally:
        for proc, conn in idle + [(p, c) for c, (p, _) in busy.items()]:
            with contextlib.suppress(BrokenPipeError, OSError):  # the worker may already be gone
                conn.send(None)
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()


def _signal_of(exitcode: int | None) -> str:
    """'signal 11, SIGSEGV' for a process killed by a signal, else 'signal none'."""
    if exitcode is None or exitcode >= 0:
        return "signal none"
    try:
        return f"signal {-exitcode}, {signal.Signals(-exitcode).name}"
    except ValueError:
        return f"signal {-exitcode}"


def _run_dask(todo: list[Case], dask: Any, finished: Callable[[dict], None], timeout: float) -> None:
    """Submit every case to a Dask cluster and store records as they complete."""
    try:
        from dask.distributed import Client, as_completed
        from distributed.scheduler import KilledWorker
    except ImportError as e:
        raise OptionError("dask sweeps need the optional extra: pip install 'empc-cosim[dask]'") from e
    if isinstance(dask, Client):
        client = dask
    else:
        try:
            client = Client(dask, timeout=timeout)
        except (OSError, TimeoutError, ValueError, TypeError) as e:
            raise OptionError(f"no Dask scheduler answered at {dask!r} within {timeout:g} s ({type(e).__name__}: "
                              f"{' '.join(str(e).split())[:200]}); check the address or raise --dask-timeout") from None
    try:
        futures = {client.submit(run_case, case, pure=False): case for case in todo}
        for future in as_completed(futures):
            case = futures[future]
            try:
                record = future.result()
            except KilledWorker as e:  # its worker died (a native crash, the OOM killer) as often as allowed
                record = {"status": "crashed", "case_id": case.case_id, "function": case.function,
                          "config": dict(case.config), "error": f"KilledWorker: {e}"}
            except Exception as e:  # e.g. the record could not be sent back
                record = {"status": "failed", "case_id": case.case_id, "function": case.function,
                          "config": dict(case.config), "error": f"{type(e).__name__}: {e}"}
            finished(record)
    finally:
        if client is not dask:
            client.close()
