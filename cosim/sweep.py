"""Sweeps: run a grid of scenario cases in parallel, store each as it finishes, skip finished ones on rerun.

A case is an importable function ("module:function") and a JSON config; it returns a JSON-able dict.
Local runs use worker processes of our own (a crashed worker fails only its case); `dask` is optional.

A case record's status is "completed", "failed" (the case function raised: rerun only with retry_failed; an
exception with a JSON-able dict `partial`, what the case had done, keeps it in the record's "partial") or
"crashed" (its worker process died, e.g. of a segfault or the OOM killer's SIGKILL: rerun on every resume).
A sweep holds a lock on its folder (OUT/.sweep.lock, with its pid) for its lifetime: a second sweep on the same
folder refuses. A sweep has at most MAX_CASES cases (100 000) unless max_cases says otherwise.
A case over `case_timeout` seconds is ended and "failed" ("timed out after S s"), the sweep going on. SIGINT or
SIGTERM ends the workers (and what their cases started), keeps every finished case and raises SweepInterrupted.
"""
from __future__ import annotations

import contextlib
import fcntl
import hashlib
import importlib
import inspect
import itertools
import json
import keyword
import math
import os
import time
import traceback
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

from cosim.errors import OptionError, SimulationError
from cosim.paths import check_output_dir
from cosim.pool import Pool, Stop, stop_on_signals
from cosim.records import check_result, json_safe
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
    is made, when there would be more than `max_cases` (so no axis may be named max_cases), when an axis is
    empty, repeats a value or is no parameter of the function (imported to check its signature)."""
    values = {name: list(axis) for name, axis in axes.items()}
    count = math.prod(len(v) for v in values.values())
    if count > max_cases:
        sizes = " x ".join(f"{len(v)} {name}" for name, v in values.items())
        raise OptionError(f"the grid has {count} cases ({sizes}), more than the limit of {max_cases}; split it, "
                          f"or raise the limit (max_cases, cosim sweep --max-cases)")
    for name, axis in values.items():
        _check_axis(name, axis)
    _check_parameters(function, list(values))
    names = list(values)
    return [Case(function, dict(zip(names, combo))) for combo in itertools.product(*values.values())]


def _check_axis(name: str, axis: list[Any]) -> None:
    """An axis is a keyword argument's name with at least one value, each value once."""
    if not name.isidentifier() or keyword.iskeyword(name):
        raise OptionError(f"grid axis {name!r} is not a valid parameter name (letters, digits, _)")
    if not axis:
        raise OptionError(f"grid axis {name!r} has no values: the grid would have no cases")
    seen: set[str] = set()
    for value in axis:
        text = json.dumps(value, sort_keys=True, default=str)
        if text in seen:
            raise OptionError(f"grid axis {name!r} has the value {value!r} more than once (its cases would run "
                              f"twice)")
        seen.add(text)


