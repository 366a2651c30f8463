"""Resumable closed loops (cosim.checkpoint): a run stopped at a sample, by SIGKILL or an error, continued with
resume=True from its checkpoint gives the unbroken run's numbers bit for bit, on the CSTR FMU (eMPC-sc 0.99, the
Table 2 state noise), for the ideal MPC and the advanced-step loop; what cannot be resumed is refused by name."""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from controllers import cstr as C
from controllers import formulations as F
from controllers.advanced_step import AdvancedStepMPC
from controllers.estimators.ekf import EKF
from controllers.estimators.mhe import MHE
from controllers.mpc import MPC
from controllers.estimators.advanced_step_mhe import AdvancedStepMHE
from controllers.output_feedback import OutputFeedback, output_feedback
from cosim.checkpoint import CHECKPOINT, Checkpoint
from cosim.disturbances import DisturbanceModel, InputDisturbance, ParameterDisturbance, Realization
from cosim.errors import OptionError
from cosim.master import PIController, run_closed_loop
from cosim.plants.fmu import FMUPlant
from cosim.timing import Timing
from scenarios import cstr_common as CC
from tests.doubles import FirstOrderPlant

STEPS, STOP = 8, 4
# wall-clock columns: measured anew in every run, so a resumed run's differ from an unbroken one's (and so do the
# k >= STOP ones of the stopped run it holds); everything else is a function of the run's data alone
WALL_CLOCK = {"solve_time", "factor_time", "online_latency", "plant_time", "background_time", "background_budget"}
ESTIMATOR_CLOCK = frozenset({"est_time", "est_solve_time", "est_bg_time"})  # an estimator's wall times [s]
ADVANCED = dict(substeps=60, timing=Timing("advanced-step", time_unit=60.0))


class Stop(Exception):
    """Raised by StopAt: the run ends with an error after sample STOP - 1."""


class StopAt:
    """An observer that ends the run by an error once `k` samples are done (after their checkpoint is written)."""

    def __init__(self, k: int) -> None:
        self.k = k

    def observe(self, k0: int, k1: int, tables) -> None:
        if k1 == self.k:
            raise Stop(f"stopped after {k1} samples")

    def finish(self, result, error) -> None:
        pass


def options(n_steps: int = STEPS, seed: int = 0) -> dict:
    return dict(sample_time=C.H, n_steps=n_steps, disturbances=CC.noise(seed), start_values=CC.START)


@pytest.fixture(scope="module")
def plant(cstr_fmu_file):
    p = FMUPlant(cstr_fmu_file)
    yield p
    p.close()


@pytest.fixture(scope="module")
def unbroken(plant, tmp_path_factory):
    """The reference: the ideal eMPC-sc 0.99 loop run without a break, written to its run folder."""
    out = tmp_path_factory.mktemp("unbroken")
    return run_closed_loop(plant, MPC(C.problem(), F.stabilizing(0.99)), **options(), out_dir=out), out


def assert_same_run(a, b, wall_clock: frozenset[str] = frozenset()) -> None:
    """States, inputs, predictions and every diagnostic but the wall-clock ones (WALL_CLOCK and `wall_clock`) equal
    bit for bit (NaN as NaN)."""
    np.testing.assert_array_equal(a.time, b.time)
    np.testing.assert_array_equal(a.outputs, b.outputs)
    np.testing.assert_array_equal(a.inputs, b.inputs)
    np.testing.assert_array_equal(a.disturbances, b.disturbances)
    assert a.diagnostics.keys() == b.diagnostics.keys() and a.predictions.keys() == b.predictions.keys()
    for key in a.diagnostics.keys() - WALL_CLOCK - wall_clock:
        np.testing.assert_array_equal(a.diagnostics[key], b.diagnostics[key], err_msg=key)
    for key in a.predictions:
        np.testing.assert_array_equal(a.predictions[key], b.predictions[key], err_msg=key)
    assert CC.accumulated_cost(a) == CC.accumulated_cost(b)


def csv_rows(folder: Path) -> list[dict[str, str]]:
    with open(folder / "result.csv", newline="") as f:
        return [{k: v for k, v in row.items() if k not in WALL_CLOCK} for row in csv.DictReader(f)]


