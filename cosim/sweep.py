"""Sweeps: run a grid of scenario cases in parallel, store each as it finishes, skip finished ones on rerun.

A case is an importable function ("module:function") and a JSON config; it returns a JSON-able dict.
Local runs use worker processes of our own (a crashed worker fails only its case); `dask` is optional.
"""
from __future__ import annotations

import contextlib
import hashlib
import importlib
import itertools
import json
import multiprocessing as mp
import os
import signal
import time
import traceback
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

from cosim.errors import OptionError
from cosim.results import write_json_atomic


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


def grid(function: str, **axes: Iterable[Any]) -> list[Case]:
    """The cartesian product of the axes as cases, in a deterministic order."""
    names = list(axes)
    return [Case(function, dict(zip(names, values))) for values in itertools.product(*axes.values())]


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
    except Exception as e:  # the case's failure is data for the sweep, not the sweep's failure
        record = {"status": "failed", "error": f"{type(e).__name__}: {e}",
                  "traceback": traceback.format_exc(limit=8)}
    record.update(case_id=case.case_id, function=case.function, config=dict(case.config),
                  wall_time=time.perf_counter() - t0)
    return record


class SweepStore:
    """One JSON file per finished case under `out_dir/cases/`, written atomically."""

    def __init__(self, out_dir: str | Path):
        self.dir = Path(out_dir) / "cases"
        self.dir.mkdir(parents=True, exist_ok=True)

    def path(self, case: Case) -> Path:
        return self.dir / f"{case.case_id}.json"

    def load(self, case: Case) -> dict[str, Any] | None:
        """The stored record of `case`, or None if it has not finished (a torn file counts as missing)."""
        try:
            return json.loads(self.path(case).read_text())
        except (OSError, ValueError):
            return None

    def save(self, record: Mapping[str, Any]) -> None:
        write_json_atomic(self.dir / f"{record['case_id']}.json", record)


Progress = Callable[[int, int, dict], None]


def run_sweep(cases: Iterable[Case], out_dir: str | Path, *, workers: int | None = None,
              dask: Any = None, retry_failed: bool = False,
              progress: Progress | None = None) -> dict[str, dict[str, Any]]:
    """Run every case not already stored in `out_dir`; return all records by case id.

    workers=0 runs serially in this process; workers=None uses every core; `dask` is a scheduler
    address or a `dask.distributed.Client`. Each record is stored the moment its case finishes.
    """
    cases = list(cases)
    ids = [c.case_id for c in cases]
    if len(set(ids)) != len(ids):
        raise OptionError("the sweep has duplicate cases (same function and config)")
    store = SweepStore(out_dir)
    records: dict[str, dict[str, Any]] = {}
    todo = []
    for case in cases:
        record = store.load(case)
        if record is not None and (record["status"] == "completed" or not retry_failed):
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
        _run_dask(todo, dask, finished)
    elif workers == 0:
        for case in todo:
            finished(run_case(case))
    else:
        _run_pool(todo, workers or os.cpu_count() or 1, finished)
    return {cid: records[cid] for cid in ids}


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
                except EOFError:  # the worker died: a native crash in an FMU or solver
                    proc.join()
                    record = {"status": "failed", "case_id": case.case_id, "function": case.function,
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


def _run_dask(todo: list[Case], dask: Any, finished: Callable[[dict], None]) -> None:
    """Submit every case to a Dask cluster and store records as they complete."""
    try:
        from dask.distributed import Client, as_completed
    except ImportError as e:
        raise OptionError("dask sweeps need the optional extra: pip install 'empc-cosim[dask]'") from e
    client = dask if isinstance(dask, Client) else Client(dask)
    try:
        futures = {client.submit(run_case, case, pure=False): case for case in todo}
        for future in as_completed(futures):
            case = futures[future]
            try:
                record = future.result()
            except Exception as e:  # e.g. KilledWorker after a native crash
                record = {"status": "failed", "case_id": case.case_id, "function": case.function,
                          "config": dict(case.config), "error": f"{type(e).__name__}: {e}"}
            finished(record)
    finally:
        if client is not dask:
            client.close()