def _check_parameters(function: str, names: Sequence[str]) -> None:
    """Every axis is a parameter of the case function and every parameter without a default has an axis."""
    try:
        parameters = inspect.signature(resolve(function)).parameters
    except (TypeError, ValueError):  # a builtin or C function without a signature: its calls will tell
        return
    if any(p.kind is p.VAR_KEYWORD for p in parameters.values()):
        return
    from cosim.variables import suggest
    named = [n for n, p in parameters.items() if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    for name in names:
        if name not in named:
            raise OptionError(f"grid axis {name!r} is not a parameter of {function}{suggest(name, named)}; its "
                              f"parameters: {', '.join(named) or 'none'}")
    missing = [n for n in named if parameters[n].default is parameters[n].empty and n not in names]
    if missing:
        raise OptionError(f"{function} needs {', '.join(missing)} (no default); give a grid axis for each")


def parse_grid(texts: Sequence[str]) -> dict[str, list[Any]]:
    """The axes of `cosim sweep --grid NAME=V1,V2,...` options (values as JSON where they parse: numbers,
    true/false, null; else strings); an OptionError names the option text and what is wrong."""
    axes: dict[str, list[Any]] = {}
    for text in texts:
        name, sep, values = text.partition("=")
        name = name.strip()
        if not sep or not name:
            raise OptionError(f"--grid {text!r}: expected NAME=V1,V2,... (a parameter name, '=', values)")
        if name == "max_cases":
            raise OptionError(f"--grid {text!r}: max_cases is the name of an option (--max-cases), not an axis")
        if name in axes:
            raise OptionError(f"--grid {text!r}: axis {name!r} given twice; give each axis once as NAME=V1,V2")
        items = [v.strip() for v in values.split(",")]
        empty = [i for i, v in enumerate(items, start=1) if not v]
        if empty:
            raise OptionError(f"--grid {text!r}: value {empty[0]} of {name!r} is empty (two commas, or a comma at "
                              f"an end); expected NAME=V1,V2,...")
        axes[name] = [_grid_value(v) for v in items]
    return axes


def _grid_value(text: str) -> Any:
    try:
        return json.loads(text)
    except ValueError:
        return text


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
    """Run one case in this process and return its record (status, result or error, wall time).

    A result that is not the documented mapping (cosim.records) fails the case, the message naming the key."""
    t0 = time.perf_counter()
    try:
        returned = resolve(case.function)(**case.config)
    except (Exception, SystemExit) as e:  # the case's failure is data for the sweep, not the sweep's failure
        record = _failure(e)
    else:
        try:
            record = {"status": "completed", "result": check_result(returned)}
        except (OptionError, RecursionError) as e:
            record = {"status": "failed", "error": f"{case.function} {e}"}
    record.update(case_id=case.case_id, function=case.function, config=dict(case.config),
                  wall_time=time.perf_counter() - t0)
    return record


def _failure(error: BaseException) -> dict[str, Any]:
    """The record of a case that raised `error`, with the JSON-able `partial` it carries, if any."""
    record = {"status": "failed", "error": f"{type(error).__name__}: {error}",
              "traceback": traceback.format_exc(limit=8)}
    partial = getattr(error, "partial", None)
    if isinstance(partial, dict):
        try:
            record["partial"] = check_result(partial)
        except (OptionError, RecursionError) as e:
            record["error"] += f" (its partial record was dropped: it {e})"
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
        write_json_atomic(self.dir / f"{record['case_id']}.json", json_safe(record))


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


class SweepInterrupted(SimulationError):
    """SIGINT or SIGTERM stopped the sweep: its workers were ended, every finished case is kept (`records`, and
    OUT/cases/). A failed run for the CLI (exit 1); the same sweep again runs the cases that are left."""

    def __init__(self, message: str, records: dict[str, dict[str, Any]]) -> None:
        super().__init__(message)
        self.records = records


def run_sweep(cases: Iterable[Case], out_dir: str | Path, *, workers: int | None = None,
              dask: Any = None, retry_failed: bool = False,
              progress: Progress | None = None, max_cases: int = MAX_CASES,
              dask_timeout: float = DASK_TIMEOUT, case_timeout: float | None = None) -> dict[str, dict[str, Any]]:
    """Run every case not already stored in `out_dir`; return all records by case id.

    workers=0 runs serially in this process; workers=None uses every core; `dask` is a scheduler
    address or a `dask.distributed.Client` (an address must answer within `dask_timeout` seconds). Each
    record is stored the moment its case finishes; crashed cases are rerun, failed ones with retry_failed.
    case_timeout: seconds a case may run in a local worker before it is ended and recorded as failed ("timed
    out after S s"); None waits forever. SIGINT / SIGTERM raise SweepInterrupted once the workers are ended.
    """
    _check_options(workers, dask, dask_timeout, case_timeout)
    cases = list(itertools.islice(cases, max_cases + 1))
    if len(cases) > max_cases:
        raise OptionError(f"the sweep has more than {max_cases} cases (the limit); split it or raise max_cases")
    ids = [c.case_id for c in cases]
    seen: set[str] = set()
    for case in cases:
        if case.case_id in seen:
            raise OptionError(f"the sweep has case {case.case_id} ({case.function}, {dict(case.config)}) twice")
        seen.add(case.case_id)
    out = check_output_dir(out_dir, "sweep folder")
    store = SweepStore(out)
    with folder_lock(out), stop_on_signals():
        records: dict[str, dict[str, Any]] = {}
        try:
            todo = [case for case in cases if not _keep(store.load(case), retry_failed, records)]

            def finished(record: dict[str, Any]) -> None:
                record = json_safe(record)
                store.save(record)
                records[record["case_id"]] = record
                if progress:
                    progress(len(records), len(cases), record)

            if dask is not None:
                _run_dask(todo, dask, finished, dask_timeout)
            elif workers == 0:
                for case in todo:
                    finished(run_case(case))
            else:
                _run_pool(todo, workers or os.cpu_count() or 1, finished, case_timeout)
        except Stop as stop:
            raise SweepInterrupted(f"stopped by {stop.name}: {len(records)} of {len(cases)} cases finished, kept in "
                                   f"{store.dir}; the same sweep again runs the other {len(cases) - len(records)}",
                                   records) from None
    return {cid: records[cid] for cid in ids}


def _check_options(workers: Any, dask: Any, dask_timeout: Any, case_timeout: Any) -> None:
    """OptionError for a worker count, Dask timeout or case timeout that is not valid (or not possible)."""
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 0):
        raise OptionError(f"workers={workers!r}; it must be an integer >= 1 (0: serially in this process)")
    if not (isinstance(dask_timeout, (int, float)) and math.isfinite(dask_timeout) and dask_timeout > 0):
        raise OptionError(f"dask_timeout={dask_timeout!r}; it must be a positive finite number of seconds")
    if case_timeout is None:
        return
    if isinstance(case_timeout, bool) or not (isinstance(case_timeout, (int, float)) and math.isfinite(case_timeout)
                                              and case_timeout > 0):
        raise OptionError(f"case_timeout={case_timeout!r} (cosim sweep --case-timeout); it must be a positive finite "
                          f"number of seconds, or None")
    if dask is not None or workers == 0:
        where = "on Dask" if dask is not None else "serially in this process (workers=0)"
        raise OptionError(f"case_timeout cannot end a case run {where}; use local workers (workers >= 1; cosim sweep --workers N)")


