"""The estimators (controllers.estimators) against independent references, and output feedback in closed loop.

References: a Kalman filter written out with numpy on a linear model whose one-element Radau IIA map is formed from
the method's stability function (the (2, 3) Pade approximant of exp), not from controllers.radau; the true state of
a noise-free nonlinear system; the CSTR's own equations for observability; the full-state closed loop on the FMU.
"""
from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from controllers import cstr as C
from controllers import formulations as F
from controllers.estimators.advanced_step_mhe import AdvancedStepMHE
from controllers.estimators.ekf import EKF
from controllers.estimators.mhe import MHE
from controllers.estimators.model import Evaluation, SampledModel
from controllers.estimators.observability import check_observable, observable_basis, unobservable_states
from controllers.advanced_step import AdvancedStepMPC
from controllers.mpc import MPC
from controllers.ocp import OCPProblem
from controllers.output_feedback import BackgroundOutputFeedback, OutputFeedback, output_feedback
from cosim.disturbances import Realization
from cosim.errors import ControllerError, OptionError, VariableError
from cosim.master import run_closed_loop
from cosim.timing import Timing
from fmus import cstr
from fmus import distillation as F_TRAIN
from fmus.model import ModelDefinition, Variable
from scenarios import cstr_common as CC

A_LIN = np.array([[-0.5, 0.2, 0.0], [0.1, -0.3, 0.4], [0.0, -0.2, -0.1]])  # [1/min]
B_LIN = np.array([[1.0], [0.0], [0.5]])
H_LIN = 0.7  # [min]
SENSORS = ["x1", "y13"]  # a state and an extra output y13 = x1 + 2 x3
Q_LIN = np.array([[2e-3, 5e-4, 0.0], [5e-4, 1e-3, 0.0], [0.0, 0.0, 3e-3]])  # a full matrix: the matrix path
R_LIN = {"x1": 4e-3, "y13": 1e-2}
P0_LIN = {"x1": 0.5, "x2": 0.2, "x3": 1.0}
X0_PRIOR = np.array([0.3, -0.2, 0.1])


def linear_model(A: np.ndarray = A_LIN) -> ModelDefinition:
    """dx/dt = A x + B u with three states and outputs x1 (a state) and y13 = x1 + 2 x3."""
    return ModelDefinition(
        name="linear", states=tuple(Variable(f"x{i + 1}", 0.0) for i in range(3)),
        inputs=(Variable("u", 0.0),), parameters=(),
        rhs=lambda x, u, p: ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B_LIN), u),
        extra_outputs=lambda x, u, p: {"y13": x[0] + 2 * x[2]})


def problem_of(model: ModelDefinition, h: float, x_ss: np.ndarray, u_ss: np.ndarray) -> OCPProblem:
    """An OCPProblem carrying what an estimator reads (model, h, p); the costs and bounds are placeholders."""
    nx, nu = len(model.states), len(model.inputs)
    zero = lambda x, u: ca.SX(0)  # noqa: E731
    return OCPProblem(model=model, h=h, N=1, x_ss=x_ss, u_ss=u_ss, Lec=zero, Ltr=zero, u_lb=np.full(nu, -np.inf),
                      u_ub=np.full(nu, np.inf), x_lb=np.full(nx, -np.inf), x_ub=np.full(nx, np.inf))


def radau_map(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """x+ = Ad x + Bd u of one 3-stage Radau IIA step with u held: R(hM) on the system augmented by u' = 0, with
    R(z) = (1 + 2z/5 + z^2/20) / (1 - 3z/5 + 3z^2/20 - z^3/60), the method's stability function (Hairer & Wanner,
    Solving ODEs II, Sec. IV.5)."""
    n, m = B.shape
    M = h * np.block([[A, B], [np.zeros((m, n + m))]])
    I = np.eye(n + m)
    R = np.linalg.solve(I - 3 * M / 5 + 3 * M @ M / 20 - M @ M @ M / 60, I + 2 * M / 5 + M @ M / 20)
    return R[:n, :n], R[:n, n:]


def linear_data(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inputs u_0..u_{n-2}, true states and measurements y_0..y_{n-1} of the linear model, Gaussian w_k and v_k."""
    rng = np.random.default_rng(seed)
    Ad, Bd = radau_map(A_LIN, B_LIN, H_LIN)
    Cm = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 2.0]])
    x = X0_PRIOR + rng.multivariate_normal(np.zeros(3), np.diag(list(P0_LIN.values())))
    U = rng.uniform(-1, 1, (n - 1, 1))
    X, Y = [], []
    for k in range(n):
        X.append(x)
        Y.append(Cm @ x + rng.normal(0, np.sqrt(list(R_LIN.values()))))
        if k < n - 1:
            x = Ad @ x + Bd @ U[k] + rng.multivariate_normal(np.zeros(3), Q_LIN)
    return U, np.array(X), np.array(Y)


def numpy_kalman(U: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The textbook Kalman filter (predict, then K = P C' (C P C' + R)^-1, P = (I - K C) P): means and covariances."""
    Ad, Bd = radau_map(A_LIN, B_LIN, H_LIN)
    Cm, R = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 2.0]]), np.diag(list(R_LIN.values()))
    x, P = X0_PRIOR.copy(), np.diag(list(P0_LIN.values()))
    xs, Ps = [], []
    for k, y in enumerate(Y):
        if k:
            x, P = Ad @ x + Bd @ U[k - 1], Ad @ P @ Ad.T + Q_LIN
        K = P @ Cm.T @ np.linalg.inv(Cm @ P @ Cm.T + R)
        x, P = x + K @ (y - Cm @ x), (np.eye(3) - K @ Cm) @ P
        xs.append(x)
        Ps.append(P)
    return np.array(xs), np.array(Ps)


