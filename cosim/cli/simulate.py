"""`cosim simulate`: an open-loop run of an FMU, or of a system of FMUs (.ssp, .ssd), with held inputs (constant
or from a file), written as a CSV (and, with --manifest, the run's manifest as JSON)."""
from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path
from typing import Any, Sequence

from cosim.cli.experiment import declared_experiment, is_system, resolve
from cosim.cli.models import nonfinite_steps, open_model
from cosim.cli.options import EXIT_OK, count, finite, fraction, name_values, positive
from cosim.errors import CosimError, OptionError, SimulationError, ValueRangeError
from cosim.results import run_status

MAX_STEPS = 1_000_000  # communication steps of `cosim simulate` unless --max-steps raises it


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The `simulate` subcommand and its options."""
    p = sub.add_parser("simulate", help="open-loop run of an FMU or a system of FMUs with held inputs",
                       description="Step an FMU, or a system of FMUs (an .ssp archive or a bare .ssd), from "
                                   "--start-time to --stop-time in steps of --step with inputs held; write a CSV "
                                   "with time, every output and every applied input (u:NAME, at its declared "
                                   "start unless set; a system's variables are COMPONENT.VARIABLE). --start-time, "
                                   "--stop-time, --step and --rtol not given are the model's DefaultExperiment "
                                   "startTime, stopTime, stepSize and tolerance (an SSD declares only startTime "
                                   "and stopTime); else --start-time is 0 and --rtol 1e-8. If the FMU asks to "
                                   "terminate, the run ends there (exit 0).")
    p.add_argument("model", type=Path, metavar="MODEL", help="an .fmu, or a system of FMUs: .ssp or .ssd")
    p.add_argument("--start-time", type=finite, default=None,
                   help="start time (model time unit; default: the DefaultExperiment's startTime, else 0)")
    p.add_argument("--stop-time", type=positive, default=None,
                   help="end time (model time unit; default: the DefaultExperiment's stopTime)")
    p.add_argument("--step", type=positive, default=None,
                   help="communication step (default: the DefaultExperiment's stepSize; a system's: --step-size)")
    p.add_argument("--input", type=name_values, action="append", default=[], metavar="NAME=VALUE",
                   help="hold input NAME at VALUE (repeatable; an array takes comma-separated values, row-major)")
    p.add_argument("--input-file", type=Path, default=None, metavar="F.csv",
                   help="inputs over time: a 'time' column and input columns, each value held until the next "
                        "row (a CSV this command wrote replays); combinable with --input")
    p.add_argument("--start", type=name_values, action="append", default=[], metavar="NAME=VALUE",
                   help="start value of a parameter or state (repeatable; an array takes comma-separated values)")
    p.add_argument("--interface", choices=["auto", "ModelExchange", "CoSimulation"], default="auto")
    p.add_argument("--rtol", type=fraction, default=None,
                   help="relative tolerance of CVode (ME) and of a CS FMU, in (0, 1) (default: the "
                        "DefaultExperiment's tolerance, else 1e-8)")
    p.add_argument("--out", type=Path, required=True, help="CSV file to write (its folder must exist)")
    p.add_argument("--manifest", type=Path, default=None, metavar="F.json",
                   help="also write the run's manifest: the model's sha256 (and each component's), the options "
                        "and where each default came from, package versions, nonfinite_steps")
    p.add_argument("--max-steps", type=count(1), default=MAX_STEPS,
                   help=f"refuse runs of more communication steps (default {MAX_STEPS})")
    p.add_argument("--in-process", action="store_true",
                   help="step the FMU in this process (faster per step; a native crash of the FMU then ends "
                        "cosim itself) instead of a worker process")
    p.add_argument("--no-validate", dest="validate", action="store_false",
                   help="skip fmpy's validation of the model description (as FMPy's validate=False); the checks "
                        "the numbers depend on still run")
    p.add_argument("--allow-nonfinite", action="store_true",
                   help="record non-finite outputs as missing values (nan) instead of ending the run; the "
                        "manifest says so and counts the steps (nonfinite_steps)")
    system = p.add_argument_group("systems of FMUs (.ssp, .ssd)")
    system.add_argument("--algorithm", choices=["jacobi", "gauss-seidel", "strong"], default=None,
                        help="master algorithm (default jacobi; strong: the Model Exchange components in one "
                             "integrator, in this process)")
    system.add_argument("--step-size", type=positive, default=None, metavar="H",
                        help="the components' communication step within each --step (default: --step)")
    system.add_argument("--algebraic-loops", choices=["refuse", "iterate"], default=None,
                        help="a cycle of direct feedthrough is refused, naming it (default), or solved by "
                             "fixed-point iteration")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Open-loop run of an FMU or a system with held inputs (constant or from a file); writes a CSV of outputs
    and inputs, and the manifest with --manifest.

    The FMU (each component FMU) runs in a worker process (IsolatedPlant) unless --in-process, so a native crash
    is an error here. The FMU asking to terminate ends the run cleanly (exit 0, said on stderr); an FMU error
    is exit 1. Either way the rows up to the last completed step are written.
    """
    from cosim.paths import check_output_file

    out = check_output_file(args.out)
    manifest = check_output_file(args.manifest, "--manifest") if args.manifest is not None else None
    if manifest is not None and manifest.resolve() == out.resolve():
        raise OptionError(f"--manifest {str(manifest)!r} is the --out file; give the manifest a name of its own")
    experiment = resolve(args, declared_experiment(args.model, args.validate))
    n_steps = experiment.n_steps(args.max_steps)
    plant, described = open_model(args, experiment)
    record = {"command": "simulate", **described, "experiment": experiment.manifest()}
    counted: dict[str, Any] = {}  # nonfinite_steps, with --allow-nonfinite
    try:
        result = _run_open_loop(plant, args, experiment, n_steps, record)
        counted = _counted(plant, args)
    except CosimError as e:
        partial = getattr(e, "partial_result", None)
        if partial is None:
            raise
        with contextlib.suppress(CosimError):  # a worker that died cannot say any more
            counted = _counted(plant, args)
        _write(partial, out, manifest, {**run_status(e), **counted})
        if isinstance(e, SimulationError):  # main prints it (exit 1), with what was kept, on one line
            raise SimulationError(f"{e}; the {len(partial.time)} rows up to t={partial.time[-1]:g} are in "
                                  f"{out}") from e
        raise
    finally:
        plant.close()
    _write(result, out, manifest, counted)
    _report(args, result, out, counted.get("nonfinite_steps"))
    return EXIT_OK


