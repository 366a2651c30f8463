"""Benchmark: 8 CSTR closed loops (N = 100) swept serially and on 2 local worker processes, same run.

Reports both wall times and the speed-up (goal >= 1.6x on 2 cores) and checks the numbers are identical.
It also measures the machine's own ceiling in the same run: a pure CPU loop once alone and `workers` times
at once in spawned processes; on a VM whose vCPUs share a host this is often far below `workers`.

    python benchmarks/sweep_speedup.py [--workers 2] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import tempfile
import time
from pathlib import Path

from cosim.sweep import grid, run_sweep


def _spin(n: int) -> float:
    """Wall time of a pure-Python loop of n additions (CPU only, no memory traffic)."""
    t0, acc = time.perf_counter(), 0
    for i in range(n):
        acc += i
    return time.perf_counter() - t0


def machine_ceiling(workers: int, n: int = 20_000_000) -> float:
    """Throughput of `workers` concurrent CPU loops relative to one: the best speed-up this machine allows now."""
    alone = _spin(n)
    with mp.get_context("spawn").Pool(workers) as pool:
        together = max(pool.map(_spin, [n] * workers))
    return workers * alone / together


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--steps", type=int, default=10, help="closed-loop steps per case (Table 2 uses 10)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    cases = grid("scenarios.cstr_sweep:case", formulation=["sc"], delta=[0.99, 0.7, 0.3, 0.01],
                 seed=[None, 0], steps=[args.steps])
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        serial = run_sweep(cases, Path(tmp) / "serial", workers=0)
        t_serial = time.perf_counter() - t0
        t0 = time.perf_counter()
        pool = run_sweep(cases, Path(tmp) / "pool", workers=args.workers)
        t_pool = time.perf_counter() - t0
    same = all(serial[c]["result"] == pool[c]["result"] for c in serial)
    ceiling = machine_ceiling(args.workers)
    report = {"cases": len(cases), "steps": args.steps, "workers": args.workers, "serial_s": t_serial, "pool_s": t_pool,
              "speedup": t_serial / t_pool, "machine_ceiling": ceiling, "identical": same}
    print(f"{len(cases)} CSTR closed loops (N=100, {args.steps} steps): serial {t_serial:.1f} s, {args.workers} workers "
          f"{t_pool:.1f} s, speed-up {report['speedup']:.2f}x (goal >= 1.6x); this machine's ceiling now: "
          f"{ceiling:.2f}x for {args.workers} CPU loops; identical numbers: {same}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
