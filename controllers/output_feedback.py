"""`OutputFeedback`: a controller that sees the plant's sensors, not its state: an estimator on the controller's model
turns each measurement into the state estimate, which the wrapped MPC (any formulation) takes as its state.

For the master it is an ordinary Controller (`input_names`, `measurement_names` = the sensors, `reset`, `control`);
the estimator runs inside `control`, so its wall time is part of the measured latency (delayed timing). Wrapping an
advanced-step controller (`cosim.timing.BackgroundController`) or an advanced-step estimator gives
`BackgroundOutputFeedback` (`output_feedback` picks): the background NLP starts from the prediction of the estimate,
the online update corrects it with the next estimate.
"""
from __future__ import annotations

import math
import time
from typing import Any, Mapping, Protocol, Sequence

import numpy as np

from controllers.estimators.advanced_step_mhe import AdvancedStepMHE
from controllers.estimators.ekf import EKF, R_DEFAULT
from controllers.estimators.mhe import MHE
from controllers.estimators.model import measurement
from controllers.ocp import OCPProblem
from controllers.estimators.observability import check_observable
from cosim.errors import OptionError
from cosim.timing import BackgroundController
from cosim.variables import check_names
from fmus.model import ModelDefinition


class Estimator(Protocol):
    """A state estimator: `update(y_k, u_{k-1})` (u None at k = 0) -> (x_k estimate in `state_names` order,
    diagnostics); `x0` the prior mean; `reset()` back to it."""

    state_names: Sequence[str]
    sensor_names: Sequence[str]
    x0: np.ndarray

    def reset(self) -> None:
        """Back to the prior (x0, its covariance) at k = 0."""

    def update(self, y: np.ndarray, u_prev: np.ndarray | None) -> tuple[np.ndarray, dict]:
        """The estimate of x_k from y_k (sensor order) and the input held since t_{k-1}, with diagnostics."""


class OutputFeedback:
    """`controller` (e.g. controllers.mpc.MPC) fed with `estimator`'s estimate of the state from the sensors.

    Diagnostics per step: the controller's own, the estimator's (EKF: covariance diagonal `P:NAME`; MHE: arrival
    weight `arrival_weight:NAME`, `est_status`, `est_iterations`), the estimate `xhat:NAME` [state unit] and the
    estimator's wall time `est_time` [s].
    """

    def __init__(self, estimator: Estimator, controller: Any) -> None:
        if len(controller.measurement_names) != len(estimator.state_names):
            raise OptionError(f"OutputFeedback: the estimator estimates {len(estimator.state_names)} states "
                              f"({', '.join(estimator.state_names)}), the controller reads "
                              f"{len(controller.measurement_names)} ({', '.join(controller.measurement_names)})")
        self.estimator, self.controller = estimator, controller
        self.input_names: tuple[str, ...] = tuple(controller.input_names)
        self.measurement_names: tuple[str, ...] = tuple(estimator.sensor_names)
        self._xhat_keys = tuple(f"xhat:{n}" for n in estimator.state_names)
        self._u: np.ndarray | None = None

    @property
    def name(self) -> str:
        """The wrapped controller's label (e.g. "eMPC-sc 0.99")."""
        return getattr(self.controller, "name", type(self.controller).__name__)

    @property
    def manifest(self) -> dict:
        """The controller's manifest with the estimator's settings under "estimator"."""
        return {**getattr(self.controller, "manifest", {}), "estimator": getattr(self.estimator, "manifest", {})}

    def reset(self) -> None:
        """Both back to k = 0: the estimator to its prior, the controller to a cold start."""
        self.estimator.reset()
        self.controller.reset()
        self._u = None

    def checkpoint(self) -> dict[str, Any]:
        """The estimator's state (`estimator.*`), the controller's (`controller.*`) and the input held since the last
        sample (`u`), for cosim.checkpoint; OptionError naming the part without `checkpoint()`."""
        for role, part in (("estimator", self.estimator), ("controller", self.controller)):
            if not callable(getattr(part, "checkpoint", None)):
                raise OptionError(f"resume=True: OutputFeedback's {role} {type(part).__name__} has no checkpoint(), "
                                  f"so its state at a sample cannot be saved; resume an EKF, MHE or AdvancedStepMHE "
                                  f"with MPC or AdvancedStepMPC, or run without resume")
        state = {**{f"estimator.{k}": v for k, v in self.estimator.checkpoint().items()},  # type: ignore[attr-defined]
                 **{f"controller.{k}": v for k, v in self.controller.checkpoint().items()}}
        if self._u is not None:
            state["u"] = self._u
        return state

    def restore(self, state: Mapping[str, Any]) -> None:
        """Bring back a `checkpoint()` after `reset()`."""
        for role, part in (("estimator", self.estimator), ("controller", self.controller)):
            head = role + "."
            part.restore({k[len(head):]: v for k, v in state.items() if k.startswith(head)})
        self._u = np.array(state["u"], dtype=float) if "u" in state else None

    def control(self, k: int, t: float, y: np.ndarray) -> tuple[np.ndarray, dict]:
        """Estimate x_k from the sensors' y_k and the input held since t_{k-1}, then u_k = controller(x_k)."""
        t0 = time.perf_counter()
        xhat, est_diag = self.estimator.update(y, self._u)
        est_time = time.perf_counter() - t0
        out = self.controller.control(k, t, xhat)
        u, diag = out if isinstance(out, tuple) else (out, {})
        self._u = np.asarray(u, dtype=float).reshape(-1).copy()
        return u, {**diag, **est_diag, **dict(zip(self._xhat_keys, map(float, xhat))), "est_time": est_time}


