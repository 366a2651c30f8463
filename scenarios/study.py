"""What the paper's studies share (Griffith, Zavala & Biegler 2017, Sec. 6): plants, noise, KPI, the paper's tables.

The CSTR (Tables 1-2) and the distillation train (Table 4) are run the same way: one plant built from the model
definition, one seeded noise realization for every case, the accumulated cost sum_k (Lec(x_k, u_k) - Lss) from the
plant's data, and a table of the paper's value, ours and the difference. A `Study` holds one case study's data
(scenarios.cstr_common.CSTR, scenarios.distillation_study.TRAIN) and binds them to these functions once.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from controllers.advanced_step import AdvancedStepMPC
from controllers.formulations import Formulation
from controllers.mpc import MPC
from controllers.ocp import OCPProblem
from cosim.disturbances import DisturbanceModel, Realization
from cosim.errors import OptionError
from cosim.master import Controller, run_closed_loop
from cosim.plants.base import Plant
from cosim.plants.collocation import CollocationPlant
from cosim.plants.fmu import FMUPlant
from cosim.results import Result
from cosim.timing import MODES, Timing
from fmus.build import build_fmu
from fmus.model import ModelDefinition

PLANTS = ("fmu", "collocation")
SYSTEM = "system"      # a further plant kind: the study's process as a system of FMUs (Study.system), where it has one
TIMINGS = MODES        # how the loop accounts for computation time (docs/advanced_step.md); the tables: "ideal"
TICK_S = 1.0           # the master's tick [s] in the delayed modes, so that a delay is counted in whole seconds
CONDITIONS = ("nominal", "uncertain")  # the two columns of Tables 2 and 4: w/o and w/ uncertainty

# The paper's reference numbers. Table 1: predicted sum_i (Lec(z_i, v_i) - Lss) of the eMPC-sc NLP at k = 4 by delta.
CSTR_TABLE1 = dict(zip((0.99, 0.9, 0.7, 0.5, 0.3, 0.1, 0.01),
                       (-28.0709, -28.4348, -28.461, -28.4872, -28.5134, -28.5396, -28.5514)))
CSTR_TABLE2 = {  # case: (w/o uncertainty, w/ uncertainty) of sum_{k=0}^{9} (Lec - Lss), Table 2
    "Tracking": (-14.0177, -12.689),
    "eMPC-reg 100%": (-14.3527, -13.0301), "eMPC-reg 75%": (-14.4694, -13.1488),
    "eMPC-reg 50%": (-14.7109, -13.3944), "eMPC-reg 25%": (-15.5087, -14.2052),
    "eMPC-sc 0.99": (-20.8853, -19.3943), "eMPC-sc 0.9": (-20.8774, -19.3459),
    "eMPC-sc 0.7": (-20.9073, -19.3292), "eMPC-sc 0.5": (-20.9122, -19.3692),
    "eMPC-sc 0.3": (-20.9106, -19.3529), "eMPC-sc 0.1": (-20.9116, -19.389),
    "eMPC-sc 0.01": (-20.9168, -19.4038),
    "Economic": (-21.7259, -20.2366),
}
DISTILLATION_LSS = -0.223  # Sec. 6.2, the offset of Table 4
DISTILLATION_TABLE4 = {  # case: (w/o uncertainty, w/ uncertainty) of sum_{k=0}^{9} (Lec - Lss), Table 4
    "Tracking": (-20.903, -20.736),
    "eMPC-reg 100%": (-22.665, -21.662), "eMPC-reg 75%": (-22.675, -21.599),
    "eMPC-reg 50%": (-22.676, -21.511), "eMPC-reg 25%": (-22.658, -21.361),
    "eMPC-sc 0.99": (-25.876, -24.283), "eMPC-sc 0.9": (-28.933, -24.162),
    "eMPC-sc 0.7": (-28.406, -24.947), "eMPC-sc 0.5": (-29.701, -24.234),
    "eMPC-sc 0.3": (-27.481, -25.199), "eMPC-sc 0.1": (-29.453, -25.656),
    "eMPC-sc 0.01": (-29.693, -24.039),
    "Economic": (-27.081, -24.479),
}
DISTILLATION_AVERAGES = {"eMPC-reg": (-22.668, -21.534), "eMPC-sc": (-28.506, -24.646)}  # Table 4's average rows

StageCost = Callable[[np.ndarray, np.ndarray], object]


def make_plant(model: ModelDefinition, h: float, kind: str, system: Callable[[], Plant] | None = None) -> Plant:
    """The plant of a study: "fmu" (the model's FMU, built on first use; CVODE, the true process),
    "collocation" (the paper's own plant: one 3-point Radau element of length h [min] per sample) or, given
    `system` (a factory of the same process as a system of FMUs under the model's names), SYSTEM."""
    if kind == "fmu":
        return FMUPlant(build_fmu(model))
    if kind == "collocation":
        return CollocationPlant(model, h)
    if kind == SYSTEM and system is not None:
        return system()
    raise OptionError(f"plant kind {kind!r}; valid: {', '.join(PLANTS + ((SYSTEM,) if system else ()))}")


def prediction_of(plant: str) -> str:
    """The advanced-step prediction matching a plant kind: the collocation plant steps one Radau element, which
    the controller then predicts exactly; any other plant is continuous, predicted by CVODES (CollocationOCP.predict)."""
    if plant not in (*PLANTS, SYSTEM):
        raise OptionError(f"plant kind {plant!r}; valid: {', '.join((*PLANTS, SYSTEM))}")
    return "element" if plant == "collocation" else "integrator"


def noise(disturbances: DisturbanceModel, head: int, n_steps: int, h: float, seed: int) -> Realization:
    """One seeded realization of `disturbances` for k < n_steps, sampled every h [min].

    Steps k < head are always the table's own draw for this seed (a shorter run gets all of them); a longer run
    continues it with one stream per state, then one per sensor of the measurement noise v_k, then one per input
    (its nominal value plus noise, or additive), seeds seed + i 2^32, i = 1, 2, ... in that order, so a longer run
    repeats a shorter one's noise and v_k leaves every w_k as it was. Parameter trajectories are not continued.
    """
    first = disturbances.realize(head, h, seed)
    if n_steps <= head:
        return first
    if disturbances.parameters:
        raise OptionError(f"noise beyond the table's {head} steps is drawn for state, measurement and input noise "
                          f"only, not for parameters ({', '.join(disturbances.parameters)})")
    streams = [("states", name, std, 0.0) for name, std in disturbances.states.items()] + \
        [("measurements", name, std, 0.0) for name, std in disturbances.measurements.items()] + \
        [("inputs", name, d.std, d.nominal or 0.0) for name, d in disturbances.inputs.items()]
    groups: dict[str, dict[str, np.ndarray]] = {"states": {}, "measurements": {}, "inputs": {}}
    for i, (group, name, std, nominal) in enumerate(streams):
        more = DisturbanceModel(states={name: std}).realize(n_steps - head, h, seed + (i + 1) * 2**32)
        groups[group][name] = np.concatenate([getattr(first, group)[name], nominal + more.states[name]])
    return Realization(seed=seed, n_steps=n_steps, additive_inputs=first.additive_inputs, **groups)


def timed(problem: OCPProblem, formulation: Formulation, timing: str, lookahead: int = 1, plant: str = "fmu",
          **options: Any) -> tuple[MPC, dict]:
    """The controller of a timing mode and the master's options for it (docs/advanced_step.md).

    ideal: MPC, u_k at t_k (the paper's tables); delayed: MPC, u_k after its measured solve time; advanced-step:
    AdvancedStepMPC with `lookahead` (the samples its background solves may take) and the prediction of the
    `plant` kind the loop runs on (prediction_of). The delayed modes run on ticks of TICK_S (the models' time is
    in minutes), except on the collocation plant, which steps whole samples: there the advanced-step update is
    taken to apply at t_k (latency 0), and `delayed` is refused. `options` go to the controller (start,
    safe_input, ...; `prediction` overrides the plant's).
    """
    if timing not in TIMINGS:
        raise OptionError(f"timing {timing!r}; valid: {', '.join(TIMINGS)}")
    if timing == "delayed" and plant == "collocation":
        raise OptionError("timing 'delayed' needs a plant that can be stepped by 1 s ticks; the collocation plant "
                          "steps whole samples (one Radau element): use the fmu plant")
    if timing == "advanced-step":
        options.setdefault("prediction", prediction_of(plant))
        controller: MPC = AdvancedStepMPC(problem, formulation, lookahead=lookahead, **options)
    elif lookahead != 1:
        raise OptionError(f"lookahead {lookahead!r} is for the advanced-step timing; this run's is {timing!r}")
    else:
        controller = MPC(problem, formulation, **options)
    if timing == "ideal":
        return controller, {}
    if plant == "collocation":
        return controller, {"timing": Timing(timing, latency=0.0, time_unit=60.0)}
    return controller, {"timing": Timing(timing, time_unit=60.0), "substeps": round(problem.h * 60.0 / TICK_S)}


def stage_costs(result: Result, Lec: StageCost, Lss: float, states: Sequence[str],
                inputs: Sequence[str]) -> np.ndarray:
    """Lec(x_k, u_k) - Lss for k = 0..n_steps-1 from the plant's states and the applied inputs (not predictions).

    Where an input reached the plant late (`applied_delay`, cosim.timing), the stage is split by time between
    the input still held, u_{k-1}, and u_k.
    """
    n = result.n_steps
    x = np.column_stack([result.output(name)[:n] for name in states]) if states else np.zeros((n, 0))
    u = np.column_stack([result.input(name) for name in inputs])
    held = np.nan_to_num(result.diagnostics.get("applied_delay", np.zeros(n))) / result.manifest.get("sample_time", 1.0)
    now = np.array([float(Lec(x[k], u[k])) for k in range(n)])
    before = np.array([float(Lec(x[k], u[k - 1])) if held[k] > 0 else now[k] for k in range(n)])
    return (1 - held) * now + held * before - Lss


def accumulated_cost(costs: np.ndarray, last: int) -> float:
    """The tables' KPI sum_{k=0}^{last} (Lec(x_k, u_k) - Lss), over the steps there are."""
    return float(np.sum(costs[:last + 1]))


@dataclass(frozen=True, eq=False)
class Study:
    """One case study of Sec. 6 as its tables run it: the plant's model, sample time, x_0, the noise w_k and the KPI.

    Its methods are the study's plant factory, noise realization, closed loop and KPI: the functions of this module
    with the study's data, so that every script, sweep, benchmark and test of a study draws the same numbers.
    """

    model: ModelDefinition           # the plant (fmus/): its FMU, or its collocation plant
    h: float                         # sample time = one Radau element of the controller [min]
    x0: np.ndarray                   # closed-loop initial state, in model.state_names order
    disturbances: DisturbanceModel   # w_k of (1) in the "uncertain" condition (CONDITIONS)
    Lec: StageCost                   # the KPI's economic stage cost Lec(x, u): the controller's (29) / Sec. 6.2
    Lss: float                       # Lec(x_ss, u_ss) at the steady state of (6)
    cost_states: tuple[str, ...]     # the plant states that are Lec's x, by name
    cost_inputs: tuple[str, ...]     # the applied inputs that are Lec's u, by name
    K: int = 9                       # last sampling instant of the tables' sum_{k=0}^{K} (10 terms)
    system: Callable[[], Plant] | None = None  # the plant as a system of FMUs, under the model's names

    @property
    def plants(self) -> tuple[str, ...]:
        """The plant kinds of this study: PLANTS, and SYSTEM where it has a system."""
        return PLANTS + ((SYSTEM,) if self.system is not None else ())

    def start_values(self) -> dict[str, float]:
        """x_0 by state name: the plant's start values."""
        return dict(zip(self.model.state_names, map(float, self.x0)))

    def make_plant(self, kind: str) -> Plant:
        """The study's plant of `kind` (`plants`): its FMU, the paper's Radau plant of element length h, or its
        system of FMUs."""
        return make_plant(self.model, self.h, kind, self.system)

    def noise(self, seed: int, n_steps: int | None = None) -> Realization:
        """The realization of w_k for k < n_steps (default K + 1); steps k = 0..K are always the table's draw."""
        return noise(self.disturbances, self.K + 1, self.K + 1 if n_steps is None else n_steps, self.h, seed)

    def run(self, plant: Plant, controller: Controller, n_steps: int, disturbances: Realization | None = None,
            **options: Any) -> Result:
        """The closed loop from x_0 sampled every h; `options` go to run_closed_loop."""
        return run_closed_loop(plant, controller, sample_time=self.h, n_steps=n_steps, disturbances=disturbances,
                               start_values=self.start_values(), **options)

    def stage_costs(self, result: Result) -> np.ndarray:
        """Lec(x_k, u_k) - Lss for each step of `result` (stage_costs)."""
        return stage_costs(result, self.Lec, self.Lss, self.cost_states, self.cost_inputs)

    def accumulated_cost(self, result: Result, last: int | None = None) -> float:
        """The tables' KPI sum_{k=0}^{last} (Lec(x_k, u_k) - Lss) (default last = K), over the steps there are."""
        return accumulated_cost(self.stage_costs(result), self.K if last is None else last)


def with_averages(paper: Mapping[str, tuple[float, ...]], averages: Mapping[str, tuple[float, ...]],
                  ours: Mapping[str, Mapping[str, float]], columns: Sequence[str]
                  ) -> list[tuple[str, list[tuple[float, float | None]]]]:
    """The paper's rows with its average rows after their groups ("eMPC-sc average" after the last eMPC-sc row),
    each cell (paper, ours or None) for the chosen `columns` of CONDITIONS; an average of ours needs its whole group."""
    cols = [(CONDITIONS.index(c), c) for c in columns]
    rows = []
    names = list(paper)
    for i, name in enumerate(names):
        rows.append((name, [(paper[name][j], ours[c].get(name)) for j, c in cols]))
        group = name.split()[0]
        if group in averages and (i + 1 == len(names) or not names[i + 1].startswith(group)):
            members = [r for r in names if r.startswith(group)]
            cells = [(averages[group][j], float(np.mean([ours[c][r] for r in members]))
                      if all(ours[c].get(r) is not None for r in members) else None) for j, c in cols]
            rows.append((f"{group} average", cells))
    return rows


def paper_table(title: str, columns: Sequence[str], rows: Sequence[tuple[str, Sequence[tuple[float, float | None]]]],
                digits: int = 4, width: int = 16) -> str:
    """The paper's layout: per column the printed value, ours and the difference (ours - paper); rows that have
    none of ours are left out."""
    w = digits + 5
    lines = [title, f"{'case':<{width}}" + "".join(f"{c + ' paper':>{w + 9}}{'ours':>{w}}{'diff':>{w - 1}}"
                                                   for c in columns)]
    for name, cells in rows:
        if all(ours is None for _, ours in cells):
            continue
        lines.append(f"{name:<{width}}" + "".join(
            f"{paper:{w + 9}.{digits}f}" + (f"{ours:{w}.{digits}f}{ours - paper:+{w - 1}.{digits}f}"
                                             if ours is not None else f"{'-':>{w}}{'':{w - 1}}")
            for paper, ours in cells))
    return "\n".join(lines)
