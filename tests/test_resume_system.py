"""Resuming a run on a System (cosim.checkpoint): Gauss-Seidel and the strong coupling, whose connected inputs at a
communication point follow from the states there (System.set_state exchanges them so), resume to the unbroken run
bit for bit; a Jacobi master, whose connected inputs hold over a step values of the last point that get_state() does
not cover, is refused naming why."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cosim.errors import OptionError
from cosim.master import PIController, run_closed_loop
from cosim.plants.system import Connection, System
from tests.fmu_factory import coupled_me_fmu

ME = {"interface": "ModelExchange", "rtol": 1e-8, "atol": 1e-10}
H, STEPS, STOP = 0.2, 10, 4


class StopAt:
    """Ends the run by an error once `k` samples are done (after their checkpoint)."""

    def __init__(self, k: int) -> None:
        self.k = k

    def observe(self, k0, k1, tables) -> None:
        if k1 == self.k:
            raise RuntimeError(f"stopped after {k1} samples")

    def finish(self, result, error) -> None:
        pass


@pytest.fixture(scope="module")
def lag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return coupled_me_fmu("lag", tmp_path_factory.mktemp("resume-system"))


def lags(lag: Path, algorithm: str) -> System:
    """Three lags in a chain, a.y into b.u, b.y into c.u, each y = x + 0.5 u (direct feedthrough); a.u the system's
    input, c.x measured. b.u is a connected input feeding an output straight through: under Jacobi it is held
    over a step at a.y of the last communication point, which get_state() does not hold."""
    return System.from_fmus({"a": lag, "b": lag, "c": lag}, [Connection("a.y", "b.u"), Connection("b.y", "c.u")],
                            start_values={"a.d": 0.5, "b.d": 0.5, "c.d": 0.5, "a.x": 0.3, "b.k": 2.0},
                            plant_options=ME, algorithm=algorithm, step_size=H / 2)


def run(plant: System, **extra):
    pi = PIController("a.u", "c.x", setpoint=0.4, Kp=1.5, Ti=0.8, sample_time=H, u0=0.0)
    return run_closed_loop(plant, pi, sample_time=H, n_steps=STEPS, **extra)


@pytest.mark.parametrize("algorithm", ["strong", "gauss-seidel"])
def test_a_system_resumes_to_the_unbroken_run(lag, tmp_path, algorithm):
    """Stopped after sample 4 and resumed: the outputs (b.y and c.y at t_4 too, read through the feedthrough of the
    re-exchanged connected inputs), the inputs and the PI's errors equal the unbroken run's bit for bit."""
    with lags(lag, algorithm) as plant:
        assert plant.resume_refusal is None
        ref = run(plant)
        with pytest.raises(RuntimeError, match="stopped after 4"):
            run(plant, out_dir=tmp_path, resume=True, observers=[StopAt(STOP)])
        res = run(plant, out_dir=tmp_path, resume=True)
    assert res.manifest["resumed_at"] == [STOP]
    for name in ("time", "outputs", "inputs"):
        np.testing.assert_array_equal(getattr(ref, name), getattr(res, name), err_msg=name)
    np.testing.assert_array_equal(ref.diagnostics["error"], res.diagnostics["error"])
    assert np.ptp(ref.inputs[:, 0]) > 0.1  # the input moves: a loop, not a constant


def test_a_jacobi_system_is_refused_naming_why(lag, tmp_path):
    """Its b.u holds a.y of the last communication point over each step: resumed, row 4 and every later one would
    differ (c.y by 9e-3 at t_4, the states by up to 2e-4 after; measured with the refusal lifted)."""
    with lags(lag, "jacobi") as plant:
        with pytest.raises(OptionError, match="resume=True: the system's jacobi master holds each connected input "
                                              "over a communication step.*algorithm='gauss-seidel' or 'strong'"):
            run(plant, out_dir=tmp_path, resume=True)
    assert not (tmp_path / "result.npz").exists()