class BackgroundOutputFeedback(OutputFeedback):
    """OutputFeedback with background calls, for an advanced-step controller (`AdvancedStepMPC`), an advanced-step
    estimator (`AdvancedStepMHE`, anything with `background(u)`), or both: after u_k is applied the estimator
    prepares its next update, then the controller its next input, in the budget that is left."""

    def __init__(self, estimator: Estimator, controller: Any) -> None:
        super().__init__(estimator, controller)
        self._controller_bg = isinstance(controller, BackgroundController)
        self._estimator_bg = callable(getattr(estimator, "background", None))
        self.lookahead = getattr(controller, "lookahead", 1)

    def prepare(self, t: float, y: np.ndarray) -> None:
        """Before the plant starts: the estimator's first window (from its prior, when it has `prepare`) and the
        controller's first solve at the estimator's prior mean (y_0 is used by control(0))."""
        if callable(getattr(self.estimator, "prepare", None)):
            self.estimator.prepare()
        if self._controller_bg:
            self.controller.prepare(t, self.estimator.x0)

    def background(self, k: int, t: float, final: bool, budget: float | None = None) -> dict:
        """After u_k is applied: the estimator's background call (not after the final step), then the
        controller's with the budget [s] that is left; their diagnostics merged."""
        diag: dict = {}
        t0 = time.perf_counter()
        if self._estimator_bg and not final:
            diag.update(self.estimator.background(self._u))
        if self._controller_bg:
            left = None if budget is None else budget - (time.perf_counter() - t0)
            diag.update(self.controller.background(k, t, final, left))
        return diag

    def drop_background(self) -> None:
        """The last background results came too late: both parts discard theirs."""
        if self._estimator_bg:
            self.estimator.drop_background()
        if self._controller_bg:
            self.controller.drop_background()


def output_feedback(estimator: Estimator, controller: Any) -> OutputFeedback:
    """The OutputFeedback for the pair: with background calls when the controller or the estimator has them."""
    background = isinstance(controller, BackgroundController) or callable(getattr(estimator, "background", None))
    return (BackgroundOutputFeedback if background else OutputFeedback)(estimator, controller)


