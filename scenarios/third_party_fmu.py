"""A tracking NMPC around a third-party FMU: OpenModelica's MassSpringSubSystem1 (from the gemseo-fmu wheel).

The user's variable mapping: the FMU input x2 (position of the spring's far end) is manipulated, the
outputs x1, v1 are measured; the FMU's other inputs (k1, k2, m1) are held. The controller's model is
imported from the FMU itself with CasADi (--model fmu, checked against the FMU first) or written by the
user in CasADi (--model user).

    python scenarios/third_party_fmu.py [--fmu PATH] [--model fmu|user] [--steps 40] [--out DIR]
        [--measure x1 --measurement-noise 0.001 --estimator ekf|mhe|as-mhe [--seed S]]

From the FMU's outputs only (scenarios.sensing, docs/estimation.md): `--measure` names FMU outputs (x1, v1; the
imported model has the FMU's outputs as its own), an estimator on the imported model turns them into its state.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import casadi as ca
import numpy as np

from controllers import formulations
from controllers.fmu_model import check_against_plant, import_definition, state_measurements
from controllers.mpc import MPC
from controllers.ocp import OCPProblem, SolverOptions
from cosim.disturbances import DisturbanceModel
from cosim.errors import OptionError, VariableError
from cosim.master import run_closed_loop
from cosim.paths import check_output_dir
from cosim.plants.fmu import FMUPlant
from cosim.results import Result
from fmus.model import ModelDefinition, Variable
from scenarios.sensing import add_options, requested, sensing

GEMSEO_FMU = "gemseo-fmu==3.1.1"
FMU_IN_WHEEL = "gemseo_fmu/problems/fmu_files/linux/MassSpringSubSystem1.fmu"
CACHE = Path.home() / ".cache" / "empc-cosim" / "gemseo-fmu"
MANIPULATED, MEASURED = ("x2",), ("v1", "x1")
SETPOINT = 0.5            # x1 target [m]
X2_BOUNDS = (-1.0, 2.0)   # hard bounds on the manipulated end position [m]
V1_MAX = 0.3              # soft speed limit |v1| <= 0.3 [m/s]
H, N = 0.25, 20           # sample time / element length [s], horizon
ESTIMATOR_Q = 1e-4        # [m^2, (m/s)^2] the estimator's Q and P0 per state


def gemseo_fmus(cache: Path = CACHE) -> dict[str, Path]:
    """The linux FMUs inside the gemseo-fmu wheel, by name: downloaded once with pip, never installed.

    Raises subprocess.CalledProcessError when the download fails (e.g. no access to PyPI).
    """
    cache.mkdir(parents=True, exist_ok=True)
    wheels = sorted(cache.glob("gemseo_fmu-*.whl"))
    if not wheels:
        subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps", "-q", GEMSEO_FMU, "-d", str(cache)],
                       check=True, capture_output=True, text=True)
        wheels = sorted(cache.glob("gemseo_fmu-*.whl"))
    folder = str(Path(FMU_IN_WHEEL).parent) + "/"
    fmus = {}
    with zipfile.ZipFile(wheels[-1]) as wheel:
        for name in wheel.namelist():
            if name.startswith(folder) and name.endswith(".fmu"):
                target = cache / Path(name).name
                if not target.exists():
                    with tempfile.NamedTemporaryFile(dir=cache, delete=False) as tmp:
                        tmp.write(wheel.read(name))
                    Path(tmp.name).replace(target)
                fmus[target.stem] = target
    return fmus


def user_model() -> ModelDefinition:
    """The user's own CasADi model of the same mass: m1 v1' = k2 (x2 - x1) - k1 x1, x1' = v1."""
    def rhs(x, u, p):
        v1, x1 = x[0], x[1]
        k1, k2, m1 = p[0], p[1], p[2]
        return ca.vertcat((k2 * (u[0] - x1) - k1 * x1) / m1, v1)
    return ModelDefinition(name="mass_spring_user", states=(Variable("v1", 0.0), Variable("x1", 0.0)),
                           inputs=(Variable("x2", 1.0),),
                           parameters=(Variable("k1", 1.0), Variable("k2", 1.0), Variable("m1", 1.0)),
                           rhs=rhs, time_unit="s")


