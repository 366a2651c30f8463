"""`cosim plot`: the standard closed-loop figure of a result, with units and bounds."""
from __future__ import annotations

import argparse
from pathlib import Path

from cosim.cli.options import EXIT_OK
from cosim.errors import OptionError


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The `plot` subcommand and its options."""
    p = sub.add_parser("plot", help="standard figure of a result (result.npz, a run folder or a result CSV)",
                       description="Draw outputs, applied inputs and per-step times of a result: a result.npz, "
                                   "a run folder, or a CSV written by 'cosim simulate' or the master. Axes "
                                   "carry units (from the run's manifest or --fmu) and the run's bounds.")
    p.add_argument("result", type=Path)
    p.add_argument("--fmu", type=Path, default=None, help="take the variables' units from this FMU (for a CSV)")
    p.add_argument("--out", type=Path, default=None, help="PNG file (default: next to the result)")
    p.add_argument("--outputs", default=None, help="comma-separated outputs to show (default: first six)")
    p.add_argument("--title", default=None)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Draw the standard closed-loop figure of a result.npz, a run folder or a result CSV, with units and bounds.

    Units come from the run's manifest (the master records the plant's) or from --fmu; bounds from the
    manifest's `bounds` ({name: [lo, hi]}), as the scenario that wrote it drew them.
    """
    from cosim.plots import plot_closed_loop
    from cosim.results import load_result
    result = load_result(args.result)
    source = args.result / "result" if args.result.is_dir() else args.result
    out = _figure_file(args.out or source.with_suffix(".png"))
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


def _figure_file(path: Path) -> Path:
    """`path` checked as --out: a writable file whose suffix is a format matplotlib writes."""
    from matplotlib.backend_bases import FigureCanvasBase

    from cosim.paths import check_output_file
    out = check_output_file(path)
    formats = FigureCanvasBase.get_supported_filetypes()
    if out.suffix.lower().lstrip(".") not in formats:
        raise OptionError(f"--out {str(out)!r}: matplotlib writes {', '.join('.' + f for f in sorted(formats))} "
                          f"files, not {out.suffix or 'files without a suffix'}")
    return out