def _counted(plant: Any, args: argparse.Namespace) -> dict[str, Any]:
    """{"nonfinite_steps": ...} with --allow-nonfinite (an FMU's count, a system's per component), else {}."""
    return {"nonfinite_steps": nonfinite_steps(plant)} if args.allow_nonfinite else {}


def _write(result: Any, out: Path, manifest: Path | None, extra: dict[str, Any]) -> None:
    """The CSV, and the manifest (the run's, with `extra`) when --manifest names a file."""
    from cosim.results import package_versions, write_json_atomic, write_outputs_csv
    write_outputs_csv(result, out)
    if manifest is not None:
        write_json_atomic(manifest, {"status": "completed", **result.manifest, **extra, "csv": str(out),
                                     "versions": package_versions()})


def _report(args: argparse.Namespace, result: Any, out: Path, counts: int | dict[str, int] | None) -> None:
    """What the run did, on one line each: a termination, non-finite outputs recorded, the rows written."""
    if result.manifest.get("status") == "terminated":
        print(f"cosim simulate: stopped at t={result.time[-1]:g}: {result.manifest['termination']}",
              file=sys.stderr)
    total = sum(counts.values()) if isinstance(counts, dict) else counts
    if total:
        print(f"cosim simulate: {total} step{'s' if total > 1 else ''} had non-finite outputs, recorded as nan "
              f"(--allow-nonfinite)",
              file=sys.stderr)
    if not args.quiet:
        print(f"wrote {len(result.time)} rows x {len(result.output_names)} outputs and "
              f"{len(result.input_names)} inputs to {out}")


def _run_open_loop(plant: Any, args: argparse.Namespace, experiment: Any, n_steps: int,
                   manifest: dict[str, Any]) -> Any:
    """The master's loop over `plant` with the inputs of --input and --input-file held, from --start values."""
    import numpy as np

    from cosim.master import ConstantInput, run_closed_loop
    constants = _element_values(plant, args.input, is_system(args.model))
    plant.set_inputs(constants)  # the plant's check names the causality of a wrong name
    declared = _declared_inputs(plant, is_system(args.model))  # so that every input is recorded as u:NAME
    if args.input_file is not None:
        from cosim.inputs import read_input_file
        controller = read_input_file(args.input_file, plant.input_names, plant.output_names, constants, declared)
    else:
        controller = ConstantInput({**declared, **constants})
    # the inputs at t = 0 are start values too, so that the first row sees them (as fmpy's does); those at their
    # declared start are written by the first step's set_inputs (docs/cli.md, Inputs)
    t0 = experiment.start_time
    first = {n: v for n, v in zip(controller.input_names, controller.control(0, t0, np.zeros(0)).tolist())
             if declared.get(n) != v}
    starts = _element_values(plant, args.start, is_system(args.model))
    return run_closed_loop(plant, controller, sample_time=experiment.step, n_steps=n_steps,
                           start_values={**first, **starts}, manifest=manifest, start_time=t0)


def _element_values(plant: Any, pairs: Sequence[tuple[str, list[float]]], system: bool) -> dict[str, float]:
    """NAME=V1,V2,... options as {element: value}: an FMU array's values go to its elements y[1], y[2], ...;
    a system's variables (COMPONENT.VARIABLE) take one value each."""
    from cosim.plants.fmu import element_values
    out: dict[str, float] = {}
    for name, values in pairs:
        if system:
            if len(values) != 1:
                raise ValueRangeError(f"{name!r}: a system's variables (COMPONENT.VARIABLE) take one value; got "
                                      f"{len(values)}")
            out[name] = values[0]
            continue
        if name not in plant.variables:
            plant.set_inputs({name: values[0]})  # raises the plant's VariableError with suggestions
        out.update(element_values(plant.variables, name, values, plant.path.name))
    return out


def _declared_inputs(plant: Any, system: bool) -> dict[str, float]:
    """The inputs at their declared start values (what the FMU holds until set, by FMI), so that every input is
    applied and recorded as u:NAME; an input declaring no start is left out."""
    values: dict[str, float] = {}
    for name in plant.input_names:
        component, _, variable = name.partition(".")
        start = (plant.components[component].variables[variable] if system else plant.variables[name]).start_value
        if start is not None:
            values[name] = start
    return values
