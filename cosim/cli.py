"""The `cosim` command: build our FMUs, inspect and simulate any FMU.

Every error empc-cosim raises on purpose is printed as one line (exit code 2); `--debug` shows the
traceback. Exit 0 means the job finished.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from cosim.errors import CosimError, OptionError

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def _name_value(text: str) -> tuple[str, float]:
    """Parse NAME=VALUE with a float value (argparse type)."""
    name, sep, value = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    try:
        return name.strip(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"value of {name!r} is not a number: {value!r}") from None


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def cmd_build_fmus(args: argparse.Namespace) -> int:
    """Export, compile and pack the CSTR and distillation FMUs; print each path."""
    from fmus import build, cstr, distillation
    for model in (cstr.definition(), distillation.definition()):
        print(build.build_fmu(model, args.out))
    return EXIT_OK


def cmd_info(args: argparse.Namespace) -> int:
    """Print an FMU's FMI version, interfaces and variables."""
    from cosim.plants.fmu import describe
    print(describe(args.fmu))
    return EXIT_OK


def cmd_simulate(args: argparse.Namespace) -> int:
    """Open-loop run of any FMU with held inputs; writes time and every output to a CSV."""
    from cosim.master import ConstantInput, run_closed_loop
    from cosim.plants.fmu import FMUPlant
    from cosim.results import write_outputs_csv

    n_steps = round(args.stop_time / args.step)
    if abs(n_steps * args.step - args.stop_time) > 1e-9 * args.stop_time:
        raise OptionError(f"--stop-time {args.stop_time:g} is not a multiple of --step {args.step:g}")
    plant = FMUPlant(args.fmu, interface=args.interface, rtol=args.rtol)
    try:
        plant.set_inputs(dict(args.input))  # the plant's check names the causality of a wrong name
        result = run_closed_loop(plant, ConstantInput(dict(args.input)), sample_time=args.step,
                                 n_steps=n_steps, start_values=dict(args.start))
    finally:
        plant.close()
    write_outputs_csv(result, args.out)
    if not args.quiet:
        print(f"wrote {len(result.time)} rows x {len(result.output_names)} outputs to {args.out}")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    """The argparse tree of `cosim` and its subcommands."""
    parser = argparse.ArgumentParser(prog="cosim", description="Economic NMPC against FMU plants.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    parser.add_argument("--quiet", action="store_true", help="print only results and errors")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("build-fmus", help="build the CSTR and distillation FMUs (cached)",
                       description="Export the plant models with CasADi as FMI 3.0 ME FMUs, compile, "
                                   "pack; print each FMU's path, one per line.")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: fmus/build)")
    p.set_defaults(func=cmd_build_fmus)

    p = sub.add_parser("info", help="FMI version, interfaces and variables of an FMU")
    p.add_argument("fmu", type=Path)
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("simulate", help="open-loop run of an FMU with held inputs",
                       description="Step an FMU from t=0 to --stop-time in steps of --step with inputs "
                                   "held; write a CSV with time and every output.")
    p.add_argument("fmu", type=Path)
    p.add_argument("--stop-time", type=_positive, required=True, help="end time (model time unit)")
    p.add_argument("--step", type=_positive, required=True, help="communication step")
    p.add_argument("--input", type=_name_value, action="append", default=[], metavar="NAME=VALUE",
                   help="hold input NAME at VALUE (repeatable)")
    p.add_argument("--start", type=_name_value, action="append", default=[], metavar="NAME=VALUE",
                   help="start value of a parameter or state (repeatable)")
    p.add_argument("--interface", choices=["auto", "ModelExchange", "CoSimulation"], default="auto")
    p.add_argument("--rtol", type=_positive, default=1e-8, help="CVode relative tolerance (ME)")
    p.add_argument("--out", type=Path, required=True, help="CSV file to write")
    p.set_defaults(func=cmd_simulate)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `cosim` console script; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except CosimError as e:
        if args.debug:
            raise
        print(f"cosim {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as e:  # a bug or a foreign library's error: still one line for the user
        if args.debug:
            raise
        print(f"cosim {args.command}: internal error ({type(e).__name__}): {e} (rerun with --debug)",
              file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
