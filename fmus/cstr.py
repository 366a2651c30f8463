"""Isothermal A -> B CSTR of Griffith, Zavala & Biegler (2017), Sec. 6.1, eq. (28).

States cA, cB [mol/L]; input q [L/min]; tunable parameters V [L], k [L/(mol min)], cAf [mol/L].
"""
from __future__ import annotations

import casadi as ca

from fmus.model import ModelDefinition, Variable


def _rhs(x: ca.SX, u: ca.SX, p: ca.SX) -> ca.SX:
    cA, cB = x[0], x[1]
    q = u[0]
    V, k, cAf = p[0], p[1], p[2]
    return ca.vertcat(q / V * (cAf - cA) - k * cA,   # (28a), first order: steady state cA = q/(q + kV)
                      -q / V * cB + k * cA)          # (28b)


def definition() -> ModelDefinition:
    """The CSTR model definition; start values are the paper's initial state (0.1, 1) and q = 12."""
    return ModelDefinition(
        name="cstr",
        description="Isothermal CSTR A -> B (Griffith, Zavala, Biegler 2017, Sec. 6.1)",
        states=(Variable("cA", 0.1, "mol/L", "concentration of A", min=0.0),
                Variable("cB", 1.0, "mol/L", "concentration of B", min=0.0)),
        inputs=(Variable("q", 12.0, "L/min", "feed flow rate", min=0.0),),
        parameters=(Variable("V", 10.0, "L", "reactor volume", min=0.0),
                    Variable("k", 1.2, "1/min", "first-order rate constant", min=0.0),
                    Variable("cAf", 1.0, "mol/L", "feed concentration of A", min=0.0)),
        rhs=_rhs,
    )
