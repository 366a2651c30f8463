"""`cosim info`: an FMU's FMI version, interfaces and variables."""
from __future__ import annotations

import argparse
from pathlib import Path

from cosim.cli.options import EXIT_OK


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The `info` subcommand and its options."""
    p = sub.add_parser("info", help="FMI version, interfaces and variables of an FMU",
                       description="Print the FMU's FMI version, interfaces, platforms and its interface "
                                   "variables (inputs, outputs, parameters, continuous states) with causality, "
                                   "variability, type and dimensions, start value and unit.")
    p.add_argument("fmu", type=Path)
    p.add_argument("--all", action="store_true", help="list every variable (locals included)")
    p.add_argument("--causality", action="append", default=[], metavar="NAME[,NAME]",
                   help="list only variables of these causalities (input, output, parameter, "
                        "calculatedParameter, structuralParameter, local, independent)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print an FMU's FMI version, interfaces and variables (the interface, everything, or some causalities)."""
    from cosim.plants.fmu import describe
    causalities = [c.strip() for text in args.causality for c in text.split(",") if c.strip()]
    print(describe(args.fmu, everything=args.all, causalities=causalities))
    return EXIT_OK
