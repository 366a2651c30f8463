"""The Table 4 study on a short horizon (N = 3): sweep cases, their records, resume, the first solve, bad options.

Same FMU plant, formulations, noise realization and accumulated cost as the N = 25 study, where one row takes
minutes; here a row takes seconds, so the default suite checks the machinery for real (two worker processes).
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from controllers import distillation as D
from cosim.errors import OptionError
from cosim.master import InputSequence, run_closed_loop
from cosim.sweep import Case
from fmus import distillation
from scenarios import distillation_study as S
from scenarios import distillation_table4 as T4
from scenarios import study

N_FAST = 3
FAST = {"N": N_FAST, "max_cpu_time": 120.0}


def must_not_run(*args, **kwargs):
    raise AssertionError("a case ran")


def stored(out) -> dict:
    """The sweep records under `out` by (row or "first solve", condition)."""
    records = [json.loads(p.read_text()) for p in (out / "cases").glob("*.json")]
    return {(r["config"].get("case", "first solve"), r["config"].get("condition")): r for r in records}


@pytest.fixture(scope="module")
def tracking_run(tmp_path_factory, distillation_fmu):
    out = tmp_path_factory.mktemp("table4")
    return out, S.table4(["Tracking"], out, workers=2, **FAST)


def test_a_row_runs_both_conditions_as_sweep_cases(tracking_run):
    out, table = tracking_run
    records = stored(out)
    assert set(records) == {("Tracking", c) for c in study.CONDITIONS}
    for condition in study.CONDITIONS:
        record = records["Tracking", condition]
        r = record["result"]
        assert record["status"] == "completed" and r["all_success"] and len(r["stage_costs"]) == S.K + 1
        assert r["cost"] == pytest.approx(sum(r["stage_costs"]), abs=1e-12)
        assert table["cases"][condition]["Tracking"]["cost"] == r["cost"]
        assert table["wall_time"][condition]["Tracking"] == record["wall_time"] > 0
        assert record["config"]["N"] == N_FAST and r["controller"]["N"] == N_FAST
        assert record["config"]["timing"] == r["timing"] == "ideal"
        solver = r["controller"]["solver"]
        assert solver["nlp_scaling_method"] == "none"  # Tracking / eMPC-reg: our settings
        assert solver["extra"] == {"neg_curv_test_tol": 1e-11} and solver["max_cpu_time"] == 120.0
        u = np.array([r["u"][n] for n in ("D1", "D2", "B2", "VB1", "VB2")])
        assert np.all(u >= 0)  # hard D, B >= 0 and VB >= 0 of the applied inputs
    nominal, uncertain = (records["Tracking", c] for c in study.CONDITIONS)
    assert nominal["result"]["u"] != uncertain["result"]["u"]  # the feed noise reaches the plant and the loop reacts
    assert nominal["config"]["seed"] is None and uncertain["config"]["seed"] == 7
    assert table["failed"] == {c: {} for c in study.CONDITIONS}


def test_a_rerun_reads_finished_cases_back(tracking_run, monkeypatch):
    out, table = tracking_run
    monkeypatch.setattr(S, "case", must_not_run)
    again = S.table4(["Tracking"], out, workers=0, **FAST)
    assert again["cases"] == table["cases"]


def test_report_runs_nothing_and_notes_rows_computed_under_other_defaults(tracking_run, tmp_path, monkeypatch,
                                                                        capsys):
    out, table = tracking_run
    monkeypatch.setattr(S, "case", must_not_run)
    same = S.table4(None, out, report_only=True, **FAST)  # every row asked for, only Tracking stored
    assert same["cases"] == table["cases"] and same["failed"] == {c: {} for c in study.CONDITIONS}
    assert S.table4(None, out, report_only=True, N=N_FAST, max_cpu_time=60.0)["cases"] == {c: {} for c in
                                                                                          study.CONDITIONS}
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    assert S.setting_notes(table["cases"]) == []
    older = shutil.copytree(out, tmp_path / "older")
    path = next((older / "cases").glob("*condition=nominal*"))
    record = json.loads(path.read_text())
    record["result"]["controller"]["solver"]["warm_mu_init"] = 1e-9
    record["result"]["controller"]["casadi_openblas_threads"] = 2
    path.write_text(json.dumps(record))
    assert T4.main(["--table4", "--report", "--N", str(N_FAST), "--max-cpu-time", "120", "--out", str(older)]) == 0
    captured = capsys.readouterr()
    assert ("note: Tracking (nominal) was computed with warm_mu_init 1e-09 (now 0.0001), casadi's OpenBLAS at 2 "
            "threads (now 1)") in captured.err
    assert "(uncertain) was computed" not in captured.err
    line = next(ln for ln in captured.out.splitlines() if ln.startswith("Tracking "))
    assert f"{record['result']['cost']:.3f}" in line and "-20.903" in line  # ours beside the paper's


def test_unknown_rows_plants_and_timings_are_refused_with_the_valid_ones(tmp_path, capsys):
    with pytest.raises(OptionError, match="case 'eMPC-sc 0.42'; valid: Tracking, eMPC-reg 100%"):
        S.table4(["eMPC-sc 0.42"], tmp_path, **FAST)
    with pytest.raises(OptionError, match="plant kind 'euler'; valid: fmu, collocation"):
        S.table4(["Tracking"], tmp_path, plant="euler", **FAST)
    with pytest.raises(OptionError, match="timing 'late'; valid: ideal, delayed, advanced-step"):
        S.case("Tracking", timing="late", N=N_FAST)
    with pytest.raises(OptionError, match="Ltr weights 'diag'; valid: unit, gershgorin"):
        S.table4(["Tracking"], tmp_path, ltr="diag", **FAST)
    with pytest.raises(OptionError, match="seed None with condition 'uncertain'"):
        S.case("Tracking", condition="uncertain", N=N_FAST)
    assert not any(tmp_path.iterdir())
    assert T4.main(["--table4", "--cases", "Tracking,Economy", "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err == "error: case 'Economy'; valid: " + ", ".join(study.DISTILLATION_TABLE4) + "\n"


def test_the_timing_mode_and_the_first_solve_are_part_of_a_rows_identity_but_its_file_is_not():
    config = {"case": "Economic", "condition": "nominal", "seed": None, "timing": "ideal", "first_solve_id": "a"}
    base = S.Table4Case(f"{S.MODULE}:case", {**config, "first_solve_file": "/x/cases/a.json"})
    assert S.Table4Case(base.function, {**config, "first_solve_file": "/y/a.json"}).case_id == base.case_id
    assert S.Table4Case(base.function, {**config, "timing": "delayed"}).case_id != base.case_id
    assert S.Table4Case(base.function, {**config, "first_solve_id": "b"}).case_id != base.case_id
    assert base.case_id == Case(base.function, config).case_id


def test_the_stored_first_solve_is_read_while_another_sweep_holds_the_folder(tmp_path):
    from cosim.sweep import folder_lock
    committed = Path(__file__).parents[1] / "docs" / "results" / "table4" / "cases"
    case_id = S.first_solve_case().case_id
    (tmp_path / "cases").mkdir()
    shutil.copy(committed / f"{case_id}.json", tmp_path / "cases")
    with folder_lock(tmp_path):            # e.g. a benchmark computing from the same folder
        start, record = S.stored_first_solve(tmp_path)
    assert start is not None and start.w.size > 0 and record["success"]



    record = {"status": "failed", "error": "SimulationError: CVODE failed",
              "partial": {"steps_completed": 5, "fallback": [0.0, 0.0, 1.0, 1.0, 0.0],
                          "deadline_met": [1.0, 0.0, 0.0, 1.0, 1.0]}}
    assert S.failure(record) == ("SimulationError: CVODE failed (after 5 of 10 steps: 2 fallback inputs, "
                                 "2 deadline misses)")
    assert S.failure({"status": "crashed", "error": "KilledWorker"}) == "KilledWorker"


class FailingAfter:
    """A plant that fails like CVODE on an emptied drum once asked to pass `t_fail` (the rest: the wrapped plant)."""

    def __init__(self, plant, t_fail: float) -> None:
        self._plant, self._t_fail = plant, t_fail

    def __getattr__(self, name):
        return getattr(self._plant, name)

    def advance(self, t_next: float) -> None:
        from cosim.errors import SimulationError
        if t_next > self._t_fail:
            raise SimulationError(f"distillation.fmu: CVODE failed advancing to t={t_next}")
        self._plant.advance(t_next)


def test_a_row_whose_plant_fails_is_stored_with_the_steps_it_completed(tmp_path, distillation_fmu, monkeypatch):
    make = S.make_plant
    monkeypatch.setattr(S, "make_plant", lambda kind: FailingAfter(make(kind), 2.5))
    out = S.table4(["Tracking"], tmp_path, conditions=["nominal"], workers=0, **FAST)
    record = stored(tmp_path)[("Tracking", "nominal")]
    assert record["status"] == "failed" and "t=3.0" in record["error"]
    done = record["partial"]
    assert done["steps_completed"] == 2 and len(done["u"]["LT1"]) == 2 and len(done["iterations"]) == 2
    assert out["failed"]["nominal"]["Tracking"].endswith("(after 2 of 10 steps: 0 fallback inputs, 0 deadline misses)")


def test_the_json_has_the_paper_layout_and_names_what_is_missing(tracking_run, tmp_path, capsys):
    out, table = tracking_run
    path = tmp_path / "t4.json"
    assert T4.main(["--table4", "--report", "--cases", "Tracking,Economic", "--N", str(N_FAST), "--max-cpu-time", "120",
                    "--out", str(out), "--json", str(path)]) == 0
    data = json.loads(path.read_text())
    for c in study.CONDITIONS:
        assert data["table4"][c] == {"Tracking": table["cases"][c]["Tracking"]["cost"]}
        assert data["missing"][c] == ["Economic"] and data["wall_time"][c]["Tracking"] > 0
    assert data["paper"]["Tracking"] == list(study.DISTILLATION_TABLE4["Tracking"])
    assert data["settings"] == {"seed": 7, "N": N_FAST, "mapping": "literal", "max_cpu_time": 120.0, "plant": "fmu",
                                "ltr": "unit", "timing": "ideal", "lookahead": 1}
    assert data["plant_bounds"]["nominal"]["Tracking"]["violation_max"] == pytest.approx(
        max(table["cases"]["nominal"]["Tracking"]["plant_bounds"]["violation_max"]), abs=1e-12)
    assert "Tracking" in capsys.readouterr().out


def test_economic_rows_start_from_the_first_solve_computed_once(tmp_path, distillation_fmu, monkeypatch):
    """eMPC-sc's first solve (no (11g)) comes from the eMPC-reg path; it is a stored case, read back, not redone."""
    table = S.table4(["eMPC-sc 0.9"], tmp_path, conditions=("nominal",), workers=0, **FAST)
    r = table["cases"]["nominal"]["eMPC-sc 0.9"]
    start = table["first_solve"]
    steps = start["result"]["steps"]
    assert [s["case"] for s in steps] == [f.name for f in D.continuation_path()] + ["Economic"]
    assert all(s["status"] == "Solve_Succeeded" for s in steps) and r["all_success"]
    assert r["first_solve_continuation"]["steps"] == steps
    assert all(m <= 1e-6 for m in r["descent_margin"][1:])  # the certificate of (11g) for k >= 1
    assert r["controller"]["solver"]["nlp_scaling_method"] == "gradient-based"  # the authors' settings
    assert r["controller"]["solver"]["extra"] == {"mu_strategy": "adaptive"}
    # warm under adaptive mu from 1e-6 from the converged economic start: k = 0 (same x0, (11g) left out) starts
    # solved (measured 3 iterations, the monotone mu 1e-9 took 0-2; the economic solve from the omega = 0.03 plan 27)
    assert r["controller"]["solver"]["warm_mu_init"] == 1e-6 and r["iterations"][0] <= 5 < steps[-1]["iterations"]
    assert start["result"]["solver"]["warm_mu_init"] == 1e-4  # from the omega = 0.03 plan, monotone mu
    assert stored(tmp_path)["eMPC-sc 0.9", "nominal"]["config"]["first_solve_id"] == start["case_id"]
    monkeypatch.setattr(D, "economic_first_solve", must_not_run)
    again = S.table4(["Economic"], tmp_path, conditions=("nominal",), workers=0, **FAST)
    assert again["cases"]["nominal"]["Economic"]["first_solve_continuation"] == r["first_solve_continuation"]
    # a moved sweep folder: every row is found again by its id, the first solve's new place notwithstanding
    moved = shutil.move(tmp_path, tmp_path.parent / "moved")
    monkeypatch.setattr(S, "case", must_not_run)
    found = S.table4(["eMPC-sc 0.9", "Economic"], moved, conditions=("nominal",), workers=0, **FAST)
    both = {**table["cases"]["nominal"], **again["cases"]["nominal"]}
    assert json.dumps(found["cases"]["nominal"], sort_keys=True) == json.dumps(both, sort_keys=True)  # NaN == NaN


