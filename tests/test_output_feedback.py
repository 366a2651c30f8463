"""Output feedback in the master: measurement noise v_k as a manipulator, the v:/xhat: columns in the files and the
plot, and the one check that refuses a bad sensor set, sigma or horizon before any solve."""
from __future__ import annotations

import json

import matplotlib.image
import numpy as np
import pytest

from controllers import cstr as C
from controllers import formulations as F
from controllers.estimators.ekf import EKF
from controllers.mpc import MPC
from controllers.output_feedback import OutputFeedback, check_output_feedback, measurement_noise
from cosim.disturbances import DisturbanceModel, Realization
from cosim.errors import OptionError, VariableError
from cosim.manipulators import MeasurementNoise
from cosim.master import PIController, run_closed_loop
from cosim.plots import plot_closed_loop
from cosim.results import Result, result_from_csv
from fmus import cstr
from scenarios import cstr_common as CC

SIGMA = 0.005  # [mol/L]


def test_measurement_noise_adds_v_to_the_named_sensors_of_a_copy():
    v = np.array([0.1, -0.2, 0.3])
    noise = MeasurementNoise({"cB": v}, ("cA", "cB"))
    y = np.array([1.0, 2.0])
    assert noise.measure(1, y).tolist() == [1.0, 1.8]
    assert y.tolist() == [1.0, 2.0] and list(noise.columns) == ["v:cB"]


def test_measurement_draws_come_after_the_others_of_the_seed():
    """Adding v_k leaves the seed's w_k as they were (common random numbers between full-state and output-feedback
    loops); v_k is N(0, sigma^2) from the same stream after them; save/load keeps it and the digest sees it."""
    states = {"cA": 0.01, "cB": 0.01}
    plain = DisturbanceModel(states=states).realize(50, 1.0, 7)
    noisy = DisturbanceModel(states=states, measurements={"cB": SIGMA}).realize(50, 1.0, 7)
    for name in states:
        np.testing.assert_array_equal(noisy.states[name], plain.states[name])
    rng = np.random.default_rng(7)
    rng.normal(size=100)
    np.testing.assert_allclose(noisy.measurements["cB"], SIGMA * rng.normal(size=50), rtol=0, atol=1e-17)
    assert noisy.digest() != plain.digest()
    assert plain.digest() == Realization(seed=7, n_steps=50, states=plain.states).digest()


def test_a_realization_with_measurement_noise_survives_save_and_load(tmp_path):
    w = DisturbanceModel(measurements={"cB": SIGMA}).realize(5, 1.0, 2)
    w.save(tmp_path / "w.npz")
    back = Realization.load(tmp_path / "w.npz")
    np.testing.assert_array_equal(back.measurements["cB"], w.measurements["cB"])
    assert back.digest() == w.digest()


@pytest.mark.parametrize("sigma", [-0.1, float("nan"), float("inf")])
def test_a_bad_measurement_sigma_is_refused_by_the_model(sigma):
    with pytest.raises(OptionError, match=r"disturbance measurements\['cB'\]: standard deviation must be a finite"):
        DisturbanceModel(measurements={"cB": sigma})


def pi_on_cb(plant, w: Realization, n_steps: int, **options) -> Result:
    """A PI loop on cB (its error is setpoint - the y it read), from the paper's x_0."""
    pi = PIController("q", "cB", 0.6, 5.0, 3.0, C.H, 15.0, 10.0, 20.0)
    return run_closed_loop(plant, pi, sample_time=C.H, n_steps=n_steps, disturbances=w, start_values=CC.START,
                           **options)


def test_the_controller_reads_y_plus_v_and_the_files_keep_the_true_outputs(cstr_fmu, fmu_plant, tmp_path):
    plant = fmu_plant(cstr_fmu)
    w = DisturbanceModel(measurements={"cB": SIGMA}).realize(4, C.H, 3)
    truth = pi_on_cb(plant, Realization.none(4), 4)
    res = pi_on_cb(plant, w, 4, out_dir=tmp_path / "run")
    v = w.measurements["cB"]
    np.testing.assert_allclose(res.diagnostics["error"], 0.6 - (res.output("cB")[:-1] + v), rtol=0, atol=1e-15)
    assert res.output("cB")[0] == truth.output("cB")[0] == CC.START["cB"]  # recorded: the plant's, not y_0 + v_0
    assert np.abs(res.input("q") - truth.input("q")).max() > 1e-4  # the noise reached the controller
    for back in (result_from_csv(tmp_path / "run" / "result.csv"), Result.from_npz(tmp_path / "run" / "result.npz")):
        assert back.disturbance_names == ("v:cB",)
        np.testing.assert_allclose(back.disturbances[:, 0], v, rtol=1e-12, atol=0)
        np.testing.assert_allclose(back.outputs, res.outputs, rtol=1e-12, atol=0)
    assert json.loads((tmp_path / "run" / "manifest.json").read_text())["measurement_noise"] == ["v:cB"]


def test_noise_on_a_sensor_the_controller_does_not_read_is_refused(cstr_fmu, fmu_plant):
    w = DisturbanceModel(measurements={"cA": SIGMA}).realize(2, C.H, 0)
    with pytest.raises(VariableError, match=r"unknown noisy sensor .*'cA'.*valid: cB"):
        pi_on_cb(fmu_plant(cstr_fmu), w, 2)


