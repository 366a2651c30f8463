"""`cosim run cstr_closed_loop` from its sensors (scenarios.sensing, issue 29 item 3): `--measure`,
`--measurement-noise`, `--estimator`; bad input refused with exit 2 and one line naming the option before any solve;
the default (the full state) the same numbers as the loop built without the new options; the measurement noise v_k
continued past the table's 10 steps without touching a draw of w_k.
"""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from controllers import cstr as C
from controllers import formulations as F
from controllers.mpc import MPC
from cosim.cli import main as cosim
from cosim.results import Result, load_result
from scenarios import cstr_closed_loop
from scenarios.cstr_common import CSTR
from scenarios.study import noise

SHORT = ["--steps", "3", "--N", "10", "--quiet"]


def run(tmp_path, name: str, *options: str) -> tuple[dict, Result]:
    """The scenario's main with `options` into tmp_path/name: its summary.json and its result."""
    out = tmp_path / name
    assert cstr_closed_loop.main([*SHORT, "--out", str(out), *options]) == 0
    return json.loads((out / "summary.json").read_text()), load_result(out)


def test_cstr_from_cb_with_an_ekf_runs_close_to_the_full_state_loop(tmp_path):
    full, _ = run(tmp_path, "full")
    of, result = run(tmp_path, "of", "--measure", "cB", "--measurement-noise", "0.005", "--estimator", "ekf")
    header = (tmp_path / "of" / "result.csv").read_text().splitlines()[0].split(",")
    assert {"xhat:cA", "xhat:cB", "v:cB"} <= set(header) and "v:cA" not in header
    v = result.disturbances[:, result.disturbance_names.index("v:cB")]
    assert 0 < np.abs(v).max() < 5 * 0.005  # drawn, with the sigma asked for
    assert np.abs(result.diagnostics["xhat:cA"] - result.output("cA")[:3]).max() < 0.05
    # the EKF's prior is the true x_0: the loops differ by the noise on cB only (measured 0.16 % over 3 steps, N = 10)
    assert of["accumulated"] == pytest.approx(full["accumulated"], rel=0.01)
    assert of["accumulated"] != full["accumulated"]


def test_the_default_is_the_loop_without_sensing(tmp_path):
    """No new option: the same controller, plant and noise as the script built them before (state noise of seed 0,
    12 steps: past the table's 10, where the noise is continued)."""
    summary, result = run(tmp_path, "default", "--noise", "--steps", "12")
    assert not any(k.startswith(("xhat:", "v:")) for k in (*result.diagnostics, *result.disturbance_names))
    loop = CSTR.run(CSTR.make_plant("fmu"), MPC(C.problem(N=10), F.stabilizing(0.99)), 12, CSTR.noise(0, 12))
    assert summary["accumulated"] == CSTR.accumulated_cost(loop)
    np.testing.assert_array_equal(result.inputs, loop.inputs)


