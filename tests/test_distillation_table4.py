"""The Table 4 scenario on a short horizon (N = 3): per-case records, the JSON layout, resume, bad case names.

Same FMU plant, formulations, noise realization and accumulated cost as the N = 25 study (docs/results), where
one row takes minutes; here a row takes seconds, so the default suite checks the machinery for real.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from controllers import distillation as D
from cosim.errors import OptionError
from scenarios import distillation_table4 as T4

N_FAST = 3


@pytest.fixture(scope="module")
def tracking_run(tmp_path_factory, distillation_fmu):
    out = tmp_path_factory.mktemp("table4")
    table = T4.run_table4(["Tracking"], out, seed=7, mapping="literal", max_cpu_time=120.0, N=N_FAST, quiet=True)
    return out, table


def test_a_row_runs_both_conditions_and_is_stored(tracking_run):
    out, table = tracking_run
    for condition in T4.CONDITIONS:
        record = json.loads((out / condition / "Tracking.json").read_text())
        assert record["all_success"] and len(record["stage_costs"]) == T4.K + 1
        assert record["cost"] == pytest.approx(sum(record["stage_costs"]), abs=1e-12)
        assert table["table4"][condition]["Tracking"] == record["cost"]
        assert record["settings"]["N"] == N_FAST
        assert record["settings"]["nlp_scaling_method"] == "none"  # Tracking / eMPC-reg: our settings
        assert record["settings"]["ipopt_extra"] == {"neg_curv_test_tol": 1e-11}
        u = np.array([record["u"][n] for n in ("D1", "D2", "B2", "VB1", "VB2")])
        assert np.all(u >= 0)  # hard D, B >= 0 and VB >= 0 of the applied inputs
    nominal, uncertain = (table["cases"][c]["Tracking"] for c in T4.CONDITIONS)
    assert nominal["u"] != uncertain["u"]  # the feed noise reaches the plant and the controller reacts
    assert nominal["settings"]["seed"] is None and uncertain["settings"]["seed"] == 7


def test_a_rerun_reads_finished_cases_back(tracking_run, monkeypatch):
    out, table = tracking_run

    def must_not_run(*args, **kwargs):
        raise AssertionError("a finished case was run again")

    monkeypatch.setattr(T4, "run_case", must_not_run)
    again = T4.run_table4(["Tracking"], out, seed=7, mapping="literal", max_cpu_time=120.0, N=N_FAST, quiet=True)
    assert again["table4"] == table["table4"]


def test_report_runs_nothing_and_names_cases_of_other_settings(tracking_run, tmp_path, monkeypatch, capsys):
    out, table = tracking_run
    monkeypatch.setattr(T4, "run_case", lambda *a, **k: (_ for _ in ()).throw(AssertionError("a case ran")))
    same = T4.run_table4(None, out, seed=7, mapping="literal", max_cpu_time=120.0, N=N_FAST, report_only=True)
    assert same["table4"] == table["table4"] and same["stale"] == {c: {} for c in T4.CONDITIONS}  # only Tracking
    other = T4.run_table4(None, out, seed=7, mapping="literal", max_cpu_time=60.0, N=N_FAST, report_only=True)
    assert other["table4"] == table["table4"]
    assert other["stale"]["nominal"] == {"Tracking": {"max_cpu_time": [120.0, 60.0]}}
    assert T4.main(["--table4", "--report", "--N", str(N_FAST), "--out", str(out), "--max-cpu-time", "60"]) == 0
    assert "note: Tracking (uncertain) was computed with max_cpu_time 120.0 (now 60.0)" in capsys.readouterr().err


def test_the_blas_thread_count_is_recorded_and_other_counts_are_noted(tracking_run, monkeypatch):
    out, table = tracking_run
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    assert {table["cases"][c]["Tracking"]["casadi_openblas_threads"] for c in T4.CONDITIONS} == {1}
    assert T4.blas_thread_notes(table["cases"]) == []
    old = {c: {"Tracking": {k: v for k, v in table["cases"][c]["Tracking"].items()
                            if k != "casadi_openblas_threads"}} for c in T4.CONDITIONS}
    old["nominal"]["Tracking"]["casadi_openblas_threads"] = 2
    assert T4.blas_thread_notes(old) == [
        "note: Tracking (nominal) ran with casadi's OpenBLAS at 2 threads (now 1); OPENBLAS_NUM_THREADS reproduces its path",
        "note: Tracking (uncertain) ran with casadi's OpenBLAS at an unrecorded thread count (before the pin: one "
        "per core) (now 1); OPENBLAS_NUM_THREADS reproduces its path"]


def test_unknown_case_names_and_plant_kinds_are_refused_with_the_valid_ones(tmp_path):

    with pytest.raises(SystemExit, match="unknown case.*valid: Tracking"):
        T4.run_table4(["eMPC-sc 0.42"], tmp_path, seed=7, mapping="literal", max_cpu_time=1.0, N=N_FAST)
    with pytest.raises(OptionError, match="plant kind 'euler'; valid: fmu, collocation"):
        T4.run_table4(["Tracking"], tmp_path, seed=7, mapping="literal", max_cpu_time=1.0, N=N_FAST,
                      plant_kind="euler")
    assert not any(tmp_path.iterdir())


def test_the_json_has_the_paper_layout(tracking_run, tmp_path, capsys):
    out, _ = tracking_run
    path = tmp_path / "t4.json"
    assert T4.main(["--table4", "--cases", "Tracking", "--N", str(N_FAST), "--out", str(out), "--json", str(path),
                    "--quiet"]) == 0
    data = json.loads(path.read_text())
    assert set(data["table4"]) == {"nominal", "uncertain"} and list(data["table4"]["nominal"]) == ["Tracking"]
    assert data["paper"]["Tracking"] == list(D.PAPER_TABLE4["Tracking"])
    assert "Tracking" in capsys.readouterr().out


def test_economic_rows_start_from_the_continuation_once(tmp_path, distillation_fmu, monkeypatch):
    """eMPC-sc's first solve (no (11g)) comes from the eMPC-reg path; it is stored and read back, not redone."""
    table = T4.run_table4(["eMPC-sc 0.9"], tmp_path, seed=7, mapping="literal", max_cpu_time=120.0, N=N_FAST,
                          conditions=("nominal",), quiet=True)
    record = table["cases"]["nominal"]["eMPC-sc 0.9"]
    steps = record["first_solve_continuation"]["steps"]
    assert [s["case"] for s in steps] == [f.name for f in D.continuation_path()] + ["Economic"]
    assert all(s["status"] == "Solve_Succeeded" for s in steps) and record["all_success"]
    assert all(m <= 1e-6 for m in record["descent_margin"][1:])  # the certificate of (11g) for k >= 1
    assert record["settings"]["nlp_scaling_method"] == "gradient-based"  # the authors' settings (docs/notes/solver.md)
    assert record["first_solve_continuation"]["settings"]["nlp_scaling_method"] == "gradient-based"
    # warm under adaptive mu from 1e-6 (D.solver_options): k = 0 (same x0, (11g) left out) starts solved
    assert record["settings"]["warm_mu_init"] == 1e-6 and record["settings"]["ipopt_extra"]["mu_strategy"] == "adaptive"
    assert record["iterations"][0] <= 5  # measured 3 at this N (the monotone mu 1e-9 took 0-2)
    assert record["first_solve_continuation"]["settings"]["warm_mu_init"] == 1e-4  # from the omega = 0.03 plan
    monkeypatch.setattr(D, "economic_first_solve", lambda *a, **k: (_ for _ in ()).throw(AssertionError("recomputed")))
    again = T4.run_table4(["Economic"], tmp_path, seed=7, mapping="literal", max_cpu_time=120.0, N=N_FAST,
                          conditions=("nominal",), quiet=True)
    assert again["cases"]["nominal"]["Economic"]["first_solve_continuation"] == record["first_solve_continuation"]


