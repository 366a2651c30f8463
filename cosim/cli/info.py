"""`cosim info`: an FMU's FMI version, interfaces and variables, or a system's components, connectors and
connections (an .ssp or .ssd)."""
from __future__ import annotations

import argparse
from pathlib import Path

from cosim.cli.experiment import is_system
from cosim.cli.options import EXIT_OK
from cosim.errors import OptionError


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The `info` subcommand and its options."""
    p = sub.add_parser("info", help="FMI version, interfaces and variables of an FMU (or an SSP's components)",
                       description="Print the FMU's FMI version, interfaces, platforms and its interface "
                                   "variables (inputs, outputs, parameters, continuous states) with causality, "
                                   "variability, type and dimensions, start value and unit. For a system of "
                                   "FMUs (an .ssp or .ssd): its components with their connectors (kind, type, "
                                   "unit), connections, parameter bindings and default experiment.")
    p.add_argument("model", type=Path, metavar="MODEL", help="an .fmu, or a system of FMUs: .ssp or .ssd")
    p.add_argument("--all", action="store_true", help="list every variable (locals included) of an FMU")
    p.add_argument("--causality", action="append", default=[], metavar="NAME[,NAME]",
                   help="list only an FMU's variables of these causalities (input, output, parameter, "
                        "calculatedParameter, structuralParameter, local, independent)")
    p.add_argument("--no-validate", dest="validate", action="store_false",
                   help="skip fmpy's validation of the FMU's model description (as FMPy's validate=False)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print an FMU's FMI version, interfaces and variables (the interface, everything, or some causalities),
    or a system's structure."""
    if is_system(args.model):
        if args.all or args.causality:
            raise OptionError(f"--all and --causality list an FMU's variables; {args.model.name} is a system, "
                              f"whose components' connectors cosim info lists without them")
        from cosim.ssp import describe as describe_system
        print(describe_system(args.model))
        return EXIT_OK
    from cosim.plants.fmu import describe
    causalities = [c.strip() for text in args.causality for c in text.split(",") if c.strip()]
    print(describe(args.model, everything=args.all, causalities=causalities, validate=args.validate))
    return EXIT_OK