CHILD = textwrap.dedent("""
    import os, signal, sys
    from controllers import cstr as C, formulations as F
    from controllers.mpc import MPC
    from cosim.master import run_closed_loop
    from cosim.plants.fmu import FMUPlant
    from scenarios import cstr_common as CC

    class KillAt:
        def observe(self, k0, k1, tables):
            if k1 == {stop}:
                os.kill(os.getpid(), signal.SIGKILL)
        def finish(self, result, error):
            pass

    run_closed_loop(FMUPlant(sys.argv[1]), MPC(C.problem(), F.stabilizing(0.99)), sample_time=C.H, n_steps={steps},
                    disturbances=CC.noise(0), start_values=CC.START, out_dir=sys.argv[2], resume=True,
                    observers=[KillAt()])
""")


def test_a_run_killed_at_a_sample_resumes_to_the_unbroken_runs_numbers(plant, unbroken, cstr_fmu_file, tmp_path):
    """SIGKILL in a child process after sample 3: its partial folder holds the checkpoint of 4 samples and no result;
    resumed here, the run's Result, CSV (but its wall-clock columns) and cost are the unbroken run's, bit for bit."""
    ref, ref_dir = unbroken
    out = tmp_path / "run"
    child = subprocess.run([sys.executable, "-c", CHILD.format(stop=STOP, steps=STEPS), str(cstr_fmu_file), str(out)],
                           env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}, capture_output=True,
                           timeout=300)
    assert child.returncode == -signal.SIGKILL, child.stderr.decode()[-2000:]
    assert not (out / "result.npz").exists()
    assert Checkpoint.load(out / ".partial-run" / CHECKPOINT).samples == STOP
    res = run_closed_loop(plant, MPC(C.problem(), F.stabilizing(0.99)), **options(), out_dir=out, resume=True)
    assert_same_run(ref, res)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "completed" and manifest["resumed_at"] == [STOP] and manifest["steps_done"] == STEPS
    assert csv_rows(out) == csv_rows(ref_dir)
    assert (out / CHECKPOINT).is_file() and not (out / ".partial-run").exists()
    assert Checkpoint.load(out / CHECKPOINT).samples == STEPS


def test_the_advanced_step_loop_resumed_after_an_error_is_the_unbroken_one(plant, tmp_path):
    """Advanced-step timing on 1 s ticks: stopped by an error after sample 3 and resumed, the background results due
    are factorized again from their stored iterates (the same gain K): inputs, states, V, margins and the statuses
    equal the unbroken loop's bit for bit. What may differ is wall-clock only (WALL_CLOCK); the applied delay is a
    whole tick in both (an online update well under 1 s), the deadlines met in both (solves well under 60 s)."""
    def controller() -> AdvancedStepMPC:
        return AdvancedStepMPC(C.problem(), F.stabilizing(0.99))
    ref = run_closed_loop(plant, controller(), **options(), **ADVANCED)
    with pytest.raises(Stop):
        run_closed_loop(plant, controller(), **options(), **ADVANCED, out_dir=tmp_path, resume=True,
                        observers=[StopAt(STOP)])
    assert json.loads((tmp_path / "manifest.json").read_text())["status"] == "failed"
    res = run_closed_loop(plant, controller(), **options(), **ADVANCED, out_dir=tmp_path, resume=True)
    assert_same_run(ref, res)
    assert np.all(res.diagnostics["deadline_met"]) and not np.any(res.diagnostics["fallback"])
    assert res.manifest["resumed_at"] == [STOP] and res.manifest["prepare_time"] > 0


def test_a_finished_advanced_step_run_is_not_extended(plant, tmp_path):
    """Its final step's background call prepared no input for the next: a longer run must start from k = 0."""
    run_closed_loop(plant, AdvancedStepMPC(C.problem(), F.stabilizing(0.99)), **options(3), **ADVANCED,
                    out_dir=tmp_path, resume=True)
    with pytest.raises(OptionError, match="ended at its n_steps=3.*cannot be extended to n_steps=5"):
        run_closed_loop(plant, AdvancedStepMPC(C.problem(), F.stabilizing(0.99)), **options(5), **ADVANCED,
                        out_dir=tmp_path, resume=True)


