"""Working folders that do not outlive their process, even one killed by SIGKILL or SIGTERM.

Each folder holds a lock file locked (flock) for its owner's lifetime; the kernel drops the lock when the
owner dies however it dies, and the next folder made here removes every folder whose lock is free.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Iterator

try:
    import fcntl
except ImportError:  # not POSIX: folders are still removed on a normal exit, orphans are not detected
    fcntl = None  # type: ignore[assignment]

LOCK = ".empc-cosim.lock"   # the name only a locked lock file carries (it is renamed to this once locked)
_ONCE = threading.local()   # .scanned: False or True inside `one_orphan_scan` (not yet, done), absent outside


@contextlib.contextmanager
def one_orphan_scan() -> Iterator[None]:
    """The folders this thread makes inside the block remove orphans once (the first one does), not each: for
    one load that makes several folders at once (an SSP and its component FMUs). Blocks nest."""
    outer = hasattr(_ONCE, "scanned")
    if not outer:
        _ONCE.scanned = False
    try:
        yield
    finally:
        if not outer:
            del _ONCE.scanned


class WorkDir:
    """A fresh folder under the temp root, locked while this object lives; `remove()` deletes it."""

    def __init__(self, prefix: str) -> None:
        scanned = getattr(_ONCE, "scanned", None)
        if not scanned:
            remove_orphans()
            if scanned is not None:
                _ONCE.scanned = True
        self.path = Path(tempfile.mkdtemp(prefix=prefix))
        self._fd: int | None = None
        if fcntl is not None:
            pending = self.path / (LOCK + ".new")
            self._fd = os.open(pending, os.O_CREAT | os.O_RDWR, 0o600)
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            os.rename(pending, self.path / LOCK)  # a cleaner sees LOCK only once it is held

    def remove(self) -> None:
        """Delete the folder, then drop the lock (idempotent)."""
        shutil.rmtree(self.path, ignore_errors=True)
        if self._fd is not None:
            fd, self._fd = self._fd, None
            os.close(fd)


def remove_orphans(root: str | Path | None = None) -> list[Path]:
    """Remove the folders directly under `root` (default: the temp root) whose owner process is gone.

    A folder is ours only if it holds LOCK; it is an orphan if that lock can be taken. Returns those removed.
    """
    if fcntl is None:
        return []
    root = Path(root if root is not None else tempfile.gettempdir())
    removed = []
    try:
        entries = list(os.scandir(root))
    except OSError:
        return []
    for entry in entries:
        try:
            if not entry.is_dir(follow_symlinks=False):
                continue
            fd = os.open(os.path.join(entry.path, LOCK), os.O_RDWR | os.O_NOFOLLOW)
        except OSError:  # no lock file: not ours (or being made); unreadable: not ours to judge
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # held: its owner is alive
            os.close(fd)
            continue
        shutil.rmtree(entry.path, ignore_errors=True)
        os.close(fd)
        removed.append(Path(entry.path))
    return removed