def test_rows_whose_first_solve_is_not_reached_are_named_not_run(tmp_path, monkeypatch, capsys):
    from controllers.continuation import ContinuationStep
    from controllers.ocp import Outcome

    stalled = ContinuationStep("eMPC-reg 3%", Outcome("Maximum_CpuTime_Exceeded", False, 40, 120.0))
    monkeypatch.setattr(D, "economic_first_solve", lambda *a, **k: (None, [stalled]))
    monkeypatch.setattr(S, "case", must_not_run)
    code = T4.main(["--table4", "--cases", "Economic", "--conditions", "nominal", "--N", str(N_FAST),
                    "--out", str(tmp_path), "--workers", "0", "--json", str(tmp_path / "t.json")])
    assert code == 1
    assert set(stored(tmp_path)) == {("first solve", None)}  # no record of a row that did not run
    data = json.loads((tmp_path / "t.json").read_text())
    assert data["failed"]["nominal"] == {"Economic": "first solve not reached: eMPC-reg 3% Maximum_CpuTime_Exceeded"}
    assert data["first_solve"]["success"] is False and "iterate" not in data["first_solve"]
    assert "warning: Economic (nominal) did not run: first solve not reached" in capsys.readouterr().err


def test_plant_bounds_names_the_worst_holdup_purity_and_violation():
    from cosim.results import Result

    names = distillation.definition().state_names
    x0 = distillation.initial_state()
    low, high = x0.copy(), x0.copy()
    low[names.index("col2.M[1]")] = 0.20          # 0.05 under the weir holdup 0.25
    high[names.index("col1.M[10]")] = 0.76        # 0.01 over 0.75
    X = np.vstack([x0, low, high])
    res = Result(time=np.arange(3.0), output_names=tuple(names), outputs=X, input_names=(), inputs=np.zeros((2, 0)))
    bounds = S.plant_bounds(res)
    assert bounds["violation_max"] == pytest.approx([0.05, 0.01], abs=1e-12)  # t_0 (x0) is not counted
    assert bounds["M_max"][1] == pytest.approx(0.76)
    assert min(bounds["purity_min"]) == pytest.approx(float(np.asarray(D.purities(x0)).min()))  # x0's, unchanged