def run_estimator(est, U: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, list[dict]]:
    est.reset()
    out = [est.update(y, None if k == 0 else U[k - 1]) for k, y in enumerate(Y)]
    return np.array([x for x, _ in out]), [d for _, d in out]


def test_the_radau_reference_is_the_controllers_step():
    """The Pade map is the step the estimators take (so the KF below is independent of controllers.radau)."""
    ekf = EKF(problem_of(linear_model(), H_LIN, np.zeros(3), np.zeros(1)), SENSORS)
    Ad, Bd = radau_map(A_LIN, B_LIN, H_LIN)
    x, u = np.array([0.4, -1.0, 2.0]), np.array([0.3])
    x_next, A = ekf.model.predict(x, u)
    np.testing.assert_allclose(x_next, Ad @ x + Bd @ u, rtol=0, atol=1e-12)
    np.testing.assert_allclose(A, Ad, rtol=0, atol=1e-12)


def test_the_step_jacobian_by_the_implicit_function_theorem_is_casadis_through_the_newton_solve():
    """On the train (246 states, away from and at its steady state): A from the collocation equations' sparse QR
    equals casadi's jacobian of the rootfinder's output to 1e-12 (measured 4e-15), and F is the OCP's step."""
    from controllers import distillation as D
    from scenarios import distillation_study as S
    pb = D.problem(N=2)
    m = SampledModel(pb, S.SENSORS)
    x, u = ca.MX.sym("x", m.nx), ca.MX.sym("u", m.nu)
    x_next = m.radau(x, u, m.p)[0]
    through_newton = ca.Function("A", [x, u], [x_next, ca.jacobian(x_next, x)])
    for x0 in (S.TRAIN.x0, pb.x_ss):
        F, A = m.predict(x0, pb.u_ss)
        F_ref, A_ref = (np.asarray(v) for v in through_newton(x0, pb.u_ss))
        np.testing.assert_array_equal(F, F_ref.ravel())
        np.testing.assert_allclose(A, A_ref, rtol=0, atol=1e-12)
        assert np.abs(A_ref).max() > 1.0  # a real Jacobian (its diagonal ~ 1, couplings between the trays)
        np.testing.assert_array_equal(m.advance(x0, pb.u_ss), F)


def test_an_evaluation_is_the_functions_call():
    """`Evaluation` (the buffer interface) gives Function's own values, dense, in its shapes: a 2 x 3 matrix input
    read column-major, an output with structural zeros, repeated calls independent (returned arrays are copies);
    a sparse input is refused by name."""
    M, v = ca.SX.sym("M", 2, 3), ca.SX.sym("v", 2)
    zero = ca.SX(1, 1)  # a structural zero
    f = ca.Function("f", [M, v], [ca.blockcat([[zero, M[0, 1] * v[0]], [M[1, 2] * v[1], zero]]), ca.sum2(M) * v[0]])
    assert f.nnz_out(0) == 2
    ev = Evaluation(f)
    A, b = np.arange(6.0).reshape(2, 3), np.array([2.0, -1.0])
    first = ev(A, b)
    ev(2 * A, b)
    for ours, ref in zip(first, f(A, b)):
        assert ours.shape == ref.shape
        np.testing.assert_array_equal(ours, np.asarray(ref))
    with pytest.raises(ControllerError, match="inputs \\['s'\\] are sparse"):
        Evaluation(ca.Function("g", [ca.SX.sym("s", ca.Sparsity.diag(2))], [ca.SX(1)], ["s"], ["o"]))


