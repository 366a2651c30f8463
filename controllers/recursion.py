"""`VRecursion`: the memory of the stabilizing constraint, V_k of (10) and Ltr(x_k, u_k), owned by one object.

Griffith, Zavala, Biegler (2017) eq. (10): V_k := sum_i Ltr(z_i^k, v_i^k) of the plan behind u_k; (11g) at step
k + 1 reads sum_i Ltr(z_i, v_i) - V_k <= -delta Ltr(x_k, u_k) + S, with x_k measured and u_k applied. An ideal MPC
advances it with its own solution, an advanced-step one with the applied plan (controllers.advanced_step).
"""
from __future__ import annotations

from typing import Mapping

import casadi as ca
import numpy as np

SCData = tuple[float, float]  # (V_{k-1}, Ltr(x_{k-1}, u_{k-1})): the data of (11g) at step k


class VRecursion:
    """V_{k-1} (10) and Ltr(x_{k-1}, u_{k-1}) between two steps; `Ltr` the tracking stage cost of (10)/(11g)."""

    def __init__(self, Ltr: ca.Function) -> None:
        self._Ltr = Ltr
        self.reset()

    def Ltr(self, x: np.ndarray, u: np.ndarray) -> float:
        """The tracking stage cost Ltr(x, u) of (10)/(11g)."""
        return float(self._Ltr(x, u))

    def reset(self) -> None:
        """Forget both: the next step is a k = 0 step, without (11g)."""
        self._V: float | None = None          # V_{k-1} (10)
        self._Ltr_prev: float | None = None   # Ltr(x_{k-1}, u_{k-1}) of the measured state and applied input

    @property
    def V(self) -> float | None:
        """V_{k-1} of (10): that of the last plan applied (None before the first)."""
        return self._V

    @property
    def data(self) -> SCData | None:
        """(V_{k-1}, Ltr(x_{k-1}, u_{k-1})): the right-hand side data of (11g) at step k; None at k = 0."""
        return (self._V, self._Ltr_prev) if self._V is not None else None

    def advance(self, V: float | None, x: np.ndarray, u: np.ndarray) -> None:
        """After step k: V_k of the plan behind u_k (None: no plan, V_{k-1} kept) and Ltr(x_k, u_k) (10)."""
        if V is not None:
            self._V = V
        self._Ltr_prev = float(self._Ltr(x, u))

    def checkpoint(self) -> dict[str, float]:
        """V_{k-1} and Ltr(x_{k-1}, u_{k-1}) by name, those that are known (cosim.checkpoint.Resumable)."""
        state = {"V": self._V, "Ltr_prev": self._Ltr_prev}
        return {key: value for key, value in state.items() if value is not None}

    def restore(self, state: Mapping[str, float]) -> None:
        """Bring back a `checkpoint()` (an entry left out: not known yet)."""
        V, Ltr_prev = state.get("V"), state.get("Ltr_prev")
        self._V = None if V is None else float(V)
        self._Ltr_prev = None if Ltr_prev is None else float(Ltr_prev)
