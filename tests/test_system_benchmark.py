"""benchmarks/system_step.py at a small size: our Jacobi run equals fmpy.ssp's and libcosim's (when installed)
on the same SSP within 1e-9, and the JSON has the fields the issue names."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from benchmarks import system_step


def test_system_benchmark_agrees_with_its_peers(tmp_path: Path) -> None:
    out = tmp_path / "system.json"
    result = system_step.main(["--steps", "200", "--repeat", "1", "--parallel", "--json", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    assert result["steps"] == 200 and result["components"] == 2
    assert set(result["us_per_step"]) == {"ours", "libcosim", "fmpy_ssp"}
    assert result["max_abs_diff"]["fmpy_ssp"] < 1e-9
    assert result["reference"]["max_abs_diff"]["bare_fmpy"] < 1e-9
    assert result["reference"]["max_abs_diff"]["ours_gauss_seidel"] > 1e-6  # another algorithm, another result
    assert result["reference"]["max_abs_diff"]["ours_parallel"] == 0.0       # the same algorithm, at once
    if importlib.util.find_spec("libcosimpy") is None:
        assert result["max_abs_diff"]["libcosim"] is None
        pytest.skip("libcosimpy is not installed (pip install libcosimpy): compared with fmpy.ssp only")
    assert result["max_abs_diff"]["libcosim"] < 1e-9


def test_slow_case_steps_in_parallel_to_the_same_numbers() -> None:
    result = system_step.main(["--case", "slow", "--steps", "20", "--repeat", "1"])
    assert result["max_abs_diff"] == {"parallel": 0.0} and set(result["us_per_step"]) == {"serial", "parallel"}
    assert result["us_per_step"]["serial"] > 50   # a slow doStep (20000 RK4 steps): about 0.25 ms each here
