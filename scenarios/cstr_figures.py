"""CSTR Figures 1-2 of Griffith, Zavala & Biegler (2017): eMPC-sc (11), delta = 0.99, two horizons.

Fig. 1 without, Fig. 2 with the additive state noise w_k ~ N(0, 0.01^2) of Sec. 6.1; cA, cB and q over
time, long enough to see the economic oscillation die out at the steady state (0.5, 0.5, 12).

    python3 scenarios/cstr_figures.py [--out results] [--plant fmu] [--horizons 100 20] [--steps 300] [--quiet]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from controllers import cstr as C
from controllers import formulations as F
from controllers.mpc import MPC
from cosim.paths import check_output_dir
from cosim.plots import plot_comparison
from cosim.progress import closed_loop_progress
from cosim.results import Result
from scenarios import study
from scenarios.cstr_common import BOUNDS, START, make_plant, noise, run

# figure: (label, tolerance on |x_k - x_ss|_inf + |u_k - u_ss| for "settled"; under noise the state
# jitters by ~0.01-0.03 mol/L and q by ~0.3 L/min around the steady state)
FIGURES = {"fig1_nominal": ("no uncertainty", 1e-3), "fig2_noise": ("uncertainty", 0.5)}


def settling_step(result: Result, tol: float) -> int | None:
    """First k from which the loop stays within `tol` of (x_ss, u_ss), or None if it never does."""
    n = result.n_steps
    x = np.column_stack([result.output(name)[:n] for name in START])
    dev = np.abs(x - C.X_SS).max(axis=1) + np.abs(result.inputs[:, 0] - C.U_SS[0])
    outside = np.flatnonzero(dev > tol)
    if outside.size == 0:
        return 0
    return int(outside[-1]) + 1 if outside[-1] + 1 < n else None


def main(argv: list[str] | None = None) -> int:
    """Run both figures' closed loops, write two PNGs into --out, print settling steps; exit code 0."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results"), help="output directory (default results)")
    parser.add_argument("--plant", choices=study.PLANTS, default="fmu", help="plant (default fmu)")
    parser.add_argument("--horizons", type=int, nargs="+", default=[C.N, 20],
                        help="horizons N (default 100 20)")
    parser.add_argument("--steps", type=int, default=300, help="closed-loop steps of 1 min (default 300)")
    parser.add_argument("--delta", type=float, default=0.99, help="delta of (11g) (default 0.99)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the Fig. 2 noise (default 0)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars on stderr")
    args = parser.parse_args(argv)
    check_output_dir(args.out).mkdir(parents=True, exist_ok=True)
    form = F.stabilizing(args.delta)
    controllers = {N: MPC(C.problem(N=N), form) for N in args.horizons}
    plant = make_plant(args.plant)
    try:
        for (stem, (label, tol)), w in zip(FIGURES.items(), (None, noise(args.seed, args.steps))):
            results = {}
            for N, ctrl in controllers.items():
                t0 = time.perf_counter()
                with closed_loop_progress(f"{stem} N = {N}", args.quiet) as progress:
                    results[f"N = {N}"] = res = run(plant, ctrl, args.steps, w, progress=progress)
                settled = settling_step(res, tol)
                state = f"settled at k = {settled}" if settled is not None else "not settled"
                print(f"{stem}: N = {N:3d}: {state} (tol {tol:g}), fallbacks "
                      f"{int(res.diagnostics['fallback'].sum())}, {time.perf_counter() - t0:.1f} s")
            png = plot_comparison(results, args.out / f"cstr_{stem}.png", variables=[*START, "q"],
                                  bounds=BOUNDS, time_unit="min",
                                  title=f"CSTR, {form.name} with {label} ({args.plant} plant)")
            print(f"wrote {png}")
    finally:
        plant.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
