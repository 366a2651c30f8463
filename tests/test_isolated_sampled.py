"""IsolatedPlant on the master's open-loop path: a run of equal inputs is one round trip to the worker
(`advance_sampled`), with the same rows as in-process stepping, and the rows before a termination kept."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cosim.master import ConstantInput, InputSequence, run_closed_loop
from cosim.plants import FMUPlant
from cosim.plants.base import SampledPlant
from cosim.plants.isolated import IsolatedPlant
from tests.fmu_factory import crash_cs_fmu


def test_open_loop_rows_are_those_of_in_process_stepping(cstr_fmu_file: Path) -> None:
    """2000 steps of an input sequence: bit for bit the in-process rows, with one worker call per run."""
    schedule = InputSequence([(0.0, {"q": 10.0}), (5.0, {"q": 14.0}), (10.0, {"q": 12.0}), (15.0, {"q": 9.0})])
    with FMUPlant(cstr_fmu_file) as local, IsolatedPlant(cstr_fmu_file) as isolated:
        assert isinstance(isolated, SampledPlant)
        ref = run_closed_loop(local, schedule, sample_time=0.01, n_steps=2000)
        res = run_closed_loop(isolated, schedule, sample_time=0.01, n_steps=2000)
        np.testing.assert_array_equal(res.outputs, ref.outputs)
        assert isolated.time == local.time == pytest.approx(20.0)
        np.testing.assert_array_equal(isolated.get_outputs(), local.get_outputs())


def test_a_termination_inside_a_run_keeps_the_rows_before_it(tmp_path: Path) -> None:
    """doStep from t >= stop_time = 1 asks to terminate: the worker's rows up to t = 1 come back, as in-process."""
    path = crash_cs_fmu(tmp_path, "faults")
    runs = []
    for plant_class in (FMUPlant, IsolatedPlant):
        with plant_class(path, start_values={"stop_time": 1.0}) as plant:
            res = run_closed_loop(plant, ConstantInput({"u": 2.0}), sample_time=0.25, n_steps=8)
        assert res.manifest["status"] == "terminated" and res.manifest["terminated_at"] == 1.0
        runs.append(res.outputs)
    np.testing.assert_array_equal(runs[1], runs[0])
    np.testing.assert_array_equal(runs[0][:, 0], [0.0, 0.5, 1.0, 1.5, 2.0])