def test_a_finished_run_is_read_back_and_a_longer_one_continues_it(plant, unbroken, tmp_path):
    """A completed run of 4 steps, resumed with n_steps = 8, continues from its last sample to the unbroken 8-step
    run's numbers (the noise of k < 10 is the same draw); resumed again, the finished run is read back from its files
    without a call to the controller."""
    ref, _ = unbroken
    run_closed_loop(plant, MPC(C.problem(), F.stabilizing(0.99)), **options(STOP), out_dir=tmp_path, resume=True)
    res = run_closed_loop(plant, MPC(C.problem(), F.stabilizing(0.99)), **options(), out_dir=tmp_path, resume=True)
    assert_same_run(ref, res)
    assert res.manifest["resumed_at"] == [STOP]
    never = MPC(C.problem(), F.stabilizing(0.99))
    never.control = None  # a call would fail: the finished run must be read back
    again = run_closed_loop(plant, never, **options(), out_dir=tmp_path, resume=True)
    assert_same_run(ref, again)


def test_a_checkpoint_of_other_options_is_refused_naming_what_differs(plant, tmp_path):
    with pytest.raises(Stop):
        run_closed_loop(plant, MPC(C.problem(), F.stabilizing(0.99)), **options(), out_dir=tmp_path, resume=True,
                        observers=[StopAt(2)])
    with pytest.raises(OptionError, match="controller_settings.formulation is 'eMPC-sc 0.99' there, 'eMPC-sc 0.5'"):
        run_closed_loop(plant, MPC(C.problem(), F.stabilizing(0.5)), **options(), out_dir=tmp_path, resume=True)
    with pytest.raises(OptionError, match="start_values.cA is 0.1 there, 0.2 here"):
        run_closed_loop(plant, MPC(C.problem(), F.stabilizing(0.99)), **{**options(), "start_values": {"cA": 0.2}},
                        out_dir=tmp_path, resume=True)
    with pytest.raises(OptionError, match="seed is 0 there, 1 here"):
        run_closed_loop(plant, MPC(C.problem(), F.stabilizing(0.99)), **options(seed=1), out_dir=tmp_path,
                        resume=True)
    w = CC.noise(0)
    other = Realization(seed=0, n_steps=w.n_steps, states={n: 2 * v for n, v in w.states.items()})
    with pytest.raises(OptionError, match="disturbance values of its 2 finished steps"):
        run_closed_loop(plant, MPC(C.problem(), F.stabilizing(0.99)), **{**options(), "disturbances": other},
                        out_dir=tmp_path, resume=True)
    with pytest.raises(OptionError, match="more than n_steps=1"):
        run_closed_loop(plant, MPC(C.problem(), F.stabilizing(0.99)), **options(1), out_dir=tmp_path, resume=True)
    assert Checkpoint.load(tmp_path / CHECKPOINT).samples == 2  # the refusals left it as it was


@pytest.mark.parametrize("advanced", [False, True], ids=["mhe", "advanced-step-mhe"])
def test_output_feedback_with_an_mhe_resumes_to_the_unbroken_run(plant, tmp_path, advanced):
    """OutputFeedback(MHE on cB alone over 3 samples, MPC), and its advanced-step form (the window solved in the
    background with the predicted measurement, corrected by its sensitivity): stopped after sample 3 (the window
    full, its arrival EKF started) and resumed, the estimates, the inputs, the states and the estimator's
    diagnostics are the unbroken run's bit for bit. Saved: the window, the arrival EKF, the warm start and the
    background result with its gain."""
    def controller() -> OutputFeedback:
        mhe = MHE(C.problem(), ["cB"], 3, x0=C.X0)
        return output_feedback(AdvancedStepMHE(mhe) if advanced else mhe, MPC(C.problem(), F.stabilizing(0.99)))
    ref = run_closed_loop(plant, controller(), **options(6))
    with pytest.raises(Stop):
        run_closed_loop(plant, controller(), **options(6), out_dir=tmp_path, resume=True, observers=[StopAt(4)])
    res = run_closed_loop(plant, controller(), **options(6), out_dir=tmp_path, resume=True)
    assert res.manifest["resumed_at"] == [4]
    assert_same_run(ref, res, ESTIMATOR_CLOCK)
    statuses = list(res.diagnostics["est_status"])
    assert statuses.count("sensitivity update") == (6 if advanced else 0), statuses


