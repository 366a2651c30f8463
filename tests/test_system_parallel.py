"""System(parallel=True): Jacobi with the components stepped at once on a thread pool gives the numbers of the
serial Jacobi bit for bit, names a failing component as the serial one does, and is refused with another
algorithm."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from cosim.errors import OptionError, SimulationError
from cosim.plants.system import Connection, System
from tests.fmu_factory import cs_system_fmu

H = 1e-3
CONNECTIONS = [Connection("a.x", "b.u", factor=-0.5), Connection("b.x", "a.u", factor=0.5)]


@pytest.fixture(scope="module")
def slow(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The Van der Pol FMU whose doStep makes 20000 RK4 steps (about 1 ms)."""
    return cs_system_fmu("vdp_slow", tmp_path_factory.mktemp("slow"))


def run(fmu: Path, parallel: bool, steps: int = 40, **options: object) -> tuple[np.ndarray, float]:
    rows = []
    with System.from_fmus({"a": fmu, "b": fmu}, CONNECTIONS, start_values={"b.v0": -1.0}, step_size=H,
                          parallel=parallel, **options) as system:
        t0 = time.perf_counter()
        for k in range(1, steps + 1):
            system.advance(k * H)
            rows.append(system.get_outputs())
        return np.array(rows), time.perf_counter() - t0


def test_parallel_jacobi_equals_the_serial_one_bit_for_bit(slow: Path) -> None:
    serial, serial_s = run(slow, False)
    parallel, parallel_s = run(slow, True)
    np.testing.assert_array_equal(parallel, serial)
    assert np.ptp(serial[:, 0]) > 1e-3 and np.ptp(serial[:, 2]) > 1e-3   # both components moved
    multirate, _ = run(slow, True, steps=20, step_sizes={"b": 2 * H})
    np.testing.assert_array_equal(multirate, run(slow, False, steps=20, step_sizes={"b": 2 * H})[0])
    print(f"40 steps of two 20000-substep doSteps: serial {serial_s:.3f} s, parallel {parallel_s:.3f} s")


def test_a_failing_component_is_named_and_other_algorithms_refuse(slow: Path) -> None:
    """b's outputs overflow in its first step (mu = 1e300): the error names b, after a's step has finished."""
    with System.from_fmus({"a": slow, "b": slow}, CONNECTIONS, start_values={"b.mu": 1e300}, step_size=H,
                          parallel=True) as system:
        with pytest.raises(SimulationError, match=r"component 'b' \(advance at t=0\): vdp_slow.fmu: non-finite "
                                                  r"output\(s\)"):
            system.advance(H)
        assert system.components["a"].time == H   # a stepped, b did not complete
    with pytest.raises(OptionError, match=r"parallel=True .* only algorithm='jacobi' does \(got algorithm="
                                          r"'gauss-seidel'\)"):
        System.from_fmus({"a": slow, "b": slow}, CONNECTIONS, step_size=H, parallel=True, algorithm="gauss-seidel")