def test_estimates_land_in_the_files_and_the_plot(cstr_fmu, fmu_plant, tmp_path):
    """xhat:NAME in CSV and NPZ beside the true states and v:cB; the figure gains one panel (estimate, truth,
    measurement): 2.3 in more at the 120 dpi cosim.plots writes."""
    pb = C.problem(N=10)
    ctrl = OutputFeedback(EKF(pb, ["cB"], R={"cB": SIGMA ** 2}, x0=C.X0), MPC(pb, F.stabilizing(0.99)))
    w = DisturbanceModel(measurements={"cB": SIGMA}).realize(3, C.H, 0)
    res = run_closed_loop(fmu_plant(cstr_fmu), ctrl, sample_time=C.H, n_steps=3, disturbances=w,
                          start_values=CC.START, out_dir=tmp_path / "run")
    header = (tmp_path / "run" / "result.csv").read_text().splitlines()[0].split(",")
    assert {"cA", "cB", "v:cB", "xhat:cA", "xhat:cB", "P:cA", "est_time"} <= set(header)
    back = Result.from_npz(tmp_path / "run" / "result.npz")
    np.testing.assert_allclose(back.diagnostics["xhat:cA"], res.diagnostics["xhat:cA"], rtol=1e-12, atol=0)
    assert np.abs(res.diagnostics["xhat:cB"] - res.output("cB")[:-1]).max() < 5 * SIGMA
    with_estimates = matplotlib.image.imread(plot_closed_loop(res, tmp_path / "a.png"))
    res.diagnostics = {k: v for k, v in res.diagnostics.items() if not k.startswith("xhat:")}
    without = matplotlib.image.imread(plot_closed_loop(res, tmp_path / "b.png"))
    assert with_estimates.shape[0] - without.shape[0] == pytest.approx(2.3 * 120, abs=2)


@pytest.mark.parametrize("kwargs, error, match", [
    (dict(sensors=["cb"]), VariableError, r"unknown --measure sensor .*'cb' \(did you mean 'cB'\?\)"),
    (dict(sensors=["cA"]), OptionError, r"--measure cA: .*cannot see cB"),
    (dict(noise={"cB": -0.1}), OptionError, r"--measurement-noise cB=-0.1: .*finite number >= 0"),
    (dict(noise={"cB": float("nan")}), OptionError, r"--measurement-noise cB=nan: .*finite number >= 0"),
    (dict(noise={"cA": 0.1}), OptionError, r"--measurement-noise cA=0.1: 'cA' is not measured; valid: cB"),
    (dict(horizon=11, n_steps=10), OptionError, r"--estimator-horizon 11: longer than the run's 10 steps"),
], ids=["not an output", "unobservable", "negative sigma", "nan sigma", "unmeasured", "horizon"])
def test_check_output_feedback_names_the_option(kwargs, error, match):
    options = {"sensors": ["cB"], "noise": {"cB": SIGMA}, "horizon": 10, "n_steps": 10, **kwargs}
    with pytest.raises(error, match=match):
        check_output_feedback(cstr.definition(), options.pop("sensors"), ("cA", "cB"), C.X_SS, C.U_SS, **options)


def test_a_good_setup_passes_the_check():
    check_output_feedback(cstr.definition(), ["cB"], ("cA", "cB"), C.X_SS, C.U_SS, noise={"cB": 0.0}, horizon=10,
                          n_steps=10)


def test_measurement_noise_option():
    assert measurement_noise("0.005", ["cA", "cB"]) == {"cA": 0.005, "cB": 0.005}
    assert measurement_noise("cB=0.005, cA=1e-2", ["cA", "cB"]) == {"cB": 0.005, "cA": 0.01}
    for bad in ("cB=", "cB:0.1", "x", "cB=0.1=2", ""):
        with pytest.raises(OptionError, match="--measurement-noise .*give one sigma"):
            measurement_noise(bad, ["cB"])


def test_make_estimator_tunes_r_to_the_noise():
    from controllers.estimators.advanced_step_mhe import AdvancedStepMHE
    from controllers.estimators.ekf import R_DEFAULT
    from controllers.estimators.mhe import MHE
    from controllers.output_feedback import make_estimator
    pb = C.problem(N=2)
    ekf = make_estimator("ekf", pb, ["cA", "cB"], {"cB": SIGMA}, q=1e-4, x0=C.X0)
    np.testing.assert_array_equal(np.diag(ekf.R), [R_DEFAULT, SIGMA ** 2])
    np.testing.assert_array_equal(np.diag(ekf.Q), [1e-4, 1e-4])
    mhe = make_estimator("mhe", pb, ["cB"], {"cB": SIGMA}, q=1e-4, x0=C.X0, N_e=3)
    assert isinstance(mhe, MHE) and mhe.N == 3
    assert isinstance(make_estimator("as-mhe", pb, ["cB"], {}, q=1e-4, x0=C.X0, N_e=2), AdvancedStepMHE)
    with pytest.raises(OptionError, match="--estimator 'kf': valid: ekf, mhe, as-mhe"):
        make_estimator("kf", pb, ["cB"], {}, q=1e-4, x0=C.X0)
