"""The paper's MPC formulations as data: objective weights on Lec and Ltr, and the stabilizing constraint.

Griffith, Zavala, Biegler (2017) Sec. 4: tracking (3), economic (7), eMPC-reg (8) and eMPC-sc (11) differ
only in the stage cost and in (11g); everything else (collocation, soft bounds, soft endpoint) is shared.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import casadi as ca

from cosim.errors import OptionError

StageCost = Callable[[ca.SX, ca.SX], ca.SX]  # L(x, u) -> scalar SX


@dataclass(frozen=True)
class Formulation:
    """Stage cost omega_ec*Lec + omega_tr*Ltr, plus (11g) with parameter delta when `delta` is not None.

    `name` is the row label used in tables and result files. `Ltr`: this formulation's own Ltr (the
    tracking cost of (3), the regularization of (8), the Ltr of (10)/(11g)); None uses the problem's.
    """

    name: str
    omega_ec: float
    omega_tr: float
    delta: float | None = None
    Ltr: StageCost | None = None

    def __post_init__(self) -> None:
        if self.omega_ec < 0 or self.omega_tr < 0 or self.omega_ec + self.omega_tr == 0:
            raise OptionError(f"formulation {self.name!r}: weights omega_ec={self.omega_ec}, "
                              f"omega_tr={self.omega_tr} must be >= 0 and not both 0")
        if self.delta is not None and not 0 < self.delta <= 1:
            raise OptionError(f"formulation {self.name!r}: delta={self.delta} must lie in (0, 1]")

    @property
    def stabilizing(self) -> bool:
        """True for eMPC-sc, whose NLP carries the stabilizing constraint (11g)."""
        return self.delta is not None


def tracking(Ltr: StageCost | None = None) -> Formulation:
    """Tracking MPC (3): min sum_i Ltr(z_i, v_i)."""
    return Formulation("Tracking", omega_ec=0.0, omega_tr=1.0, Ltr=Ltr)


def economic() -> Formulation:
    """Purely economic MPC (7): min sum_i Lec(z_i, v_i)."""
    return Formulation("Economic", omega_ec=1.0, omega_tr=0.0)


def regularized(omega: float, Ltr: StageCost | None = None) -> Formulation:
    """eMPC-reg (8): min sum_i (Lec + omega Ltr); omega = 1 is 100 % of the Gershgorin weights."""
    if omega <= 0:
        raise OptionError(f"eMPC-reg: omega={omega} must be > 0 (omega = 0 is economic())")
    return Formulation(f"eMPC-reg {round(100 * omega):d}%", omega_ec=1.0, omega_tr=omega, Ltr=Ltr)


def stabilizing(delta: float, Ltr: StageCost | None = None) -> Formulation:
    """eMPC-sc (11): min sum_i Lec + rho S s.t. (11g).

    (11g): sum_i Ltr(z_i, v_i) - V_{k-1} <= -delta Ltr(x_{k-1}, u_{k-1}) + S, with V_k of (10).
    """
    return Formulation(f"eMPC-sc {delta:g}", omega_ec=1.0, omega_tr=0.0, delta=delta, Ltr=Ltr)
