"""Benchmark: the CSTR FMU stepped in a worker process (IsolatedPlant, `cosim simulate`'s default) against the same
FMU in this process (FMUPlant, `--in-process`), the same run, interleaved.

Two loops of K samples of 1 min under a constant input: the open-loop path (`ConstantInput`: the master hands a
run of equal inputs to one `advance_sampled` call, one worker round trip per run) and the per-sample loop a
feedback controller takes (`PerStep(ConstantInput)`: a round trip per sample). Reported per loop: the median wall
time of each plant over the repetitions, isolated / in-process, the largest output difference, the load average.

    python benchmarks/isolated_step.py [--steps 20000] [--repeat 5] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np

from cosim.master import ConstantInput, PerStep, run_closed_loop
from cosim.plants.fmu import FMUPlant
from cosim.plants.isolated import IsolatedPlant
from fmus import build, cstr

INPUT = {"q": 14.0}  # [L/min] inside the CSTR's bounds 10 ... 20


def timed(plant, controller, steps: int) -> tuple[float, np.ndarray]:
    """Wall time of one run of `steps` samples on `plant` and its outputs."""
    t0 = time.perf_counter()
    res = run_closed_loop(plant, controller, sample_time=1.0, n_steps=steps)
    return time.perf_counter() - t0, np.column_stack([res.output(n) for n in plant.output_names])


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000, help="samples of 1 min per run (default 20000)")
    ap.add_argument("--repeat", type=int, default=5, help="interleaved repetitions (median reported)")
    ap.add_argument("--json", type=Path, help="write the numbers to this JSON file")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.repeat < 1:
        ap.error(f"--steps {args.steps} and --repeat {args.repeat} must be >= 1")
    path = build.build_fmu(cstr.definition())
    loops = {"open_loop": ConstantInput(INPUT), "per_sample": PerStep(ConstantInput(INPUT))}
    report: dict = {"steps": args.steps, "repeat": args.repeat, "loadavg_start": list(os.getloadavg())}
    with FMUPlant(path) as inside, IsolatedPlant(path) as worker:
        for name, controller in loops.items():
            times: dict[str, list[float]] = {"in_process": [], "isolated": []}
            outputs = {}
            for _ in range(args.repeat):  # interleaved: a drift in the machine's load hits both alike
                for label, plant in (("in_process", inside), ("isolated", worker)):
                    wall, outputs[label] = timed(plant, controller, args.steps)
                    times[label].append(wall)
            med = {k: statistics.median(v) for k, v in times.items()}
            report[name] = {"in_process_s": med["in_process"], "isolated_s": med["isolated"],
                            "ratio_isolated_over_in_process": med["isolated"] / med["in_process"],
                            "max_abs_diff": float(np.max(np.abs(outputs["isolated"] - outputs["in_process"]))),
                            "runs_s": times}
    report["loadavg_end"] = list(os.getloadavg())
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    print(json.dumps({k: v for k, v in report.items()}, indent=1))
    return report


if __name__ == "__main__":
    main()
