"""`cosim sweep`: the grid of cases of a case function, run locally (worker processes) or on Dask."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cosim.cli.options import EXIT_FAILED, EXIT_OK, count, positive


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The `sweep` subcommand and its options."""
    from cosim.sweep import DASK_TIMEOUT, MAX_CASES
    p = sub.add_parser("sweep", help="run a grid of cases in parallel (local processes or Dask)",
                       description="Run FUNCTION ('module:function', called with one keyword argument per "
                                   "grid axis) over the cartesian product of the --grid axes. Each case is "
                                   "stored in OUT/cases as it finishes; a rerun skips finished cases.")
    p.add_argument("function", help="case function, e.g. scenarios.cstr_sweep:case")
    p.add_argument("--grid", action="append", default=[], metavar="NAME=V1,V2",
                   help="one axis of the grid (repeatable; values as JSON where they parse: numbers, true/false, "
                        "null; else strings)")
    p.add_argument("--out", type=Path, required=True, help="sweep folder (created)")
    p.add_argument("--workers", type=count(0), default=None, help="local worker processes, >= 1 (0: serially "
                                                                  "in this process; default: one per core)")
    p.add_argument("--dask", metavar="ADDRESS", default=None, help="Dask scheduler address instead of local "
                                                                   "workers (needs the dask extra)")
    p.add_argument("--dask-timeout", type=positive, default=DASK_TIMEOUT, metavar="SECONDS",
                   help=f"how long to wait for the Dask scheduler to answer (default {DASK_TIMEOUT:g})")
    p.add_argument("--max-cases", type=count(1), default=MAX_CASES,
                   help=f"refuse grids of more cases than this (default {MAX_CASES})")
    p.add_argument("--case-timeout", type=positive, default=None, metavar="SECONDS",
                   help="end a case that runs longer than this and record it as failed ('timed out after S s'), "
                        "the sweep going on (local workers only; default: no limit)")
    p.add_argument("--retry-failed", action="store_true", help="rerun cases stored as failed (crashed cases, "
                                                               "whose worker died, are always rerun)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the grid of cases of a case function locally (worker processes) or on Dask; skip finished ones."""
    from cosim.paths import check_output_dir
    from cosim.progress import progress_bar
    from cosim.sweep import grid, parse_grid, resolve, run_sweep, write_summary
    check_output_dir(args.out)  # fail before importing or starting anything
    axes = parse_grid(args.grid)
    resolve(args.function)
    cases = grid(args.function, max_cases=args.max_cases, **axes)
    bar = progress_bar(len(cases), "cases", args.quiet)

    def progress(done: int, total: int, record: dict) -> None:
        bar.update(1)
        if record["status"] != "completed":
            bar.write(f"case {record['case_id']} {record['status']}: {record.get('error', '')}", file=sys.stderr)

    bar.update(0)
    records = run_sweep(cases, args.out, workers=args.workers, dask=args.dask, retry_failed=args.retry_failed,
                        progress=progress, max_cases=args.max_cases, dask_timeout=args.dask_timeout,
                        case_timeout=args.case_timeout)
    bar.close()
    summary = write_summary(args.out, records)
    bad = [r for r in records.values() if r["status"] != "completed"]
    if not args.quiet:
        print(f"{len(records) - len(bad)}/{len(records)} cases completed; records in {args.out}/cases, "
              f"summary in {summary}")
    return EXIT_FAILED if bad else EXIT_OK
