"""Benchmark: output feedback against full state on the FMU plant, and our MHE against do-mpc's (issue 29).

One realization per run: the study's state (CSTR) or feed (train) disturbances of `--seed`, plus measurement noise
v_k on the sensors drawn after them from the same stream (cosim.disturbances), so the full-state loop and the
output-feedback loops see the same w_k. Three loops of the same controller (CSTR: eMPC-sc 0.99, N = 100; train:
eMPC-sc 0.9 with the descent Ltr), fed from the full state, from the EKF and from the MHE (train: advanced-step MHE
with advanced-step eMPC-sc, advanced-step timing). Estimators tuned to the noise: Q the state noise's variance (CSTR
0.01^2; train 1e-6, the feed noise acting through the model), R = sigma^2, prior at the true x_0 with P0 = Q.

Reported (`--json F`, the issue's keys): cost, the Table 2 / Table 4 sum on the plant data; rmse per state, over the
run, of xhat_k against the FMU's x_k; update_latency_s, the estimator's wall time per update; online_latency_s, the
MHE loop's online call (estimator + controller); do_mpc (CSTR), do-mpc 5.1.2's MHE on the same samples (DO_MPC_NOTES).

    python benchmarks/estimation.py --system cstr|distillation [--steps K] [--seed S] [--horizon N] --json F
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import casadi as ca
import numpy as np

from controllers import cstr as C
from controllers import formulations as F
from controllers.estimators.ekf import EKF
from controllers.estimators.mhe import MHE
from controllers.mpc import MPC
from controllers.ocp import OCPProblem
from controllers.advanced_step import AdvancedStepMPC
from controllers.estimators.advanced_step_mhe import AdvancedStepMHE
from controllers.output_feedback import OutputFeedback, check_output_feedback, output_feedback
from controllers.radau import radau_step
from cosim.disturbances import Realization
from cosim.errors import SimulationError
from cosim.master import run_closed_loop
from cosim.results import Result
from cosim.timing import Timing
from scenarios import cstr_common as CC

N_E = 5     # [samples] the MHE window (default of --estimator-horizon)
PASSES = 5  # do-mpc comparison: passes over the run's samples, ours and theirs interleaved per sample
DO_MPC_NOTES = (
    "same NLP: do-mpc's MHE (collocation radau, deg 3, ni 1, n_horizon N_e) on the CSTR model (28), cB measured with "
    "noise weight P_v = R^-1, q measured without noise (do-mpc's inputs are decision variables tied to their "
    "measurement), states >= 0, IPOPT with our MHE's options",
    "arrival: do-mpc's window has no measurement on its first node, ours has; ours is the filtering EKF prior at "
    "t_(k-N_e) plus y_(k-N_e), so do-mpc is given the EKF's posterior at t_(k-N_e) (mean as _x_prev, inverse "
    "covariance as P_x, a model parameter): the same objective, the model being affine in x for a given q",
    "process noise: do-mpc's w is added to dx/dt over the element, ours to x_(k+1); P_w = M' Q^-1 M per element "
    "(a time-varying parameter), M = d x_(k+1) / d w of the Radau step, makes the weights the same",
    "compared from k = N_e (do-mpc's own start-up repeats the first measurement, ours holds the states); do-mpc is "
    "driven through its solve() with those parameters, make_step would overwrite the arrival prior",
    "time: ours re-run offline on the loop's measurements, interleaved with do-mpc per sample (PASSES passes): the "
    "wall time of our MHE's update (push: the arrival EKF; solve: the window's parameters, the shifted guess, the "
    "NLP, its stats) against that of do-mpc's solve() (its NLP call from its last solution, its stats and aux "
    "expressions; the parameters it is given are set before the clock starts); ours_solve: our update without its "
    "arrival EKF (MHE.solve, the work do-mpc's timed solve() does: its arrival prior is computed outside it, above); "
    "ours_ipopt: our MHE with nlp_solver='ipopt' (IPOPT against IPOPT), interleaved as well; solver_wall: the "
    "solver's own t_wall_total (ours: est_solve_time, the call); and the CPU (thread) times, which a loaded "
    "machine's preemptions do not inflate; max_abs_diff over do-mpc's and the offline run's estimates against the "
    "loop's",
)


@dataclass(frozen=True)
class System:
    """What the benchmark needs of one plant: sensors and their noise, the loops' parts, the study's cost."""

    name: str
    sensors: tuple[str, ...]
    sigma: float                                  # [sensor unit] measurement noise
    q: float                                      # [state unit^2] the estimators' Q and P0 per state
    make_plant: Callable[[], Any]
    problem: Callable[[int | None], OCPProblem]
    formulation: F.Formulation
    realization: Callable[[int, int, float], Realization]
    start_values: dict[str, float]
    cost: Callable[[Result], float]
    table_steps: int
    advanced: bool = False                        # the MHE loop: advanced-step MHE and MPC, advanced-step timing


def cstr_noise(seed: int, n_steps: int, sigma: float) -> Realization:
    """Table 2's state noise of `seed` (drawn first: the same w_k as CSTR.noise) and v_k on cB."""
    model = dataclasses.replace(CC.CSTR.disturbances, measurements={"cB": sigma})
    return model.realize(max(n_steps, CC.K + 1), C.H, seed)


