"""Output paths: checked before any work is done (`check_output_file`, `check_output_dir`, the public names of
fmus.paths, where the FMU builder on the ground floor uses them too), and written as a user expects
(`output_file`): what is not a regular file is never replaced by one."""
from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import IO, Any, Iterator

from fmus.paths import check_output_dir, check_output_file

__all__ = ["check_output_dir", "check_output_file", "output_file"]


@contextlib.contextmanager
def output_file(path: str | os.PathLike, mode: str = "w", **kwargs: Any) -> Iterator[IO[Any]]:
    """`path` opened for writing (`open`'s mode and keywords): a regular or new file is written beside and moved
    in by os.replace when the block ends (readers never see half a file; on an error nothing stray is left),
    a symbolic link is followed (its target replaced, the link kept), a FIFO or device (/dev/null) is written
    through. A block device or socket is refused earlier, by check_output_file."""
    target = Path(os.path.realpath(path))
    if target.exists() and not target.is_file():
        with open(path, mode, **kwargs) as through:  # the path as given: /dev/fd/N of a shell's >(...) works
            yield through
        return
    tmp = target.with_name(target.name + ".tmp")
    try:
        with open(tmp, mode, **kwargs) as f:
            yield f
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)  # nothing stray left behind (a full disk, an interrupt)
        raise
