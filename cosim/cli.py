"""The `cosim` command: build our FMUs, inspect and simulate any FMU, run scenarios and sweeps, plot results.

Exit codes: 0 the job finished; 1 it ran but something failed (a sweep case, an internal error);
2 bad input (a one-line message naming the culprit; `--debug` shows the traceback).
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import math
import os
import pkgutil
import sys
import warnings
from pathlib import Path
from typing import Any, Iterator, Sequence

from cosim.errors import CosimError, OptionError, SimulationError

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def _name_values(text: str) -> tuple[str, list[float]]:
    """Parse NAME=V or NAME=V1,V2,... (an FMI 3.0 array, row-major) with float values (argparse type)."""
    name, sep, values = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE or NAME=V1,V2,..., got {text!r}")
    try:
        numbers = [float(v) for v in values.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"value of {name!r} is not a number or a comma-separated list of "
                                         f"numbers: {values!r}") from None
    if not all(math.isfinite(x) for x in numbers):
        raise argparse.ArgumentTypeError(f"value of {name!r} must be a finite number, got {values!r}")
    return name.strip(), numbers


def _positive(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _fraction(text: str) -> float:
    """argparse type: a number in (0, 1)."""
    value = _positive(text)
    if not value < 1:
        raise argparse.ArgumentTypeError(f"must be < 1, got {text}")
    return value


def _fmu_limit(text: str) -> tuple[str, str]:
    """Parse NAME=VALUE of --fmu-limit into (environment variable, value), NAME one of size, ratio, entries."""
    from cosim.plants.archive import LIMIT_ENV
    name, sep, value = text.partition("=")
    if not sep or name.strip() not in LIMIT_ENV:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE with NAME one of {', '.join(LIMIT_ENV)}, got {text!r}")
    try:
        number = float(value)
    except ValueError:
        number = math.nan
    if not (math.isfinite(number) and number > 0):
        raise argparse.ArgumentTypeError(f"{name.strip()} must be a positive finite number, got {value!r}")
    return LIMIT_ENV[name.strip()], value.strip()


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


def cmd_build_fmus(args: argparse.Namespace) -> int:
    """Export, compile and pack the CSTR and distillation FMUs; print each path."""
    from cosim.paths import check_output_dir
    from fmus import build, cstr, distillation
    if args.out is not None:
        check_output_dir(args.out)
    for model in (cstr.definition(), distillation.definition()):
        print(build.build_fmu(model, args.out))
    return EXIT_OK


def cmd_info(args: argparse.Namespace) -> int:
    """Print an FMU's FMI version, interfaces and variables (the interface, everything, or some causalities)."""
    from cosim.plants.fmu import describe
    causalities = [c.strip() for text in args.causality for c in text.split(",") if c.strip()]
    print(describe(args.fmu, everything=args.all, causalities=causalities))
    return EXIT_OK


MAX_STEPS = 1_000_000  # communication steps of `cosim simulate` unless --max-steps raises it


def cmd_simulate(args: argparse.Namespace) -> int:
    """Open-loop run of any FMU with held inputs (constant or from a file); writes a CSV of outputs and inputs.

    The FMU runs in a worker process (IsolatedPlant) unless --in-process, so a native crash is an error here.
    The FMU asking to terminate ends the run cleanly (exit 0, said on stderr); an FMU error is exit 1. Either
    way the rows up to the last completed step are written.
    """
    import numpy as np

    from cosim.errors import SimulationError
    from cosim.master import ConstantInput, run_closed_loop
    from cosim.paths import check_output_file
    from cosim.results import write_outputs_csv

    out = check_output_file(args.out)
    ratio = args.stop_time / args.step
    if not ratio <= args.max_steps + 0.5:
        raise OptionError(f"--stop-time {args.stop_time:g} / --step {args.step:g} is {ratio:.3g} steps, more than "
                          f"--max-steps {args.max_steps}; use a larger --step or raise --max-steps")
    n_steps = round(ratio)
    if abs(n_steps * args.step - args.stop_time) > 1e-9 * args.stop_time:
        raise OptionError(f"--stop-time {args.stop_time:g} is not a multiple of --step {args.step:g}")
    if args.in_process:
        from cosim.plants.fmu import FMUPlant as Plant
    else:
        from cosim.plants.isolated import IsolatedPlant as Plant
    plant = Plant(args.fmu, interface=args.interface, rtol=args.rtol)
    try:
        constants = _element_values(plant, args.input)
        plant.set_inputs(constants)  # the plant's check names the causality of a wrong name
        if args.input_file is not None:
            from cosim.inputs import read_input_file
            controller = read_input_file(args.input_file, plant.input_names, plant.output_names, constants)
        else:
            controller = ConstantInput(constants)
        # the inputs at t = 0 are start values too, so that the first row sees them (as fmpy's does)
        first = dict(zip(controller.input_names, controller.control(0, 0.0, np.zeros(0)).tolist()))
        result = run_closed_loop(plant, controller, sample_time=args.step, n_steps=n_steps,
                                 start_values={**first, **_element_values(plant, args.start)})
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