def test_advanced_step_mhe_with_the_advanced_step_controller_resumes_to_the_unbroken_run(plant, tmp_path):
    """Both parts in the background (advanced-step timing on 1 s ticks): the estimator's background result and the
    controller's due ones are saved and brought back; stopped after sample 3 and resumed, the run is the unbroken one
    bit for bit but for wall-clock columns, every deadline met, no fallback."""
    def controller() -> OutputFeedback:
        return output_feedback(AdvancedStepMHE(MHE(C.problem(), ["cB"], 3, x0=C.X0)),
                               AdvancedStepMPC(C.problem(), F.stabilizing(0.99)))
    ref = run_closed_loop(plant, controller(), **options(6), **ADVANCED)
    with pytest.raises(Stop):
        run_closed_loop(plant, controller(), **options(6), **ADVANCED, out_dir=tmp_path, resume=True,
                        observers=[StopAt(3)])
    res = run_closed_loop(plant, controller(), **options(6), **ADVANCED, out_dir=tmp_path, resume=True)
    assert_same_run(ref, res, ESTIMATOR_CLOCK)
    assert np.all(res.diagnostics["deadline_met"]) and not np.any(res.diagnostics["fallback"])
    assert list(res.diagnostics["est_status"]) == ["sensitivity update"] * 6


def test_an_mhe_restored_into_a_fresh_one_continues_as_the_first():
    """MHE.checkpoint() after 4 updates (the window of N_e = 3 full, the arrival EKF started) restored into a fresh MHE:
    the sensitivity at the last solve (its KKT point rebuilt from the warm start) and the next 3 estimates equal the
    first's bit for bit; the same for AdvancedStepMHE with its background result pending."""
    problem = C.problem()
    u = problem.model.u0 * np.array([1.1])
    ys = [np.array([C.X0[1] + 0.01 * np.sin(k)]) for k in range(7)]
    for advanced in (False, True):
        def estimator():
            mhe = MHE(problem, ["cB"], 3, x0=C.X0)
            return AdvancedStepMHE(mhe) if advanced else mhe
        first, second = estimator(), estimator()
        for k in range(4):
            first.update(ys[k], None if k == 0 else u)
            if advanced:
                first.background(u)
        second.restore(first.checkpoint())
        if not advanced:
            np.testing.assert_array_equal(first.sensitivity(), second.sensitivity())
        for k in range(4, 7):
            a, b = first.update(ys[k], u), second.update(ys[k], u)
            np.testing.assert_array_equal(a[0], b[0])
            assert a[1]["est_status"] == b[1]["est_status"] and a[1]["est_iterations"] == b[1]["est_iterations"]
            if advanced:
                first.background(u)
                second.background(u)


def test_output_feedback_with_an_ekf_resumes_to_the_unbroken_run(plant, tmp_path):
    """OutputFeedback(EKF on cB alone, MPC): the estimator's mean, covariance and held input are part of the state."""
    def controller() -> OutputFeedback:
        return OutputFeedback(EKF(C.problem(), ["cB"], x0=C.X0), MPC(C.problem(), F.stabilizing(0.99)))
    ref = run_closed_loop(plant, controller(), **options(6))
    with pytest.raises(Stop):
        run_closed_loop(plant, controller(), **options(6), out_dir=tmp_path, resume=True, observers=[StopAt(3)])
    res = run_closed_loop(plant, controller(), **options(6), out_dir=tmp_path, resume=True)
    np.testing.assert_array_equal(ref.outputs, res.outputs)
    np.testing.assert_array_equal(ref.inputs, res.inputs)
    np.testing.assert_array_equal(ref.diagnostics["xhat:cA"], res.diagnostics["xhat:cA"])


class Stateless:
    """A controller without checkpoint()/restore()."""

    input_names, measurement_names = ("q",), ()

    def reset(self) -> None:
        pass

    def control(self, k, t, y):
        return np.array([15.0])


