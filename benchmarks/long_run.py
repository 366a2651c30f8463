"""Benchmark: cost per step of long runs, 10k / 100k / 1M steps of the CSTR FMU, master vs FMPy, same run.

The master's storage must be O(1) per step, so its time per step at 1M steps stays within 1.1x of that at
10k (goal), and the master stays within 1.05x of FMPy's own stepping (`fmpy.simulate_fmu`, whose recorder
is O(1) per step) at every length. Like for like, as in benchmarks/plant_step.py: one extracted and
instantiated FMU each, reused (fmpy through `fmu_instance=`); the same CVode settings (BDF, rtol,
abstol = rtol, max_step = stop / 50, fmpy's cap); an output every `--step` min; constant input q; both
record all outputs. The master also times the plant and the controller per step and keeps those columns.
ConstantInput is an OpenLoop controller, so the master steps it a run of equal inputs per plant call
(`FMUPlant.advance_sampled`); the per-step loop a feedback controller gets is timed beside it.
Reported per length: seconds, microseconds per step, master / fmpy, and per-step growth against the first
length, in the process's CPU time (`time.process_time`: CVode and the FMU run in this process, and other
processes on a shared machine do not count) with the wall times beside. Lengths run in increasing order,
each once (the longest one takes minutes).

    python benchmarks/long_run.py [--lengths 10000,100000,1000000] [--step 0.01] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import fmpy
import numpy as np
from fmpy.fmi3 import FMU3Model

from cosim.master import ConstantInput, PerStep, run_closed_loop
from cosim.plants.fmu import FMUPlant
from fmus import build, cstr


def _lengths(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated step counts, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"step counts must be >= 1, got {text!r}")
    return sorted(values)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lengths", type=_lengths, default=[10_000, 100_000, 1_000_000], help="step counts")
    ap.add_argument("--step", type=float, default=0.01, help="sampling time [min]")
    ap.add_argument("--rtol", type=float, default=1e-6, help="CVode relative tolerance for both")
    ap.add_argument("--json", type=Path, help="write the numbers to this JSON file")
    args = ap.parse_args(argv)

    path = str(build.build_fmu(cstr.definition()))
    md = fmpy.read_model_description(path)
    inputs = {"q": 12.0}
    unzipdir = fmpy.extract(path)
    fmu = FMU3Model(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=md.modelExchange.modelIdentifier,
                    instanceName="fmpy")
    fmu.instantiate()
    rows = []
    try:
        for i, n in enumerate(args.lengths):
            stop = n * args.step
            if i:
                fmu.reset()  # simulate_fmu initializes the instance it is given and leaves it terminated
            c0, w0 = time.process_time(), time.perf_counter()
            ref = fmpy.simulate_fmu(unzipdir, fmu_instance=fmu, model_description=md, stop_time=stop,
                                    output_interval=args.step, relative_tolerance=args.rtol,
                                    start_values=inputs)
            t_fmpy, wall_fmpy = time.process_time() - c0, time.perf_counter() - w0
            with FMUPlant(path, rtol=args.rtol, atol=args.rtol, max_step=stop / 50) as plant:
                c0, w0 = time.process_time(), time.perf_counter()
                res = run_closed_loop(plant, ConstantInput(inputs), sample_time=args.step, n_steps=n)
                t_master, wall_master = time.process_time() - c0, time.perf_counter() - w0
                c0 = time.process_time()  # the same inputs through the per-step loop a feedback controller takes
                run_closed_loop(plant, PerStep(ConstantInput(inputs)), sample_time=args.step, n_steps=n)
                t_step = time.process_time() - c0
            difference = max(float(np.max(np.abs(res.output(name) - ref[name]))) for name in plant.output_names)
            rows.append({"steps": n, "fmpy_cpu_s": t_fmpy, "master_cpu_s": t_master, "fmpy_wall_s": wall_fmpy,
                         "master_wall_s": wall_master, "ratio_master_over_fmpy": t_master / t_fmpy,
                         "master_us_per_step": 1e6 * t_master / n, "fmpy_us_per_step": 1e6 * t_fmpy / n,
                         "per_step_loop_us_per_step": 1e6 * t_step / n, "ratio_per_step_loop_over_fmpy": t_step / t_fmpy,
                         "rows": len(ref), "max_abs_difference": difference})
            del ref, res
            r = rows[-1]
            r["master_growth"] = r["master_us_per_step"] / rows[0]["master_us_per_step"]
            r["fmpy_growth"] = r["fmpy_us_per_step"] / rows[0]["fmpy_us_per_step"]
            print(f"{n:>9} steps, CPU time: fmpy {t_fmpy:8.2f} s ({r['fmpy_us_per_step']:6.1f} us/step), master "
                  f"{t_master:8.2f} s ({r['master_us_per_step']:6.1f} us/step), master/fmpy "
                  f"{r['ratio_master_over_fmpy']:.3f} (goal <= 1.05), per-step growth master "
                  f"{r['master_growth']:.3f} (goal <= 1.1) fmpy {r['fmpy_growth']:.3f}; wall: fmpy "
                  f"{wall_fmpy:.2f} s, master {wall_master:.2f} s; outputs differ by {difference:.1e}; per-step loop "
                  f"{r['per_step_loop_us_per_step']:.1f} us/step ({r['ratio_per_step_loop_over_fmpy']:.2f} x fmpy)",
                  flush=True)
    finally:
        fmu.terminate()
        fmu.freeInstance()
        shutil.rmtree(unzipdir, ignore_errors=True)
    report = {"step": args.step, "rtol": args.rtol, "lengths": rows}
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