def _element_values(plant: Any, pairs: Sequence[tuple[str, list[float]]]) -> dict[str, float]:
    """NAME=V1,V2,... options as {element: value}: an array's values go to its elements y[1], y[2], ..."""
    from cosim.plants.fmu import element_values
    out: dict[str, float] = {}
    for name, values in pairs:
        if name not in plant.variables:
            plant.set_inputs({name: values[0]})  # raises the plant's VariableError with suggestions
        out.update(element_values(plant.variables, name, values, plant.path.name))
    return out


def _scenarios() -> list[str]:
    """Names of the runnable scenario modules (those with a main function)."""
    import scenarios
    folder = Path(scenarios.__path__[0])  # read, not imported: --help stays fast
    return sorted(m.name for m in pkgutil.iter_modules(scenarios.__path__)
                  if "\ndef main(" in (folder / f"{m.name}.py").read_text(encoding="utf-8"))


def cmd_run(args: argparse.Namespace) -> int:
    """Run a scenario script of `scenarios/` by name, passing on its own arguments."""
    names = _scenarios()
    if args.scenario not in names:
        from cosim.variables import suggest
        raise OptionError(f"unknown scenario {args.scenario!r}{suggest(args.scenario, names)}; "
                          f"available: {', '.join(names)}")
    module = importlib.import_module(f"scenarios.{args.scenario}")
    argv0, sys.argv[0] = sys.argv[0], f"cosim run {args.scenario}"  # the scenario's usage names this command
    try:
        code = module.main(list(args.args))
    finally:
        sys.argv[0] = argv0
    return EXIT_OK if code is None else int(code)


def _grid_axis(text: str) -> tuple[str, list[Any]]:
    """Parse NAME=V1,V2,... (values as JSON where possible: numbers, true/false, null; else strings)."""
    name, sep, values = text.partition("=")
    if not sep or not name or not values:
        raise argparse.ArgumentTypeError(f"expected NAME=V1,V2,..., got {text!r}")

    def parse(v: str) -> Any:
        try:
            return json.loads(v)
        except ValueError:
            return v
    return name.strip(), [parse(v.strip()) for v in values.split(",")]


def cmd_sweep(args: argparse.Namespace) -> int:
    """Run the grid of cases of a case function locally (worker processes) or on Dask; skip finished ones."""
    from cosim.progress import progress_bar
    from cosim.paths import check_output_dir
    from cosim.sweep import grid, resolve, run_sweep, write_summary
    check_output_dir(args.out)  # fail before importing or starting anything
    resolve(args.function)
    axes = dict(args.grid)
    if len(axes) != len(args.grid):
        twice = sorted({n for n, _ in args.grid if [m for m, _ in args.grid].count(n) > 1})
        raise OptionError(f"--grid axis {', '.join(twice)} given more than once; give each axis once as NAME=V1,V2")
    cases = grid(args.function, max_cases=args.max_cases, **axes)
    bar = progress_bar(len(cases), "cases", args.quiet)

    def progress(done: int, total: int, record: dict) -> None:
        bar.update(1)
        if record["status"] != "completed":
            bar.write(f"case {record['case_id']} {record['status']}: {record.get('error', '')}")

    bar.update(0)
    records = run_sweep(cases, args.out, workers=args.workers, dask=args.dask, retry_failed=args.retry_failed,
                        progress=progress, max_cases=args.max_cases, dask_timeout=args.dask_timeout)
    bar.close()
    summary = write_summary(args.out, records)
    bad = [r for r in records.values() if r["status"] != "completed"]
    if not args.quiet:
        print(f"{len(records) - len(bad)}/{len(records)} cases completed; records in {args.out}/cases, "
              f"summary in {summary}")
    return EXIT_FAILED if bad else EXIT_OK


