"""CollocationPlant against independent references: the Radau IIA(3) Butcher tableau and cvodes.

Tolerances: 1e-10 against the tableau (both solve the same implicit step to ~1e-12); 1e-6 against cvodes
at h = 0.02 min, where the order-5 scheme's global error is far below that.
"""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from cosim.errors import OptionError, VariableError
from cosim.plants.base import Plant
from cosim.plants.collocation import CollocationPlant
from fmus import cstr

S6 = np.sqrt(6.0)
RADAU_A = np.array([[(88 - 7 * S6) / 360, (296 - 169 * S6) / 1800, (-2 + 3 * S6) / 225],
                    [(296 + 169 * S6) / 1800, (88 + 7 * S6) / 360, (-2 - 3 * S6) / 225],
                    [(16 - S6) / 36, (16 + S6) / 36, 1 / 9]])  # Hairer & Wanner, Table IV.5.6
RADAU_B = RADAU_A[-1]


def tableau_step(f: ca.Function, x: np.ndarray, u: np.ndarray, p: np.ndarray, h: float) -> np.ndarray:
    """One Radau IIA(3) step in stage form K_i = f(x + h sum_j a_ij K_j), solved by Newton in numpy."""
    nx = len(x)
    xs, us, ps = f.mx_in()
    jac = ca.Function("J", [xs, us, ps], [ca.jacobian(f(xs, us, ps), xs)])
    K = np.zeros((3, nx))
    for _ in range(20):
        X = x + h * RADAU_A @ K
        F = np.array([np.asarray(f(X[i], u, p)).ravel() for i in range(3)])
        R = (K - F).ravel()
        if np.max(np.abs(R)) < 1e-13:
            return x + h * RADAU_B @ K
        Jf = [np.asarray(jac(X[i], u, p)) for i in range(3)]
        M = np.eye(3 * nx) - np.block([[h * RADAU_A[i, j] * Jf[i] for j in range(3)] for i in range(3)])
        K -= np.linalg.solve(M, R).reshape(3, nx)
    raise AssertionError("reference Newton iteration did not converge")


@pytest.fixture
def model():
    return cstr.definition()


def test_satisfies_plant_protocol(model):
    plant = CollocationPlant(model, 1.0)
    assert isinstance(plant, Plant)
    assert plant.state_names == plant.output_names == ("cA", "cB")
    assert plant.input_names == ("q",) and plant.parameter_names == ("V", "k", "cAf")


@pytest.mark.parametrize("x0, q", [((0.1, 1.0), 17.627), ((0.5, 0.5), 12.0), ((0.9, 0.05), 10.0)])
def test_one_element_equals_butcher_tableau(model, x0, q):
    plant = CollocationPlant(model, 1.0)
    plant.reset({"cA": x0[0], "cB": x0[1], "q": q})
    plant.advance(1.0)
    ref = tableau_step(model.ode_function(), np.array(x0), np.array([q]), model.p0, 1.0)
    np.testing.assert_allclose(plant.get_state(), ref, rtol=0, atol=1e-10)
    assert plant.time == 1.0


def test_many_small_elements_converge_to_cvodes(model):
    h, T = 0.02, 3.0
    plant = CollocationPlant(model, h)
    plant.set_inputs({"q": 15.0})
    plant.advance(T)
    x, u, p = model.symbols()
    ode = {"x": x, "p": ca.vertcat(u, p), "ode": model.ode_function()(x, u, p)}
    F = ca.integrator("F", "cvodes", ode, 0.0, T, {"abstol": 1e-12, "reltol": 1e-12})
    ref = np.asarray(F(x0=model.x0, p=np.concatenate([[15.0], model.p0]))["xf"]).ravel()
    np.testing.assert_allclose(plant.get_state(), ref, rtol=0, atol=1e-6)


def test_advance_by_several_elements_equals_single_steps(model):
    a, b = CollocationPlant(model, 1.0), CollocationPlant(model, 1.0)
    a.advance(3.0)
    for t in (1.0, 2.0, 3.0):
        b.advance(t)
    np.testing.assert_array_equal(a.get_state(), b.get_state())


def test_state_parameters_and_reset(model):
    plant = CollocationPlant(model, 1.0)
    plant.set_state(np.array([0.3, 0.6]))
    np.testing.assert_array_equal(plant.get_outputs(["cB", "cA"]), [0.6, 0.3])
    plant.set_parameters({"k": 0.0})   # no reaction: cA + cB relaxes towards cAf = 1, cB decays
    plant.advance(1.0)
    ref = tableau_step(model.ode_function(), np.array([0.3, 0.6]), model.u0, np.array([10.0, 0.0, 1.0]), 1.0)
    np.testing.assert_allclose(plant.get_state(), ref, atol=1e-10)
    plant.reset(start_time=5.0)
    assert plant.time == 5.0
    np.testing.assert_array_equal(plant.get_state(), model.x0)


def test_errors_name_the_problem(model):
    plant = CollocationPlant(model, 1.0)
    with pytest.raises(OptionError, match="multiple of h"):
        plant.advance(0.5)
    with pytest.raises(VariableError, match="no input 'F'"):
        plant.set_inputs({"F": 1.0})
    with pytest.raises(VariableError, match="unknown start value"):
        plant.reset({"cC": 1.0})