def test_a_replay_of_the_stored_inputs_gives_the_stored_cost_and_plant_bounds(tracking_run, distillation_fmu):
    """The plant is deterministic: its stored inputs, applied again under the same realization, give the record."""
    from cosim.plants.fmu import FMUPlant

    _, table = tracking_run
    plant = FMUPlant(distillation_fmu)
    for condition, w in (("nominal", None), ("uncertain", S.noise(7))):
        record = table["cases"][condition]["Tracking"]
        u = record["u"]
        steps = [(k * D.H, {n: u[n][k] for n in distillation.MANIPULATED}) for k in range(S.K + 1)]
        seq = InputSequence(steps, measurement_names=distillation.definition().state_names)
        res = run_closed_loop(plant, seq, sample_time=D.H, n_steps=len(steps), disturbances=w,
                              start_values=S.start_values())
        assert S.accumulated_cost(res)[0] == pytest.approx(record["cost"], abs=1e-12)
        for key, values in S.plant_bounds(res).items():
            assert values == pytest.approx(record["plant_bounds"][key], rel=1e-9, abs=1e-12)
        assert S.prediction_error(res)["max"] == pytest.approx(record["prediction_error"]["max"], rel=1e-6)


@pytest.mark.parametrize("plant, prediction", [("fmu", "integrator"), ("collocation", "element")])
def test_advanced_step_rows_predict_as_their_plant_steps(tmp_path, distillation_fmu, plant, prediction):
    out = S.table4(["Tracking"], tmp_path, conditions=["nominal"], timing="advanced-step", plant=plant, workers=0,
                   **FAST)
    assert not out["failed"]["nominal"]
    row = out["cases"]["nominal"]["Tracking"]
    assert row["controller"]["prediction"] == prediction and row["all_success"]
    assert stored(tmp_path)[("Tracking", "nominal")]["config"]["prediction"] == prediction  # part of its identity
    with pytest.raises(OptionError, match="prediction 'element' is for the advanced-step timing"):
        S.case("Tracking", prediction="element", **FAST)


