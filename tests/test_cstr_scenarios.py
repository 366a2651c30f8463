"""The CSTR scripts end to end on the FMU plant: the main job's files and numbers, the figures, the noise.

Short runs only (the main job at its default N = 100 for 5 steps; the figures at N = 10 and 5); the full
studies are the Tables 1-2 tests in test_controllers_cstr.py.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from controllers import cstr as C
from controllers.mpc import DESCENT_TOL
from cosim.pytest_plugin import assert_descent

from cosim.results import Result
from scenarios import cstr_closed_loop, cstr_figures
from scenarios.cstr_common import K, accumulated_cost, noise


def test_closed_loop_main_writes_its_files(tmp_path, capsys):
    assert cstr_closed_loop.main(["--steps", "5", "--out", str(tmp_path)]) == 0
    for name in ("result.csv", "result.npz", "manifest.json", "summary.json", "closed_loop.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    res = Result.from_npz(tmp_path / "result.npz")
    assert res.n_steps == 5 and res.manifest["status"] == "completed"
    assert np.isfinite(res.outputs).all() and np.isfinite(res.inputs).all()
    assert np.isfinite(res.diagnostics["V"]).all() and np.isfinite(res.diagnostics["descent_margin"][1:]).all()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["last_k"] == 4 and summary["paper"] is None
    assert summary["accumulated"] == pytest.approx(accumulated_cost(res, 4), rel=1e-12)  # from the stored plant data
    assert res.manifest["controller_settings"]["formulation"] == "eMPC-sc 0.99"  # the script's default delta
    assert_descent(res, tol=DESCENT_TOL, Ltr=C.Ltr, delta=0.99)
    assert summary["descent_ok"] and summary["fallbacks"] == 0
    out = capsys.readouterr().out
    assert out.count("Solve_Succeeded") == 5 and "sum_(k=0..4)" in out


def test_figures_main_writes_both_pngs(tmp_path):
    assert cstr_figures.main(["--out", str(tmp_path), "--horizons", "10", "5", "--steps", "4"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cstr_fig1_nominal.png", "cstr_fig2_noise.png"]


def test_longer_noise_repeats_shorter_noise():
    table2, short, long = noise(3), noise(3, 40), noise(3, 70)
    assert (table2.n_steps, short.n_steps, long.n_steps) == (K + 1, 40, 70)
    for name in table2.states:
        np.testing.assert_array_equal(short.states[name][:K + 1], table2.states[name])
        np.testing.assert_array_equal(long.states[name][:40], short.states[name])
        assert 0.005 < np.std(long.states[name][K + 1:]) < 0.02  # the paper's w_k, std 0.01
