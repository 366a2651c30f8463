"""`cosim run`: run a study by name, passing on its own arguments.

The studies announce themselves: each is an entry point of the group `empc_cosim.scenarios` (NAME =
"package.module:main", declared in pyproject.toml), so the core names no study and a package of one's own
can add its studies to `cosim run`. Names are read from the installed metadata, not imported: --help stays fast.
"""
from __future__ import annotations

import argparse
import sys
from importlib.metadata import EntryPoint, entry_points

from cosim.cli.options import EXIT_OK
from cosim.errors import OptionError

GROUP = "empc_cosim.scenarios"


def scenarios() -> dict[str, EntryPoint]:
    """The runnable studies by name, sorted: the entry points of GROUP in the installed packages' metadata."""
    return {ep.name: ep for ep in sorted(entry_points(group=GROUP), key=lambda ep: ep.name)}


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The `run` subcommand: the study's name, then its own arguments."""
    p = sub.add_parser("run", help="run a scenario of scenarios/ by name (arguments pass through)",
                       description="Run SCENARIO's main() with ARGS; 'cosim run SCENARIO --help' shows "
                                   "its options. Scenarios: " + ", ".join(scenarios()))
    p.add_argument("scenario")
    p.add_argument("args", nargs=argparse.REMAINDER, help="the scenario's own arguments")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the study `args.scenario`'s main(ARGS), its usage naming this command; its return is the exit code."""
    studies = scenarios()
    if args.scenario not in studies:
        from cosim.variables import suggest
        names = list(studies)
        available = ", ".join(names) if names else (f"none (no entry points of group {GROUP!r} are installed: "
                                                     f"reinstall empc-cosim, e.g. pip install -e .)")
        raise OptionError(f"unknown scenario {args.scenario!r}{suggest(args.scenario, names)}; "
                          f"available: {available}")
    main = studies[args.scenario].load()
    argv0, sys.argv[0] = sys.argv[0], f"cosim run {args.scenario}"  # the scenario's usage names this command
    try:
        code = main(list(args.args))
    finally:
        sys.argv[0] = argv0
    return EXIT_OK if code is None else int(code)