def cstr_system() -> System:
    """The CSTR from cB (sigma 0.005 mol/L), eMPC-sc 0.99 (Table 2)."""
    return System("cstr", ("cB",), 0.005, CC.NOISE_STD ** 2, lambda: CC.make_plant("fmu"),
                  lambda N: C.problem() if N is None else C.problem(N=N), F.stabilizing(0.99), cstr_noise,
                  dict(CC.START), lambda r: CC.accumulated_cost(r, min(CC.K, r.n_steps - 1)), CC.K + 1)


def distillation_system() -> System:
    """The train from 15 sensors (the three purities, the four drum holdups, xA and xB on trays 10 and 30 of each
    column; docs/estimation.md), sigma 1e-3 in each sensor's unit, eMPC-sc 0.9 with the descent Ltr (Table 4)."""
    from controllers import distillation as D
    from fmus import distillation as dist
    from scenarios import distillation_study as DS
    drums = [dist.state_name(c, "M", i) for c in dist.COLUMNS for i in (1, dist.NT)]
    trays = [dist.state_name(c, q, i) for c in dist.COLUMNS for i in (10, 30) for q in ("xA", "xB")]
    sensors = ("xD1_A", "xD2_B", "xB2_C", *drums, *trays)
    form = F.stabilizing(0.9, D.descent_cost)

    def realization(seed: int, n_steps: int, sigma: float) -> Realization:
        model = dataclasses.replace(DS.TRAIN.disturbances, measurements=dict.fromkeys(sensors, sigma))
        return model.realize(max(n_steps, DS.K + 1), D.H, seed)  # the feed: Table 4's draw (TRAIN.noise), first

    def problem(N: int | None) -> OCPProblem:
        return D.problem(**({} if N is None else {"N": N}), solver=D.solver_options(form))

    return System("distillation", sensors, 1e-3, 1e-6, lambda: DS.make_plant("fmu"), problem, form, realization,
                  DS.start_values(), lambda r: DS.accumulated_cost(r, min(DS.K, r.n_steps - 1))[0], DS.K + 1,
                  advanced=True)


def loops(system: System, steps: int, seed: int, horizon: int | None, n_e: int = N_E,
          prediction: str = "integrator") -> dict[str, Result]:
    """The full-state, EKF and MHE loops of `system` on one plant and one realization (`prediction`: how the
    advanced-step controller predicts over a sample, AdvancedStepMPC's option)."""
    plant = system.make_plant()
    pb = system.problem(horizon)
    model = pb.model
    w = system.realization(seed, steps, system.sigma)
    check_output_feedback(model, system.sensors, plant.output_names, pb.x_ss, pb.u_ss,
                          noise=dict.fromkeys(system.sensors, system.sigma), horizon=n_e, n_steps=steps)
    tuning = dict(Q=dict.fromkeys(model.state_names, system.q), R=dict.fromkeys(system.sensors, system.sigma ** 2),
                  P0=dict.fromkeys(model.state_names, system.q),
                  x0=np.array([system.start_values[n] for n in model.state_names]))
    options = dict(sample_time=pb.h, n_steps=steps, start_values=system.start_values)
    full_state = Realization(seed=w.seed, n_steps=w.n_steps, states=w.states, inputs=w.inputs,
                             parameters=w.parameters, additive_inputs=w.additive_inputs)
    try:
        runs = {"full_state": completed(plant, MPC(pb, system.formulation), disturbances=full_state, **options)}
        runs["ekf"] = completed(plant, OutputFeedback(EKF(pb, system.sensors, **tuning), MPC(pb, system.formulation)),
                                disturbances=w, **options)
        mhe = MHE(pb, system.sensors, n_e, **tuning)
        if system.advanced:
            ctrl = output_feedback(AdvancedStepMHE(mhe), AdvancedStepMPC(pb, system.formulation, prediction=prediction))
            options["timing"] = Timing("advanced-step", time_unit=60.0)  # model minutes, wall seconds
        else:
            ctrl = OutputFeedback(mhe, MPC(pb, system.formulation))
        runs["mhe"] = completed(plant, ctrl, disturbances=w, **options)
        runs["mhe"].manifest["tuning"] = tuning
    finally:
        plant.close()
    return runs


