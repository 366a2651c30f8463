"""Eight CSTR closed loops swept serially, on the local pool and on Dask: bit-identical numbers."""
from __future__ import annotations

import pytest

from cosim.sweep import grid, run_sweep

CASES = grid("scenarios.cstr_sweep:case", formulation=["sc"], delta=[0.99, 0.1], N=[15, 25], seed=[None, 3])


def _numbers(records):
    return {cid: (r["result"]["accumulated_cost"], tuple(r["result"]["q"])) for cid, r in records.items()}


def test_serial_pool_and_dask_sweeps_agree(tmp_path):
    assert len(CASES) == 8
    serial = run_sweep(CASES, tmp_path / "serial", workers=0)
    assert all(r["status"] == "completed" for r in serial.values()), serial
    pool = run_sweep(CASES, tmp_path / "pool", workers=2)
    assert _numbers(pool) == _numbers(serial)
    distributed = pytest.importorskip("dask.distributed", reason="the dask extra is not installed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        on_dask = run_sweep(CASES, tmp_path / "dask", dask=client)
    assert _numbers(on_dask) == _numbers(serial)
    # the noisy cases really differ from the nominal ones (the seed travels with the case)
    costs = {(c.config["delta"], c.config["N"], c.config["seed"]): serial[c.case_id]["result"]["accumulated_cost"]
             for c in CASES}
    assert costs[(0.99, 25, None)] != costs[(0.99, 25, 3)]