def test_a_stored_first_solve_is_reused_under_any_budget_but_a_failed_one_only_under_its_own(tmp_path, monkeypatch,
                                                                                             capsys):
    from controllers.continuation import ContinuationStep
    from controllers.ocp import Iterate, Outcome

    calls: list[float] = []
    results = {"ok": Iterate(np.arange(3.0), np.zeros(3), np.zeros(2)), "failed": None}

    def fake_first_solve(N, max_cpu_time, mapping, outcome="ok", on_step=None):
        calls.append(max_cpu_time)
        status = "Solve_Succeeded" if outcome == "ok" else "Maximum_CpuTime_Exceeded"
        steps = [ContinuationStep("Economic", Outcome(status, outcome == "ok", 3, 1.0))]
        on_step(steps[0])
        return results[outcome], steps

    monkeypatch.setattr(D, "economic_first_solve", fake_first_solve)
    start, _ = T4.economic_start(tmp_path, 1800.0, N_FAST, "literal")
    assert "  Economic: Solve_Succeeded, 3 iterations, 1 s\n" in capsys.readouterr().out  # progress as it goes
    again, _ = T4.economic_start(tmp_path, 400.0, N_FAST, "literal")  # a benchmark's smaller budget: read back
    assert calls == [1800.0] and np.array_equal(again.w, start.w)
    T4.economic_start(tmp_path, 1800.0, N_FAST + 1, "literal")  # another horizon: computed
    assert calls == [1800.0, 1800.0]

    failed_dir = tmp_path / "failed"
    monkeypatch.setattr(D, "economic_first_solve", lambda *a, **k: fake_first_solve(*a, **k, outcome="failed"))
    assert T4.economic_start(failed_dir, 100.0, N_FAST, "literal")[0] is None
    assert T4.economic_start(failed_dir, 50.0, N_FAST, "literal")[0] is None  # no more budget: not redone
    assert calls == [1800.0, 1800.0, 100.0]
    T4.economic_start(failed_dir, 200.0, N_FAST, "literal")  # more budget: tried again
    assert calls == [1800.0, 1800.0, 100.0, 200.0]


