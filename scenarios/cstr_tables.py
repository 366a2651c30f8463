"""CSTR study, Griffith, Zavala & Biegler (2017), Sec. 6.1: Tables 1 and 2 beside the paper's values.

Table 2: sum_{k=0}^{9} (Lec(x_k, u_k) - Lss) from the plant's data, nominal and with additive state
noise w_k ~ N(0, 0.01^2) (one seeded realization for every case). Table 1: the predicted
sum_i (Lec(z_i, v_i) - Lss) of the eMPC-sc NLP solved at k = 4 of the nominal run (docs/results/cstr.md).
--plant collocation reproduces the paper's own plant (Sec. 5); the default FMU plant is the true ODE.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from controllers import cstr as C
from cosim.plants.base import Plant
from cosim.plants.collocation import CollocationPlant
from cosim.progress import progress_bar
from scenarios import study
from scenarios.cstr_common import K, accumulated_cost, make_plant, noise, run

TABLE1_STEP = 4       # Table 1: the 5th NLP, x0 counted as step 1


def run_tables(plant: Plant, seed: int, N: int = C.N, quiet: bool = False, timing: str = "ideal") -> dict:
    """Every Table 2 case nominal and uncertain, and Table 1 from the nominal eMPC-sc runs.

    Returns {"table1": {delta: v}, "table2": {"nominal": {case: v}, "uncertain": {case: v}},
    "timing": {...}, "results": {"nominal": {case: Result}, "uncertain": {...}}} with the paper's keys.
    One progress bar over the closed loops on stderr (cosim.progress; off with `quiet` or $COSIM_QUIET).
    `timing`: study.TIMINGS, how the loops account for computation time ("ideal": the paper's tables).
    """
    cases = dict(zip(study.CONDITIONS, (None, noise(seed))))
    out: dict = {"table1": {}, "table2": {c: {} for c in cases}, "timing": {},
                 "results": {c: {} for c in cases}}
    forms = C.table2_formulations()
    kind = "collocation" if isinstance(plant, CollocationPlant) else "fmu"  # what the advanced-step prediction follows
    bar = progress_bar(len(forms) * len(cases), "loops", quiet)
    for form in forms:
        ctrl, loop = study.timed(C.problem(N=N), form, timing, plant=kind)
        for case, w in cases.items():
            bar.set_description(f"{form.name} ({case})")
            res = run(plant, ctrl, K + 1, w, **loop)
            bar.update(1)
            out["results"][case][form.name] = res
            out["table2"][case][form.name] = accumulated_cost(res)
            d = res.diagnostics
            if not d["success"].all():
                bar.write(f"warning: {form.name} ({case}): fallback at k = {np.flatnonzero(~d['success'])}",
                          file=sys.stderr)
            if case == "nominal":
                out["timing"][form.name] = {"cold_ms": 1e3 * d["solve_time"][0],
                                            "warm_ms_mean": 1e3 * float(np.mean(d["solve_time"][1:])),
                                            "warm_iterations_mean": float(np.mean(d["iterations"][1:]))}
                if form.delta is not None:
                    out["table1"][f"{form.delta:g}"] = float(d["Lec_pred"][TABLE1_STEP] - N * C.LSS)
    bar.close()
    return out


def print_tables(tables: dict) -> None:
    """The paper's layout: value printed in the paper, ours, and the difference (ours - paper)."""
    table1 = [(f"delta {delta}", [(study.CSTR_TABLE1[float(delta)], ours)]) for delta, ours in tables["table1"].items()]
    print(study.paper_table("Table 1: predicted sum_i (Lec(z_i, v_i) - Lss) of the NLP at k = 4, N = 100",
                            ["predicted"], table1))
    table2 = [(case, [(paper[j], tables["table2"][c].get(case)) for j, c in enumerate(study.CONDITIONS)])
              for case, paper in study.CSTR_TABLE2.items()]
    print("\n" + study.paper_table("Table 2: sum_{k=0}^{9} (Lec(x_k, u_k) - Lss), N = 100", study.CONDITIONS,
                                   table2))


def main(argv: list[str] | None = None) -> int:
    """Run both tables on the chosen plant, print them, optionally write JSON; exit code 0."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", choices=study.PLANTS, default="fmu",
                        help="fmu: our CSTR FMU (CVODE); collocation: the paper's Radau plant")
    parser.add_argument("--seed", type=int, default=0, help="seed of the noise realization (default 0)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the tables as JSON to FILE")
    parser.add_argument("--timing", choices=study.TIMINGS, default="ideal",
                        help="computation time in the loop (docs/advanced_step.md): ideal (the paper's tables), "
                        "delayed (each input after its measured solve time), advanced-step (AdvancedStepMPC)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    args = parser.parse_args(argv)
    plant = make_plant(args.plant)
    t0 = time.perf_counter()
    try:
        tables = run_tables(plant, args.seed, quiet=args.quiet, timing=args.timing)
    finally:
        plant.close()
    print_tables(tables)
    print(f"\nplant {args.plant}, seed {args.seed}, timing {args.timing}, wall time {time.perf_counter() - t0:.1f} s")
    if args.json is not None:
        args.json.write_text(json.dumps({k: tables[k] for k in ("table1", "table2")}, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
