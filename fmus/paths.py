"""Output paths checked before any work is done, so a bad one is a one-line OptionError naming the option and
the path at the start of a run, not a failure after it. Relative paths are relative to the current folder."""
from __future__ import annotations

import os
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
    folder = out.parent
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
        raise OptionError(f"{option} {str(out)!r} is a file; it must be a folder (created if missing)")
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