def test_a_row_whose_first_solve_is_not_reached_is_recorded_not_run(tmp_path, monkeypatch, capsys):
    from controllers.continuation import ContinuationStep
    from controllers.ocp import Outcome

    stalled = ContinuationStep("eMPC-reg 1%", Outcome("Maximum_CpuTime_Exceeded", False, 40, 120.0))
    monkeypatch.setattr(D, "economic_first_solve", lambda *a, **k: (None, [stalled]))
    monkeypatch.setattr(T4, "run_case", lambda *a, **k: (_ for _ in ()).throw(AssertionError("closed loop ran")))
    code = T4.main(["--table4", "--cases", "Economic", "--conditions", "nominal", "--N", str(N_FAST),
                    "--out", str(tmp_path), "--quiet"])
    assert code == 1
    record = json.loads((tmp_path / "nominal" / "Economic.json").read_text())
    assert record["cost"] is None and "eMPC-reg 1% Maximum_CpuTime_Exceeded" in record["not_run"]
    assert "Economic (nominal): first solve not reached" in capsys.readouterr().err


def test_plant_bounds_names_the_worst_holdup_purity_and_violation():
    from cosim.results import Result
    from fmus import distillation

    names = distillation.definition().state_names
    x0 = distillation.initial_state()
    low, high = x0.copy(), x0.copy()
    low[names.index("col2.M[1]")] = 0.20          # 0.05 under the weir holdup 0.25
    high[names.index("col1.M[10]")] = 0.76        # 0.01 over 0.75
    X = np.vstack([x0, low, high])
    res = Result(time=np.arange(3.0), output_names=tuple(names), outputs=X, input_names=(), inputs=np.zeros((2, 0)))
    bounds = T4.plant_bounds(res)
    assert bounds["violation_max"] == pytest.approx([0.05, 0.01], abs=1e-12)  # t_0 (x0) is not counted
    assert bounds["M_max"][1] == pytest.approx(0.76)
    assert min(bounds["purity_min"]) == pytest.approx(float(np.asarray(D.purities(x0)).min()))  # x0's purities, unchanged