def test_the_collocation_plant_and_gershgorin_rows_are_cases_of_their_own(tracking_run, capsys):
    out, table = tracking_run
    fmu_files = {p.name: p.read_text() for p in (out / "cases").glob("*.json")}
    for flags in (["--plant", "collocation"], ["--ltr", "gershgorin"]):
        assert T4.main(["--table4", "--cases", "Tracking", "--conditions", "nominal", "--N", str(N_FAST),
                        "--max-cpu-time", "120", "--out", str(out), "--workers", "0", "--quiet", *flags]) == 0
    records = [json.loads(p.read_text()) for p in (out / "cases").glob("*.json") if p.name not in fmu_files]
    by = {(r["config"]["plant"], r["config"]["ltr"]): r["result"] for r in records}
    assert set(by) == {("collocation", "unit"), ("fmu", "gershgorin")}
    assert all(r["all_success"] for r in by.values()) and by["collocation", "unit"]["plant_kind"] == "collocation"
    # the authors' plant is the controllers' own element: no prediction error; the FMU integrates the ODE
    assert max(by["collocation", "unit"]["prediction_error"]["max"]) < 1e-9
    assert max(table["cases"]["nominal"]["Tracking"]["prediction_error"]["max"]) > 1e-4
    for r in by.values():  # another plant, other weights: another closed loop
        assert r["cost"] != pytest.approx(table["cases"]["nominal"]["Tracking"]["cost"], abs=1e-6)
    assert all((out / "cases" / name).read_text() == text for name, text in fmu_files.items())  # untouched
    assert "plant: collocation" in capsys.readouterr().out


