"""Train of two ternary distillation columns of Griffith, Zavala & Biegler (2017), Sec. 6.2, eqs. (31)-(38).

Column 1 separates A (distillate) from B+C; its bottoms feed column 2, which separates B (distillate)
from C (bottoms). Stage 1 is the reboiler, stage 21 the feed stage, stage 41 the total condenser.

FMI names: states `col{c}.xA[i]`, `col{c}.xB[i]` (liquid mole fractions, 1) and `col{c}.M[i]` (holdup,
kmol) for c = 1, 2 and i = 1..41; manipulated inputs LT1, VB1, D1, B1, LT2, VB2, D2, B2 (kmol/min);
disturbance inputs F (kmol/min), zA, zB (1); tunable parameter qF (liquid fraction of the feed, 1).
Extra outputs: product purities xD1_A, xD2_B, xB2_C and column holdups col1.holdup, col2.holdup (kmol).
State order: x1A(1..41), x1B(1..41), M1(1..41), x2A, x2B, M2. Time in minutes.

Each column is also a model of its own (`column_definition`, for a system of two FMUs): states xA[i], xB[i],
M[i]; inputs LT, VB, D, B, F, zA, zB; parameter qF (column 1 only); outputs beyond the states: the bottoms stream
bottoms.F (kmol/min), bottoms.xA, bottoms.xB, bottoms.xC (1) and holdup (kmol). Column 2's feed inputs are
column 1's bottoms outputs (`SERIES_FEED`). The train and the columns share `_column` and `_bottoms`.
"""
from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from typing import Any

import casadi as ca
import numpy as np

from fmus.errors import VariableError
from fmus.model import ModelDefinition, Variable

NT = 41                      # stages per column: 1 = reboiler, NT = total condenser
NF = 21                      # feed stage
ALPHA_A, ALPHA_B = 2.0, 1.5  # relative volatilities of A and B to C
KBF, KUF = 29.65032, 21.65032  # Francis weir constants below (i = 2..NF) / above the feed (kmol/min)
MUW = 0.25                   # holdup under the weir (kmol)
WEIR_EPS = 1e-8              # smoothing of max(M - Muw, 0) in the weir formula (33)

pF, pA, pB, pC, pV = 1.0, 1.0, 2.0, 1.0, 0.008  # prices ($/kmol): feed, A, B, C products, vaporization

COLUMNS = ("col1", "col2")
QUANTITIES = ("xA", "xB", "M")
MANIPULATED = ("LT1", "VB1", "D1", "B1", "LT2", "VB2", "D2", "B2")
DISTURBANCES = ("F", "zA", "zB")
PURITY_MIN = 0.95            # required product purities: xD1_A, xD2_B, xB2_C
N_STATES = len(COLUMNS) * len(QUANTITIES) * NT  # 246
COLUMN_INPUTS = ("LT", "VB", "D", "B", "F", "zA", "zB")  # a column model's inputs, in the order of `_column`
SERIES_FEED = {"F": "bottoms.F", "zA": "bottoms.xA", "zB": "bottoms.xB"}  # column 2 feed input <- column 1 output
SERIES_QF = 1.0              # column 2 is fed with column 1's reboiler liquid: saturated, qF = 1


def state_index(column: str, quantity: str, stage: int) -> int:
    """Position of one state in the 246-vector, e.g. state_index('col2', 'xB', 41) = 204.

    The order x1A, x1B, M1, x2A, x2B, M2 (41 stages each) is the one of the paper's code.
    """
    if column not in COLUMNS or quantity not in QUANTITIES or not 1 <= stage <= NT:
        raise VariableError(f"distillation state ({column!r}, {quantity!r}, {stage!r}) does not exist; "
                            f"valid: column in {COLUMNS}, quantity in {QUANTITIES}, stage in 1..{NT}")
    return (COLUMNS.index(column) * len(QUANTITIES) + QUANTITIES.index(quantity)) * NT + stage - 1


def state_name(column: str, quantity: str, stage: int) -> str:
    """FMI name of one state, e.g. 'col2.xB[41]'.

    Validated like `state_index`, so a typo fails here and not inside a plant.
    """
    state_index(column, quantity, stage)
    return f"{column}.{quantity}[{stage}]"


