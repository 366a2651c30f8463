"""The CSTR study (Griffith, Zavala & Biegler 2017, Sec. 6.1) as its scripts run it: `CSTR`, and its plot.

Tables (`cstr_tables`), figures (`cstr_figures`), the main job (`cstr_closed_loop`) and the sweep (`cstr_sweep`) all
run the paper's closed loop x_0 = (0.1, 1), h = 1 min through the master, on the FMU plant or the paper's own Radau
plant. The controller's problem (Lec (29), Ltr (30), the steady state of (6)) is controllers.cstr; what the plant
sees (its noise w_k) and the KPI of Table 2 are `CSTR`, a scenarios.study.Study.
"""
from __future__ import annotations

from pathlib import Path

from controllers import cstr as C
from cosim.disturbances import DisturbanceModel
from cosim.plots import plot_closed_loop
from cosim.results import Result
from fmus import cstr
from scenarios import study

NOISE_STD = 0.01       # [mol/L] standard deviation of the additive state noise w_k on cA and cB (Sec. 6.1)
BOUNDS = {"cB": (0.45, 1.0), "q": (10.0, 20.0)}  # (11d) soft state bounds, (11e) hard input bounds

_MODEL = cstr.definition()
CSTR = study.Study(model=_MODEL, h=C.H, x0=C.X0,
                   disturbances=DisturbanceModel(states={name: NOISE_STD for name in _MODEL.state_names}),
                   Lec=C.Lec, Lss=C.LSS, cost_states=tuple(_MODEL.state_names),
                   cost_inputs=tuple(_MODEL.input_names), K=9)  # Table 2: sum_{k=0}^{9} (Lec - Lss), 10 terms

# The study's names as its scripts and tests use them (the methods of CSTR, not copies).
K = CSTR.K
START = CSTR.start_values()
make_plant, noise, run = CSTR.make_plant, CSTR.noise, CSTR.run
stage_cost, accumulated_cost = CSTR.stage_costs, CSTR.accumulated_cost


def plot(result: Result, path: str | Path, title: str) -> Path:
    """The standard closed-loop figure (cosim.plots) with the CSTR's bounds and stage cost Lec - Lss."""
    return plot_closed_loop(result, path, outputs=list(START), bounds=BOUNDS, stage_cost=stage_cost(result),
                            cost_label="Lec - Lss", time_unit="min", title=title)
