"""The advanced-step controller's options on the train without the clock: prediction and safeguard, one at a time.

    python benchmarks/advanced_step_ablation.py [--configs integrator+safeguard,...] [--conditions uncertain]
                                                [--start-dir DIR] --json F

The loops of `benchmarks/advanced_step.py` depend on which background solves miss their deadline, which depends
on the machine's load: two runs of one setting can differ. Here AdvancedStepMPC (eMPC-sc 0.9, Table 4 noise, seed 7)
runs under the ideal timing, where every background result is used, so each configuration is deterministic and
the comparison is of the algorithm alone: `prediction` integrator|element x `safeguard` on|off. Reported per
configuration: the accumulated cost (Table 4's sum), whether the plant survived the 10 samples (and where it
failed), the smallest drum holdup of the plant, the largest online correction |K dx| and the step fractions.
Each finished configuration is written to F at once, as "CONFIG (CONDITION)" (a stop loses only the running one).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from advanced_step import distillation_system  # the sibling benchmark (benchmarks/): the train's System
from controllers.advanced_step import SAFEGUARD_TOL, AdvancedStepMPC
from cosim.errors import SimulationError
from cosim.master import run_closed_loop
from cosim.results import write_json_atomic
from scenarios.distillation_study import K

CONFIGS = ("integrator+safeguard", "integrator", "element+safeguard", "element")


def run_config(config: str, uncertain: bool, start_dir: Path, tol: float = SAFEGUARD_TOL) -> dict:
    """One configuration's loop under the ideal timing, summarized (a plant failure is a result)."""
    prediction, _, guard = config.partition("+")
    system = distillation_system(start_dir, 1800.0)
    ctrl = AdvancedStepMPC(system.problem, system.formulation, prediction=prediction,
                           safeguard=tol if guard == "safeguard" else None, **system.controller_options)
    plant = system.plant()
    t0, failed = time.perf_counter(), None
    try:
        res = run_closed_loop(plant, ctrl, sample_time=system.problem.h, n_steps=K + 1,
                              start_values=system.start_values, disturbances=system.noise(K + 1) if uncertain else None)
    except SimulationError as e:
        failed, res = str(e), e.partial_result
    finally:
        plant.close()
    d = res.diagnostics
    holdups = [n for n in system.problem.model.state_names if ".M[" in n]
    M = np.column_stack([res.output(n) for n in holdups])
    return {"cost": None if failed else system.cost(res), "failed": failed, "steps_completed": res.n_steps,
            "M_min": float(M.min()), "du_max": float(np.max(d["du_sensitivity"])),
            "step_fraction": [float(v) for v in d["step_fraction"]], "wall_s": time.perf_counter() - t0}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", default=",".join(CONFIGS), help=f"comma-separated, of {', '.join(CONFIGS)}")
    parser.add_argument("--conditions", choices=("nominal", "uncertain"), default="uncertain")
    parser.add_argument("--start-dir", type=Path, default=Path("results/table4"),
                        help="where the train's first solve is stored (computed there if absent)")
    parser.add_argument("--safeguard", type=float, default=SAFEGUARD_TOL, metavar="TOL",
                        help=f"the violation a safeguarded correction may add (default {SAFEGUARD_TOL:g})")
    parser.add_argument("--json", type=Path, required=True, metavar="F")
    args = parser.parse_args(argv)
    configs = [c.strip() for c in args.configs.split(",") if c.strip()]
    if not configs or set(configs) - set(CONFIGS):
        parser.error(f"--configs {args.configs!r}: give some of {', '.join(CONFIGS)}")
    out = json.loads(args.json.read_text()) if args.json.exists() else {}
    for config in configs:
        key = f"{config} ({args.conditions})" + (f" tol {args.safeguard:g}" if "+" in config else "")
        print(f"{key} ...", file=sys.stderr, flush=True)
        out[key] = run_config(config, args.conditions == "uncertain", args.start_dir, args.safeguard)
        write_json_atomic(args.json, out)
        print(json.dumps({key: out[key]}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