def Lec(u: Any, F: Any) -> Any:
    """Economic stage cost Lec = pF F + pV (VB1 + VB2) - pA D1 - pB D2 - pC B2 (Sec. 6.2, after (38)).

    `u` holds the 8 manipulated inputs in `MANIPULATED` order (SX, MX or numbers); F is the feed (kmol/min).
    """
    VB1, D1, VB2, D2, B2 = u[1], u[2], u[5], u[6], u[7]
    return pF * F + pV * (VB1 + VB2) - pA * D1 - pB * D2 - pC * B2


def economic_stage_cost(x: Any, u: Any, p: Any) -> Any:
    """Lec as a function of the model's (x, u, p), u being all 11 inputs (F = u[8] is the feed).

    The form `controllers.steady_state` and the OCPs take; Lec depends on the inputs only.
    """
    return Lec(u[:8], u[8])


def bounds() -> dict[str, dict[str, tuple[float, float]]]:
    """The paper's constraint sets X and U by FMI name, keyed as `solve_steady_state`'s keyword arguments.

    x >= 0, 0.25 <= M <= 0.75, 0 <= LT, VB <= 10, D, B >= 0 and purities xD1_A, xD2_B, xB2_C >= 0.95 (Sec. 6.2).
    """
    inf = float("inf")
    x_bounds = {state_name(c, q, i): ((0.0, inf) if q != "M" else (MUW, 0.75))
                for c in COLUMNS for q in QUANTITIES for i in range(1, NT + 1)}
    u_bounds = {n: ((0.0, 10.0) if n[:2] in ("LT", "VB") else (0.0, inf)) for n in MANIPULATED}
    output_bounds = {n: (PURITY_MIN, inf) for n in ("xD1_A", "xD2_B", "xB2_C")}
    return {"x_bounds": x_bounds, "u_bounds": u_bounds, "output_bounds": output_bounds}


def steady_state_fixed() -> dict[str, float]:
    """Values fixed in the steady-state problem (6): the nominal disturbances and the four end-stage holdups.

    Reboiler and condenser holdups enter no steady-state equation (D and B absorb the level balances),
    so they are pinned at the reference values.
    """
    ref = reference_steady_state()
    fixed = dict(zip(DISTURBANCES, map(float, ref["d"])))
    for c in COLUMNS:
        for i in (1, NT):
            fixed[state_name(c, "M", i)] = float(ref["x"][state_index(c, "M", i)])
    return fixed


@lru_cache(maxsize=1)
def data() -> dict:
    """The published data of the train (fmus/data/distillation.json: steady state, weights of newd.dat), read once."""
    return json.loads(resources.files("fmus").joinpath("data/distillation.json").read_text())


def reference_steady_state() -> dict[str, np.ndarray]:
    """The paper's reference steady state: x (246), u (8, `MANIPULATED`), d = (F, zA, zB), p = (qF,).

    Read from the published data (7 significant digits); it is the economic optimum of (6), Lss = -0.2235483.
    """
    d = data()
    x = np.concatenate([d["x1_ref_A"], d["x1_ref_B"], d["M1_ref"], d["x2_ref_A"], d["x2_ref_B"], d["M2_ref"]])
    u = np.array([d[f"{name}_ref"] for name in MANIPULATED])
    return {"x": x, "u": u, "d": np.array([d["F_ref"], 0.4, 0.2]), "p": np.array([d["qF_ref"]])}


def initial_state() -> np.ndarray:
    """The paper's closed-loop initial state x0 (246; `initial_data.dat` of the authors' code).

    A high-reflux, over-purified near-steady state holding 54.17 kmol against 43.64 kmol at the reference.
    """
    d = data()
    return np.concatenate([d["x0_col1_A"], d["x0_col1_B"], d["M0_col1"],
                           d["x0_col2_A"], d["x0_col2_B"], d["M0_col2"]])


