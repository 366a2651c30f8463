"""Our FMUs, stepped by the master, against independent casadi cvodes integrations of the same equations.

Tolerance 1e-6 relative: both sides integrate at rtol 1e-10 (CVode in the plant, cvodes in the
reference), so their difference is integration error far below 1e-6.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from controllers import distillation as D
from cosim.master import ConstantInput, InputSequence, run_closed_loop
from cosim.plants.fmu import FMUPlant
from fmus import build, cstr, distillation


def cvodes_reference(model, x0, u_rows, p, h, n_steps):
    """x_k at t_k = k h under ZOH inputs u_rows[k], by casadi cvodes at 1e-11."""
    x, u, pp = model.symbols()
    f = model.ode_function()
    F = ca.integrator("F", "cvodes", {"x": x, "p": ca.vertcat(u, pp), "ode": f(x, u, pp)}, 0.0, h,
                      {"abstol": 1e-11, "reltol": 1e-11, "max_num_steps": 1000000})
    xs = [np.array(x0, dtype=float)]
    for k in range(n_steps):
        xs.append(np.array(F(x0=xs[-1], p=np.r_[u_rows[k], p])["xf"]).ravel())
    return np.array(xs)


def piecewise_inputs(u_nom, n_steps, seed, rel):
    """Inputs changed every 5 min by up to +-rel (relative); None where the input is held."""
    rng = np.random.default_rng(seed)
    return [rng.uniform(1 - rel, 1 + rel, u_nom.size) * u_nom if k % 5 == 0 else None for k in range(n_steps)]


def test_cstr_fmu_under_piecewise_input_matches_cvodes(tmp_path):
    model = cstr.definition()
    plant = FMUPlant(build.build_fmu(model, tmp_path), rtol=1e-10, atol=1e-12)
    rows = piecewise_inputs(model.u0, 30, seed=1, rel=0.4)
    table = [(float(k), {"q": float(r[0])}) for k, r in enumerate(rows) if r is not None]
    res = run_closed_loop(plant, InputSequence(table), sample_time=1.0, n_steps=30)
    u_rows = res.inputs
    ref = cvodes_reference(model, model.x0, u_rows, model.p0, 1.0, 30)
    got = np.column_stack([res.output(n) for n in model.state_names])
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-9)
    assert len({float(v) for v in u_rows[:, 0]}) == 6   # six input levels were really applied
    plant.close()


def test_distillation_fmu_under_piecewise_input_matches_cvodes(distillation_fmu):
    model = distillation.definition()
    plant = FMUPlant(distillation_fmu, rtol=1e-10, atol=1e-12)
    ref_ss = distillation.reference_steady_state()
    u_nom = np.r_[ref_ss["u"], 1.41, 0.4, 0.2]
    # Reflux and boilup of a column move together (LT + d, VB + d) and D, B stay put, so the drum
    # levels, which integrate any imbalance, neither run dry nor flood; feed F, zA, zB vary freely.
    rng = np.random.default_rng(2)
    rows = []
    for k in range(30):
        if k % 5:
            rows.append(None)
            continue
        d1, d2 = rng.uniform(-0.3, 0.3, 2)
        row = u_nom + np.r_[d1, d1, 0, 0, d2, d2, 0, 0, 0, 0, 0]
        row[8:] *= rng.uniform(0.97, 1.03, 3)
        rows.append(row)
    table = [(float(k), dict(zip(model.input_names, map(float, r)))) for k, r in enumerate(rows)
             if r is not None]
    res = run_closed_loop(plant, InputSequence(table), sample_time=1.0, n_steps=30)
    ref = cvodes_reference(model, model.x0, res.inputs, model.p0, 1.0, 30)
    got = np.column_stack([res.output(n) for n in model.state_names])
    np.testing.assert_allclose(got, ref, rtol=1e-6, atol=1e-9)
    holdups = got[:, [i for i, n in enumerate(model.state_names) if ".M[" in n]]
    assert holdups.min() > 0.25 and len({tuple(r) for r in res.inputs}) == 6  # a meaningful trajectory
    plant.close()


def test_distillation_steady_state_stays_put_for_an_hour(distillation_fmu):
    """The steady state of the equations (the research data to 3e-6) holds to 1e-6 over 60 min.

    The 7-digit published data themselves leave a residual of 1.4e-6 kmol/min that the integrating
    levels accumulate (measured: 4.9e-5 after 60 min), so the plant starts from the re-solved point.
    """
    model = distillation.definition()
    ref = distillation.reference_steady_state()
    ss = D.steady_state()
    assert ss.success and np.max(np.abs(ss.x - ref["x"])) < 1e-4
    plant = FMUPlant(distillation_fmu, rtol=1e-10, atol=1e-12)
    inputs = dict(zip(distillation.MANIPULATED, map(float, ss.u[:8])), F=1.41, zA=0.4, zB=0.2)
    res = run_closed_loop(plant, ConstantInput(inputs), sample_time=1.0, n_steps=60,
                          start_values=dict(zip(model.state_names, map(float, ss.x))))
    got = np.column_stack([res.output(n) for n in model.state_names])
    assert np.max(np.abs(got - ss.x)) < 1e-6
    plant.close()