def completed(plant: Any, controller: Any, **options: Any) -> Result:
    """run_closed_loop, or where the plant fails (SimulationError) the steps it completed, the error in the
    manifest's "failed" (the report names it): a loop that breaks the plant still shows its latencies."""
    try:
        return run_closed_loop(plant, controller, **options)
    except SimulationError as e:
        res = e.partial_result
        res.manifest["failed"] = f"after {res.n_steps} steps: {e}"
        return res


def rmse(res: Result) -> dict[str, float]:
    """Per state, sqrt(mean_k (xhat_k - x_k)^2) over the run, x_k the plant's."""
    names = [k[5:] for k in res.diagnostics if k.startswith("xhat:") and k[5:] in res.output_names]
    return {n: float(np.sqrt(np.mean((res.diagnostics[f"xhat:{n}"] - res.output(n)[:-1]) ** 2))) for n in names}


def spread(values: np.ndarray) -> dict[str, float]:
    """Median and max [s]."""
    return {"median": float(np.median(values)), "max": float(np.max(values))}


def process_noise_map(pb: OCPProblem) -> ca.Function:
    """u -> M = d x_(k+1) / d w for w added to dx/dt over one Radau element (the model is affine in x and w)."""
    model = pb.model
    x, u, p = model.symbols()
    w = ca.SX.sym("w", len(model.states))
    ode = ca.Function("ode_w", [x, ca.vertcat(u, w), p], [model.ode_function()(x, u, p) + w])
    step = radau_step(ode, pb.h, 3)
    xs, us, ws = ca.MX.sym("x", x.numel()), ca.MX.sym("u", u.numel()), ca.MX.sym("w", w.numel())
    x_next = step(xs, ca.vertcat(us, ws), ca.DM(pb.p))[0]
    return ca.Function("M", [xs, us, ws], [ca.jacobian(x_next, ws)])


class DoMPCMHE:
    """do-mpc 5.1.2's MHE on the CSTR model, horizon N_e, driven sample by sample with our arrival (DO_MPC_NOTES)."""

    def __init__(self, pb: OCPProblem, ours: MHE) -> None:
        import do_mpc
        model = do_mpc.model.Model("continuous", "SX")
        names, definition = pb.model.state_names, pb.model
        x = ca.vertcat(*(model.set_variable("_x", n) for n in names))
        u = model.set_variable("_u", "q")
        _symmetric(model, "_p", "P_x", len(names))
        _symmetric(model, "_tvp", "P_w", len(names))
        for n, rhs in zip(names, ca.vertsplit(definition.rhs(x, u, ca.DM(definition.p0)))):
            model.set_rhs(n, rhs, process_noise=True)
        model.set_meas("cB_meas", x[1], meas_noise=True)
        model.set_meas("q_meas", u, meas_noise=False)
        model.setup()
        mhe = do_mpc.estimator.MHE(model, p_est_list=[])
        settings = dict(n_horizon=ours.N, t_step=pb.h, state_discretization="collocation", collocation_type="radau",
                        collocation_deg=3, collocation_ni=1, meas_from_data=True,
                        nlpsol_opts={"print_time": False, "record_time": True,
                                     **{f"ipopt.{k}": v for k, v in ours.options.ipopt(warm=False).items()}})
        for key, value in settings.items():
            setattr(mhe.settings, key, value)
        mhe.set_default_objective(_symmetric_of(model.p, "P_x", len(names)),
                                  P_v=ca.DM(np.linalg.inv(ours.arrival.R)),
                                  P_w=_symmetric_of(model.tvp, "P_w", len(names)))
        for i, n in enumerate(names):
            if np.isfinite(ours.x_lb[i]):
                mhe.bounds["lower", "_x", n] = ours.x_lb[i]
            if np.isfinite(ours.x_ub[i]):
                mhe.bounds["upper", "_x", n] = ours.x_ub[i]
        tvp, p = mhe.get_tvp_template(), mhe.get_p_template()
        mhe.set_tvp_fun(lambda t: tvp)
        mhe.set_p_fun(lambda t: p)
        mhe.setup()
        mhe.x0 = ours.x0
        mhe.set_initial_guess()
        self.mhe, self.M, self.Qinv = mhe, process_noise_map(pb), np.linalg.inv(ours.arrival.Q)

    def estimate(self, x_prev: np.ndarray, P_prev: np.ndarray, y: np.ndarray, u: np.ndarray) -> tuple[np.ndarray,
                                                                                                     float, dict]:
        """x_k from the EKF posterior (x_prev, P_prev) at t_(k-N_e), y = cB_(k-N_e+1..k), u = q_(k-N_e..k-1);
        with the wall and CPU (thread) time of solve() [s] and IPOPT's stats."""
        mhe, opt_p = self.mhe, self.mhe.opt_p_num
        opt_p["_x_prev"] = x_prev
        opt_p["_p_set"] = _upper(np.linalg.inv(P_prev))
        for j in range(len(y)):
            M = np.asarray(self.M(x_prev, u[j], np.zeros(len(x_prev))))
            opt_p["_tvp", j] = _upper(M.T @ self.Qinv @ M)
            opt_p["_y_meas", j] = ca.vertcat(y[j], u[j])
        t0, c0 = time.perf_counter(), time.thread_time()
        mhe.solve()
        wall, cpu = time.perf_counter() - t0, time.thread_time() - c0
        return np.asarray(mhe.opt_x_num["_x", -1, -1]).ravel(), (wall, cpu), mhe.solver_stats