def test_the_figure_is_drawn_from_the_committed_records_and_ends_at_their_costs(tmp_path, capsys):
    from scenarios import distillation_figures
    committed = Path(__file__).parent.parent / "docs" / "results"
    sweep = tmp_path / "table4"
    shutil.copytree(committed / "table4", sweep)
    assert distillation_figures.main(["--sweep", str(sweep), "--out", str(tmp_path / "figs"),
                                      "--cases", "Tracking,eMPC-sc 0.9"]) == 0
    assert (tmp_path / "figs" / "distillation_table4.png").stat().st_size > 10_000
    printed = [line.split() for line in capsys.readouterr().out.splitlines() if "paper" in line]
    table = json.loads((committed / "table4.json").read_text())["table4"]
    assert len(printed) == 4
    for words in printed:
        condition, name, final = words[0], " ".join(words[1:-3]), float(words[-3])
        assert final == pytest.approx(table[condition][name], abs=1e-4)  # the running sum ends at the row's cost
    assert distillation_figures.main(["--sweep", str(sweep), "--cases", "eMPC-sc 0.42"]) == 2
    assert "'eMPC-sc 0.42' not in Table 4" in capsys.readouterr().err
    assert distillation_figures.main(["--sweep", str(tmp_path / "nothing")]) == 2
