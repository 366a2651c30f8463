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
    ekf, _ = run(tmp_path, "ekf", "--measure", "cB", "--measurement-noise", "0.005", "--estimator", "ekf")
    # the CSTR is linear in x for a given q, its bounds inactive: the MHE is the EKF (docs/estimation.md)
    assert summary["accumulated"] == pytest.approx(ekf["accumulated"], abs=1e-6)
