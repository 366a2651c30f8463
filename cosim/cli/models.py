"""What `cosim simulate` runs: one FMU (FMUPlant, or IsolatedPlant in a worker process) or a system of FMUs from
an .ssp / .ssd (cosim.ssp.load_ssp), opened with the command's options, and what the manifest records of it."""
from __future__ import annotations

import argparse
from typing import Any

from cosim.cli.experiment import Experiment, is_system
from cosim.errors import OptionError

SYSTEM_OPTIONS = ("algorithm", "step_size", "algebraic_loops")  # dests of the options only a system takes


def open_model(args: argparse.Namespace, experiment: Experiment) -> tuple[Any, dict[str, Any]]:
    """The plant `args.model` names, and the manifest entries that describe it (file digests, options)."""
    options = {"interface": args.interface, "rtol": experiment.rtol, "validate": args.validate,
               "allow_nonfinite": args.allow_nonfinite}
    if is_system(args.model):
        return _open_system(args, options, args.step_size or experiment.step)
    given = [f"--{dest.replace('_', '-')}" for dest in SYSTEM_OPTIONS if getattr(args, dest) is not None]
    if given:
        raise OptionError(f"{', '.join(given)}: {'it applies' if len(given) == 1 else 'they apply'} to a system "
                          f"of FMUs (an .ssp or .ssd); {args.model.name} is one FMU")
    if args.in_process:
        from cosim.plants.fmu import FMUPlant as Plant
    else:
        from cosim.plants.isolated import IsolatedPlant as Plant
    return Plant(args.model, **options), {"model": str(args.model), "isolated": not args.in_process, **options}


def _open_system(args: argparse.Namespace, options: dict[str, Any], step_size: float) -> tuple[Any, dict[str, Any]]:
    """load_ssp with the system options (their defaults: jacobi, refuse) and the components' communication step;
    each component in a worker process unless --in-process or strong coupling (which integrates them here)."""
    from fmpy.util import sha256_checksum

    from cosim.ssp import load_ssp, read_structure
    algorithm, loops = args.algorithm or "jacobi", args.algebraic_loops or "refuse"
    isolated = not args.in_process and algorithm != "strong"  # one integrator over in-process Model Exchange FMUs
    sources = read_structure(args.model).sources
    system = load_ssp(args.model, algorithm=algorithm, step_size=step_size, algebraic_loops=loops,
                      isolated=isolated, plant_options=options)
    components = {name: {"source": sources[name], "sha256": plant.sha256} for name, plant in system.components.items()}
    return system, {"model": str(args.model), "ssp_sha256": sha256_checksum(args.model), "components": components,
                    "algorithm": system.algorithm, "step_size": system.step_size,
                    "algebraic_loops": system.algebraic_loops, "loop_tolerance": system.loop_tolerance,
                    "loop_max_iterations": system.loop_max_iterations, "isolated": isolated, **options}


def nonfinite_steps(plant: Any) -> int | dict[str, int]:
    """Steps after which an output was non-finite (recorded as NaN): an FMU's count, or a system's per
    component."""
    components = getattr(plant, "components", None)
    if components is None:
        return plant.nonfinite_steps
    return {name: component.nonfinite_steps for name, component in components.items()}
