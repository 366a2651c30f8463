"""The local worker processes of a sweep: one case per worker at a time, each worker in a process group of its own.

The group is what lets the sweep end a worker *and* whatever its case started (an IsolatedPlant's worker, a
solver's helpers) with one signal: on a case's timeout, on SIGINT / SIGTERM of the sweep, and at the end.
Ending is SIGTERM first (the case's `finally` clauses run, its temporary folders go), SIGKILL after END_GRACE.
A worker whose sweep died (even of SIGKILL: the kernel tells it, on Linux) ends its case and its group itself.
"""
from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import signal
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any, Callable, Iterator

from cosim.tempdirs import remove_orphans

END_GRACE = 5.0            # seconds a worker has, after SIGTERM, to end its case before SIGKILL
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
PR_SET_PDEATHSIG = 1       # prctl(2) option (Linux): a signal for this process when its parent dies
ORPHAN_SIGNAL = signal.SIGHUP  # that signal for a worker: not SIGTERM, which the sweep itself sends (and which
                               # may come while the dying sweep still has a thread, so getppid cannot tell them apart)

Record = dict[str, Any]
RunCase = Callable[[Any], Record]


class Stop(BaseException):
    """SIGINT or SIGTERM arrived (`signum`; in a worker also ORPHAN_SIGNAL). A BaseException, so that a case's
    `except Exception` lets it pass."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum

    @property
    def name(self) -> str:
        """The signal's name, e.g. 'SIGTERM'."""
        return signal.Signals(self.signum).name


def _raise_stop(signum: int, frame: Any) -> None:
    """Signal handler: raise Stop once; a second signal meanwhile is ignored (one Ctrl-C stops, cleanly)."""
    for sig in STOP_SIGNALS + ((signum,) if signum not in STOP_SIGNALS else ()):
        signal.signal(sig, signal.SIG_IGN)
    raise Stop(signum)


@contextlib.contextmanager
def stop_on_signals() -> Iterator[None]:
    """Turn SIGINT and SIGTERM into Stop inside the block (main thread only), the previous handlers restored."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, _raise_stop) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back during the block (delivered after it), so that ending workers is never cut."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, held)


def _worker(conn: Connection, run: RunCase, sweep: int) -> None:
    """Worker process: receive a case, send back run(case), until told to stop (None) or orphaned (EOF, or
    SIGTERM from the kernel when the sweep process `sweep` dies, even of SIGKILL). Orphaned, it ends what its
    cases started (its process group), as the sweep would have."""
    os.setpgid(0, 0)  # a group of its own: a terminal's Ctrl-C reaches the sweep only, which ends this group
    signal.signal(signal.SIGTERM, _raise_stop)
    signal.signal(ORPHAN_SIGNAL, _raise_stop)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)  # started while the sweep held them (Pool.submit)
    orphaned = False
    try:
        try:
            _end_with(sweep)
            _serve(conn, run)
        finally:  # the case's own finally clauses have run; from here on no signal may cut this short
            signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS + (ORPHAN_SIGNAL,))
    except (EOFError, BrokenPipeError, ConnectionResetError):  # the sweep's end of the pipe is closed
        orphaned = True
    except Stop as stop:  # ended by the sweep (a timeout, an interrupt), or by the kernel: the sweep died
        orphaned = stop.signum == ORPHAN_SIGNAL
    if orphaned:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        os.killpg(0, signal.SIGTERM)  # what the cases started; this process has it blocked or ignored


def _serve(conn: Connection, run: RunCase) -> None:
    while True:
        case = conn.recv()
        if case is None:
            return
        conn.send(run(case))


def _end_with(sweep: int) -> None:
    """Linux: ask the kernel for ORPHAN_SIGNAL when the sweep process dies (prctl PR_SET_PDEATHSIG); elsewhere
    the worker ends at its next read of the closed pipe."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, int(ORPHAN_SIGNAL))
    except (OSError, AttributeError):  # not Linux
        return
    if os.getppid() != sweep:  # it died before the request
        raise Stop(ORPHAN_SIGNAL)


@dataclass
class _Worker:
    proc: Any
    conn: Connection
    case: Any = None
    started: float = 0.0

    def signal_group(self, sig: int) -> None:
        """Send `sig` to the worker's process group (to the worker alone before it has made its group); called
        only before the worker is reaped, so its pid is not anyone else's."""
        with contextlib.suppress(ProcessLookupError, PermissionError):
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:  # no such group yet (or any more): the worker itself, if alive
                os.kill(self.proc.pid, sig)


