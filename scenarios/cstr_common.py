"""What the CSTR scenarios share (Griffith, Zavala & Biegler 2017, Sec. 6.1): plant, noise, loop, KPI, plot.

Tables (`cstr_tables`), figures (`cstr_figures`) and the main job (`cstr_closed_loop`) all run the paper's
closed loop x_0 = (0.1, 1), h = 1 min through the master, on the FMU plant or the paper's own Radau plant;
the parts every study shares come from `scenarios.study`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from controllers import cstr as C
from cosim.disturbances import DisturbanceModel, Realization
from cosim.master import Controller, run_closed_loop
from cosim.plants.base import Plant
from cosim.plots import plot_closed_loop
from cosim.results import Result
from fmus import cstr
from scenarios import study

K = 9                  # last sampling instant of the Table 2 sum (10 terms)
NOISE_STD = 0.01       # [mol/L] standard deviation of w_k on cA and cB (Sec. 6.1)
PLANTS = study.PLANTS
START = dict(zip(cstr.definition().state_names, C.X0))
BOUNDS = {"cB": (0.45, 1.0), "q": (10.0, 20.0)}  # (11d) soft state bounds, (11e) hard input bounds


def make_plant(kind: str) -> Plant:
    """The CSTR plant: "fmu" (our FMU, built on first use; CVODE) or "collocation" (the paper's Radau plant)."""
    return study.make_plant(cstr.definition(), C.H, kind)


def noise(seed: int, n_steps: int = K + 1) -> Realization:
    """Additive state noise w_k ~ N(0, NOISE_STD^2 I) for k < n_steps, one realization per seed; steps
    k = 0..K are always Table 2's draw for this seed (study.noise)."""
    return study.noise(DisturbanceModel(states={name: NOISE_STD for name in START}), K + 1, n_steps, C.H, seed)


def run(plant: Plant, controller: Controller, n_steps: int, disturbances: Realization | None = None,
        **options) -> Result:
    """The closed loop from x_0 = (0.1, 1) sampled every h = 1 min; `options` go to run_closed_loop."""
    return run_closed_loop(plant, controller, sample_time=C.H, n_steps=n_steps, disturbances=disturbances,
                           start_values=START, **options)


def stage_cost(result: Result) -> np.ndarray:
    """Lec(x_k, u_k) - Lss (29) for each step, from the plant's data and the applied inputs."""
    return study.stage_costs(result, C.Lec, C.LSS, list(START), cstr.definition().input_names)


def accumulated_cost(result: Result, last: int = K) -> float:
    """Table 2's KPI sum_{k=0}^{last} (Lec(x_k, u_k) - Lss), over the steps the run has."""
    return study.accumulated_cost(stage_cost(result), last)


def plot(result: Result, path: str | Path, title: str) -> Path:
    """The standard closed-loop figure (cosim.plots) with the CSTR's bounds and stage cost Lec - Lss."""
    return plot_closed_loop(result, path, outputs=list(START), bounds=BOUNDS, stage_cost=stage_cost(result),
                            cost_label="Lec - Lss", time_unit="min", title=title)
