"""Benchmark: the distillation FMU stepped 60 x 1 min by our master vs FMPy's own `simulate_fmu`, same run.

Like for like (the figure of merit, goal master / simulate_fmu <= 1.05):
  - the same CVode settings: BDF, rtol, abstol = rtol (fmpy uses rtol * nominal; the nominals are 1 here,
    which is checked), max_step = stop / 50 (fmpy's cap), output interval 1 min, constant inputs;
  - the same work per run: initialize (our `reset`: fmi3Reset + initialization; fmpy: fmi3Reset + its
    initialization), integrate, and record every output at every sample (the master always records all
    outputs, so fmpy is given output=None, its default: all outputs);
  - the same setup outside the timing: both reuse one extracted, instantiated FMU (fmpy through
    `fmu_instance=`), so neither pays for unzipping, loading the library or fmi3Instantiate per run.
Also reported, for reference: fmpy recording only two outputs (the master still records all 251), and the
end-to-end times where both open the file each run (parse + validate the XML, extract, instantiate, free,
clean up: `FMUPlant(path)` + run + `close()` vs `simulate_fmu(path)`). The master's per-step overhead is
its wall time minus the time inside the plant (set_inputs + advance) and the controller.

    python benchmarks/plant_step.py [--repeat 7] [--rtol 1e-6] [--json FILE]
"""
from __future__ import annotations

import argparse
import ctypes
import json
import shutil
import statistics
import time
from pathlib import Path
from typing import Callable

import fmpy
import numpy as np
from fmpy.fmi3 import FMU3Model

from cosim.master import ConstantInput, run_closed_loop
from cosim.plants.fmu import FMUPlant
from fmus import build, distillation

CHECKED = ["col1.M[1]", "col2.xB[41]"]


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
    max_step = stop / 50  # fmpy caps the CVode step at (stop - start) / 50; the same cap for our plant
    common = dict(stop_time=stop, output_interval=1.0, relative_tolerance=args.rtol, start_values=inputs)

    unzipdir = fmpy.extract(path)
    fmu = FMU3Model(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=md.modelExchange.modelIdentifier,
                    instanceName="fmpy")
    fmu.instantiate()
    nominals = np.zeros(md.numberOfContinuousStates)
    fmu.getNominalsOfContinuousStates(nominals.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), nominals.size)
    if not np.all(nominals == 1.0):
        raise SystemExit("the state nominals are not all 1: fmpy's abstol (rtol * nominal) would differ from ours")
    first = [True]

    def run_fmpy(output: list[str] | None) -> np.ndarray:
        if not first[0]:
            fmu.reset()  # simulateME initializes the instance it is given; it ends terminated
        first[0] = False
        r = fmpy.simulate_fmu(unzipdir, fmu_instance=fmu, model_description=md, output=output, **common)
        return np.array([r[n][-1] for n in CHECKED])

    plant = FMUPlant(path, rtol=args.rtol, atol=args.rtol, max_step=max_step)
    controller = ConstantInput(inputs)
    overheads: list[float] = []

    def run_master() -> np.ndarray:
        t0 = time.perf_counter()
        res = run_closed_loop(plant, controller, sample_time=1.0, n_steps=args.steps)
        wall = time.perf_counter() - t0
        inside = float(np.sum(res.diagnostics["plant_time"]) + np.sum(res.diagnostics["online_latency"]))
        overheads.append((wall - inside) / args.steps)
        return np.array([res.output(n)[-1] for n in CHECKED])

    def open_and_run_master() -> np.ndarray:
        with FMUPlant(path, rtol=args.rtol, atol=args.rtol, max_step=max_step) as p:
            res = run_closed_loop(p, controller, sample_time=1.0, n_steps=args.steps)
        return np.array([res.output(n)[-1] for n in CHECKED])

    def open_and_run_fmpy() -> np.ndarray:
        r = fmpy.simulate_fmu(path, output=None, **common)
        return np.array([r[n][-1] for n in CHECKED])

    runs: dict[str, Callable[[], np.ndarray]] = {
        "master": run_master, "fmpy": lambda: run_fmpy(None), "fmpy_two_outputs": lambda: run_fmpy(CHECKED),
        "master_end_to_end": open_and_run_master, "fmpy_end_to_end": open_and_run_fmpy}
    times: dict[str, list[float]] = {name: [] for name in runs}
    finals: dict[str, np.ndarray] = {}
    try:
        for _ in range(args.repeat):  # interleaved, so drifts in machine load hit all alike
            for name, run in runs.items():
                t0 = time.perf_counter()
                finals[name] = run()
                times[name].append(time.perf_counter() - t0)
    finally:
        plant.close()
        fmu.terminate()
        fmu.freeInstance()
        shutil.rmtree(unzipdir, ignore_errors=True)
    t = {name: statistics.median(v) for name, v in times.items()}
    difference = max(float(np.max(np.abs(finals[name] - finals["fmpy"]))) for name in finals)
    report = {"steps": args.steps, "rtol": args.rtol, "repeat": args.repeat,
              "simulate_fmu_s": t["fmpy"], "master_s": t["master"],
              "ratio_master_over_fmpy": t["master"] / t["fmpy"],
              "simulate_fmu_two_outputs_s": t["fmpy_two_outputs"],
              "ratio_master_over_fmpy_two_outputs": t["master"] / t["fmpy_two_outputs"],
              "end_to_end_master_s": t["master_end_to_end"], "end_to_end_simulate_fmu_s": t["fmpy_end_to_end"],
              "ratio_end_to_end": t["master_end_to_end"] / t["fmpy_end_to_end"],
              "master_ms_per_step": 1e3 * t["master"] / args.steps,
              "master_overhead_us_per_step": 1e6 * statistics.median(overheads),
              "max_abs_difference_of_final_values": difference}
    n_out = len(plant.output_names)
    print(f"distillation FMU ({md.numberOfContinuousStates} states, {n_out} outputs), {args.steps} x 1 min, "
          f"rtol {args.rtol:g}, median of {args.repeat}")
    print("  one instance reused, init + integrate + record all outputs each run:")
    print(f"    fmpy.simulate_fmu : {t['fmpy']:8.4f} s")
    print(f"    cosim master      : {t['master']:8.4f} s  ({report['master_ms_per_step']:.2f} ms/step)")
    print(f"    ratio master/fmpy : {report['ratio_master_over_fmpy']:8.3f}  (goal <= 1.05)")
    print(f"  fmpy recording 2 outputs only: {t['fmpy_two_outputs']:8.4f} s, "
          f"ratio {report['ratio_master_over_fmpy_two_outputs']:.3f}")
    print(f"  end to end (open the file each run): master {t['master_end_to_end']:.4f} s, "
          f"fmpy {t['fmpy_end_to_end']:.4f} s, ratio {report['ratio_end_to_end']:.3f}")
    print(f"  master overhead   : {report['master_overhead_us_per_step']:8.1f} us/step "
          f"(outside plant and controller)")
    print(f"  final values differ by {difference:.2e}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