def test_the_plant_bounds_are_stored_and_a_replay_of_the_inputs_gives_them_again(tracking_run, distillation_fmu):
    from cosim.plants.fmu import FMUPlant

    out, table = tracking_run
    plant = FMUPlant(distillation_fmu)
    for condition, w in (("nominal", None), ("uncertain", T4.noise(7))):
        record = table["cases"][condition]["Tracking"]
        stored = record["plant_bounds"]
        assert len(stored["violation_max"]) == T4.K + 1
        res = T4.replay(plant, record, w)
        again = T4.plant_bounds(res)
        for key in stored:
            assert again[key] == pytest.approx(stored[key], rel=1e-9, abs=1e-12)
        assert T4.prediction_error(res)["max"] == pytest.approx(record["prediction_error"]["max"], rel=1e-6)
    # the report falls back to the replay for records stored before plant_bounds existed
    old = {c: {"Tracking": {k: v for k, v in table["cases"][c]["Tracking"].items()
                            if k not in ("plant_bounds", "prediction_error")}} for c in T4.CONDITIONS}
    worst = T4.plant_bounds_of(old)
    for c in T4.CONDITIONS:
        assert worst[c]["Tracking"]["violation_max"] == pytest.approx(
            max(table["cases"][c]["Tracking"]["plant_bounds"]["violation_max"]), abs=1e-12)


def test_the_collocation_plant_rows_are_kept_apart_from_the_fmu_rows(tracking_run, capsys):
    out, table = tracking_run
    fmu_record = (out / "nominal" / "Tracking.json").read_text()
    assert T4.main(["--table4", "--cases", "Tracking", "--conditions", "nominal", "--N", str(N_FAST),
                    "--out", str(out), "--plant", "collocation", "--quiet"]) == 0
    record = json.loads((out / "collocation_plant" / "nominal" / "Tracking.json").read_text())
    assert record["plant_kind"] == "collocation" and record["all_success"]
    # the authors' plant is the controllers' own element: no prediction error; the FMU integrates the ODE
    assert max(record["prediction_error"]["max"]) < 1e-9
    assert max(table["cases"]["nominal"]["Tracking"]["prediction_error"]["max"]) > 1e-4
    assert (out / "nominal" / "Tracking.json").read_text() == fmu_record  # the FMU row is untouched
    # the same controller on the authors' plant: a different closed loop (the FMU integrates the ODE exactly)
    assert record["cost"] != pytest.approx(table["table4"]["nominal"]["Tracking"], abs=1e-6)
    assert "plant: collocation" in capsys.readouterr().out


def test_gershgorin_rows_are_kept_apart_and_older_records_count_as_unit_weights(tracking_run, tmp_path):
    out, table = tracking_run
    record = json.loads((out / "nominal" / "Tracking.json").read_text())
    assert record["settings"]["ltr"] == "unit"
    old = tmp_path / "old"  # a case stored before the setting existed is not rerun
    (old / "nominal").mkdir(parents=True)
    del record["settings"]["ltr"]
    (old / "nominal" / "Tracking.json").write_text(json.dumps(record))
    again = T4.run_table4(["Tracking"], old, seed=7, mapping="literal", N=N_FAST, conditions=("nominal",),
                          max_cpu_time=record["settings"]["max_cpu_time"], report_only=True)
    assert again["stale"] == {"nominal": {}} and again["table4"]["nominal"] == {"Tracking": record["cost"]}
    assert T4.main(["--table4", "--cases", "Tracking", "--conditions", "nominal", "--N", str(N_FAST),
                    "--out", str(out), "--ltr", "gershgorin", "--quiet"]) == 0
    gershgorin = json.loads((out / "ltr_gershgorin" / "nominal" / "Tracking.json").read_text())
    assert gershgorin["settings"]["ltr"] == "gershgorin" and gershgorin["all_success"]
    assert gershgorin["cost"] != pytest.approx(table["table4"]["nominal"]["Tracking"], abs=1e-6)
    with pytest.raises(OptionError, match="Ltr weights 'diag'; valid: unit, gershgorin"):
        T4.run_table4(["Tracking"], out, seed=7, mapping="literal", max_cpu_time=120.0, N=N_FAST, ltr="diag")