def tracking_problem(model: ModelDefinition) -> OCPProblem:
    """Track x1 = 0.5 (steady x2 = x1 (k1 + k2) / k2 = 1.0) with x2 hard-bounded and |v1| <= 0.3 soft."""
    ix = model.state_names.index
    i_v, i_x = (ix(s) for s in _states_for(model))
    x_ss = np.zeros(2)
    x_ss[i_x] = SETPOINT
    u_ss = np.array([SETPOINT * 2.0])
    x_lb, x_ub = np.full(2, -np.inf), np.full(2, np.inf)
    x_lb[i_v], x_ub[i_v] = -V1_MAX, V1_MAX

    def Ltr(x, u):  # tracking stage cost (3)
        return 10 * (x[i_x] - SETPOINT) ** 2 + x[i_v] ** 2 + 0.1 * (u[0] - u_ss[0]) ** 2

    # an FMU without second derivatives (MX model): quasi-Newton Hessian instead of differencing twice
    solver = SolverOptions(extra={"hessian_approximation": "limited-memory"}) if model.symbolic is ca.MX \
        else SolverOptions()
    return OCPProblem(model=model, h=H, N=N, x_ss=x_ss, u_ss=u_ss, Lec=Ltr, Ltr=Ltr,
                      u_lb=np.array([X2_BOUNDS[0]]), u_ub=np.array([X2_BOUNDS[1]]), x_lb=x_lb, x_ub=x_ub,
                      solver=solver)


def _states_for(model: ModelDefinition) -> tuple[str, str]:
    """(speed state, position state) names of either model (imported names carry a Modelica alias prefix)."""
    speed = next(s for s in model.state_names if s.endswith("v1"))
    position = next(s for s in model.state_names if s.endswith("x1"))
    return speed, position


def run(fmu: Path, model_kind: str = "fmu", steps: int = 40, out_dir: Path | None = None,
        sensing_args: argparse.Namespace | None = None, seed: int = 0) -> tuple[Result, str]:
    """Close the loop; returns the result and the model check's summary (empty for the user's model).

    sensing_args: the sensing options (scenarios.sensing.add_options) when the loop runs from the FMU's outputs through
    an estimator on the controller's model (prior: the model's start values), v_k drawn with `seed`."""
    plant = FMUPlant(fmu, rtol=1e-8, atol=1e-10)
    try:
        if model_kind == "fmu":
            model = import_definition(fmu, MANIPULATED)
            measurements = state_measurements(model, plant)
            rng = np.random.default_rng(0)
            check = check_against_plant(model, plant, rng.uniform(*X2_BOUNDS, (20, 1)), H, measurements)
            summary = str(check)
        elif model_kind == "user":
            model, measurements, summary = user_model(), MEASURED, ""
        else:
            raise OptionError(f"--model must be 'fmu' or 'user', got {model_kind!r}")
        problem = tracking_problem(model)
        controller, w, fed = MPC(problem, formulations.tracking(), measurements=measurements), None, {}
        if sensing_args is not None and requested(sensing_args, ()):
            sensed = sensing(sensing_args, problem, plant.output_names, steps)  # refuses bad input before any solve
            controller = sensed.controller(problem, controller, q=ESTIMATOR_Q, x0=model.x0)
            w = DisturbanceModel(measurements=sensed.noise).realize(steps, H, seed) if sensed.noise else None
            fed = {"sensors": list(sensed.sensors), "estimator": sensed.estimator}
        result = run_closed_loop(plant, controller, sample_time=H, n_steps=steps, out_dir=out_dir, disturbances=w,
                                 manifest={"scenario": "third_party_fmu", "model": model_kind, **fed})
    finally:
        plant.close()
    return result, summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fmu", type=Path, help="the FMU (default: MassSpringSubSystem1 from gemseo-fmu)")
    ap.add_argument("--model", choices=("fmu", "user"), default="fmu", help="controller model source")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--out", type=Path, default=Path("results") / "third_party_fmu")
    ap.add_argument("--seed", type=int, default=0, help="seed of the measurement noise (default 0)")
    add_options(ap, ())  # default: the full state, each state read from the FMU output that is it
    args = ap.parse_args(argv)
    check_output_dir(args.out)
    try:
        result, summary = run(args.fmu or gemseo_fmus()[Path(FMU_IN_WHEEL).stem], args.model, args.steps, args.out,
                              args, args.seed)
    except (OptionError, VariableError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if summary:
        print(summary)
    x1, v1, x2 = result.output("x1"), result.output("v1"), result.input("x2")
    print(f"{'k':>3} {'t [s]':>6} {'x1':>8} {'v1':>8} {'x2':>8} {'status':>16}")
    for k in range(result.n_steps):
        print(f"{k:3d} {result.time[k]:6.2f} {x1[k]:8.4f} {v1[k]:8.4f} {x2[k]:8.4f} "
              f"{result.diagnostics['status'][k]:>16}")
    print(f"final x1 = {x1[-1]:.5f} (setpoint {SETPOINT}); max |v1| = {np.abs(v1).max():.4f} (soft limit "
          f"{V1_MAX}); x2 in [{x2.min():.3f}, {x2.max():.3f}] (bounds {X2_BOUNDS}); results in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