def _column(xA: ca.SX, xB: ca.SX, M: ca.SX, LT: ca.SX, VB: ca.SX, D: ca.SX, B: ca.SX,
            F: ca.SX, zA: ca.SX, zB: ca.SX, qF: ca.SX) -> list[ca.SX]:
    """dxA/dt, dxB/dt, dM/dt of one column (41 stages each), eqs. (31)-(38); index 0 is stage 1."""
    den = [1 + (ALPHA_A - 1) * xA[i] + (ALPHA_B - 1) * xB[i] for i in range(NT - 1)]      # (31b)
    yA = [ALPHA_A * xA[i] / den[i] for i in range(NT - 1)]                               # (31a, 31c)
    yB = [ALPHA_B * xB[i] / den[i] for i in range(NT - 1)]
    V = [VB if i + 1 < NF else VB + (1 - qF) * F for i in range(NT - 1)]                 # (32)
    L = [None] * NT                  # L[0] unused: the reboiler liquid leaves as B
    for i in range(1, NT - 1):       # stages 2..40, (33a-b)
        over = M[i] - MUW
        L[i] = (KBF if i + 1 <= NF else KUF) * ((over + ca.sqrt(over**2 + WEIR_EPS)) / 2) ** 1.5
    L[NT - 1] = LT                   # (33c)
    dM, dMxA, dMxB = [], [], []
    dM.append(L[1] - VB - B)                                                             # (36a)
    dMxA.append(L[1] * xA[1] - VB * yA[0] - B * xA[0])                                   # (36b)
    dMxB.append(L[1] * xB[1] - VB * yB[0] - B * xB[0])
    for i in range(1, NT - 1):                                                           # (34), (35)
        dM.append(L[i + 1] - L[i] + V[i - 1] - V[i])
        dMxA.append(L[i + 1] * xA[i + 1] - L[i] * xA[i] + V[i - 1] * yA[i - 1] - V[i] * yA[i])
        dMxB.append(L[i + 1] * xB[i + 1] - L[i] * xB[i] + V[i - 1] * yB[i - 1] - V[i] * yB[i])
    dM[NF - 1] += F
    dMxA[NF - 1] += F * zA
    dMxB[NF - 1] += F * zB
    dM.append(V[NT - 2] - LT - D)                                                        # (37a)
    dMxA.append(V[NT - 2] * yA[NT - 2] - (LT + D) * xA[NT - 1])                          # (37b)
    dMxB.append(V[NT - 2] * yB[NT - 2] - (LT + D) * xB[NT - 1])
    dxA = [(dMxA[i] - xA[i] * dM[i]) / M[i] for i in range(NT)]                           # (38)
    dxB = [(dMxB[i] - xB[i] * dM[i]) / M[i] for i in range(NT)]
    return [*dxA, *dxB, *dM]


def _bottoms(xA: ca.SX, xB: ca.SX, B: ca.SX) -> dict[str, ca.SX]:
    """The bottoms stream of one column: flow B and the reboiler liquid's composition (stage 1)."""
    return {"bottoms.F": B, "bottoms.xA": xA[0], "bottoms.xB": xB[0], "bottoms.xC": 1 - xA[0] - xB[0]}


def _split(x: ca.SX, blocks: int = 6) -> tuple[ca.SX, ...]:
    """The 41-blocks of a state vector: x1A, x1B, M1, x2A, x2B, M2 (train) or xA, xB, M (one column)."""
    return tuple(x[k * NT:(k + 1) * NT] for k in range(blocks))


def _rhs(x: ca.SX, u: ca.SX, p: ca.SX) -> ca.SX:
    x1A, x1B, M1, x2A, x2B, M2 = _split(x)
    LT1, VB1, D1, B1, LT2, VB2, D2, B2, F, zA, zB = (u[k] for k in range(11))
    qF = p[0]
    col1 = _column(x1A, x1B, M1, LT1, VB1, D1, B1, F, zA, zB, qF)
    bottoms1 = _bottoms(x1A, x1B, B1)   # column 2 is fed at its stage NF with column 1's bottoms
    col2 = _column(x2A, x2B, M2, LT2, VB2, D2, B2, *(bottoms1[SERIES_FEED[n]] for n in ("F", "zA", "zB")),
                   SERIES_QF)
    return ca.vertcat(*col1, *col2)


def _outputs(x: ca.SX, u: ca.SX, p: ca.SX) -> dict[str, ca.SX]:
    x1A, _, M1, x2A, x2B, M2 = _split(x)
    return {"xD1_A": x1A[NT - 1], "xD2_B": x2B[NT - 1], "xB2_C": _bottoms(x2A, x2B, u[7])["bottoms.xC"],
            "col1.holdup": ca.sum1(M1), "col2.holdup": ca.sum1(M2)}


def _column_rhs(qF: float | None):
    """The rhs (x, u, p) -> dx/dt of one column: x = (xA, xB, M), u in `COLUMN_INPUTS` order; p = (qF,) if qF
    is None, else p = () and qF fixed (column 2: the train's very expressions, where qF is the number SERIES_QF)."""
    def rhs(x: ca.SX, u: ca.SX, p: ca.SX) -> ca.SX:
        inputs = (u[k] for k in range(len(COLUMN_INPUTS)))
        return ca.vertcat(*_column(*_split(x, 3), *inputs, p[0] if qF is None else qF))
    return rhs