def _count(minimum: int) -> Any:
    """argparse type: an integer >= minimum."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value
    return parse


def cmd_plot(args: argparse.Namespace) -> int:
    """Draw the standard closed-loop figure of a result.npz, a run folder or a result CSV, with units and bounds.

    Units come from the run's manifest (the master records the plant's) or from --fmu; bounds from the
    manifest's `bounds` ({name: [lo, hi]}), as the scenario that wrote it drew them.
    """
    from cosim.paths import check_output_file
    from cosim.plots import plot_closed_loop
    from cosim.results import load_result
    result = load_result(args.result)
    source = args.result / "result" if args.result.is_dir() else args.result
    out = check_output_file(args.out or source.with_suffix(".png"))
    from matplotlib.backend_bases import FigureCanvasBase
    formats = FigureCanvasBase.get_supported_filetypes()
    if out.suffix.lower().lstrip(".") not in formats:
        raise OptionError(f"--out {str(out)!r}: matplotlib writes {', '.join('.' + f for f in sorted(formats))} "
                          f"files, not {out.suffix or 'files without a suffix'}")
    outputs = args.outputs.split(",") if args.outputs else None
    if outputs:
        from cosim.variables import check_names
        check_names(outputs, result.output_names, "output")
    units = dict(result.manifest.get("units") or {})
    if args.fmu is not None:
        from cosim.plants.archive import check_archive, read_description
        from cosim.plants.fmu import variable_units
        check_archive(args.fmu)
        units.update(variable_units(read_description(args.fmu)))
    bounds = {name: tuple(float(b) for b in pair) for name, pair in (result.manifest.get("bounds") or {}).items()}
    plot_closed_loop(result, out, outputs=outputs, bounds=bounds, units=units, time_unit=units.get("time", ""),
                     title=args.title or str(result.manifest.get("scenario", "")))
    if not args.quiet:
        print(out)
    return EXIT_OK


class _Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors (exit 2), like every other error of the command."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The argparse tree of `cosim` and its subcommands."""
    from cosim.sweep import DASK_TIMEOUT, MAX_CASES
    parser = _Parser(prog="cosim", description="Economic NMPC against FMU plants.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    parser.add_argument("--quiet", action="store_true",
                        help="print only results and errors; no progress bars (sets COSIM_QUIET=1)")
    parser.add_argument("--fmu-limit", type=_fmu_limit, action="append", default=[], metavar="NAME=VALUE",
                        help="raise an FMU archive limit checked before extraction (repeatable): size (bytes "
                             "unpacked, default 2 GiB), ratio (per entry, default 200), entries (default 10000)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("build-fmus", help="build the CSTR and distillation FMUs (cached)",
                       description="Export the plant models with CasADi as FMI 3.0 ME FMUs, compile, "
                                   "pack; print each FMU's path, one per line.")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: fmus/build)")
    p.set_defaults(func=cmd_build_fmus)

    p = sub.add_parser("info", help="FMI version, interfaces and variables of an FMU",
                       description="Print the FMU's FMI version, interfaces, platforms and its interface "
                                   "variables (inputs, outputs, parameters, continuous states) with causality, "
                                   "variability, type and dimensions, start value and unit.")
    p.add_argument("fmu", type=Path)
    p.add_argument("--all", action="store_true", help="list every variable (locals included)")
    p.add_argument("--causality", action="append", default=[], metavar="NAME[,NAME]",
                   help="list only variables of these causalities (input, output, parameter, "
                        "calculatedParameter, structuralParameter, local, independent)")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("simulate", help="open-loop run of an FMU with held inputs",
                       description="Step an FMU from t=0 to --stop-time in steps of --step with inputs "
                                   "held; write a CSV with time, every output and the applied inputs (u:NAME). "
                                   "If the FMU asks to terminate, the run ends there (exit 0).")
    p.add_argument("fmu", type=Path)
    p.add_argument("--stop-time", type=_positive, required=True, help="end time (model time unit)")
    p.add_argument("--step", type=_positive, required=True, help="communication step")
    p.add_argument("--input", type=_name_values, action="append", default=[], metavar="NAME=VALUE",
                   help="hold input NAME at VALUE (repeatable; an array takes comma-separated values, row-major)")
    p.add_argument("--input-file", type=Path, default=None, metavar="F.csv",
                   help="inputs over time: a 'time' column and input columns, each value held until the next "
                        "row (a CSV this command wrote replays); combinable with --input")
    p.add_argument("--start", type=_name_values, action="append", default=[], metavar="NAME=VALUE",
                   help="start value of a parameter or state (repeatable; an array takes comma-separated values)")
    p.add_argument("--interface", choices=["auto", "ModelExchange", "CoSimulation"], default="auto")
    p.add_argument("--rtol", type=_fraction, default=1e-8, help="CVode relative tolerance (ME), in (0, 1)")
    p.add_argument("--out", type=Path, required=True, help="CSV file to write (its folder must exist)")
    p.add_argument("--max-steps", type=_count(1), default=MAX_STEPS,
                   help=f"refuse runs of more communication steps (default {MAX_STEPS})")
    p.add_argument("--in-process", action="store_true",
                   help="step the FMU in this process (faster per step; a native crash of the FMU then ends "
                        "cosim itself) instead of a worker process")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("run", help="run a scenario of scenarios/ by name (arguments pass through)",
                       description="Run SCENARIO's main() with ARGS; 'cosim run SCENARIO --help' shows "
                                   "its options. Scenarios: " + ", ".join(_scenarios()))
    p.add_argument("scenario")
    p.add_argument("args", nargs=argparse.REMAINDER, help="the scenario's own arguments")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("sweep", help="run a grid of cases in parallel (local processes or Dask)",
                       description="Run FUNCTION ('module:function', called with one keyword argument per "
                                   "grid axis) over the cartesian product of the --grid axes. Each case is "
                                   "stored in OUT/cases as it finishes; a rerun skips finished cases.")
    p.add_argument("function", help="case function, e.g. scenarios.cstr_sweep:case")
    p.add_argument("--grid", type=_grid_axis, action="append", default=[], metavar="NAME=V1,V2",
                   help="one axis of the grid (repeatable)")
    p.add_argument("--out", type=Path, required=True, help="sweep folder (created)")
    p.add_argument("--workers", type=_count(0), default=None, help="local worker processes, >= 1 (0: serially "
                                                                   "in this process; default: one per core)")
    p.add_argument("--dask", metavar="ADDRESS", default=None, help="Dask scheduler address instead of local "
                                                                   "workers (needs the dask extra)")
    p.add_argument("--dask-timeout", type=_positive, default=DASK_TIMEOUT, metavar="SECONDS",
                   help=f"how long to wait for the Dask scheduler to answer (default {DASK_TIMEOUT:g})")
    p.add_argument("--max-cases", type=_count(1), default=MAX_CASES,
                   help=f"refuse grids of more cases than this (default {MAX_CASES})")
    p.add_argument("--retry-failed", action="store_true", help="rerun cases stored as failed (crashed cases, "
                                                               "whose worker died, are always rerun)")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("plot", help="standard figure of a result (result.npz, a run folder or a result CSV)",
                       description="Draw outputs, applied inputs and per-step times of a result: a result.npz, "
                                   "a run folder, or a CSV written by 'cosim simulate' or the master. Axes "
                                   "carry units (from the run's manifest or --fmu) and the run's bounds.")
    p.add_argument("result", type=Path)
    p.add_argument("--fmu", type=Path, default=None, help="take the variables' units from this FMU (for a CSV)")
    p.add_argument("--out", type=Path, default=None, help="PNG file (default: next to the result)")
    p.add_argument("--outputs", default=None, help="comma-separated outputs to show (default: first six)")
    p.add_argument("--title", default=None)
    p.set_defaults(func=cmd_plot)
    return parser