def measurement_noise(text: str, sensors: Sequence[str]) -> dict[str, float]:
    """`--measurement-noise` as {sensor: sigma}: one number for every sensor ("0.005") or NAME=SIGMA pairs
    ("cB=0.005,cA=0.01"; a sensor left out has none). OptionError naming what is malformed."""
    items = [s.strip() for s in text.split(",") if s.strip()]
    try:
        if len(items) == 1 and "=" not in items[0]:
            return {name: float(items[0]) for name in sensors}
        pairs = [item.split("=") for item in items]
        if not pairs or any(len(p) != 2 for p in pairs):
            raise ValueError
        return {name.strip(): float(sigma) for name, sigma in pairs}
    except ValueError:
        raise OptionError(f"--measurement-noise {text!r}: give one sigma (e.g. 0.005) or NAME=SIGMA pairs separated "
                          f"by commas (e.g. {sensors[0] if sensors else 'cB'}=0.005)") from None


def check_output_feedback(model: ModelDefinition, sensors: Sequence[str], plant_outputs: Sequence[str],
                          x_ss: np.ndarray, u_ss: np.ndarray, *, noise: Mapping[str, float] | None = None,
                          horizon: int | None = None, n_steps: int | None = None) -> None:
    """Refuse an output-feedback setup before any solve (the CLI's and the Python API's one check), naming the option:
    `--measure` sensors that are not plant outputs (close names suggested) or not in the controller's model, or from
    which the model is not observable at its steady state (x_ss, u_ss); a `--measurement-noise` sigma [sensor unit]
    that is negative or not finite, or on a sensor not measured; an `--estimator-horizon` N_e [samples] longer than
    the run's n_steps."""
    check_names(sensors, plant_outputs, "--measure sensor (a plant output)")
    measurement(model, sensors)  # each a state or an output of the controller's model
    check_observable(model, sensors, x_ss, u_ss)
    for name, sigma in (noise or {}).items():
        if name not in sensors:
            raise OptionError(f"--measurement-noise {name}={sigma!r}: {name!r} is not measured; valid: "
                              f"{', '.join(sensors)}")
        if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma >= 0):
            raise OptionError(f"--measurement-noise {name}={sigma!r}: the standard deviation must be a finite number "
                              f">= 0 (in {name}'s unit)")
    if horizon is not None and n_steps is not None and horizon > n_steps:
        raise OptionError(f"--estimator-horizon {horizon}: longer than the run's {n_steps} steps; give "
                          f"1..{n_steps} samples")


ESTIMATORS = ("ekf", "mhe", "as-mhe")  # --estimator: EKF, MHE, advanced-step MHE


def make_estimator(kind: str, problem: OCPProblem, sensors: Sequence[str], noise: Mapping[str, float], *,
                   q: float, x0: np.ndarray, N_e: int = 10, elements: int = 1) -> Estimator:
    """The `--estimator` KIND on `problem`'s model, tuned to the run: R = sigma^2 of each sensor's noise [unit^2]
    (R_DEFAULT where a sensor has none), Q = P0 = q [state unit^2] on every state, prior mean x0; MHE window N_e;
    the EKF's prediction over `elements` Radau elements per sample (the MHE collocates one per sample)."""
    if kind not in ESTIMATORS:
        raise OptionError(f"--estimator {kind!r}: valid: {', '.join(ESTIMATORS)}")
    if elements != 1 and kind != "ekf":
        raise OptionError(f"--estimator-elements {elements!r}: for --estimator ekf only; the MHE ({kind}) "
                          f"collocates one Radau element per sample, give 1")
    names = problem.model.state_names
    tuning = dict(Q=dict.fromkeys(names, q), P0=dict.fromkeys(names, q), x0=x0,
                  R={n: noise[n] ** 2 if noise.get(n, 0.0) > 0 else R_DEFAULT for n in sensors})
    if kind == "ekf":
        return EKF(problem, sensors, elements=elements, **tuning)
    mhe = MHE(problem, sensors, N_e, **tuning)
    return AdvancedStepMHE(mhe) if kind == "as-mhe" else mhe
