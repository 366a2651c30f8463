"""tqdm progress bars on stderr for sweeps and closed loops, shared by the CLI and the scenario scripts.

Quiet: a bar is disabled when its caller passes ``quiet=True`` (a script's own ``--quiet``) or when the
environment variable ``COSIM_QUIET`` is set to anything but ``""``/``"0"``. The CLI's global
``cosim --quiet`` sets that variable for the duration of the command (:func:`quiet_env`), so
``cosim --quiet run SCENARIO ...`` silences the scenario's bars too; since it is an environment variable,
worker processes started meanwhile inherit it, and ``COSIM_QUIET=1 python scenarios/...`` works as well.
Bars go to stderr, so stdout (tables, paths) stays clean either way, and only when stderr is a terminal
(as tqdm's own ``disable=None``): a log file or a pipe gets the results without hundreds of bar redraws.
"""
from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Iterator

QUIET_ENV = "COSIM_QUIET"


def is_quiet(quiet: bool = False) -> bool:
    """True if `quiet` or if $COSIM_QUIET is set (not "" or "0")."""
    return quiet or os.environ.get(QUIET_ENV, "") not in ("", "0")


@contextlib.contextmanager
def quiet_env(quiet: bool = True) -> Iterator[None]:
    """Set $COSIM_QUIET=1 inside the block if `quiet` (restored after); a no-op otherwise."""
    if not quiet:
        yield
        return
    old = os.environ.get(QUIET_ENV)
    os.environ[QUIET_ENV] = "1"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(QUIET_ENV, None)
        else:
            os.environ[QUIET_ENV] = old


def progress_bar(total: int | None, unit: str, quiet: bool = False, desc: str | None = None,
                 leave: bool = True):
    """A tqdm bar on stderr, disabled if :func:`is_quiet` (`quiet` or $COSIM_QUIET) or stderr is no terminal."""
    from tqdm import tqdm
    disable = is_quiet(quiet) or not sys.stderr.isatty()
    return tqdm(total=total, unit=unit, desc=desc, disable=disable, file=sys.stderr,
                dynamic_ncols=True, leave=leave)


@contextlib.contextmanager
def closed_loop_progress(desc: str | None = None, quiet: bool = False,
                         unit: str = "step") -> Iterator[Callable[[int, int], None]]:
    """A `progress(k, n_steps)` callback for :func:`cosim.master.run_closed_loop`, backed by a tqdm bar.

        with closed_loop_progress("eMPC-sc 0.99", quiet=args.quiet) as progress:
            run_closed_loop(..., progress=progress)

    The bar's total is taken from the first call; the bar is closed (and erased) on leaving the block.
    The callback's `bar` attribute is the tqdm bar (its `n` counts the steps done unless disabled).
    """
    bar = progress_bar(None, unit, quiet, desc, leave=False)

    def progress(done: int, total: int) -> None:
        if bar.total != total:
            bar.total = total
            bar.refresh()
        bar.update(done - bar.n)

    progress.bar = bar  # type: ignore[attr-defined]
    try:
        yield progress
    finally:
        bar.close()
