"""`cosim run`: run a study by name, passing on its own arguments.

The studies announce themselves: each is an entry point of the group `empc_cosim.scenarios` (NAME =
"package.module:main", declared in pyproject.toml), so the core names no study and a package of one's own
can add its studies to `cosim run`. Names are read from the declarations, not imported: --help stays fast.
"""
from __future__ import annotations

import argparse
import sys
from importlib.metadata import EntryPoint, entry_points
from pathlib import Path

from cosim.cli.options import EXIT_OK
from cosim.errors import OptionError

GROUP = "empc_cosim.scenarios"


def scenarios() -> dict[str, EntryPoint]:
    """The runnable studies by name, sorted: GROUP's entry points in the installed packages' metadata, and in
    the pyproject.toml of the source checkout cosim runs from (newer than an editable install's metadata)."""
    found = {ep.name: ep for ep in entry_points(group=GROUP)}
    found.update(_declared_in_checkout())
    return dict(sorted(found.items()))


def _declared_in_checkout() -> dict[str, EntryPoint]:
    """GROUP as declared by empc-cosim's pyproject.toml beside the cosim package ({} in an installed wheel)."""
    pyproject = Path(__file__).resolve().parents[2] / "pyproject.toml"
    if not pyproject.is_file():
        return {}
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10: the installed metadata alone
        return {}
    project = tomllib.loads(pyproject.read_text(encoding="utf-8")).get("project", {})
    if project.get("name") != "empc-cosim":
        return {}
    declared = project.get("entry-points", {}).get(GROUP, {})
    return {name: EntryPoint(name, value, GROUP) for name, value in declared.items()}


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
