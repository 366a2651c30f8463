"""Benchmark: the distillation FMU stepped 60 x 1 min by our master vs FMPy's own `simulate_fmu`, same run.

Both use FMPy's CVode with the same relative tolerance and abstol = rtol (fmpy's setting); the ratio
master / simulate_fmu is the figure of merit (goal <= 1.05). Also reports the master's per-step
overhead with a constant-input controller: wall time minus time inside the plant and controller.

    python benchmarks/plant_step.py [--repeat 7] [--rtol 1e-6] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import fmpy
import numpy as np

from cosim.master import ConstantInput, run_closed_loop
from cosim.plants.fmu import FMUPlant
from fmus import build, distillation


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7, help="timed repetitions of each (median reported)")
    ap.add_argument("--rtol", type=float, default=1e-6, help="CVode relative tolerance for both")
    ap.add_argument("--steps", type=int, default=60, help="number of 1-min steps")
    ap.add_argument("--json", type=Path, help="write the numbers to this JSON file")
    args = ap.parse_args(argv)

    path = str(build.build_fmu(distillation.definition()))
    ref = distillation.reference_steady_state()
    inputs = dict(zip(distillation.MANIPULATED, ref["u"]))
    inputs.update(F=1.41, zA=0.4, zB=0.2)
    stop = float(args.steps)
    md = fmpy.read_model_description(path)
    # fmpy caps the CVode step at (stop - start) / 50; give our plant the same cap for a like-for-like run
    max_step = stop / 50

    def run_fmpy() -> np.ndarray:
        r = fmpy.simulate_fmu(path, stop_time=stop, output_interval=1.0, relative_tolerance=args.rtol,
                              start_values=inputs, output=["col1.M[1]", "col2.xB[41]"], model_description=md)
        return np.array([r["col1.M[1]"][-1], r["col2.xB[41]"][-1]])

    plant = FMUPlant(path, rtol=args.rtol, atol=args.rtol, max_step=max_step)
    controller = ConstantInput(inputs)

    def run_master():
        res = run_closed_loop(plant, controller, sample_time=1.0, n_steps=args.steps)
        return res

    fmpy_times, master_times, overheads = [], [], []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        y_fmpy = run_fmpy()
        fmpy_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        res = run_master()
        wall = time.perf_counter() - t0
        master_times.append(wall)
        inside = float(np.sum(res.diagnostics["plant_time"]) + np.sum(res.diagnostics["controller_time"]))
        overheads.append((wall - inside) / args.steps)
    plant.close()
    y_master = np.array([res.output("col1.M[1]")[-1], res.output("col2.xB[41]")[-1]])
    t_fmpy, t_master = statistics.median(fmpy_times), statistics.median(master_times)
    report = {"steps": args.steps, "rtol": args.rtol, "repeat": args.repeat,
              "simulate_fmu_s": t_fmpy, "master_s": t_master, "ratio_master_over_fmpy": t_master / t_fmpy,
              "master_ms_per_step": 1e3 * t_master / args.steps,
              "master_overhead_us_per_step": 1e6 * statistics.median(overheads),
              "max_abs_difference_of_final_values": float(np.max(np.abs(y_master - y_fmpy)))}
    print(f"distillation FMU, {args.steps} x 1 min, rtol {args.rtol:g}, median of {args.repeat}")
    print(f"  fmpy.simulate_fmu : {t_fmpy:8.4f} s")
    print(f"  cosim master      : {t_master:8.4f} s  ({report['master_ms_per_step']:.2f} ms/step)")
    print(f"  ratio master/fmpy : {report['ratio_master_over_fmpy']:8.3f}  (goal <= 1.05)")
    print(f"  master overhead   : {report['master_overhead_us_per_step']:8.1f} us/step "
          f"(outside plant and controller)")
    print(f"  final values differ by {report['max_abs_difference_of_final_values']:.2e}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
