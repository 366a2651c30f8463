"""Soak test: many plant steps and many FMU open/close cycles must not grow memory or leave folders behind.

Phases (the CSTR FMU, FMI 3.0 Model Exchange):
  1. steps: 10,000 sampling steps through the master (10 runs of 1,000 with a reset between them) under a
     PI controller, so the input changes at every step and CVODE is re-initialized every step;
  2. cycles: 2,000 x (FMUPlant(path): check, extract, load, instantiate, initialize; one advance; close());
  3. big cycles: 100 x the same with the 246-state distillation FMU, whose CVODE dense matrix (0.5 MB) makes
     any per-plant leak of solver memory visible (fmpy's CVodeSolver leaked it; FMUPlant frees it).
Reported: the resident set size (from /proc/self/statm) after a warm-up and after each phase, the growth in
MB (goal < 50 MB in total), and the FMU folders left in the temp directory (goal 0; FMUPlant extracts each
FMU once per plant and removes the folder on close). The temp directory is a fresh one of this run, so
folders of other processes are not counted.

    python benchmarks/soak.py [--steps 10000] [--cycles 2000] [--big-cycles 100] [--json FILE]
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from cosim.master import PIController, run_closed_loop
from cosim.plants.fmu import FMUPlant
from fmus import build, cstr, distillation

PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_mb() -> float:
    """Resident set size of this process in MB (Linux /proc/self/statm: pages)."""
    gc.collect()
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE / 2**20


def open_close_cycles(path, n: int) -> float:
    """Open, step once and close the FMU at `path` n times; returns the wall time [s]."""
    t0 = time.perf_counter()
    for _ in range(n):
        plant = FMUPlant(path)
        plant.advance(0.5)
        plant.close()
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10_000, help="plant steps through the master (multiple of 1000)")
    ap.add_argument("--cycles", type=int, default=2_000, help="FMUPlant open/close cycles")
    ap.add_argument("--big-cycles", type=int, default=100, help="open/close cycles of the distillation FMU")
    ap.add_argument("--json", type=Path, help="write the numbers to this JSON file")
    args = ap.parse_args(argv)
    if not sys.platform.startswith("linux"):
        raise SystemExit("soak.py reads /proc/self/statm: Linux only")

    path = build.build_fmu(cstr.definition())
    big = build.build_fmu(distillation.definition())
    temp = Path(tempfile.mkdtemp(prefix="empc-soak-"))
    tempfile.tempdir = str(temp)  # FMUPlant's mkdtemp lands here; leftovers are then ours to count
    controller = PIController(input="q", measurement="cB", setpoint=0.5, Kp=2.0, Ti=5.0, sample_time=0.5,
                              u0=0.8, u_min=0.0, u_max=5.0)
    runs = max(1, args.steps // 1000)

    def steps(plant: FMUPlant, n: int) -> None:
        res = run_closed_loop(plant, controller, sample_time=0.5, n_steps=n)
        assert res.inputs.shape == (n, 1)

    try:
        # warm-up: one-time allocations (imports, caches, first library load) before the baseline
        with FMUPlant(path) as plant:
            steps(plant, 200)
        for _ in range(20):
            FMUPlant(path).close()
        for _ in range(3):
            FMUPlant(big).close()
        base = rss_mb()

        t0 = time.perf_counter()
        with FMUPlant(path) as plant:
            for _ in range(runs):
                steps(plant, args.steps // runs)
        t_steps = time.perf_counter() - t0
        after_steps = rss_mb()

        t_cycles = open_close_cycles(path, args.cycles)
        after_cycles = rss_mb()
        t_big = open_close_cycles(big, args.big_cycles)
        after_big = rss_mb()
        leftovers = sorted(p.name for p in temp.iterdir())
    finally:
        tempfile.tempdir = None
        shutil.rmtree(temp, ignore_errors=True)

    report = {"steps": runs * (args.steps // runs), "cycles": args.cycles, "big_cycles": args.big_cycles,
              "rss_base_mb": base, "rss_after_steps_mb": after_steps, "rss_after_cycles_mb": after_cycles,
              "rss_after_big_cycles_mb": after_big, "growth_steps_mb": after_steps - base,
              "growth_cycles_mb": after_cycles - after_steps, "growth_big_cycles_mb": after_big - after_cycles,
              "growth_total_mb": after_big - base, "leftover_folders": len(leftovers),
              "steps_s": t_steps, "cycles_s": t_cycles, "big_cycles_s": t_big}
    print(f"soak: CSTR FMU, {report['steps']} master steps and {args.cycles} open/close cycles; "
          f"{args.big_cycles} distillation open/close cycles")
    print(f"  RSS after warm-up   : {base:8.1f} MB")
    print(f"  after the steps     : {after_steps:8.1f} MB  (+{report['growth_steps_mb']:.1f} MB, "
          f"{t_steps:.1f} s, {1e6 * t_steps / max(report['steps'], 1):.0f} us/step)")
    print(f"  after the cycles    : {after_cycles:8.1f} MB  (+{report['growth_cycles_mb']:.1f} MB, "
          f"{t_cycles:.1f} s, {1e3 * t_cycles / max(args.cycles, 1):.1f} ms/cycle)")
    print(f"  after the big cycles: {after_big:8.1f} MB  (+{report['growth_big_cycles_mb']:.1f} MB, "
          f"{t_big:.1f} s, {1e3 * t_big / max(args.big_cycles, 1):.1f} ms/cycle)")
    print(f"  growth in total     : {report['growth_total_mb']:8.1f} MB  (goal < 50 MB)")
    print(f"  leftover folders    : {len(leftovers):8d}     (goal 0){': ' + ', '.join(leftovers[:5]) if leftovers else ''}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
