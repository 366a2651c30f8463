"""`cosim build-fmus`: export, compile and pack our plant models as FMUs (cached by their digest)."""
from __future__ import annotations

import argparse
from pathlib import Path

from cosim.cli.options import EXIT_OK


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The `build-fmus` subcommand and its options."""
    p = sub.add_parser("build-fmus", help="build the CSTR and distillation FMUs (cached)",
                       description="Export the plant models with CasADi as FMI 3.0 ME FMUs, compile, "
                                   "pack; also each distillation column as its own FMU and the train as an SSP "
                                   "connecting them; print each path, one per line.")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: fmus/build)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Export, compile and pack the CSTR and distillation FMUs, the two column FMUs and the train's SSP; print
    each path."""
    from cosim.paths import check_output_dir
    from cosim.ssp import write_fmus_ssp
    from fmus import build, cstr, distillation, train_system
    if args.out is not None:
        check_output_dir(args.out)
    for model in (cstr.definition(), distillation.definition()):
        print(build.build_fmu(model, args.out))
    columns = train_system.build_column_fmus(args.out)
    print(*columns.values(), sep="\n")
    ssp = next(iter(columns.values())).parent / f"{train_system.SSP_NAME}.ssp"
    start, stop = train_system.EXPERIMENT
    print(write_fmus_ssp(ssp, columns, train_system.connections(), name=train_system.SSP_NAME, start_time=start,
                         stop_time=stop))
    return EXIT_OK