class Forgetful:
    """An estimator without checkpoint(): an EKF's estimates, its state kept to itself."""

    def __init__(self, ekf: EKF) -> None:
        self.ekf, self.state_names, self.sensor_names, self.x0 = ekf, ekf.state_names, ekf.sensor_names, ekf.x0

    def reset(self) -> None:
        self.ekf.reset()

    def update(self, y, u_prev):
        return self.ekf.update(y, u_prev)


def test_what_cannot_be_resumed_is_refused_before_the_first_sample(plant, c_fmus, crash_fmu, tmp_path):
    """No checkpoint()/restore() on the controller, or on its estimator; an FMU with discrete variables (the timer's
    output a), which get_state/set_state do not cover; a Co-Simulation FMU, whose state lives in its process; no
    out_dir."""
    with pytest.raises(OptionError, match="Stateless has no checkpoint"):
        run_closed_loop(plant, Stateless(), sample_time=1.0, n_steps=2, out_dir=tmp_path / "a", resume=True)
    forgetful = OutputFeedback(Forgetful(EKF(C.problem(), ["cB"], x0=C.X0)), MPC(C.problem(), F.stabilizing(0.99)))
    with pytest.raises(OptionError, match="OutputFeedback's estimator Forgetful has no checkpoint"):
        run_closed_loop(plant, forgetful, **options(), out_dir=tmp_path / "a", resume=True)
    from cosim.master import ConstantInput
    with FMUPlant(c_fmus["timer"]) as timer:
        with pytest.raises(OptionError, match="discrete variables \\(a\\)"):
            run_closed_loop(timer, ConstantInput({"u": 1.0}), sample_time=0.1, n_steps=2, out_dir=tmp_path / "b",
                            resume=True)
    with FMUPlant(crash_fmu) as cs:
        with pytest.raises(OptionError, match="runs as Co-Simulation"):
            run_closed_loop(cs, ConstantInput({}), sample_time=0.1, n_steps=2, out_dir=tmp_path / "c", resume=True)
    with pytest.raises(OptionError, match="resume=True needs out_dir"):
        run_closed_loop(plant, MPC(C.problem(), F.stabilizing(0.99)), **options(), resume=True)
    assert not (tmp_path / "a" / "result.npz").exists()


BENCHMARK_CHILD = textwrap.dedent("""
    import os, signal, sys
    sys.path.insert(0, {bench!r})
    import advanced_step as bench

    def kill():
        os.kill(os.getpid(), signal.SIGKILL)

    class KillAt:
        def observe(self, k0, k1, tables):
            if k1 == 2:
                kill()
        def finish(self, result, error):
            pass

    if sys.argv[1] == "loop":  # SIGKILL in the advanced-step loop after its sample 1
        real_loop = bench.run_closed_loop
        def run_closed_loop(plant, ctrl, **options):
            advanced = getattr(options.get("timing"), "mode", options.get("timing")) == "advanced-step"
            return real_loop(plant, ctrl, **options, observers=[KillAt()] if advanced else [])
        bench.run_closed_loop = run_closed_loop
    elif sys.argv[1] == "exact":  # SIGKILL once two exact re-solves are stored
        real_save = bench.ExactStore.save
        def save(self, u, X, guess):
            real_save(self, u, X, guess)
            if len(u) == 2:
                kill()
        bench.ExactStore.save = save
    sys.exit(bench.main(sys.argv[2:]))
""")


def run_benchmark(mode: str, json_file: Path, *extra: str) -> subprocess.CompletedProcess:
    """benchmarks/advanced_step.py --system cstr --steps 4 (ideal and advanced-step loops) in a child process, killed
    by SIGKILL where `mode` says ("loop", "exact"; "none": not killed)."""
    bench = str(Path(__file__).resolve().parents[1] / "benchmarks")
    args = ["--system", "cstr", "--steps", "4", "--loops", "ideal,advanced_step", "--json", str(json_file), *extra]
    return subprocess.run([sys.executable, "-c", BENCHMARK_CHILD.format(bench=bench), mode, *args],
                          env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}, capture_output=True,
                          timeout=600)