def _symmetric(model: Any, kind: str, name: str, n: int) -> None:
    """Scalar do-mpc variables NAME_i_j (i <= j) of a symmetric n x n weight (do-mpc's MHE takes scalar p only)."""
    for i in range(n):
        for j in range(i, n):
            model.set_variable(kind, f"{name}_{i}_{j}")


def _symmetric_of(struct: Any, name: str, n: int) -> ca.SX:
    """The symmetric matrix of the set-up model's scalars NAME_i_j."""
    return ca.vertcat(*(ca.horzcat(*(struct[f"{name}_{min(i, j)}_{max(i, j)}"] for j in range(n))) for i in range(n)))


def _upper(P: np.ndarray) -> ca.DM:
    """The entries P[i, j], i <= j, in the order `_symmetric` declared them."""
    return ca.DM([P[i, j] for i in range(len(P)) for j in range(i, len(P))])


def timed(call: Callable[[], Any]) -> tuple[Any, float, float]:
    """call()'s result, its wall time and its CPU (thread) time [s]."""
    t0, c0 = time.perf_counter(), time.thread_time()
    out = call()
    return out, time.perf_counter() - t0, time.thread_time() - c0


def compare_do_mpc(system: System, res: Result, horizon: int | None, n_e: int) -> dict:
    """do-mpc's MHE on the MHE loop's measurements and inputs, from k = N_e, against our estimates (ours: the
    default MHE and, interleaved, the same with nlp_solver="ipopt", IPOPT against IPOPT)."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import do_mpc  # noqa: F401
    except ImportError as err:
        return {"unavailable": f"do-mpc cannot be imported ({err}); pip install 'empc-cosim[bench]'"}
    pb = system.problem(horizon)
    tuning = res.manifest["tuning"]
    ours = {"ours": MHE(pb, system.sensors, n_e, **tuning), "ours_ipopt": MHE(pb, system.sensors, n_e, **tuning,
                                                                               nlp_solver="ipopt")}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        theirs = DoMPCMHE(pb, ours["ours"])
    ekf = EKF(pb, system.sensors, **tuning)
    y = res.output("cB")[:-1] + res.disturbances[:, res.disturbance_names.index("v:cB")]
    q = res.input("q")
    posterior = []
    for k in range(res.n_steps):
        ekf.update(y[[k]], None if k == 0 else q[[k - 1]])
        posterior.append((ekf.x, ekf.P))
    xhat = np.column_stack([res.diagnostics[f"xhat:{n}"] for n in pb.model.state_names])
    diffs, ok = {"ours": [], "ours_ipopt": []}, True
    walls, cpus = ({"ours": [], "ours_solve": [], "ours_ipopt": [], "theirs": []} for _ in range(2))
    solves, iterations = ({"ours": [], "ours_ipopt": [], "theirs": []} for _ in range(2))
    for _ in range(PASSES):
        for mhe in ours.values():
            mhe.reset()
        for k in range(res.n_steps):
            u_prev = None if k == 0 else q[[k - 1]]
            steps = {}
            for name, mhe in ours.items():  # update = push (the arrival EKF), then solve; timed apart
                _, push_wall, push_cpu = timed(lambda: mhe.push(y[[k]], u_prev))
                steps[name] = (*timed(mhe.solve), push_wall, push_cpu)
            if k < n_e:
                continue
            x_prev, P_prev = posterior[k - n_e]
            x, (their_wall, their_cpu), stats = theirs.estimate(x_prev, P_prev, y[k - n_e + 1:k + 1], q[k - n_e:k])
            diffs["ours"].append(np.max(np.abs(x - xhat[k])))
            for name, ((x_ours, d), wall, cpu, push_wall, push_cpu) in steps.items():
                diffs[name].append(np.max(np.abs(x_ours - xhat[k])))
                walls[name].append(push_wall + wall)
                cpus[name].append(push_cpu + cpu)
                solves[name].append(d["est_solve_time"])
                iterations[name].append(d["est_iterations"])
                ok &= d["est_success"]
            walls["ours_solve"].append(steps["ours"][1])
            cpus["ours_solve"].append(steps["ours"][2])
            walls["theirs"].append(their_wall)
            cpus["theirs"].append(their_cpu)
            solves["theirs"].append(float(stats["t_wall_total"]))
            iterations["theirs"].append(int(stats["iter_count"]))
            ok &= bool(stats["success"])
    median = lambda d: {w: float(np.median(v)) for w, v in d.items()}  # noqa: E731
    return {"max_abs_diff": float(np.max(diffs["ours"])), "ours_median_s": float(np.median(walls["ours"])),
            "theirs_median_s": float(np.median(walls["theirs"])),
            "ours_solve_median_s": float(np.median(walls["ours_solve"])),
            "nlp_solver": ours["ours"].manifest["nlp_solver"],
            "ours_ipopt": {"max_abs_diff": float(np.max(diffs["ours_ipopt"])),
                           "median_s": float(np.median(walls["ours_ipopt"]))},
            "wall_median_s": median(walls), "cpu_median_s": median(cpus), "solver_wall_median_s": median(solves),
            "iterations_median": median(iterations), "samples": len(walls["ours"]), "success": bool(ok),
            "notes": list(DO_MPC_NOTES)}


def report(system: System, runs: dict[str, Result], steps: int, horizon: int | None, n_e: int) -> dict:
    """The issue's JSON: cost, rmse, update and online latencies, do_mpc (CSTR)."""
    out: dict[str, Any] = {
        "system": system.name, "sensors": list(system.sensors),
        "measurement_noise": dict.fromkeys(system.sensors, system.sigma),
        "cost": {name: float(system.cost(r)) for name, r in runs.items()},
        "rmse": {name: rmse(runs[name]) for name in ("ekf", "mhe")},
        "update_latency_s": {name: spread(runs[name].diagnostics["est_time"]) for name in ("ekf", "mhe")},
        "online_latency_s": spread(runs["mhe"].diagnostics["online_latency"]),
        "failed": {name: r.manifest["failed"] for name, r in runs.items() if "failed" in r.manifest}}
    if system.name == "cstr":
        out["do_mpc"] = compare_do_mpc(system, runs["mhe"], horizon, n_e)
    out["steps"], out["N_e"], out["horizon"] = steps, n_e, horizon
    out["cost_vs_full_state"] = {n: out["cost"][n] / out["cost"]["full_state"] - 1 for n in ("ekf", "mhe")}
    return out