def end_workers(workers: list[_Worker], grace: float | None = None) -> None:
    """SIGTERM to each worker's group, SIGKILL to what is left after `grace` seconds (None: END_GRACE); reap;
    close the pipes.

    The exit is awaited on the process sentinel, which does not reap: a dead worker's pid (its group's id) stays
    ours until the join, so the SIGKILL of its group can reach no one else's process.
    """
    for w in workers:
        w.signal_group(signal.SIGTERM)
    deadline = time.monotonic() + (END_GRACE if grace is None else grace)
    pending = {w.proc.sentinel for w in workers}
    while pending and deadline > time.monotonic():
        pending.difference_update(wait(list(pending), timeout=deadline - time.monotonic()))
    for w in workers:
        w.signal_group(signal.SIGKILL)  # the worker if it hung, and any process of its case still in its group
        w.proc.join()
        w.conn.close()


class Pool:
    """`size` worker processes running cases with `run`; a case over `case_timeout` seconds is ended and failed."""

    def __init__(self, size: int, run: RunCase, case_timeout: float | None = None) -> None:
        self.size, self.run, self.case_timeout = size, run, case_timeout
        self.ctx = mp.get_context("spawn")
        self.idle: list[_Worker] = []
        self.busy: dict[Connection, _Worker] = {}

    def submit(self, case: Any) -> None:
        """Give `case` to an idle worker (started if none is). Signals wait: no worker is ever in neither list."""
        with _signals_held():
            worker = self.idle.pop() if self.idle else self._start()
            worker.case, worker.started = case, time.monotonic()
            self.busy[worker.conn] = worker
            worker.conn.send(case)

    def _start(self) -> _Worker:
        parent, child = self.ctx.Pipe()
        # not daemonic, so that a case may start processes of its own (cosim.plants.IsolatedPlant does)
        proc = self.ctx.Process(target=_worker, args=(child, self.run, os.getpid()), daemon=False)
        proc.start()
        child.close()
        return _Worker(proc, parent)

    def collect(self) -> list[Record]:
        """Wait for at least one busy worker to finish, crash or time out; the records of those."""
        timeout = None
        if self.case_timeout is not None:
            first = min(w.started for w in self.busy.values())
            timeout = max(0.0, first + self.case_timeout - time.monotonic())
        ready = wait(list(self.busy), timeout=timeout)  # where a signal may stop the sweep
        with _signals_held():
            records = [self._receive(conn) for conn in ready]
            now = time.monotonic()
            late = [w for w in self.busy.values() if self.case_timeout is not None
                    and now - w.started >= self.case_timeout]
            for w in late:
                del self.busy[w.conn]
            end_workers(late)
        return records + [_timed_out(w.case, self.case_timeout, now - w.started) for w in late]

    def _receive(self, conn: Connection) -> Record:
        worker = self.busy.pop(conn)
        try:
            record = conn.recv()
        except EOFError:  # the worker died: a native crash in an FMU or solver, or a kill
            end_workers([worker], grace=0.0)  # what its case started dies with it
            return _crashed(worker.case, worker.proc.exitcode)
        self.idle.append(worker)
        return record

    def close(self) -> None:
        """End every worker: idle ones are told to stop, busy ones ended (SIGTERM, then SIGKILL); then remove
        the temporary folders any killed process left (cosim.tempdirs). Signals wait until this is done."""
        with _signals_held():
            for w in self.idle:
                with contextlib.suppress(OSError):  # the worker may already be gone
                    w.conn.send(None)
            end_workers(list(self.busy.values()) + self.idle)
            self.idle, self.busy = [], {}
            remove_orphans()


def _case_fields(case: Any) -> Record:
    return {"case_id": case.case_id, "function": case.function, "config": dict(case.config)}


def _timed_out(case: Any, limit: float, elapsed: float) -> Record:
    return {"status": "failed", "error": f"timed out after {limit:g} s", **_case_fields(case), "wall_time": elapsed}


def _crashed(case: Any, exitcode: int | None) -> Record:
    return {"status": "crashed", **_case_fields(case),
            "error": f"worker process died with exit code {exitcode} ({signal_of(exitcode)})"}


def signal_of(exitcode: int | None) -> str:
    """'signal 11, SIGSEGV' for a process killed by a signal, else 'signal none'."""
    if exitcode is None or exitcode >= 0:
        return "signal none"
    try:
        return f"signal {-exitcode}, {signal.Signals(-exitcode).name}"
    except ValueError:
        return f"signal {-exitcode}"