def test_the_benchmark_killed_in_a_loop_and_in_its_re_solves_resumes_to_the_unbroken_figures(tmp_path):
    """Killed in the advanced-step loop, then in the exact re-solves, each time run again with --resume: the ideal
    loop is read back, the advanced-step loop continues from its sample 2, the re-solves from the two stored; the
    costs, u_error_vs_ideal and sensitivity_check are an unbroken run's, bit for bit."""
    unbroken = run_benchmark("none", tmp_path / "unbroken.json")
    assert unbroken.returncode == 0, unbroken.stderr.decode()[-2000:]
    json_file, runs = tmp_path / "b.json", tmp_path / "b-runs"
    killed = run_benchmark("loop", json_file, "--resume")
    assert killed.returncode == -signal.SIGKILL, killed.stderr.decode()[-2000:]
    assert list(json.loads((tmp_path / "b.partial.json").read_text())["loops"]) == ["ideal"]
    assert Checkpoint.load(runs / "advanced_step" / ".partial-run" / CHECKPOINT).samples == 2
    ideal_manifest = (runs / "ideal" / "manifest.json").read_text()
    killed = run_benchmark("exact", json_file, "--resume")
    assert killed.returncode == -signal.SIGKILL, killed.stderr.decode()[-2000:]
    assert len(np.load(runs / "exact_inputs.npz")["u"]) == 2
    assert (runs / "ideal" / "manifest.json").read_text() == ideal_manifest  # read back, not run again
    assert json.loads((runs / "advanced_step" / "manifest.json").read_text())["resumed_at"] == [2]
    done = run_benchmark("none", json_file, "--resume")
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    a, b = (json.loads(p.read_text()) for p in (tmp_path / "unbroken.json", json_file))
    assert b["cost"] == a["cost"] and b["u_error_vs_ideal"] == a["u_error_vs_ideal"]
    assert b["sensitivity_check"] == a["sensitivity_check"] and b["descent_margin_max"] == a["descent_margin_max"]
    for key in ("stopped", "fallbacks", "finished_inputs", "deadline_misses"):
        assert b[key] == a[key], key
    assert json.loads((tmp_path / "b.partial.json").read_text())["checks"]["u_error_vs_ideal"] == a["u_error_vs_ideal"]


class ResumableFirstOrder(FirstOrderPlant):
    """The exact first-order plant, saying that its state x is all of it."""

    resume_refusal = None


def test_a_delayed_loop_with_input_and_parameter_noise_resumes_with_the_input_held_over_the_delay(tmp_path):
    """Any plant, controller and timing: a PI loop on the exact first-order plant, u_k applied 0.3 after t_k (u_{k-1}
    held until then: restored from the last applied row), the feed c and the parameter a drawn per step. Stopped
    after 5 of 12 samples and resumed, it is the unbroken loop, bit for bit; a plant that does not say its state is
    complete (no resume_refusal) is refused."""
    w = DisturbanceModel(inputs={"c": InputDisturbance(0.2, nominal=0.5)},
                         parameters={"a": ParameterDisturbance(0.5, std=0.05)}).realize(12, 1.0, 3)

    def run(**extra):
        pi = PIController("u", "x", setpoint=2.0, Kp=0.8, Ti=3.0, sample_time=1.0, u0=0.0)
        return run_closed_loop(ResumableFirstOrder(), pi, sample_time=1.0, n_steps=12, substeps=10, disturbances=w,
                               timing=Timing("delayed", latency=0.3), **extra)
    ref = run()
    with pytest.raises(Stop):
        run(out_dir=tmp_path, resume=True, observers=[StopAt(5)])
    res = run(out_dir=tmp_path, resume=True)
    assert res.manifest["resumed_at"] == [5]
    for name in ("time", "outputs", "inputs", "disturbances"):
        np.testing.assert_array_equal(getattr(ref, name), getattr(res, name), err_msg=name)
    np.testing.assert_array_equal(ref.diagnostics["error"], res.diagnostics["error"])
    np.testing.assert_allclose(res.diagnostics["applied_delay"], [0.0] + [0.3] * 11, rtol=1e-15)  # 3 ticks
    pi = PIController("u", "x", setpoint=2.0, Kp=0.8, Ti=3.0, sample_time=1.0, u0=0.0)
    with pytest.raises(OptionError, match="FirstOrderPlant does not say whether get_state\\(\\) holds all"):
        run_closed_loop(FirstOrderPlant(), pi, sample_time=1.0, n_steps=2, out_dir=tmp_path / "x", resume=True)
