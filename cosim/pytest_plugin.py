"""pytest plugin (entry point `pytest11`): fixtures for FMU plants and closed loops, and co-sim assertions.

Users write `def test_x(fmu_plant, closed_loop): ...` and check results with `assert_descent`,
`assert_constraints` and `assert_matches_golden`; `pytest --update-golden` (re)writes golden files.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import pytest

from cosim.results import Result

__all__ = ["assert_constraints", "assert_descent", "assert_matches_golden"]


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("empc-cosim")
    group.addoption("--update-golden", action="store_true", default=False,
                    help="write golden trajectory files instead of comparing against them")


_UPDATE_GOLDEN = False


def pytest_configure(config: pytest.Config) -> None:
    global _UPDATE_GOLDEN
    _UPDATE_GOLDEN = bool(config.getoption("--update-golden", default=False))


@pytest.fixture
def fmu_plant() -> Callable[..., Any]:
    """Factory: `fmu_plant(path, **options)` opens an FMUPlant that is closed after the test."""
    from cosim.plants.fmu import FMUPlant
    opened = []

    def make(path: str | Path, **options: Any) -> FMUPlant:
        plant = FMUPlant(path, **options)
        opened.append(plant)
        return plant

    yield make
    for plant in opened:
        plant.close()


@pytest.fixture
def closed_loop(tmp_path: Path) -> Callable[..., Result]:
    """Factory: `closed_loop(plant, controller, sample_time=, n_steps=, ...)` runs the master, files in tmp."""
    from cosim.master import run_closed_loop
    count = 0

    def run(plant: Any, controller: Any, **options: Any) -> Result:
        nonlocal count
        count += 1
        options.setdefault("out_dir", tmp_path / f"run{count}")
        return run_closed_loop(plant, controller, **options)

    return run


@pytest.fixture(scope="session")
def cstr_fmu() -> Path:
    """Path of the paper's CSTR FMU, built on first use and cached by model digest (fmus.build)."""
    from fmus import build, cstr
    return build.build_fmu(cstr.definition())


@pytest.fixture(scope="session")
def distillation_fmu() -> Path:
    """Path of the two-column distillation train FMU (246 states), built once and cached by digest."""
    from fmus import build, distillation
    return build.build_fmu(distillation.definition())


def assert_descent(result: Result, tol: float = 1e-6, start: int = 1) -> None:
    """Check eMPC-sc's certificate V_k - V_{k-1} + delta Ltr(x_{k-1}, u_{k-1}) - S_k <= tol for k >= start.

    Reads the controller's `descent_margin` diagnostic (the left-hand side) recorded by the master.
    """
    margin = result.diagnostics.get("descent_margin")
    if margin is None:
        raise AssertionError("the result has no 'descent_margin' diagnostic: was the controller eMPC-sc?")
    bad = [(k, float(m)) for k, m in enumerate(margin) if k >= start and not (m <= tol)]
    if bad:
        k, m = bad[0]
        raise AssertionError(f"descent certificate violated at {len(bad)} step(s); first at k={k} "
                             f"(t={result.time[k]:g}): margin {m:.3e} > {tol:g}")


def assert_constraints(result: Result, bounds: Mapping[str, tuple[float, float]], tol: float = 0.0) -> None:
    """Check every named output or applied input stays within [lo - tol, hi + tol] on the plant data."""
    for name, (lo, hi) in bounds.items():
        values = result.output(name) if name in result.output_names else result.input(name)
        low, high = values < lo - tol, values > hi + tol
        if low.any() or high.any():
            k = int(np.argmax(low | high))
            raise AssertionError(f"'{name}' leaves [{lo:g}, {hi:g}] (tol {tol:g}) at {int((low | high).sum())} "
                                 f"sample(s); first at t={result.time[k]:g}: {values[k]:.6g}")


def assert_matches_golden(result: Result, path: str | Path, rtol: float = 1e-6, atol: float = 1e-9) -> None:
    """Compare time, outputs and inputs with a golden NPZ file (written instead under --update-golden).

    The message names the variable, time and size of the largest deviation.
    """
    path = Path(path)
    if _UPDATE_GOLDEN:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, time=result.time, outputs=result.outputs, inputs=result.inputs,
                 output_names=np.array(result.output_names, dtype=str),
                 input_names=np.array(result.input_names, dtype=str))
        return
    if not path.exists():
        raise AssertionError(f"golden file {path} does not exist; create it with pytest --update-golden")
    with np.load(path) as golden:
        if not np.array_equal(golden["time"], result.time):
            raise AssertionError(f"time grid differs from golden file {path}: {len(golden['time'])} vs "
                                 f"{len(result.time)} samples")
        for kind, names, actual in (("output", result.output_names, result.outputs),
                                    ("input", result.input_names, result.inputs)):
            gold_names = tuple(str(n) for n in golden[f"{kind}_names"])
            if gold_names != names:
                raise AssertionError(f"{kind} names differ from golden file {path}: {gold_names} vs {names}")
            expected = golden[f"{kind}s"]
            excess = np.abs(actual - expected) - (atol + rtol * np.abs(expected))
            if (excess > 0).any():
                k, j = np.unravel_index(np.argmax(excess), excess.shape)
                raise AssertionError(f"{kind} '{names[j]}' deviates from golden file {path} at t="
                                     f"{result.time[k]:g}: {actual[k, j]:.10g} vs {expected[k, j]:.10g} "
                                     f"(rtol {rtol:g}, atol {atol:g}); {int((excess > 0).sum())} value(s) off")