@pytest.mark.parametrize("elements", [2, 5])
def test_the_ekf_predicts_a_sample_over_several_elements(elements):
    """elements = n: F is n Radau elements of h/n and A = dF/dx their chain, against the Pade map of h/n to the n-th
    power (independent of controllers.radau), and closer to exp(h A) than one element of h."""
    from scipy.linalg import expm
    ekf = EKF(problem_of(linear_model(), H_LIN, np.zeros(3), np.zeros(1)), SENSORS, elements=elements)
    Ad, Bd = radau_map(A_LIN, B_LIN, H_LIN / elements)
    x, u = np.array([0.4, -1.0, 2.0]), np.array([0.3])
    x_ref, A_ref = x.copy(), np.eye(3)
    for _ in range(elements):
        x_ref, A_ref = Ad @ x_ref + Bd @ u, Ad @ A_ref
    x_next, A = ekf.model.predict(x, u)
    np.testing.assert_allclose(x_next, x_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(A, A_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ekf.model.advance(x, u), x_next, rtol=0, atol=1e-14)
    one = EKF(problem_of(linear_model(), H_LIN, np.zeros(3), np.zeros(1)), SENSORS).model.predict(x, u)[1]
    assert np.abs(A - expm(H_LIN * A_LIN)).max() < np.abs(one - expm(H_LIN * A_LIN)).max()
    assert ekf.manifest["elements"] == elements


@pytest.mark.parametrize("elements", [0, 1.5, True])
def test_bad_elements_are_named(elements):
    with pytest.raises(OptionError, match="elements"):
        EKF(problem_of(linear_model(), H_LIN, np.zeros(3), np.zeros(1)), SENSORS, elements=elements)


# The first 5 inputs (LT1, VB1, D1, B1, LT2, VB2, D2, B2) of the eMPC-sc 0.9 loop from the installed sensors
# (docs/results/table4-of, nominal), rounded: drums swung between their bounds within a sample.
TRAIN_INPUTS = [[0.951, 3.605, 2.911, 2.845, 7.119, 7.045, 0.0, 1.882],
                [2.336, 2.69, 0.0, 3.069, 7.603, 10.0, 2.055, 0.044],
                [3.668, 3.866, 0.051, 0.0, 7.644, 9.517, 1.873, 0.0],
                [3.353, 2.852, 0.0, 0.0, 0.588, 7.937, 7.849, 0.0],
                [3.234, 5.356, 2.123, 0.0, 0.607, 5.248, 4.141, 0.624]]


class _Replay:
    """A controller that applies TRAIN_INPUTS whatever it reads (the train's 246 states)."""

    def __init__(self, state_names) -> None:
        self.input_names, self.measurement_names = tuple(F_TRAIN.MANIPULATED), tuple(state_names)

    def reset(self) -> None:
        pass

    def control(self, k, t, y):
        return np.array(TRAIN_INPUTS[k]), {}


def train_estimate_errors(distillation_fmu, elements: int) -> tuple[float, float]:
    """Largest |xhat - x| over t_1..t_4 of the EKF from the 15 installed sensors (sigma 1e-3, seed 7) on the FMU
    plant under TRAIN_INPUTS: (compositions, holdups [kmol])."""
    from controllers import distillation as D
    from cosim.plants.fmu import FMUPlant
    from scenarios import distillation_study as S
    from scenarios.sensing import Sensing
    pb = D.problem(N=2)
    sensed = Sensing(S.SENSORS, dict.fromkeys(S.SENSORS, 1e-3), "ekf", 10, elements)
    loop = sensed.controller(pb, _Replay(pb.model.state_names), q=S.ESTIMATOR_Q, x0=S.TRAIN.x0)
    with FMUPlant(distillation_fmu) as plant:
        res = S.TRAIN.run(plant, loop, len(TRAIN_INPUTS), sensed.realization(S.TRAIN, 7, S.K + 1, False))
    names = pb.model.state_names
    err = np.array([[res.diagnostics[f"xhat:{n}"][k] - res.output(n)[k] for n in names] for k in range(1, 5)])
    held = np.array([".M[" in n for n in names])
    return float(np.abs(err[:, ~held]).max()), float(np.abs(err[:, held]).max())


def test_on_the_train_the_estimate_error_is_the_one_element_discretization_error(distillation_fmu):
    """With one 1-min Radau element per sample (the controller's step) the EKF's estimate carries that element's
    error against the FMU plant (CVODE) in the unmeasured tray holdups: measured 0.0296 kmol and 0.0124 in a
    composition by t_4; four elements of 15 s take both to about the sensors' sigma 1e-3 (measured 0.0011 kmol,
    0.0012; two elements 0.0055, 0.0030) (docs/notes/output-feedback-gap.md)."""
    one = train_estimate_errors(distillation_fmu, 1)
    four = train_estimate_errors(distillation_fmu, 4)
    assert one[1] > 0.02 and one[0] > 0.008
    assert four[1] < 0.003 and four[0] < 0.003


def test_ekf_on_a_linear_model_is_the_kalman_filter():
    """Means and covariances over 25 samples equal the numpy KF's to 1e-10 (the Joseph form and the standard form
    agree in exact arithmetic; the rest is round-off and the step's Newton tolerance 1e-12;
    measured 1.2e-14)."""
    U, _, Y = linear_data(25, seed=3)
    ekf = EKF(problem_of(linear_model(), H_LIN, np.zeros(3), np.zeros(1)), SENSORS, Q=Q_LIN, R=R_LIN, P0=P0_LIN,
              x0=X0_PRIOR)
    xs, diags = run_estimator(ekf, U, Y)
    x_ref, P_ref = numpy_kalman(U, Y)
    np.testing.assert_allclose(xs, x_ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(ekf.P, P_ref[-1], rtol=0, atol=1e-10)
    np.testing.assert_allclose([[d[f"P:x{i + 1}"] for i in range(3)] for d in diags],
                               [np.diag(P) for P in P_ref], rtol=0, atol=1e-10)


@pytest.mark.parametrize("nlp_solver", ["auto", "ipopt"])
@pytest.mark.parametrize("N_e", [1, 4])
def test_mhe_with_the_ekf_arrival_cost_is_the_kalman_filter_on_a_linear_gaussian_model(N_e, nlp_solver):
    """Linear model, Gaussian noise, no bounds: the window's objective is the negative log posterior of its states
    given its data and a prior that summarizes all earlier data exactly (the lagged KF's), so its last node is the
    KF's mean (Rao, Rawlings & Mayne 2003). The NLP is an unconstrained QP, which IPOPT solves by one exact Newton
    step, and "auto"'s sqpmethod by one SQP step (1 iteration each, measured): agreement to 1e-10 (measured 6e-15),
    while the window grows (k < N_e) and while it slides."""
    U, _, Y = linear_data(12, seed=5)
    mhe = MHE(problem_of(linear_model(), H_LIN, np.zeros(3), np.zeros(1)), SENSORS, N_e, Q=Q_LIN, R=R_LIN,
              P0=P0_LIN, x0=X0_PRIOR, nlp_solver=nlp_solver)
    assert mhe.nlp_method == ("sqpmethod" if nlp_solver == "auto" else "ipopt")
    xs, diags = run_estimator(mhe, U, Y)
    x_ref, _ = numpy_kalman(U, Y)
    assert all(d["est_success"] for d in diags) and diags[0]["est_cold"] and not diags[-1]["est_cold"]
    assert all(d["est_iterations"] == 1 for d in diags)
    np.testing.assert_allclose(xs, x_ref, rtol=0, atol=1e-10)


def test_mhe_keeps_its_state_bounds():
    """A bound the true x2 keeps (x2 >= -1.14; its least value is -1.1345) and the KF breaks (-1.1499 at k = 6): every
    MHE estimate keeps it (IPOPT's result is projected onto the bounds), and at k = 6 the MHE is closer to the truth."""
    U, X, Y = linear_data(12, seed=5)
    x_kf, _ = numpy_kalman(U, Y)
    mhe = MHE(problem_of(linear_model(), H_LIN, np.zeros(3), np.zeros(1)), SENSORS, 4, Q=Q_LIN, R=R_LIN,
              P0=P0_LIN, x0=X0_PRIOR, x_lb={"x2": -1.14})
    xs, diags = run_estimator(mhe, U, Y)
    assert all(d["est_success"] for d in diags)
    assert X[:, 1].min() > -1.14 and x_kf[6, 1] < -1.145
    assert np.all(xs[:, 1] >= -1.14)
    assert abs(xs[6, 1] - X[6, 1]) < abs(x_kf[6, 1] - X[6, 1])


def second_order_cstr() -> ModelDefinition:
    """The CSTR with a second-order reaction k cA^2: nonlinear in the state, so the EKF's linearization is inexact."""
    base = cstr.definition()
    def rhs(x, u, p):
        q, (V, k, cAf) = u[0], (p[0], p[1], p[2])
        return ca.vertcat(q / V * (cAf - x[0]) - k * x[0] ** 2, -q / V * x[1] + k * x[0] ** 2)
    return ModelDefinition(name="cstr2", states=base.states, inputs=base.inputs, parameters=base.parameters, rhs=rhs)


def noise_free_run(est, n: int, x_true0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Estimates and true states of the second-order CSTR under a varying q, simulated by the estimator's own step."""
    x, u, X, Xhat = x_true0.copy(), None, [], []
    est.reset()
    for k in range(n):
        xhat, d = est.update(x[[1]], u)
        assert d.get("est_success", True), d["est_status"]
        X.append(x)
        Xhat.append(xhat)
        u = np.array([12.0 + 6.0 * np.sin(0.7 * k)])
        x = est.model.predict(x, u)[0]
    return np.array(Xhat), np.array(X)


def test_mhe_without_noise_recovers_the_true_state():
    """From cB alone, no noise, a model nonlinear in cA. With the true prior the true trajectory has zero cost: the
    MHE returns it at every sample to IPOPT's tolerance (1e-7; measured 1e-10). From a prior 0.15 mol/L off with a
    weak weight (P0 = 1), the error falls below 1e-6 mol/L once the window is full (k >= N_e = 5; measured 3e-8) and
    below 1e-9 by k = 14 (measured 1e-13); at k = 1 the MHE, which re-linearizes on its window, is 10 times closer
    on cA than the EKF (measured 9.7e-5 against 1.6e-3 mol/L)."""
    pb = problem_of(second_order_cstr(), C.H, C.X_SS, C.U_SS)
    options = dict(Q={"cA": 1e-4, "cB": 1e-4}, R={"cB": 1e-4})
    exact = MHE(pb, ["cB"], 5, P0={"cA": 1e-2, "cB": 1e-2}, x0=C.X0, **options)
    xhat, x = noise_free_run(exact, 12, C.X0)
    np.testing.assert_allclose(xhat, x, rtol=0, atol=1e-7)
    off = dict(P0={"cA": 1.0, "cB": 1.0}, x0=C.X0 + np.array([0.15, -0.15]), **options)
    xhat, x = noise_free_run(MHE(pb, ["cB"], 5, **off), 15, C.X0)
    err = np.abs(xhat - x)
    assert np.all(err[5:] < 1e-6) and np.all(err[-1] < 1e-9)
    xhat_ekf, _ = noise_free_run(EKF(pb, ["cB"], **off), 2, C.X0)
    assert err[1, 0] < 0.1 * abs(xhat_ekf[1, 0] - x[1, 0])


def test_a_qp_window_is_solved_by_sqpmethod_to_ipopts_estimates():
    """The CSTR (28) is affine in the state for given q and cB is a state, so its window is a QP: "auto" takes
    sqpmethod with qrqp, IPOPT's estimates to IPOPT's tol 1e-8 over 12 noisy samples (measured 8e-10) with
    one SQP iteration each; the second-order CSTR's window is not a QP and goes to IPOPT. A misspelt nlp_solver is
    named with the valid ones."""
    rng = np.random.default_rng(1)
    Y, U = 0.52 + 0.01 * rng.standard_normal((12, 1)), 12.0 + 3.0 * rng.standard_normal((11, 1))
    runs = {}
    for name in ("auto", "ipopt"):
        mhe = MHE(C.problem(N=2), ["cB"], 5, x0=C.X0, nlp_solver=name)
        runs[name] = run_estimator(mhe, U, Y)
        assert mhe.manifest["nlp_solver"] == {"auto": "sqpmethod/qrqp", "ipopt": "ipopt"}[name]
        assert all(d["est_success"] for d in runs[name][1])
    assert all(d["est_iterations"] == 1 for d in runs["auto"][1][1:])
    np.testing.assert_allclose(runs["auto"][0], runs["ipopt"][0], rtol=0, atol=1e-8)
    assert MHE(problem_of(second_order_cstr(), C.H, C.X_SS, C.U_SS), ["cB"], 2).nlp_method == "ipopt"
    with pytest.raises(OptionError, match="nlp_solver='qrqp'; valid: auto, ipopt"):
        MHE(C.problem(N=2), ["cB"], 2, nlp_solver="qrqp")


@pytest.mark.parametrize("samples", [3, 8], ids=["growing window", "sliding window"])
def test_mhe_sensitivity_is_first_order_against_a_resolve(samples):
    """Advanced-step MHE's update z_N + K dy against the re-solved window, on the nonlinear CSTR with noise: the
    error falls as |dy|^2 (one decade of dy, two of error: ratio 100 within 20 %; measured 99.95 and 99.99), and K
    is the central finite difference of the re-solves (step 1e-4) to 1e-8 (measured 2e-12)."""
    pb = problem_of(second_order_cstr(), C.H, C.X_SS, C.U_SS)
    mhe = MHE(pb, ["cB"], 5, Q={"cA": 1e-4, "cB": 1e-4}, R={"cB": 1e-4}, P0={"cA": 1e-2, "cB": 1e-2}, x0=C.X0)
    rng = np.random.default_rng(0)
    x, u = C.X0.copy(), None
    for k in range(samples):
        mhe.update(x[[1]] + 0.01 * rng.standard_normal(1), u)
        u = np.array([12.0 + 6.0 * np.sin(0.7 * k)])
        x = mhe.model.predict(x, u)[0] + 0.01 * rng.standard_normal(2)
    y = x[[1]]
    mhe.push(y, u)
    z_N, _ = mhe.solve()
    K = mhe.sensitivity()[:, 0]

    def resolved(dy: float) -> np.ndarray:
        mhe.replace_newest(y + dy)
        return mhe.solve()[0]

    errors = [np.max(np.abs(resolved(dy) - z_N - K * dy)) for dy in (1e-2, 1e-3)]
    assert errors[0] / errors[1] == pytest.approx(100.0, rel=0.2)
    np.testing.assert_allclose(K, (resolved(1e-4) - resolved(-1e-4)) / 2e-4, rtol=0, atol=1e-8)


@pytest.mark.parametrize("prepared", [False, True], ids=["k = 0 solved", "k = 0 prepared"])
def test_advanced_step_mhe_on_a_linear_model_is_the_mhe(prepared):
    """On the linear Gaussian data the window's NLP is a QP, so the sensitivity update is exact: the advanced-step
    estimates are the MHE's (and the KF's) to 1e-9 (measured 6e-15); every update after k = 0 is a sensitivity one,
    and k = 0's too after `prepare` (the first window solved with y_0 predicted from the prior)."""
    U, _, Y = linear_data(12, seed=5)
    make = lambda: MHE(problem_of(linear_model(), H_LIN, np.zeros(3), np.zeros(1)), SENSORS, 4, Q=Q_LIN,  # noqa: E731
                       R=R_LIN, P0=P0_LIN, x0=X0_PRIOR)
    reference, _ = run_estimator(make(), U, Y)
    est = AdvancedStepMHE(make())
    est.reset()
    if prepared:
        assert est.prepare()["est_bg_status"] == "Solve_Succeeded"
    xs, statuses = [], []
    for k, y in enumerate(Y):
        xhat, d = est.update(y, None if k == 0 else U[k - 1])
        xs.append(xhat)
        statuses.append(d["est_status"])
        if k < len(U):
            assert est.background(U[k])["est_bg_status"] == "Solve_Succeeded"
    assert statuses[0] == ("sensitivity update" if prepared else "Solve_Succeeded")
    assert set(statuses[1:]) == {"sensitivity update"}
    np.testing.assert_allclose(xs, reference, rtol=0, atol=1e-9)
    np.testing.assert_allclose(xs, numpy_kalman(U, Y)[0], rtol=0, atol=1e-9)


def test_a_dropped_background_result_is_replaced_by_a_solve():
    U, _, Y = linear_data(4, seed=5)
    est = AdvancedStepMHE(MHE(problem_of(linear_model(), H_LIN, np.zeros(3), np.zeros(1)), SENSORS, 2, Q=Q_LIN,
                              R=R_LIN, P0=P0_LIN, x0=X0_PRIOR))
    est.update(Y[0], None)
    est.background(U[0])
    est.drop_background()
    xhat, d = est.update(Y[1], U[0])
    assert d["est_status"] == "Solve_Succeeded" and d["est_iterations"] > 0
    np.testing.assert_allclose(xhat, numpy_kalman(U, Y)[0][1], rtol=0, atol=1e-9)
    with pytest.raises(Exception, match="background call assumed"):
        est.background(U[1])
        est.update(Y[2], U[1] + 1.0)


@pytest.mark.parametrize("kind", ["EKF", "MHE", "AdvancedStepMHE"])
def test_an_mx_model_gives_the_sx_estimates(kind):
    """A controller model in MX (as one that calls an FMU is, controllers.fmu_model) builds the same estimators:
    equal estimates over 8 samples to 1e-12 (measured 1e-16)."""
    rng = np.random.default_rng(0)
    Y, U = 0.5 + 0.1 * rng.standard_normal((8, 1)), 12.0 + rng.standard_normal((7, 1))
    make = {"EKF": lambda pb: EKF(pb, ["cB"], x0=C.X0), "MHE": lambda pb: MHE(pb, ["cB"], 3, x0=C.X0),
            "AdvancedStepMHE": lambda pb: AdvancedStepMHE(MHE(pb, ["cB"], 3, x0=C.X0))}[kind]
    runs = []
    for model in (cstr.definition(), dataclasses.replace(cstr.definition(), symbolic=ca.MX)):
        est = make(C.problem(N=2, model=model))
        est.reset()
        xs = []
        for k, y in enumerate(Y):
            xs.append(est.update(y, None if k == 0 else U[k - 1])[0])
            if kind == "AdvancedStepMHE" and k < len(U):
                est.background(U[k])
        runs.append(np.array(xs))
    np.testing.assert_allclose(runs[1], runs[0], rtol=0, atol=1e-12)


def test_observability_from_the_cstr_equations():
    """(28a): dcA/dt = q/V (cAf - cA) - k cA has no cB, and cA is not an output of cB: from cA alone cB cannot be seen;
    from cB alone both can (dcB/dt has k cA)."""
    model = cstr.definition()
    assert unobservable_states(model, ["cA"], C.X_SS, C.U_SS) == ["cB"]
    assert unobservable_states(model, ["cB"], C.X_SS, C.U_SS) == []
    assert unobservable_states(model, ["cA", "cB"], C.X_SS, C.U_SS) == []
    with pytest.raises(OptionError, match=r"--measure cA: .*cannot see cB"):
        check_observable(model, ["cA"], C.X_SS, C.U_SS)
    check_observable(model, ["cB"], C.X_SS, C.U_SS)


def test_observability_of_the_linear_model_through_an_output():
    """x2 enters x1' and x3' (A[0,1], A[2,1]), x3 enters x2': everything is seen through x1, or through y13 = x1 + 2 x3.
    Without A[0,1] and A[2,1], x1' = -0.5 x1 sees nothing else, and y13 sees x1 and x3, never x2."""
    origin = (np.zeros(3), np.zeros(1))
    assert unobservable_states(linear_model(), ["x1"], *origin) == []
    assert unobservable_states(linear_model(), ["y13"], *origin) == []
    hidden = A_LIN.copy()
    hidden[0, 1] = hidden[2, 1] = 0.0
    assert unobservable_states(linear_model(hidden), ["x1"], *origin) == ["x2", "x3"]
    assert unobservable_states(linear_model(hidden), ["y13"], *origin) == ["x2"]


def test_the_rank_test_accepts_what_the_kalman_filter_cannot_see_on_the_train():
    """The purities and the two column holdups pass the rank test, yet the steady-state Kalman filter (Q = R = 1e-6,
    the benchmark's) leaves the split of column 2's holdup between its drums at a std of 36 kmol (measured); the 15
    installed sensors (SENSORS) bring every state within 1.5 times the per-sample noise std 1e-3 (measured 1.43e-3)."""
    from controllers import distillation as D
    from controllers.estimators.observability import kalman_std
    from scenarios import distillation_study as S
    pb = D.problem(N=2)
    totals = ("xD1_A", "xD2_B", "xB2_C", "col1.holdup", "col2.holdup")
    Q = np.eye(len(pb.x_ss)) * 1e-6
    std = {name: kalman_std(pb, sensors, Q, np.eye(len(sensors)) * 1e-6) for name, sensors in
           (("totals", totals), ("installed", S.SENSORS))}
    assert unobservable_states(pb.model, totals, pb.x_ss, pb.u_ss, pb.p) == []
    names = pb.model.state_names
    assert std["totals"].max() > 10.0 and names[int(np.argmax(std["totals"]))] == "col2.M[1]"
    assert 1e-3 < std["installed"].max() < 1.5e-3


def test_observable_basis_of_a_rotated_kalman_decomposition():
    """A = T [[A11, 0], [A21, A22]] T', C = [C1, 0] T' with random blocks: the observable subspace is the span of
    T's first r columns (r = the size of A11, (A11, C1) generically observable). Over 100 random systems of 8 states
    the basis has r columns and spans it to 1e-8 (where numpy's matrix_rank of the observability matrix, built from
    powers up to A^7, was measured to miscount)."""
    rng = np.random.default_rng(1)
    n = 8
    for _ in range(100):
        r, p = int(rng.integers(1, n)), int(rng.integers(1, 3))
        A = np.block([[rng.standard_normal((r, r)), np.zeros((r, n - r))],
                      [rng.standard_normal((n - r, r)), rng.standard_normal((n - r, n - r))]])
        Cm = np.hstack([rng.standard_normal((p, r)), np.zeros((p, n - r))])
        T = np.linalg.qr(rng.standard_normal((n, n)))[0]
        V = observable_basis(T @ A @ T.T, Cm @ T.T)
        W = T[:, :r]
        assert V.shape[1] == r and np.linalg.norm(W - V @ (V.T @ W)) < 1e-8
        np.testing.assert_allclose(V.T @ V, np.eye(r), rtol=0, atol=1e-12)


def test_bad_sensors_and_covariances_are_named():
    pb = C.problem(N=2)
    with pytest.raises(VariableError, match=r"sensor 'cb' .*did you mean cB"):
        EKF(pb, ["cb"])
    with pytest.raises(OptionError, match="EKF R: must be finite and positive definite"):
        EKF(pb, ["cB"], R={"cB": 0.0})
    with pytest.raises(VariableError, match="EKF Q: no variable 'cC'"):
        EKF(pb, ["cB"], Q={"cC": 1.0})
    with pytest.raises(OptionError, match="MHE N_e=0"):
        MHE(pb, ["cB"], 0)


SIGMA_CB = 0.005  # [mol/L] measurement noise on cB
TUNING = dict(Q={"cA": 1e-4, "cB": 1e-4}, R={"cB": SIGMA_CB ** 2}, P0={"cA": 1e-4, "cB": 1e-4}, x0=C.X0)


def noisy_cb(seed: int) -> Realization:
    """Table 2's state noise of `seed` (the same w_k as CC.noise(seed): drawn first) and v_k ~ N(0, SIGMA_CB^2) on
    cB, drawn after it from the same stream (the master's MeasurementNoise adds it to the controller's y)."""
    return dataclasses.replace(CC.CSTR.disturbances, measurements={"cB": SIGMA_CB}).realize(CC.K + 1, C.H, seed)


@pytest.fixture(scope="module")
def cstr_output_feedback(cstr_fmu_file):
    """eMPC-sc 0.99 on the CSTR FMU with Table 2's state noise (seed 0): from the full state, and from cB alone
    (noise sigma 0.005 from the master, seed 0) through the EKF and the MHE (N_e = 10), tuned to the noise:
    Q = 0.01^2, R = 0.005^2, prior at the true x_0 with P0 = 0.01^2."""
    from cosim.plants.fmu import FMUPlant
    plant = FMUPlant(cstr_fmu_file)
    options = dict(sample_time=C.H, n_steps=10, start_values=CC.START)
    runs = {"full": run_closed_loop(plant, MPC(C.problem(), F.stabilizing(0.99)), disturbances=CC.noise(0),
                                    **options)}
    for name, est in (("ekf", EKF(C.problem(), ["cB"], **TUNING)), ("mhe", MHE(C.problem(), ["cB"], 10, **TUNING))):
        ctrl = OutputFeedback(est, MPC(C.problem(), F.stabilizing(0.99)))
        runs[name] = run_closed_loop(plant, ctrl, disturbances=noisy_cb(0), **options)
    as_mhe = AdvancedStepMHE(MHE(C.problem(), ["cB"], 5, **TUNING))
    ctrl = output_feedback(as_mhe, MPC(C.problem(), F.stabilizing(0.99)))
    runs["as-mhe"] = run_closed_loop(plant, ctrl, disturbances=noisy_cb(0), **options)
    plant.close()
    return runs


def test_output_feedback_from_cb_costs_close_to_the_full_state_loop(cstr_output_feedback):
    """Table 2's sum within 1 % of the full-state loop's (measured 0.151 % for every estimator, with v_k from the
    master's stream of seed 0; 0.504 % with the former test wrapper's separate stream of seed 1; the issue's goal is
    0.5 %), cA's RMSE below 0.01 mol/L (measured 0.0066, against the state noise's 0.01). The v:cB column is the
    realization's, the recorded outputs the plant's own."""
    runs = cstr_output_feedback
    full = CC.accumulated_cost(runs["full"])
    for name in ("ekf", "mhe", "as-mhe"):
        r = runs[name]
        d = r.diagnostics
        assert np.all(d["success"]) and not np.any(d["fallback"])
        assert CC.accumulated_cost(r) == pytest.approx(full, rel=1e-2)
        assert CC.accumulated_cost(r) != full  # the estimate, not the state, drove it
        rmse = np.sqrt(np.mean((d["xhat:cA"] - r.output("cA")[:-1]) ** 2))
        assert rmse < 0.01
        assert np.all(d["est_time"] > 0)
        assert np.all(d["online_latency"] >= d["est_time"])  # the estimator runs inside the timed control call
        np.testing.assert_array_equal(r.disturbances[:, r.disturbance_names.index("v:cB")],
                                      noisy_cb(0).measurements["cB"][:10])
        np.testing.assert_array_equal(r.disturbances[:, :2], runs["full"].disturbances)  # the same w_k
    assert np.all(runs["mhe"].diagnostics["est_success"])


def test_on_the_cstr_the_mhe_is_the_ekf(cstr_output_feedback):
    """The CSTR is linear in the state for a given q and the bounds cA, cB >= 0 stay inactive: with the filtering
    arrival cost the MHE's estimates (N_e = 10, and advanced-step with N_e = 5) are the EKF's (1e-8: IPOPT's tolerance
    and its barrier on the inactive bounds; measured 1.4e-11)."""
    ekf, mhe = cstr_output_feedback["ekf"].diagnostics, cstr_output_feedback["mhe"].diagnostics
    as_mhe = cstr_output_feedback["as-mhe"].diagnostics
    assert list(as_mhe["est_status"][1:]) == ["sensitivity update"] * 9
    for n in ("cA", "cB"):
        np.testing.assert_allclose(mhe[f"xhat:{n}"], ekf[f"xhat:{n}"], rtol=0, atol=1e-8)
        np.testing.assert_allclose(as_mhe[f"xhat:{n}"], ekf[f"xhat:{n}"], rtol=0, atol=1e-8)


def test_output_feedback_around_the_advanced_step_controller(cstr_fmu_file):
    """`output_feedback` gives an advanced-step controller its background calls: prepared at the prior mean, each
    input the sensitivity-corrected one, applied one 1 s tick late (the EKF and the update take well under a second),
    the cost within 1 % of the ideal output-feedback loop's (measured 0.034 %, 6 steps, N = 40)."""
    from cosim.plants.fmu import FMUPlant
    plant = FMUPlant(cstr_fmu_file)
    options = dict(sample_time=C.H, n_steps=6, disturbances=noisy_cb(0), start_values=CC.START, substeps=60)
    pb = C.problem(N=40)  # a shorter horizon than the paper's 100 keeps the test fast; the mechanism is the same
    ideal_ctrl = output_feedback(EKF(pb, ["cB"], **TUNING), MPC(pb, F.stabilizing(0.99)))
    ctrl = output_feedback(EKF(pb, ["cB"], **TUNING), AdvancedStepMPC(pb, F.stabilizing(0.99)))
    assert type(ideal_ctrl) is OutputFeedback and isinstance(ctrl, BackgroundOutputFeedback)
    ideal = run_closed_loop(plant, ideal_ctrl, **options)
    advanced = run_closed_loop(plant, ctrl, timing=Timing("advanced-step", time_unit=60.0), **options)
    plant.close()
    d = advanced.diagnostics
    assert np.all(d["deadline_met"]) and not np.any(d["fallback"])
    np.testing.assert_allclose(d["applied_delay"], [0.0] + [1 / 60] * 5)
    assert CC.accumulated_cost(advanced) == pytest.approx(CC.accumulated_cost(ideal), rel=1e-2)
    assert np.max(np.abs(advanced.input("q") - ideal.input("q"))) > 1e-3  # corrected predictions, not re-solves
