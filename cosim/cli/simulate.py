"""`cosim simulate`: an open-loop run of any FMU with held inputs (constant or from a file), written as a CSV."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Sequence

from cosim.cli.options import EXIT_OK, count, fraction, name_values, positive
from cosim.errors import CosimError, OptionError, SimulationError

MAX_STEPS = 1_000_000  # communication steps of `cosim simulate` unless --max-steps raises it


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The `simulate` subcommand and its options."""
    p = sub.add_parser("simulate", help="open-loop run of an FMU with held inputs",
                       description="Step an FMU from t=0 to --stop-time in steps of --step with inputs "
                                   "held; write a CSV with time, every output and the applied inputs (u:NAME). "
                                   "If the FMU asks to terminate, the run ends there (exit 0).")
    p.add_argument("fmu", type=Path)
    p.add_argument("--stop-time", type=positive, required=True, help="end time (model time unit)")
    p.add_argument("--step", type=positive, required=True, help="communication step")
    p.add_argument("--input", type=name_values, action="append", default=[], metavar="NAME=VALUE",
                   help="hold input NAME at VALUE (repeatable; an array takes comma-separated values, row-major)")
    p.add_argument("--input-file", type=Path, default=None, metavar="F.csv",
                   help="inputs over time: a 'time' column and input columns, each value held until the next "
                        "row (a CSV this command wrote replays); combinable with --input")
    p.add_argument("--start", type=name_values, action="append", default=[], metavar="NAME=VALUE",
                   help="start value of a parameter or state (repeatable; an array takes comma-separated values)")
    p.add_argument("--interface", choices=["auto", "ModelExchange", "CoSimulation"], default="auto")
    p.add_argument("--rtol", type=fraction, default=1e-8, help="CVode relative tolerance (ME), in (0, 1)")
    p.add_argument("--out", type=Path, required=True, help="CSV file to write (its folder must exist)")
    p.add_argument("--max-steps", type=count(1), default=MAX_STEPS,
                   help=f"refuse runs of more communication steps (default {MAX_STEPS})")
    p.add_argument("--in-process", action="store_true",
                   help="step the FMU in this process (faster per step; a native crash of the FMU then ends "
                        "cosim itself) instead of a worker process")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Open-loop run of any FMU with held inputs (constant or from a file); writes a CSV of outputs and inputs.

    The FMU runs in a worker process (IsolatedPlant) unless --in-process, so a native crash is an error here.
    The FMU asking to terminate ends the run cleanly (exit 0, said on stderr); an FMU error is exit 1. Either
    way the rows up to the last completed step are written.
    """
    from cosim.paths import check_output_file
    from cosim.results import write_outputs_csv

    out = check_output_file(args.out)
    n_steps = _communication_steps(args.stop_time, args.step, args.max_steps)
    if args.in_process:
        from cosim.plants.fmu import FMUPlant as Plant
    else:
        from cosim.plants.isolated import IsolatedPlant as Plant
    plant = Plant(args.fmu, interface=args.interface, rtol=args.rtol)
    try:
        result = _run_open_loop(plant, args, n_steps)
    except CosimError as e:
        partial = getattr(e, "partial_result", None)
        if partial is None:
            raise
        write_outputs_csv(partial, out)
        if isinstance(e, SimulationError):  # main prints it (exit 1), with what was kept, on one line
            raise SimulationError(f"{e}; the {len(partial.time)} rows up to t={partial.time[-1]:g} are in "
                                  f"{out}") from e
        raise
    finally:
        plant.close()
    write_outputs_csv(result, out)
    if result.manifest.get("status") == "terminated":
        print(f"cosim simulate: stopped at t={result.time[-1]:g}: {result.manifest['termination']}",
              file=sys.stderr)
    if not args.quiet:
        print(f"wrote {len(result.time)} rows x {len(result.output_names)} outputs and "
              f"{len(result.input_names)} inputs to {out}")
    return EXIT_OK


def _communication_steps(stop_time: float, step: float, max_steps: int) -> int:
    """The number of steps from 0 to `stop_time`, refused when over `max_steps` or not a whole number."""
    ratio = stop_time / step
    if not ratio <= max_steps + 0.5:
        raise OptionError(f"--stop-time {stop_time:g} / --step {step:g} is {ratio:.3g} steps, more than "
                          f"--max-steps {max_steps}; use a larger --step or raise --max-steps")
    n_steps = round(ratio)
    if abs(n_steps * step - stop_time) > 1e-9 * stop_time:
        raise OptionError(f"--stop-time {stop_time:g} is not a multiple of --step {step:g}")
    return n_steps


def _run_open_loop(plant: Any, args: argparse.Namespace, n_steps: int) -> Any:
    """The master's loop over `plant` with the inputs of --input and --input-file held, from --start values."""
    import numpy as np

    from cosim.master import ConstantInput, run_closed_loop
    constants = _element_values(plant, args.input)
    plant.set_inputs(constants)  # the plant's check names the causality of a wrong name
    if args.input_file is not None:
        from cosim.inputs import read_input_file
        controller = read_input_file(args.input_file, plant.input_names, plant.output_names, constants)
    else:
        controller = ConstantInput(constants)
    # the inputs at t = 0 are start values too, so that the first row sees them (as fmpy's does)
    first = dict(zip(controller.input_names, controller.control(0, 0.0, np.zeros(0)).tolist()))
    return run_closed_loop(plant, controller, sample_time=args.step, n_steps=n_steps,
                           start_values={**first, **_element_values(plant, args.start)})


def _element_values(plant: Any, pairs: Sequence[tuple[str, list[float]]]) -> dict[str, float]:
    """NAME=V1,V2,... options as {element: value}: an array's values go to its elements y[1], y[2], ..."""
    from cosim.plants.fmu import element_values
    out: dict[str, float] = {}
    for name, values in pairs:
        if name not in plant.variables:
            plant.set_inputs({name: values[0]})  # raises the plant's VariableError with suggestions
        out.update(element_values(plant.variables, name, values, plant.path.name))
    return out
