"""One CSTR closed loop as a sweep case: formulation, tuning, horizon, noise seed -> the Table 2 KPI.

    cosim sweep scenarios.cstr_sweep:case --grid formulation=sc --grid delta=0.99,0.5,0.01 \\
        --grid N=20,100 --grid seed=0,1 --out sweep/ --workers 2
"""
from __future__ import annotations

import sys

import numpy as np

from controllers import cstr as C
from controllers import formulations
from controllers.mpc import MPC
from cosim.errors import OptionError
from scenarios import cstr_common as common
from scenarios import study

FORMULATIONS = ("tracking", "economic", "reg", "sc")


def case(formulation: str = "sc", delta: float = 0.99, omega: float = 1.0, N: int = C.N, seed: int | None = None,
         steps: int = common.K + 1, plant: str = "fmu") -> dict:
    """Run one closed loop; seed None is the nominal case, an integer draws the paper's state noise.

    Returns the accumulated cost sum_{k=0}^{9} (Lec - Lss), the applied inputs, and solver statistics.
    """
    if formulation not in FORMULATIONS:
        raise OptionError(f"formulation {formulation!r}; valid: {', '.join(FORMULATIONS)}")
    if not isinstance(N, int) or N < 1:
        raise OptionError(f"N must be an integer >= 1, got {N!r}")
    form = {"tracking": formulations.tracking, "economic": formulations.economic,
            "reg": lambda: formulations.regularized(float(omega)),
            "sc": lambda: formulations.stabilizing(float(delta))}[formulation]()
    p = common.make_plant(plant)
    try:
        w = common.noise(seed, steps) if seed is not None else None
        result = common.run(p, MPC(C.problem(N=N), form), steps, w)
    finally:
        p.close()
    return {"case": form.name, "accumulated_cost": common.accumulated_cost(result),
            "q": result.input("q").tolist(), "cB_final": float(result.output("cB")[-1]),
            "iterations": int(np.sum(result.diagnostics["iterations"])),
            "fallbacks": int(np.sum(result.diagnostics["fallback"]))}


def main(argv: list[str] | None = None) -> int:
    """Run one case from the command line (the sweep runs many): prints its KPI."""
    import argparse
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--formulation", choices=FORMULATIONS, default="sc")
    ap.add_argument("--delta", type=float, default=0.99)
    ap.add_argument("--omega", type=float, default=1.0)
    ap.add_argument("--N", type=int, default=C.N)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--plant", choices=study.PLANTS, default="fmu")
    args = ap.parse_args(argv)
    out = case(args.formulation, args.delta, args.omega, args.N, args.seed, plant=args.plant)
    print(f"{out['case']}: accumulated cost {out['accumulated_cost']:.4f}, {out['iterations']} IPOPT "
          f"iterations, {out['fallbacks']} fallbacks")
    return 0


if __name__ == "__main__":
    sys.exit(main())
