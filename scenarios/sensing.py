"""What a study's closed loop needs to run from its sensors (docs/estimation.md): the options `--measure`,
`--measurement-noise`, `--estimator`, `--estimator-horizon`, `--estimator-elements`, their one check before any
solve, the realization with the measurement noise v_k, and the controller wrapped in its estimator.

The default `--measure` is the model's full state and no estimator: the loop every published number comes from;
`--measure installed` names the study's own sensor set (the train's: `scenarios.distillation_study.SENSORS`).
"""
from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from controllers.ocp import OCPProblem
from controllers.output_feedback import ESTIMATORS, check_output_feedback, make_estimator, measurement_noise, \
    output_feedback
from cosim.disturbances import DisturbanceModel, Realization
from cosim.errors import OptionError
from scenarios.study import Study
from scenarios.study import noise as realize

MHE_WINDOW = 10  # [samples] default --estimator-horizon
INSTALLED = "installed"  # --measure INSTALLED: the sensors the study names as installed (add_options)


@dataclass(frozen=True)
class Sensing:
    """The sensors a loop reads, their noise sigma [sensor unit] and the estimator (None: the full state read),
    the MHE's window [samples] and the EKF's Radau elements per sample."""

    sensors: tuple[str, ...]
    noise: dict[str, float]
    estimator: str | None
    window: int
    elements: int = 1

    def controller(self, problem: OCPProblem, controller: Any, q: float, x0: np.ndarray) -> Any:
        """`controller` itself when the full state is read, else output_feedback(estimator, controller), the
        estimator tuned to the noise (make_estimator; Q = P0 = q [state unit^2], prior mean x0)."""
        if self.estimator is None:
            return controller
        return output_feedback(make_estimator(self.estimator, problem, self.sensors, self.noise, q=q, x0=x0,
                                              N_e=self.window, elements=self.elements), controller)

    def realization(self, study: Study, seed: int, n_steps: int, state_noise: bool) -> Realization | None:
        """The study's w_k of `seed` (when `state_noise`) and v_k on the sensors, drawn after them (None: neither)."""
        if not state_noise and not self.noise:
            return None
        model = study.disturbances if state_noise else DisturbanceModel()
        return realize(dataclasses.replace(model, measurements=self.noise), study.K + 1, n_steps, study.h, seed)

    def config(self, seed: int) -> dict[str, Any]:
        """As JSON for a sweep case (its identity), with the `seed` of v_k (from_config reads it back); "elements"
        only when not 1, so that the cases run before it existed keep their identities."""
        return {"sensors": list(self.sensors), "noise": dict(self.noise), "estimator": self.estimator,
                "window": self.window, "seed": seed, **({"elements": self.elements} if self.elements != 1 else {})}

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> "Sensing":
        """The Sensing of a sweep case's `config` (its "seed" is the caller's)."""
        return cls(tuple(config["sensors"]), dict(config["noise"]), config["estimator"], int(config["window"]),
                   int(config.get("elements", 1)))

    @property
    def label(self) -> str:
        """How the run is fed, for its title: "full state" or "sensors cB, noise cB 0.005, EKF"."""
        if self.estimator is None and not self.noise:
            return "full state"
        noise = ", ".join(f"{n} {s:g}" for n, s in self.noise.items())
        return f"sensors {','.join(self.sensors)}" + (f", noise {noise}" if noise else "") + \
            (f", {self.estimator.upper()}" if self.estimator else "") + \
            (f" ({self.elements} elements per sample)" if self.elements != 1 else "")


def add_options(parser: argparse.ArgumentParser, states: tuple[str, ...], installed: tuple[str, ...] = ()) -> None:
    """The sensing options of a study's CLI; the default sensors are `states` (the full state), `--measure
    installed` the study's `installed` sensors (when it names some)."""
    preset = f"; {INSTALLED}: the study's {len(installed)} installed sensors, docs/estimation.md" if installed else ""
    full = "" if not states else f": {','.join(states)}" if len(states) <= 4 else f": {len(states)} states"
    parser.add_argument("--measure", default=",".join(states), metavar="NAMES",
                        help=f"comma-separated plant outputs the controller reads (default the full state{full}"
                             f"{preset})")
    parser.set_defaults(installed_sensors=tuple(installed))
    parser.add_argument("--measurement-noise", metavar="SIGMA|NAME=SIGMA,...",
                        help="Gaussian noise on the sensors: one standard deviation for all, or NAME=SIGMA pairs, "
                             "in each sensor's unit (default none)")
    parser.add_argument("--estimator", choices=ESTIMATORS,
                        help="the state estimator on the controller's model (needed unless the full state is read)")
    parser.add_argument("--estimator-horizon", type=int, metavar="N_e",
                        help=f"the MHE's window in samples (default {MHE_WINDOW}, or the run's steps if fewer)")
    parser.add_argument("--estimator-elements", type=int, default=1, metavar="N",
                        help="the EKF predicts each sample over N Radau elements of h/N (default 1: the "
                             "controller's step; docs/notes/output-feedback-gap.md)")


def requested(args: argparse.Namespace, states: tuple[str, ...]) -> bool:
    """Whether `args` ask for anything but the full state without noise (the default loop)."""
    return args.measure != ",".join(states) or bool(args.measurement_noise) or args.estimator is not None or \
        getattr(args, "estimator_elements", 1) != 1


def sensing(args: argparse.Namespace, problem: OCPProblem, plant_outputs: tuple[str, ...], n_steps: int) -> Sensing:
    """The checked sensing of `args` (check_output_feedback): OptionError / VariableError naming the option."""
    installed = getattr(args, "installed_sensors", ())
    sensors = installed if args.measure.strip() == INSTALLED and installed else \
        tuple(s.strip() for s in args.measure.split(",") if s.strip())
    if not sensors:
        raise OptionError(f"--measure {args.measure!r}: no sensor named; give plant outputs, e.g. "
                          f"{', '.join(plant_outputs[:3])}")
    noise = measurement_noise(args.measurement_noise, sensors) if args.measurement_noise else {}
    states = problem.model.state_names
    if args.estimator is None and list(sensors) != list(states):
        full = ", ".join(states) if len(states) <= 4 else f"the {len(states)} states of {problem.model.name}"
        raise OptionError(f"--measure {args.measure}: not the full state ({full}, in that order); give "
                          f"--estimator {'|'.join(ESTIMATORS)}")
    window = min(MHE_WINDOW, n_steps) if args.estimator_horizon is None else args.estimator_horizon
    horizon = window if args.estimator in ("mhe", "as-mhe") else None
    if horizon is not None and horizon < 1:
        raise OptionError(f"--estimator-horizon {horizon}: give 1..{n_steps} samples")
    elements = getattr(args, "estimator_elements", 1)
    if elements < 1 or (elements != 1 and args.estimator != "ekf"):
        raise OptionError(f"--estimator-elements {elements}: an integer >= 1, and other than 1 only with "
                          f"--estimator ekf (this run's: {args.estimator})")
    check_output_feedback(problem.model, sensors, plant_outputs, problem.x_ss, problem.u_ss, noise=noise,
                          horizon=horizon, n_steps=n_steps)
    return Sensing(sensors, noise, args.estimator, window, elements)
