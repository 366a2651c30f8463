"""Benchmark: candidate sensor sets of the distillation train, the rank test against the Kalman filter's std.

For each set, at the steady state of the controller's model: the states the rank test (observability.
unobservable_states) cannot see, and per kind (compositions, holdups) the largest steady-state Kalman posterior std
(observability.kalman_std) with Q = R = 1e-6 per state and sensor, the benchmark's tuning (docs/estimation.md,
Observability: the table there is this script's output).

    python benchmarks/train_sensors.py [--json F]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from controllers import distillation as D
from controllers.estimators.observability import kalman_std, unobservable_states
from fmus import distillation as dist
from scenarios.distillation_study import ESTIMATOR_Q, SENSORS

PURITIES = ("xD1_A", "xD2_B", "xB2_C")
DRUMS = tuple(dist.state_name(c, "M", i) for c in dist.COLUMNS for i in (1, dist.NT))


def trays(stages: tuple[int, ...]) -> tuple[str, ...]:
    """xA and xB on these stages of each column."""
    return tuple(dist.state_name(c, q, i) for c in dist.COLUMNS for i in stages for q in ("xA", "xB"))


CANDIDATES = {
    "the 3 purities": PURITIES,
    "purities, col1.holdup, col2.holdup": PURITIES + ("col1.holdup", "col2.holdup"),
    "purities, the 4 drum levels": PURITIES + DRUMS,
    "those, trays 10 and 30 (SENSORS)": SENSORS,
    "those, trays 10, 21, 30": PURITIES + DRUMS + trays((10, 21, 30)),
    "those, trays 5, 15, 25, 35": PURITIES + DRUMS + trays((5, 15, 25, 35)),
}


def grade(sensors: tuple[str, ...]) -> dict:
    """The rank test's hidden states and the largest Kalman std per kind (with its state), for one set."""
    pb = D.problem(N=2)
    names = pb.model.state_names
    t0 = time.perf_counter()
    hidden = unobservable_states(pb.model, sensors, pb.x_ss, pb.u_ss, pb.p)
    out: dict = {"n": len(sensors), "rank_test_hidden": hidden}
    if not hidden:
        std = kalman_std(pb, sensors, np.eye(len(names)) * ESTIMATOR_Q, np.eye(len(sensors)) * ESTIMATOR_Q)
        for kind, mask in (("composition", [".x" in n for n in names]), ("holdup", [".M" in n for n in names])):
            i = int(np.flatnonzero(mask)[np.argmax(std[mask])])
            out[f"std_max_{kind}"], out[f"std_max_{kind}_state"] = float(std[i]), names[i]
    out["seconds"] = time.perf_counter() - t0
    return out


def main(argv: list[str] | None = None) -> dict:
    """Grade every candidate set, print one line each, optionally write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the grades as JSON to FILE")
    args = parser.parse_args(argv)
    out = {name: grade(tuple(sensors)) for name, sensors in CANDIDATES.items()}
    for name, g in out.items():
        seen = (f"cannot see {', '.join(g['rank_test_hidden'])}" if g["rank_test_hidden"] else
                f"std max {g['std_max_composition']:.2e} ({g['std_max_composition_state']}), "
                f"{g['std_max_holdup']:.2e} kmol ({g['std_max_holdup_state']})")
        print(f"{name:38s} n={g['n']:2d}  {seen}  [{g['seconds']:.1f} s]")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    return out


if __name__ == "__main__":
    main()
