"""Output paths checked before any work is done, so a bad one is a one-line OptionError naming the option and
the path at the start of a run, not a failure after it. Relative paths are relative to the current folder.

What is never replaced: a symbolic link is followed to its target (as the shell's `>` does), a FIFO or a character
device (`/dev/null`) is written through (cosim.paths.output_file); a block device or a socket is refused."""
from __future__ import annotations

import os
import stat
import tempfile
from pathlib import Path

from fmus.errors import OptionError


def check_output_file(path: str | os.PathLike, option: str = "--out") -> Path:
    """`path` as a Path if a file can be written there: not a folder, its folder existing and writable."""
    try:
        return _output_file(Path(path), option)
    except OSError as e:  # e.g. a name too long, a loop of symbolic links
        raise OptionError(f"{option} {str(path)!r}: {e.strerror or e}") from e


def check_output_dir(path: str | os.PathLike, option: str = "--out") -> Path:
    """`path` as a Path if it is a writable folder or can be created as one (its nearest existing ancestor a
    writable folder)."""
    try:
        return _output_dir(Path(path), option)
    except OSError as e:
        raise OptionError(f"{option} {str(path)!r}: {e.strerror or e}") from e


def _output_file(out: Path, option: str) -> Path:
    if out.is_dir():
        raise OptionError(f"{option} {str(out)!r} is a directory; give the name of a file to write")
    if out.exists() and not out.is_file():  # (through a link) a device, FIFO or socket: written through or refused
        mode = out.stat().st_mode
        if not (stat.S_ISFIFO(mode) or stat.S_ISCHR(mode)):
            kind = "block device" if stat.S_ISBLK(mode) else "socket" if stat.S_ISSOCK(mode) else "special file"
            raise OptionError(f"{option} {str(out)!r} is a {kind}; give a regular file, a FIFO or a character device "
                              f"such as /dev/null")
        if not os.access(out, os.W_OK):
            raise OptionError(f"{option} {str(out)!r} exists and is not writable")
        return out
    folder = Path(os.path.realpath(out)).parent if out.is_symlink() else out.parent  # a link: its target's
    if not folder.is_dir():
        raise OptionError(f"{option} {str(out)!r}: its folder {str(folder)!r} does not exist"
                          f"{' (it is a file)' if folder.exists() else ''}; create it first")
    if not _writable(folder):
        raise OptionError(f"{option} {str(out)!r}: its folder {str(folder)!r} is not writable (read-only or "
                          f"permission denied)")
    if out.exists() and not os.access(out, os.W_OK):
        raise OptionError(f"{option} {str(out)!r} exists and is not writable")
    return out


def _output_dir(out: Path, option: str) -> Path:
    if out.exists() and not out.is_dir():
        raise OptionError(f"{option} {str(out)!r} is a {'file' if out.is_file() else 'special file, not a folder'}; "
                          f"it must be a folder (created if missing)")
    if out.is_symlink() and not out.exists():  # a dangling link: its target may be an unmounted disk's folder
        raise OptionError(f"{option} {str(out)!r} is a symbolic link to {os.readlink(out)!r}, which does not "
                          f"exist; create that folder or give another folder")
    ancestor = next((p for p in (out, *out.parents) if p.exists()), Path.cwd())
    if not ancestor.is_dir():
        raise OptionError(f"{option} {str(out)!r}: {str(ancestor)!r} is a file, so the folder cannot be created")
    if not _writable(ancestor):
        what = "the folder" if ancestor == out else f"its ancestor {str(ancestor)!r}"
        raise OptionError(f"{option} {str(out)!r}: {what} is not writable (read-only or permission denied)")
    return out


def _writable(folder: Path) -> bool:
    """Whether a file can be created in `folder`: tried (os.access misses read-only mounts seen by root)."""
    try:
        fd, name = tempfile.mkstemp(dir=folder, prefix=".cosim-probe-")
    except OSError:
        return False
    os.close(fd)
    os.unlink(name)
    return True
