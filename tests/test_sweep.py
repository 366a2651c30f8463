"""Sweeps: serial and local-pool runs agree, finished cases are skipped, crashes fail only their case."""
from __future__ import annotations

import json

import pytest

from cosim.errors import OptionError
from cosim.sweep import Case, grid, run_sweep


def test_serial_and_pool_give_identical_results(tmp_path):
    cases = grid("tests.sweep_cases:noisy_sum", n=[3, 5], seed=[0, 1])
    serial = run_sweep(cases, tmp_path / "serial", workers=0)
    pool = run_sweep(cases, tmp_path / "pool", workers=2)
    assert [r["status"] for r in serial.values()] == ["completed"] * 4
    assert {k: v["result"]["value"] for k, v in serial.items()} == \
           {k: v["result"]["value"] for k, v in pool.items()}
    assert len({v["result"]["pid"] for v in pool.values()}) <= 2


def test_rerun_skips_finished_cases(tmp_path):
    cases = grid("tests.sweep_cases:noisy_sum", n=[3], seed=[0, 1, 2])
    first = run_sweep(cases[:2], tmp_path, workers=0)
    seen = []
    again = run_sweep(cases, tmp_path, workers=0, progress=lambda done, total, rec: seen.append(rec["case_id"]))
    assert seen == [cases[2].case_id]
    for cid, rec in first.items():
        assert again[cid] == rec


def test_a_crashing_case_fails_alone(tmp_path):
    cases = [Case("tests.sweep_cases:noisy_sum", {"n": 2, "seed": s}) for s in range(3)]
    cases.insert(1, Case("tests.sweep_cases:crash", {"n": 1, "seed": 0}))
    cases.append(Case("tests.sweep_cases:fail", {"n": 7, "seed": 0}))
    records = run_sweep(cases, tmp_path, workers=2)
    status = {c.function.split(":")[1] + str(c.config["seed"]): records[c.case_id]["status"] for c in cases}
    assert status == {"noisy_sum0": "completed", "crash0": "crashed", "noisy_sum1": "completed",
                      "noisy_sum2": "completed", "fail0": "failed"}
    crash = records[cases[1].case_id]
    assert "signal 11" in crash["error"]
    assert "case n=7 is invalid" in records[cases[-1].case_id]["error"]
    stored = json.loads((tmp_path / "cases" / f"{cases[1].case_id}.json").read_text())
    assert stored["status"] == "crashed"


@pytest.mark.parametrize("workers", [0, 2])
def test_a_failed_case_keeps_what_it_had_done(tmp_path, workers):
    cases = [Case("tests.sweep_cases:fail_midway", {"steps": 3}), Case("tests.sweep_cases:fail", {"n": 1, "seed": 0})]
    records = run_sweep(cases, tmp_path, workers=workers)
    midway, plain = (records[c.case_id] for c in cases)
    assert midway["status"] == "failed" and "after 3 steps" in midway["error"]
    assert midway["partial"] == {"steps_completed": 3, "values": [0, 1, 2]}
    assert "partial" not in plain
    stored = json.loads((tmp_path / "cases" / f"{cases[0].case_id}.json").read_text())
    assert stored["partial"]["steps_completed"] == 3


def test_bad_case_function_is_reported(tmp_path):
    with pytest.raises(OptionError, match="module:function"):
        from cosim.sweep import resolve
        resolve("no_colon")
    records = run_sweep([Case("tests.nonexistent:f", {})], tmp_path, workers=0)
    assert "cannot import module 'tests.nonexistent'" in next(iter(records.values()))["error"]


def test_dask_local_cluster_gives_the_serial_numbers(tmp_path):
    distributed = pytest.importorskip("dask.distributed", reason="the dask extra is not installed")
    cases = grid("tests.sweep_cases:noisy_sum", n=[4], seed=[0, 1, 2, 3])
    serial = run_sweep(cases, tmp_path / "serial", workers=0)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        on_dask = run_sweep(cases, tmp_path / "dask", dask=client)
    assert {k: v["result"]["value"] for k, v in serial.items()} == \
           {k: v["result"]["value"] for k, v in on_dask.items()}
