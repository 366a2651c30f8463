"""One Ctrl-C stops a run cleanly: SIGINT becomes `Interrupted` (cosim.errors), raised at once, or at the end
of the sample in progress while a run folder is being written (a checkpoint, `ResultFiles`); a second press
while the first waits for its checkpoint raises at once, anywhere (a sample that never ends). Once Interrupted
is raised, further presses are ignored, so that writing what was done is never cut short.

Why the checkpoint: CasADi's solvers catch an exception raised inside a solve and report a failed solve, so
the run would go on (hence the two or three presses) and the row would hold a fallback input; deferred to the end
of the sample, the solve finishes and every kept row is a true one.
"""
from __future__ import annotations

import contextlib
import signal
import threading
from typing import Any, Iterator

from cosim.errors import Interrupted

MESSAGE = "interrupted by SIGINT (Ctrl-C); the finished rows are kept"


class _State:
    """What the handler knows: whether SIGINT arrived, and how many run folders stop at their checkpoints."""

    pending = False
    checkpoints = 0


def _handler(signum: int, frame: Any) -> None:
    """SIGINT: raise Interrupted, unless a run folder will stop at its next checkpoint (the first press only)."""
    first, _State.pending = not _State.pending, True
    if first and _State.checkpoints:
        return
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    raise Interrupted(MESSAGE)


@contextlib.contextmanager
def stop_on_interrupt() -> Iterator[None]:
    """SIGINT raises Interrupted inside the block (main thread only; a worker process of a sweep keeps its own);
    the previous handler is restored when the block ends normally, SIGINT ignored when it ends by an error."""
    if not _main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, _handler)
    _State.pending = False
    try:
        yield
    except BaseException:  # the command ends with its error: more presses must not cut its report short
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        raise
    else:
        signal.signal(signal.SIGINT, previous)
    finally:
        _State.pending = False


class Checkpoints:
    """Held by a run writing its folder (from its start to `release()`): the first SIGINT meanwhile waits for
    `check()`, which the run calls after recording each sample."""

    def __init__(self) -> None:
        _State.checkpoints += 1
        self.held = True

    def check(self) -> None:
        """Raise Interrupted if SIGINT arrived (a sample has just been recorded: stopping here loses nothing)."""
        if _State.pending:
            if _main_thread():
                signal.signal(signal.SIGINT, signal.SIG_IGN)
            raise Interrupted(MESSAGE)

    def release(self) -> None:
        """The run has ended (idempotent)."""
        if self.held:
            self.held = False
            _State.checkpoints -= 1


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()
