"""The wall time of one resumable run's checkpoint (cosim.checkpoint.RunCheckpoints.observe) after K finished
samples, K = 100 and 10,000: the CSTR's eMPC-sc 0.99 rows and controller state (a real 3-sample run on the FMU),
replicated to K rows. A checkpoint whose cost grows with K makes a 20,000-sample run quadratic.

    python3 benchmarks/checkpoint_cost.py [--rows 100,10000] [--repeat 20] [--json F]

Prints (and writes) the median and max seconds per checkpoint at each K, and the size of the files written.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from controllers import cstr as C
from controllers import formulations as F
from controllers.mpc import MPC
from cosim.checkpoint import RunCheckpoints
from cosim.master import run_closed_loop
from cosim.plants.fmu import FMUPlant
from cosim.record import RunTables
from scenarios import cstr_common as CC

TEMPLATE_STEPS = 3


class Capture:
    """An observer keeping the run's tables (to copy its rows)."""

    tables: RunTables | None = None

    def observe(self, k0: int, k1: int, tables: RunTables) -> None:
        self.tables = tables

    def finish(self, result, error) -> None:
        pass


class NoTiming:
    """The ideal timing part's state: none."""

    @staticmethod
    def checkpoint() -> dict:
        return {}


def replicated(template: RunTables, rows: int) -> RunTables:
    """Tables of `rows` finished samples, each a copy of one of the template's (cyclically)."""
    disturbances = {n: np.resize(np.asarray(c[:TEMPLATE_STEPS], dtype=float), rows)
                    for n, c in zip(template.disturbance_names, template.disturbance_columns)}
    tables = RunTables(rows, template.output_names, template.input_names, disturbances, tuple(template.timing),
                       template.deadline_met is not None, {})
    for k in range(rows):
        j = k % TEMPLATE_STEPS
        tables.time[k], tables.outputs[k], tables.inputs[k] = float(k), template.outputs[j], template.inputs[j]
        for key, column in template.timing.items():
            tables.timing[key][k] = column[j]
        tables.add_diagnostics({key: column[j] for key, column in template.diagnostics.items()}, k)
        tables.add_diagnostics({key: values[j] for key, values in template.predictions.items()}, k)
    return tables


def per_checkpoint(tables: RunTables, rows: int, repeat: int, plant, controller, folder: Path) -> dict:
    """Seconds of each of `repeat` checkpoints after rows, rows + 1, ... finished samples (one untimed before)."""
    names = {"output_names": list(tables.output_names), "input_names": list(tables.input_names),
             "disturbance_names": list(tables.disturbance_names)}
    observer = RunCheckpoints(folder, plant, controller, NoTiming(), {"identity": {}, "manifest": {}, **names,
                                                                      "csv_keys": None})
    k = rows - repeat - 1
    tables.done = tables.measured = k
    observer.observe(k - 1, k, tables)
    times = []
    for _ in range(repeat):
        tables.done = tables.measured = k + 1
        t0 = time.perf_counter()
        observer.observe(k, k + 1, tables)
        times.append(time.perf_counter() - t0)
        k += 1
    size = sum(p.stat().st_size for p in folder.iterdir() if p.is_file())
    observer.finish(None, None)
    return {"median_s": statistics.median(times), "max_s": max(times), "bytes_on_disk": size}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", default="100,10000")
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--json")
    args = parser.parse_args(argv)
    from fmus import build, cstr
    with tempfile.TemporaryDirectory() as tmp:
        plant = FMUPlant(build.build_fmu(cstr.definition(), Path(tmp) / "fmu"))
        controller, capture = MPC(C.problem(), F.stabilizing(0.99)), Capture()
        run_closed_loop(plant, controller, sample_time=C.H, n_steps=TEMPLATE_STEPS, disturbances=CC.noise(0),
                        start_values=CC.START, observers=[capture])
        figures: dict[int, dict] = {}
        for rows in (int(r) for r in args.rows.split(",")):
            tables = replicated(capture.tables, rows + args.repeat + 1)
            folder = Path(tmp) / f"rows-{len(figures)}-{rows}"
            folder.mkdir()
            figures[rows] = per_checkpoint(tables, rows + args.repeat + 1, args.repeat, plant, controller, folder)
            print(f"K = {rows:>6}: median {1e3 * figures[rows]['median_s']:8.2f} ms, max "
                  f"{1e3 * figures[rows]['max_s']:8.2f} ms per checkpoint, {figures[rows]['bytes_on_disk']} bytes")
        plant.close()
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
