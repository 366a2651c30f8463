"""The master's open-loop path (OpenLoop controller on a SampledPlant: a run of equal inputs per plant call)
gives the per-step loop's run exactly: tables, streamed rows, terminations and failures with their rows."""
from __future__ import annotations

import csv

import numpy as np
import pytest

from cosim.disturbances import Realization
from cosim.errors import SimulationError
from cosim.master import ConstantInput, InputSequence, OpenLoop, PerStep, run_closed_loop
from cosim.plants.fmu import FMUPlant

INTERFACES = ["ModelExchange", "CoSimulation"]


def both(plant, controller, tmp_path, monkeypatch, **options):
    """(block run, per-step run, their CSV rows) of one controller on one plant, and the block calls each made."""
    assert isinstance(controller, OpenLoop) and not isinstance(PerStep(controller), OpenLoop)
    calls, sampled = [], plant.advance_sampled
    monkeypatch.setattr(plant, "advance_sampled", lambda times, out: (calls.append(len(times)), sampled(times, out)))
    runs, rows, counts = [], [], []
    for name, ctrl in (("blocks", controller), ("steps", PerStep(controller))):
        calls.clear()
        runs.append(run_closed_loop(plant, ctrl, out_dir=tmp_path / name, **options))
        rows.append(list(csv.reader(open(tmp_path / name / "result.csv"))))
        counts.append(list(calls))
    return runs, rows, counts


def assert_same(a, b) -> None:
    np.testing.assert_array_equal(a.time, b.time)
    np.testing.assert_array_equal(a.outputs, b.outputs)
    np.testing.assert_array_equal(a.inputs, b.inputs)
    np.testing.assert_array_equal(a.disturbances, b.disturbances)
    assert a.input_names == b.input_names and set(a.diagnostics) == set(b.diagnostics)
    assert a.manifest.get("status") == b.manifest.get("status")


def test_changing_inputs_and_input_disturbances_give_the_per_step_run_bit_for_bit(cstr_fmu_file, tmp_path,
                                                                                   monkeypatch):
    # input changes inside and across blocks (1024 steps), an additive input disturbance on q from step 1500
    table = [(0.0, {"q": 12.0}), (3.0, {"q": 11.0}), (10.25, {"q": 13.0}), (12.0, {"q": 12.5})]
    n = 2500
    w = np.zeros(n)
    w[1500:] = 0.2
    dist = Realization(n_steps=n, seed=None, inputs={"q": w}, additive_inputs=("q",))
    with FMUPlant(cstr_fmu_file) as plant:
        (blocks, steps), (rows_b, rows_s), calls = both(plant, InputSequence(table), tmp_path, monkeypatch,
                                                        sample_time=0.01, n_steps=n, disturbances=dist)
    assert calls == [[300, 725, 175, 300, 1000], []]  # a call per run of equal inputs; per step: none
    assert_same(blocks, steps)
    q = blocks.input("q")
    assert q[299] == 12.0 and q[300] == 11.0 and q[1024] == 11.0 and q[1025] == 13.0
    assert q[1199] == 13.0 and q[1499] == 12.5 and q[1500] == q[-1] == pytest.approx(12.7)
    assert len(rows_b) == len(rows_s) == 2 + n and rows_b[0] == rows_s[0]
    timing = {rows_b[0].index(c) for c in ("online_latency", "plant_time")}  # wall times differ run to run
    assert [[v for i, v in enumerate(r) if i not in timing] for r in rows_b] == \
        [[v for i, v in enumerate(r) if i not in timing] for r in rows_s]
    assert np.all(blocks.diagnostics["plant_time"] > 0) and np.all(blocks.diagnostics["applied_delay"] == 0)


@pytest.mark.parametrize("interface", INTERFACES)
def test_a_termination_request_keeps_the_same_rows(c3_fmus, tmp_path, monkeypatch, interface):
    with FMUPlant(c3_fmus["counter"], interface=interface) as plant:
        (blocks, steps), (rows_b, rows_s), calls = both(plant, ConstantInput({}), tmp_path, monkeypatch,
                                                        sample_time=0.5, n_steps=40)
    assert calls == [[40], []]
    assert_same(blocks, steps)
    assert blocks.manifest["status"] == "terminated" and blocks.manifest["terminated_at"] == 9.0
    assert blocks.n_steps == 18 and len(rows_b) == len(rows_s) == 1 + 19


@pytest.mark.parametrize("interface", INTERFACES)
def test_an_fmu_error_keeps_the_same_partial_result(c3_fmus, tmp_path, interface):
    partial = []
    for ctrl in (ConstantInput({}), PerStep(ConstantInput({}))):
        with FMUPlant(c3_fmus["counter"], interface=interface, start_values={"fail_at": 5}) as plant:
            with pytest.raises(SimulationError, match="fail_at reached") as e:
                run_closed_loop(plant, ctrl, sample_time=1.0, n_steps=10, out_dir=tmp_path / type(ctrl).__name__)
        partial.append(e.value.partial_result)
    assert_same(*partial)
    assert partial[0].n_steps == 4 and partial[0].manifest["status"] == "failed"
