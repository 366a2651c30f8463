"""Distillation train study, Griffith, Zavala & Biegler (2017), Sec. 6.2 and Table 4.

Mode --steady-state solves the steady-state economic problem (6) and prints Lss beside the paper's -0.223.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from controllers.steady_state import SteadyState, solve_steady_state
from fmus import distillation

PAPER_LSS = -0.223  # Sec. 6.2 / Table 4 offset (the authors' data give -0.2235483)


def steady_state() -> SteadyState:
    """Problem (6) for the train: Lec, the paper's bounds and purities, nominal F and zF, end-stage holdups fixed.

    Started from the reference steady state; the optimum is unique (a flat start reaches the same point).
    """
    model = distillation.definition()
    ref = distillation.reference_steady_state()
    return solve_steady_state(model, distillation.economic_stage_cost, **distillation.bounds(),
                              fixed=distillation.steady_state_fixed(),
                              x_guess=ref["x"], u_guess=np.concatenate([ref["u"], ref["d"]]))


def _run_steady_state(args: argparse.Namespace) -> int:
    json_path = args.json
    ss = steady_state()
    ref = distillation.reference_steady_state()
    print(f"IPOPT {ss.status}: {ss.iterations} iterations, {ss.solve_time:.3f} s")
    print(f"L_ss = {ss.Lss:.7f}   (paper: {PAPER_LSS})")
    print(f"max |x - x_ref| = {np.max(np.abs(ss.x - ref['x'])):.2e}, "
          f"max |u - u_ref| = {np.max(np.abs(ss.u[:len(ref['u'])] - ref['u'])):.2e}")
    if json_path is not None:
        json_path.write_text(json.dumps({"Lss": ss.Lss, "steady_state": ss.as_dict(),
                                         "solver": {"status": ss.status, "iterations": ss.iterations}},
                                        indent=1))
        print(f"wrote {json_path}")
    return 0 if ss.success else 1


def main(argv: list[str] | None = None) -> int:
    """Parse the command line and run the chosen mode; the exit code is 0 on success.

    Exactly one mode flag is given (each stores its runner in `args.run`); --json names the result file.
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--steady-state", dest="run", action="store_const", const=_run_steady_state,
                      help="solve the steady-state economic optimization (6) and report L_ss")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the results as JSON to FILE")
    args = parser.parse_args(argv)
    return args.run(args)


if __name__ == "__main__":
    sys.exit(main())