def _one_line_warning(command: str) -> Any:
    """A warnings.showwarning that prints 'cosim COMMAND: warning: ...' as one line on stderr."""
    def show(message: Warning | str, category: type, *args: Any, **kwargs: Any) -> None:
        print(f"cosim {command}: warning: {' '.join(str(message).split())}", file=sys.stderr)
    return show


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `cosim` console script; returns the process exit code.

    `--debug` may stand anywhere before a `--` (also after the subcommand or a scenario's name); a closed
    stdout (`cosim info X | head`) ends the command quietly.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    end = argv.index("--") if "--" in argv else len(argv)
    debug = "--debug" in argv[:end]
    argv = [a for a in argv[:end] if a != "--debug"] + argv[end:]
    parser = build_parser()
    args = parser.parse_args(argv)
    args.debug = args.debug or debug
    from cosim.progress import quiet_env
    try:
        with quiet_env(args.quiet), _environment(dict(args.fmu_limit)), warnings.catch_warnings():
            warnings.showwarning = _one_line_warning(args.command)  # scenarios and workers see the environment
            code = args.func(args)
            sys.stdout.flush()  # a closed pipe shows here, not at exit
            return code
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # nothing more to say to a closed pipe
        return EXIT_FAILED
    except CosimError as e:  # bad input, or (SimulationError) a run that failed: the FMU, not the user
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


def _one_line(error: BaseException) -> str:
    """The message on one line: the FMU log lines some errors carry are joined with ' | '."""
    return " | ".join(line.strip() for line in str(error).splitlines() if line.strip())


if __name__ == "__main__":
    sys.exit(main())