def _keep(record: dict[str, Any] | None, retry_failed: bool, records: dict[str, dict[str, Any]]) -> bool:
    """Whether a stored record stands (completed, or failed and not retried); if so it goes into `records`."""
    if record is None or record["status"] == "crashed" or record["status"] == "failed" and retry_failed:
        return False
    records[record["case_id"]] = record
    return True


def write_summary(out_dir: str | Path, records: Mapping[str, Mapping[str, Any]]) -> Path:
    """OUT/summary.json: the counts by status and every record, written atomically as strict JSON (a NaN or
    infinity is null, and named in its record's "nonfinite")."""
    path = Path(out_dir) / "summary.json"
    counts = {status: sum(r["status"] == status for r in records.values()) for status in STATUSES}
    write_json_atomic(path, {"cases": len(records), **counts,
                             "records": {cid: json_safe(r) for cid, r in records.items()}})
    return path


def _run_pool(todo: list[Case], workers: int, finished: Callable[[dict], None],
              case_timeout: float | None) -> None:
    """Our own process pool (cosim.pool): one case per worker at a time; a worker that dies fails only its case,
    a case over case_timeout is ended; every worker is ended on the way out, however it is left."""
    pool = Pool(workers, run_case, case_timeout)
    queue = list(reversed(todo))
    try:
        while queue or pool.busy:
            while queue and len(pool.busy) < workers:
                pool.submit(queue.pop())
            for record in pool.collect():
                finished(record)
    finally:
        pool.close()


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