def _column_outputs(x: ca.SX, u: ca.SX, p: ca.SX) -> dict[str, ca.SX]:
    xA, xB, M = _split(x, 3)
    return {**_bottoms(xA, xB, u[COLUMN_INPUTS.index("B")]), "holdup": ca.sum1(M)}


def _column_states(column: str, prefix: str) -> tuple[Variable, ...]:
    """One column's 123 states, named `{prefix}xA[i]` etc., starting at the paper's x0."""
    x0 = initial_state()
    meaning = {"xA": ("1", "liquid mole fraction of A"), "xB": ("1", "liquid mole fraction of B"),
               "M": ("kmol", "liquid holdup")}
    out = []
    for q in QUANTITIES:
        unit, text = meaning[q]
        for i in range(1, NT + 1):
            out.append(Variable(f"{prefix}{q}[{i}]", float(x0[state_index(column, q, i)]), unit,
                                f"{column} stage {i}: {text}"))
    return tuple(out)


def _flow(kind: str, column: int, start: float, name: str) -> Variable:
    """LT and VB carry the hard bounds 0..10 of the paper's code; D and B have none (only soft >= 0)."""
    flows = {"LT": "reflux", "VB": "boilup", "D": "distillate", "B": "bottoms"}
    bounds = {"min": 0.0, "max": 10.0} if kind in ("LT", "VB") else {}
    return Variable(name, start, "kmol/min", f"column {column} {flows[kind]} flow", **bounds)


def _feed(column: int, F: float, zA: float, zB: float) -> list[Variable]:
    """The feed inputs F (kmol/min), zA, zB (1) of a column."""
    return [Variable("F", F, "kmol/min", f"feed flow to column {column}", min=0.0),
            Variable("zA", zA, "1", "mole fraction of A in the feed", min=0.0, max=1.0),
            Variable("zB", zB, "1", "mole fraction of B in the feed", min=0.0, max=1.0)]


def _qF(column: int, start: float) -> Variable:
    return Variable("qF", start, "1", f"liquid fraction of the feed to column {column}", min=0.0)


def definition() -> ModelDefinition:
    """The two-column train as a model definition: 246 states starting at the paper's x0.

    Manipulated inputs start at the reference steady state, disturbances at F = 1.41, zF = (0.4, 0.2).
    """
    ref = reference_steady_state()
    inputs = [_flow(n[:-1], int(n[-1]), float(v), n) for n, v in zip(MANIPULATED, ref["u"])]
    inputs += _feed(1, *map(float, ref["d"]))
    return ModelDefinition(
        name="distillation",
        description="Two ternary distillation columns in series (Griffith, Zavala, Biegler 2017, Sec. 6.2)",
        states=tuple(v for c in COLUMNS for v in _column_states(c, f"{c}.")),
        inputs=tuple(inputs),
        parameters=(_qF(1, float(ref["p"][0])),),
        rhs=_rhs,
        extra_outputs=_outputs,
    )


def column_definition(column: int) -> ModelDefinition:
    """Column 1 or 2 of the train as a model of its own: 123 states at the paper's x0, equations of the train.

    Flows start at the reference steady state. Column 1's feed starts at the nominal disturbance, its tunable
    qF at the reference; column 2's feed at column 1's bottoms (reference B1, composition of x0), and its qF
    is fixed at SERIES_QF as in the train (no parameter).
    """
    if column not in (1, 2):
        raise VariableError(f"distillation column {column!r} does not exist; valid: 1, 2")
    ref, c = reference_steady_state(), f"col{column}"
    flows = dict(zip(MANIPULATED, map(float, ref["u"])))
    inputs = [_flow(kind, column, flows[f"{kind}{column}"], kind) for kind in COLUMN_INPUTS[:4]]
    if column == 1:
        feed, parameters = tuple(map(float, ref["d"])), (_qF(1, float(ref["p"][0])),)
    else:
        x0 = initial_state()
        feed = (flows["B1"], float(x0[state_index("col1", "xA", 1)]), float(x0[state_index("col1", "xB", 1)]))
        parameters = ()
    return ModelDefinition(
        name=f"distillation_{c}",
        description=f"Column {column} of the ternary distillation train (Griffith, Zavala, Biegler 2017, Sec. 6.2)",
        states=_column_states(c, ""),
        inputs=tuple(inputs + _feed(column, *feed)),
        parameters=parameters,
        rhs=_column_rhs(None if column == 1 else SERIES_QF),
        extra_outputs=_column_outputs,
    )