def main(argv: list[str] | None = None) -> dict:
    """Run the three loops (and do-mpc for the CSTR), print and optionally write the JSON; returns it."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--system", choices=("cstr", "distillation"), required=True)
    parser.add_argument("--steps", type=int, default=None, help="samples (default: the table's 10)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the realization (default 0)")
    parser.add_argument("--horizon", type=int, default=None, help="controller horizon N (default the paper's)")
    parser.add_argument("--estimator-horizon", type=int, default=N_E, help=f"MHE window N_e (default {N_E})")
    parser.add_argument("--prediction", choices=("integrator", "element"), default="integrator",
                        help="the train's advanced-step controller: its prediction over a sample (AdvancedStepMPC; "
                             "default integrator, CVODES; element: one Radau element, the controller's own model)")
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the report as JSON to FILE")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message=r"\s*casadi: a numpy function was called", category=FutureWarning)
    system = cstr_system() if args.system == "cstr" else distillation_system()
    steps = args.steps or system.table_steps
    t0 = time.perf_counter()
    runs = loops(system, steps, args.seed, args.horizon, args.estimator_horizon, args.prediction)
    out = report(system, runs, steps, args.horizon, args.estimator_horizon)
    out["prediction"] = args.prediction
    out["wall_s"] = time.perf_counter() - t0
    print(json.dumps(out, indent=2))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return out


if __name__ == "__main__":
    main()
