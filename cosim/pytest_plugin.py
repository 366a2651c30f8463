"""pytest plugin (entry point `pytest11`): fixtures for FMU plants and closed loops, and co-sim assertions.

Users write `def test_x(fmu_plant, closed_loop): ...` and check results with `assert_descent`,
`assert_constraints` and `assert_matches_golden`; `pytest --update-golden` (re)writes golden files.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pytest

from cosim.results import Result

__all__ = ["assert_constraints", "assert_descent", "assert_matches_golden"]


def pytest_addoption(parser: pytest.Parser) -> None:
    """pytest hook: adds `--update-golden`, which makes `assert_matches_golden` write its file instead."""
    group = parser.getgroup("empc-cosim")
    group.addoption("--update-golden", action="store_true", default=False,
                    help="write golden trajectory files instead of comparing against them")


_UPDATE_GOLDEN = False


def pytest_configure(config: pytest.Config) -> None:
    """pytest hook: reads `--update-golden` once per session."""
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


def assert_descent(result: Result, tol: float = 1e-6, start: int = 1, *, controller: Any = None,
                   Ltr: Callable[[Any, Any], Any] | None = None, delta: float | None = None,
                   states: Sequence[str] | None = None, inputs: Sequence[str] | None = None,
                   agree: float = 1e-8) -> None:
    """Check eMPC-sc's certificate (10)+(11g), V_k - V_{k-1} <= -delta Ltr(x_{k-1}, u_{k-1}) + S_k (+ tol), k >= start.

    Independent of the OCP: V_k = sum_{i<N} Ltr(z_i^k, v_i^k) (10) is recomputed from the recorded predictions
    (`result.predictions["pred_x"]`, `["pred_u"]`) with Ltr evaluated here, and Ltr(x_{k-1}, u_{k-1}) from the
    recorded measured states (outputs `states`) and the controller's inputs (applied `inputs` less any additive
    input disturbance). The controller's own `V` and `descent_margin` diagnostics must agree with the
    recomputation within `agree` (relative to max(1, |V|)), and each prediction must start at the measurement.
    Give `controller` (an `controllers.mpc.MPC`: its formulation's delta, its OCP's Ltr, its measurement and
    input names) or `Ltr(x, u)` (a casadi- or numpy-evaluable stage cost) with `delta`, and `states`, `inputs`
    when the result's outputs and inputs are not exactly the predicted states and inputs. `S_k` is read from the
    `S` diagnostic (checked >= 0). Steps whose solve failed (diagnostic `success` False) are not certified.
    """
    import casadi as ca
    if controller is not None:
        Ltr = Ltr or controller.ocp.Ltr
        delta = controller.formulation.delta if delta is None else delta
        states = states or tuple(controller.measurement_names)
        inputs = inputs or tuple(controller.input_names)
    if Ltr is None or delta is None:
        raise TypeError("assert_descent needs controller=, or Ltr= and delta=, to recompute the certificate")
    d, p = result.diagnostics, result.predictions
    missing = [key for key, where in (("pred_x", p), ("pred_u", p), ("V", d), ("S", d), ("descent_margin", d))
               if key not in where]
    if missing:
        raise AssertionError(f"the result lacks {', '.join(missing)}: was the controller eMPC-sc (controllers.mpc.MPC)?")
    pred_x, pred_u = p["pred_x"], p["pred_u"]
    nx, nu = pred_x.shape[-1], pred_u.shape[-1]
    states = tuple(states or result.output_names)
    inputs = tuple(inputs or result.input_names)
    if len(states) != nx or len(inputs) != nu:
        raise TypeError(f"assert_descent: {len(states)} states, {len(inputs)} inputs named for predictions of "
                        f"{nx} states and {nu} inputs; pass states= and inputs=")
    x_sym, u_sym = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    stage = ca.Function("Ltr", [x_sym, u_sym], [Ltr(x_sym, u_sym)])

    def ltr(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.asarray(stage.map(len(x))(x.T, u.T)).ravel()

    x_meas = np.column_stack([result.output(n) for n in states])[: result.n_steps]
    u_ctrl = np.column_stack([result.input(n) - (result.disturbances[:, result.disturbance_names.index(f"d:{n}")]
                                                 if f"d:{n}" in result.disturbance_names else 0.0)
                              for n in inputs])
    V = np.array([ltr(xk[:-1], uk).sum() for xk, uk in zip(pred_x, pred_u)])
    ok = d["success"].astype(bool) if "success" in d else np.ones(result.n_steps, bool)
    S, margin_rec = d["S"], d["descent_margin"]
    for k in range(result.n_steps):
        scale = max(1.0, abs(V[k]))
        if not ok[k]:
            continue
        if np.max(np.abs(pred_x[k][0] - x_meas[k])) > agree * max(1.0, np.max(np.abs(x_meas[k]))):
            raise AssertionError(f"the prediction at k={k} starts at {pred_x[k][0]}, not at the measured state "
                                 f"{x_meas[k]}")
        if not abs(d["V"][k] - V[k]) <= agree * scale:
            raise AssertionError(f"the controller's V at k={k} is {d['V'][k]:.10g}; recomputed from its "
                                 f"predictions (10): {V[k]:.10g}")
        if k < max(start, 1) or not ok[k - 1]:
            continue
        if not S[k] >= -agree:
            raise AssertionError(f"the slack S of (11g) at k={k} is negative: {S[k]:.3e}")
        margin = V[k] - V[k - 1] + delta * float(ltr(x_meas[k - 1:k], u_ctrl[k - 1:k])[0]) - S[k]
        if not abs(margin_rec[k] - margin) <= agree * scale:
            raise AssertionError(f"the controller's descent_margin at k={k} is {margin_rec[k]:.6e}; recomputed "
                                 f"from the predictions, measured states and applied inputs: {margin:.6e}")
        if not margin <= tol:
            raise AssertionError(f"descent certificate violated at k={k} (t={result.time[k]:g}): "
                                 f"V_k - V_k-1 + delta Ltr(x_k-1, u_k-1) - S_k = {margin:.3e} > {tol:g}")


def assert_constraints(result: Result, bounds: Mapping[str, tuple[float, float]], tol: float = 0.0) -> None:
    """Check every named output or applied input stays within [lo - tol, hi + tol] on the plant data."""
    for name, (lo, hi) in bounds.items():
        values = result.output(name) if name in result.output_names else result.input(name)
        low, high = values < lo - tol, values > hi + tol
        if low.any() or high.any():
            k = int(np.argmax(low | high))
            raise AssertionError(f"'{name}' leaves [{lo:g}, {hi:g}] (tol {tol:g}) at {int((low | high).sum())} "
                                 f"sample(s); first at t={result.time[k]:g}: {values[k]:.6g}")


def assert_matches_golden(result: Result, path: str | Path, rtol: float = 1e-6, atol: float = 1e-9, *,
                          diagnostics: Sequence[str] = (), scalars: Mapping[str, float] | None = None) -> None:
    """Compare time, outputs, inputs, the named per-step `diagnostics` (e.g. "V", "objective") and `scalars`
    (e.g. an accumulated cost) with a golden NPZ file, within atol + rtol |golden|; under --update-golden the
    file is written instead. The message names the variable, time and size of the largest deviation.
    """
    path = Path(path)
    scalars = dict(scalars or {})
    if _UPDATE_GOLDEN:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, time=result.time, outputs=result.outputs, inputs=result.inputs,
                 output_names=np.array(result.output_names, dtype=str),
                 input_names=np.array(result.input_names, dtype=str),
                 **{f"diag:{k}": np.asarray(result.diagnostics[k], dtype=float) for k in diagnostics},
                 **{f"scalar:{k}": np.float64(v) for k, v in scalars.items()})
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
            _compare(path, kind, names, result.time, actual, golden[f"{kind}s"], rtol, atol)
        for key, actual in [*((k, result.diagnostics[k]) for k in diagnostics), *scalars.items()]:
            tag = f"diag:{key}" if key in diagnostics else f"scalar:{key}"
            if tag not in golden.files:
                raise AssertionError(f"golden file {path} has no {tag!r}; rewrite it with pytest --update-golden")
            actual = np.asarray(actual, dtype=float).reshape(-1, 1)
            _compare(path, "diagnostic" if key in diagnostics else "scalar", (key,),
                     result.time if key in diagnostics else None, actual,
                     np.asarray(golden[tag], dtype=float).reshape(-1, 1), rtol, atol)


def _compare(path: Path, kind: str, names: Sequence[str], time: np.ndarray | None, actual: np.ndarray,
             expected: np.ndarray, rtol: float, atol: float) -> None:
    """Raise naming the largest deviation of `actual` from `expected` beyond atol + rtol |expected| (nan == nan)."""
    if actual.shape != expected.shape:
        raise AssertionError(f"{kind} {list(names)}: shape {actual.shape} vs {expected.shape} in golden file {path}")
    both_nan = np.isnan(actual) & np.isnan(expected)
    excess = np.where(both_nan, -1.0, np.abs(actual - expected) - (atol + rtol * np.abs(expected)))
    excess = np.where(np.isnan(excess), np.inf, excess)
    if (excess > 0).any():
        k, j = np.unravel_index(np.argmax(excess), excess.shape)
        where = "" if time is None else f" at t={time[k]:g}"
        raise AssertionError(f"{kind} '{names[j]}' deviates from golden file {path}{where}: "
                             f"{actual[k, j]:.10g} vs {expected[k, j]:.10g} (rtol {rtol:g}, atol {atol:g}); "
                             f"{int((excess > 0).sum())} value(s) off")
