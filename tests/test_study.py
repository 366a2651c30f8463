"""The shared study layer: the paper's tables as data, the table printer and its averages, the KPI, noise, plants."""
from __future__ import annotations

import numpy as np
import pytest

from controllers import cstr as C
from cosim.disturbances import DisturbanceModel, InputDisturbance, ParameterDisturbance
from cosim.errors import OptionError
from cosim.results import Result
from fmus import cstr
from scenarios import cstr_tables, study


def test_the_paper_tables_cover_every_formulation_and_their_averages_are_the_papers():
    assert list(study.CSTR_TABLE2) == [f.name for f in C.table2_formulations()]
    assert sorted(study.CSTR_TABLE1) == sorted(C.DELTAS)
    for group, (nominal, uncertain) in study.DISTILLATION_AVERAGES.items():
        rows = [v for k, v in study.DISTILLATION_TABLE4.items() if k.startswith(group)]
        # the paper prints its averages rounded to 1e-3 from unrounded rows
        assert np.mean([r[0] for r in rows]) == pytest.approx(nominal, abs=1e-3), group
        assert np.mean([r[1] for r in rows]) == pytest.approx(uncertain, abs=1e-3), group


def test_averages_follow_their_group_and_need_all_of_it():
    ours = {"nominal": {"eMPC-sc 0.99": -26.0, "eMPC-sc 0.9": -29.0, "eMPC-sc 0.7": -28.0, "eMPC-sc 0.5": -30.0,
                        "eMPC-sc 0.3": -27.0, "eMPC-sc 0.1": -29.5, "eMPC-sc 0.01": -29.5, "Tracking": -21.0},
            "uncertain": {"Tracking": -20.5}}
    rows = dict(study.with_averages(study.DISTILLATION_TABLE4, study.DISTILLATION_AVERAGES, ours,
                                    ["uncertain", "nominal"]))
    names = list(dict(study.with_averages(study.DISTILLATION_TABLE4, study.DISTILLATION_AVERAGES, ours,
                                          ["nominal"])))
    assert names.index("eMPC-reg average") == names.index("eMPC-reg 25%") + 1
    assert names.index("eMPC-sc average") == names.index("eMPC-sc 0.01") + 1 == names.index("Economic") - 1
    assert rows["eMPC-sc average"] == [(-24.646, None), (-28.506, pytest.approx(-199.0 / 7, abs=1e-12))]
    assert rows["eMPC-reg average"] == [(-21.534, None), (-22.668, None)]
    assert rows["Tracking"] == [(-20.736, -20.5), (-20.903, -21.0)]  # columns by condition, not by position


def test_the_table_shows_paper_ours_and_difference_and_leaves_out_rows_without_ours():
    text = study.paper_table("T", ["nominal", "uncertain"], [("a", [(-1.0, -1.25), (2.0, None)]),
                                                             ("b", [(3.0, None), (4.0, None)])], digits=3)
    lines = text.splitlines()
    assert lines[0] == "T" and len(lines) == 3
    assert lines[2].split() == ["a", "-1.000", "-1.250", "-0.250", "2.000", "-"]


def test_cstr_tables_print_ours_beside_the_paper(capsys):
    table2 = {c: {case: paper[j] + 0.01 for case, paper in study.CSTR_TABLE2.items()}
              for j, c in enumerate(study.CONDITIONS)}
    cstr_tables.print_tables({"table1": {"0.99": -28.0}, "table2": table2})
    out = capsys.readouterr().out.splitlines()
    assert next(ln for ln in out if ln.startswith("delta 0.99")).split()[2:] == ["-28.0709", "-28.0000", "+0.0709"]
    tracking = next(ln for ln in out if ln.startswith("Tracking")).split()
    assert tracking[1:] == ["-14.0177", "-14.0077", "+0.0100", "-12.6890", "-12.6790", "+0.0100"]


def test_stage_costs_are_lec_of_the_plants_states_and_applied_inputs_minus_lss():
    x = np.array([[0.1, 1.0], [0.3, 0.8], [0.5, 0.5]])
    q = np.array([[12.0], [15.0]])
    res = Result(time=np.arange(3.0), output_names=("cA", "cB"), outputs=x, input_names=("q",), inputs=q)
    costs = study.stage_costs(res, C.Lec, C.LSS, ["cA", "cB"], cstr.definition().input_names)
    expected = [-12.0 * (2 * 1.0 - 0.5) + 6.0, -15.0 * (2 * 0.8 - 0.5) + 6.0]  # (29): -q (2 cB - 1/2) - Lss
    assert costs == pytest.approx(expected, abs=1e-12)
    assert study.accumulated_cost(costs, 0) == pytest.approx(expected[0], abs=1e-12)
    assert study.accumulated_cost(costs, 9) == pytest.approx(sum(expected), abs=1e-12)  # over the steps there are


def test_noise_keeps_the_tables_draw_and_extends_input_noise_but_not_parameters():
    model = DisturbanceModel(states={"cA": 0.01, "cB": 0.01})
    table = model.realize(10, 1.0, 5)
    short = study.noise(model, 10, 4, 1.0, 5)
    assert short.n_steps == 10 and all(np.array_equal(short.states[n], table.states[n]) for n in table.states)
    feed = DisturbanceModel(inputs={"F": InputDisturbance(0.1, nominal=1.41), "q": InputDisturbance(0.5)})
    long = study.noise(feed, 10, 2000, 1.0, 5)
    np.testing.assert_array_equal(long.inputs["F"][:10], feed.realize(10, 1.0, 5).inputs["F"])
    assert long.additive_inputs == ("q",) and long.n_steps == 2000
    # beyond the table: nominal + N(0, std^2), each input its own stream (3 standard errors of 1990 draws)
    for name, nominal, std in (("F", 1.41, 0.1), ("q", 0.0, 0.5)):
        tail = long.inputs[name][10:]
        assert abs(tail.mean() - nominal) < 3 * std / np.sqrt(tail.size) and abs(tail.std() / std - 1) < 0.05
    assert not np.array_equal(long.inputs["F"][10:] - 1.41, long.inputs["q"][10:] / 5)
    ramp = DisturbanceModel(parameters={"k1": ParameterDisturbance(1.0, steps=((5.0, 2.0),))})
    with pytest.raises(OptionError, match="not for parameters \\(k1\\)"):
        study.noise(ramp, 10, 11, 1.0, 5)


def test_an_unknown_plant_kind_names_the_valid_ones():
    with pytest.raises(OptionError, match="plant kind 'euler'; valid: fmu, collocation"):
        study.make_plant(cstr.definition(), 1.0, "euler")