@pytest.mark.parametrize("options, words", [
    (["--measure", "cA", "--estimator", "ekf"], ["--measure cA", "not observable", "cannot see cB"]),
    (["--measure", "cX", "--estimator", "ekf"], ["--measure", "'cX'", "valid: cA, cB"]),
    (["--measure", "cb", "--estimator", "ekf"], ["--measure", "did you mean 'cB'?"]),
    (["--measure", "cB", "--estimator", "ekf", "--measurement-noise", "-1"], ["--measurement-noise", ">= 0"]),
    (["--measure", "cB", "--estimator", "ekf", "--measurement-noise", "cA=0.01"],
     ["--measurement-noise", "not measured"]),
    (["--measure", "cB", "--measurement-noise", "0.005"], ["--measure cB", "--estimator"]),
    (["--measure", "cB", "--estimator", "mhe", "--estimator-horizon", "5"], ["--estimator-horizon 5", "1..3"]),
    (["--measure", "cB", "--estimator", "mhe", "--estimator-elements", "4"], ["--estimator-elements 4", "ekf"]),
    (["--measure", "cB", "--estimator", "ekf", "--estimator-elements", "0"], ["--estimator-elements 0", ">= 1"]),
])
def test_bad_sensing_exits_2_with_one_line_before_any_solve(tmp_path, capsys, options, words):
    out = tmp_path / "bad"
    assert cosim(["run", "cstr_closed_loop", *SHORT, "--out", str(out), *options]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cosim run: error: "), captured.err
    assert all(w in lines[0] for w in words), lines[0]
    assert "k " not in captured.out and not (out / "result.csv").exists()  # nothing ran


def test_measurement_noise_past_the_table_leaves_the_state_noise_as_it_was():
    with_v = dataclasses.replace(CSTR.disturbances, measurements={"cB": 0.005})
    for seed in (0, 3):
        w, wv = CSTR.noise(seed, 25), noise(with_v, CSTR.K + 1, 25, CSTR.h, seed)
        for name in w.states:
            np.testing.assert_array_equal(wv.states[name], w.states[name])
        short = noise(with_v, CSTR.K + 1, 15, CSTR.h, seed)
        assert wv.measurements["cB"].shape == (25,)
        np.testing.assert_array_equal(short.measurements["cB"], wv.measurements["cB"][:15])
        np.testing.assert_array_equal(wv.measurements["cB"][:10], with_v.realize(10, CSTR.h, seed).measurements["cB"])
        assert 0.002 < np.std(wv.measurements["cB"][10:]) < 0.01
        assert not np.isin(wv.measurements["cB"][10:], np.concatenate(list(w.states.values()))).any()


@pytest.mark.parametrize("estimator", ["mhe", "as-mhe"])
def test_the_mhe_window_defaults_to_the_run_when_it_is_shorter(tmp_path, estimator):
    summary, result = run(tmp_path, estimator, "--measure", "cB", "--measurement-noise", "0.005",
                          "--estimator", estimator)
    manifest = json.loads((tmp_path / estimator / "manifest.json").read_text())
    assert manifest["controller_settings"]["estimator"]["N_e"] == 3
    # the advanced-step MHE's first window is prepared before the plant starts: no NLP solve online, even at k = 0
    expected = "sensitivity update" if estimator == "as-mhe" else "Solve_Succeeded"
    assert set(result.diagnostics["est_status"]) == {expected}
    ekf, _ = run(tmp_path, "ekf", "--measure", "cB", "--measurement-noise", "0.005", "--estimator", "ekf")
    # the CSTR is linear in x for a given q, its bounds inactive: the MHE is the EKF (docs/estimation.md)
    assert summary["accumulated"] == pytest.approx(ekf["accumulated"], abs=1e-6)


def test_the_ekf_elements_enter_a_case_identity_only_when_not_one():
    """Cases run before `--estimator-elements` existed keep their identities; 4 elements are a case of their own."""
    from scenarios.sensing import Sensing
    one, four = (Sensing(("cB",), {"cB": 0.005}, "ekf", 10, e) for e in (1, 4))
    assert one.config(7) == {"sensors": ["cB"], "noise": {"cB": 0.005}, "estimator": "ekf", "window": 10, "seed": 7}
    assert four.config(7) == {**one.config(7), "elements": 4}
    assert Sensing.from_config(four.config(7)) == four and Sensing.from_config(one.config(7)) == one
    assert four.label.endswith("EKF (4 elements per sample)")


TRACKING_N2_FULL_STATE = -22.4547  # Table 4's Tracking row (nominal) at N = 2 from the full state, measured
TRAIN_FAST = ["--table4", "--cases", "Tracking", "--conditions", "nominal", "--N", "2", "--workers", "0", "--quiet"]


def test_a_table4_row_runs_from_the_installed_sensors_and_is_read_back_on_a_rerun(tmp_path, distillation_fmu,
                                                                                   monkeypatch):
    """Tracking at N = 2 from the train's 15 installed sensors through the EKF, against the full-state row."""
    from scenarios import distillation_study as S
    from scenarios import distillation_table4 as T4
    sensing = ["--measure", "installed", "--measurement-noise", "0.001", "--estimator", "ekf"]
    assert T4.main([*TRAIN_FAST, "--out", str(tmp_path / "of"), "--json", str(tmp_path / "of.json"), *sensing]) == 0
    of = json.loads((tmp_path / "of.json").read_text())
    assert of["settings"]["sensing"]["sensors"] == list(S.SENSORS)
    record = json.loads(next((tmp_path / "of" / "cases").glob("*.json")).read_text())
    assert record["config"]["sensing"] == {"sensors": list(S.SENSORS), "noise": dict.fromkeys(S.SENSORS, 0.001),
                                           "estimator": "ekf", "window": 10, "seed": 7}
    est = record["result"]["estimation"]
    # the prior is the true x_0 (P0 = Q = 1e-6): measured 0.0034 (compositions), 0.0086 kmol (holdups) over 10 steps
    assert est["rmse_max_composition"] < 0.01 and est["rmse_max_holdup"] < 0.02
    assert len(record["result"]["est_time"]) == S.K + 1
    # the full-state row at N = 2 (the same command without the sensing options) costs -22.4547; from the sensors
    # measured -22.4580 (0.015 %)
    assert of["table4"]["nominal"]["Tracking"] == pytest.approx(TRACKING_N2_FULL_STATE, rel=0.005)
    monkeypatch.setattr(S, "case", lambda *a, **k: pytest.fail("a finished row ran again"))
    assert T4.main([*TRAIN_FAST, "--out", str(tmp_path / "of"), *sensing]) == 0


@pytest.mark.parametrize("options, words", [
    (["--measure", "xD1_A,xD2_B,xB2_C", "--estimator", "ekf"], ["not observable", "cannot see col1.M[1]"]),
    (["--measure", "xd1_a", "--estimator", "ekf"], ["--measure", "did you mean 'xD1_A'?"]),
    (["--measure", "installed"], ["--measure installed", "not the full state", "--estimator"]),
    (["--measure", "installed", "--estimator", "mhe", "--estimator-horizon", "11"], ["--estimator-horizon 11"]),
])
def test_bad_sensing_of_the_train_exits_2_with_one_line_before_any_solve(tmp_path, capsys, distillation_fmu,
                                                                         options, words):
    out = tmp_path / "bad"
    assert cosim(["run", "distillation_table4", *TRAIN_FAST, "--out", str(out), *options]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and all(w in lines[0] for w in words), lines
    assert not (out / "cases").exists()  # nothing ran


def test_the_third_party_fmu_runs_from_one_output_through_its_imported_model(gemseo_fmus, tmp_path):
    """MassSpringSubSystem1 from x1 alone (sigma 1 mm), the EKF on the model imported from the FMU."""
    from scenarios import third_party_fmu as scenario
    fmu = gemseo_fmus["MassSpringSubSystem1"]
    parser = __import__("argparse").ArgumentParser()
    scenario.add_options(parser, ())
    args = parser.parse_args(["--measure", "x1", "--measurement-noise", "0.001", "--estimator", "ekf"])
    result, _ = scenario.run(fmu, "fmu", steps=30, out_dir=tmp_path, sensing_args=args)
    assert result.manifest["sensors"] == ["x1"] and "v:x1" in result.disturbance_names
    v1 = result.output("v1")
    xhat_v1 = next(v for k, v in result.diagnostics.items() if k.startswith("xhat:") and k.endswith("v1"))
    assert np.abs(xhat_v1 - v1[:30])[5:].max() < 0.05  # the speed, never measured, estimated from x1
    assert result.output("x1")[-1] == pytest.approx(scenario.SETPOINT, abs=5e-3)  # measured 0.50008
    assert cosim(["run", "third_party_fmu", "--fmu", str(fmu), "--steps", "2", "--out", str(tmp_path / "bad"),
                  "--measure", "x", "--estimator", "ekf"]) == 2
