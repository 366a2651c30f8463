"""The `cosim` command: build our FMUs, inspect and simulate any FMU or system of FMUs (SSP), run scenarios and
sweeps, plot results.

One module per verb (`build_fmus`, `info`, `simulate`, `run`, `sweep`, `plot`), each with its `add_parser` and
its `run`; this module assembles them and turns errors into one line and an exit code.
Exit codes: 0 the job finished; 1 it ran but something failed (a sweep case, an internal error) or was stopped
by Ctrl-C (the finished rows kept: cosim.interrupts; 1 as for `cosim sweep` stopped by a signal); 2 bad input
(a one-line message naming the culprit; `--debug` shows the traceback).
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import warnings
from typing import Any, Iterator, Sequence

from cosim.cli import build_fmus, info, plot, run, simulate, sweep
from cosim.cli.options import EXIT_FAILED, EXIT_OK, EXIT_USAGE, fmu_limit
from cosim.errors import CosimError, SimulationError

__all__ = ["EXIT_FAILED", "EXIT_OK", "EXIT_USAGE", "build_parser", "main"]

VERBS = (build_fmus, info, simulate, run, sweep, plot)  # in the order `cosim --help` lists them


class _Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors (exit 2), like every other error of the command."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The argparse tree of `cosim`: its global options, then each verb's subcommand."""
    parser = _Parser(prog="cosim", description="Economic NMPC against FMU plants.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    parser.add_argument("--quiet", action="store_true",
                        help="print only results and errors; no progress bars (sets COSIM_QUIET=1)")
    parser.add_argument("--fmu-limit", type=fmu_limit, action="append", default=[], metavar="NAME=VALUE",
                        help="raise an archive limit (of an .fmu or .ssp) checked before extraction (repeatable): "
                             "size (bytes unpacked, default 2 GiB), ratio (per entry, default 200), entries "
                             "(default 10000); or elements, the FMI 3 array elements an FMU may declare (default "
                             "1000000)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for verb in VERBS:
        verb.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `cosim` console script; returns the process exit code.

    `--debug` may stand anywhere before a `--` (also after the subcommand or a scenario's name). A closed stdout
    (`cosim info X | head -1`) ends the command quietly with exit 1, as Python's signal docs ("Note on SIGPIPE")
    recommend: BrokenPipeError caught, stdout pointed at devnull, SIGPIPE left ignored; not all was delivered.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    end = argv.index("--") if "--" in argv else len(argv)
    debug = "--debug" in argv[:end]
    argv = [a for a in argv[:end] if a != "--debug"] + argv[end:]
    args = build_parser().parse_args(argv)
    args.debug = args.debug or debug
    from cosim.interrupts import stop_on_interrupt
    from cosim.progress import quiet_env
    try:
        with stop_on_interrupt(), quiet_env(args.quiet), _environment(dict(args.fmu_limit)), \
                warnings.catch_warnings():
            warnings.showwarning = _one_line_warning(args.command)  # scenarios and workers see the environment
            code = args.func(args)
            sys.stdout.flush()  # a closed pipe shows here, not at exit
            return code
    except BrokenPipeError:  # the reader left: no message (it would have no reader either), exit 1
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # so the flush at exit raises no more
        return EXIT_FAILED
    except KeyboardInterrupt:  # Ctrl-C just outside the handler's block (cosim.interrupts): nothing ran to keep
        print(f"cosim {args.command}: error: interrupted by SIGINT (Ctrl-C)", file=sys.stderr)
        return EXIT_FAILED
    except CosimError as e:  # bad input, or (SimulationError) a run that failed (Ctrl-C: Interrupted)
        if args.debug:
            raise
        print(f"cosim {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_FAILED if isinstance(e, SimulationError) else EXIT_USAGE
    except Exception as e:  # a bug or a foreign library's error: still one line for the user
        if args.debug:
            raise
        print(f"cosim {args.command}: internal error ({type(e).__name__}): {_one_line(e)} (rerun with --debug)",
              file=sys.stderr)
        return EXIT_FAILED


@contextlib.contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    """Set environment variables for the command (and the processes it starts), then restore them."""
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _one_line_warning(command: str) -> Any:
    """A warnings.showwarning that prints 'cosim COMMAND: warning: ...' as one line on stderr."""
    def show(message: Warning | str, category: type, *args: Any, **kwargs: Any) -> None:
        print(f"cosim {command}: warning: {' '.join(str(message).split())}", file=sys.stderr)
    return show


def _one_line(error: BaseException) -> str:
    """The message on one line: the FMU log lines some errors carry are joined with ' | '."""
    return " | ".join(line.strip() for line in str(error).splitlines() if line.strip())
