"""`AdvancedStepMHE`: the MHE's NLP solved between samples, corrected by its sensitivity when the measurement comes.

Zavala, Laird & Biegler (2008), "A fast moving horizon estimation algorithm based on nonlinear programming
sensitivity", J. Process Control 18: after x_hat_k, the background call predicts y_{k+1} = h(F(x_hat_k, u_k), u_k),
solves the window ending at t_{k+1} with it and takes K = d z_N / d y_N (`MHE.sensitivity`). When y_{k+1} arrives
the online update is x_hat_{k+1} = z_N + K (y_{k+1} - y_pred): a matrix-vector product, exact to first order
(the error falls as |y - y_pred|^2; on a linear model without active bounds it is exact). The measured y then
replaces the predicted one in the window, so the next solve sees the data, not the prediction.
"""
from __future__ import annotations

import time
from typing import Any, Mapping, NamedTuple

import numpy as np

from controllers.estimators.mhe import MHE
from controllers.estimators.model import OnModel, SampledModel
from cosim.errors import ControllerError


class Prepared(NamedTuple):
    """A background result: the input it assumed, the predicted measurement, the solution's z_N, K, diagnostics."""

    u: np.ndarray | None
    y_pred: np.ndarray
    z_N: np.ndarray
    K: np.ndarray
    diag: dict


class AdvancedStepMHE(OnModel):
    """`mhe` split into a background call (`background(u_k)`, after u_k is applied) and an online update.

    Without a background result (k = 0, after `drop_background`, or a failed background solve) `update` solves the
    window with the measurement itself, as MHE does. Diagnostics as MHE's, plus `est_dy_max` (the largest
    |y - y_pred| corrected) and, from the background call, `est_bg_status`, `est_bg_iterations`, `est_bg_time` [s].
    """

    def __init__(self, mhe: MHE) -> None:
        self.mhe = mhe
        self.reset()

    @property
    def model(self) -> SampledModel:
        """The MHE's model of the sample and the sensors."""
        return self.mhe.model

    @property
    def x0(self) -> np.ndarray:
        """The prior mean at k = 0 [state units]."""
        return self.mhe.x0

    @property
    def manifest(self) -> dict:
        """The MHE's settings, labelled advanced-step."""
        return {**self.mhe.manifest, "estimator": "advanced-step MHE"}

    def reset(self) -> None:
        """The MHE back to its prior; any background result forgotten."""
        self.mhe.reset()
        self._xhat: np.ndarray | None = None
        self._pending = False                    # the window's newest measurement is a predicted one
        self._pushed: np.ndarray | None = None   # the input it assumed (None: k = 0, the prior's)
        self._prepared: Prepared | None = None

    def checkpoint(self) -> dict[str, Any]:
        """The state between two samples (cosim.checkpoint, through OutputFeedback): the MHE's (`mhe.*`), the last
        estimate (`xhat`), whether the window's newest measurement is a predicted one (`pending`) and the input it
        assumed (`pushed`), and the background result (`prepared.*`: y_pred, z_N, K and its diagnostics), each left
        out where there is none."""
        state: dict[str, Any] = {f"mhe.{k}": v for k, v in self.mhe.checkpoint().items()}
        state["pending"] = int(self._pending)
        for key, value in (("xhat", self._xhat), ("pushed", self._pushed)):
            if value is not None:
                state[key] = value.copy()
        pr = self._prepared
        if pr is not None:
            state.update({"prepared.y_pred": pr.y_pred, "prepared.z_N": pr.z_N, "prepared.K": pr.K,
                          **{f"prepared.diag.{k}": v for k, v in pr.diag.items()}})
        return state

    def restore(self, state: Mapping[str, Any]) -> None:
        """Bring back a `checkpoint()` after `reset()`: the next `update` corrects (or solves) as the stopped run's
        would have."""
        self.mhe.restore({k[4:]: v for k, v in state.items() if k.startswith("mhe.")})
        self._pending = bool(state["pending"])
        self._xhat, self._pushed = (np.array(state[k], dtype=float) if k in state else None for k in ("xhat", "pushed"))
        if "prepared.K" in state:
            y_pred, z_N, K = (np.array(state[f"prepared.{k}"], dtype=float) for k in ("y_pred", "z_N", "K"))
            diag = {k[14:]: v for k, v in state.items() if k.startswith("prepared.diag.")}
            self._prepared = Prepared(self._pushed, y_pred, z_N, K, diag)

    def update(self, y: np.ndarray, u_prev: np.ndarray | None) -> tuple[np.ndarray, dict]:
        """x_hat_k from y_k: the sensitivity update of the background result, else a full solve."""
        if not self._pending:
            xhat, diag = self.mhe.update(y, u_prev)
        else:
            given = None if u_prev is None else np.asarray(u_prev, dtype=float).ravel()
            if (given is None) != (self._pushed is None) or (given is not None and
                                                             not np.array_equal(given, self._pushed)):
                raise ControllerError(f"AdvancedStepMHE: the background call assumed u_prev={self._pushed}, "
                                      f"the update was given u_prev={u_prev}")
            self.mhe.replace_newest(y)
            pr = self._prepared
            if pr is None:
                xhat, diag = self.mhe.solve()
            else:
                dy = self.model.checked(y, "AdvancedStepMHE") - pr.y_pred
                xhat = pr.z_N + pr.K @ dy
                diag = {**pr.diag, "est_status": "sensitivity update", "est_iterations": 0,
                        "est_dy_max": float(np.max(np.abs(dy)))}
        self._xhat, self._pending, self._pushed, self._prepared = xhat, False, None, None
        return xhat.copy(), diag

    def prepare(self) -> dict:
        """Before the plant starts (k = 0): the first window solved with y_0 predicted from the prior, h(x0, u0), so
        that update(y_0) is a sensitivity update as well, not an NLP solve in the loop's first sample."""
        if self._xhat is not None or self._pending:
            raise ControllerError("AdvancedStepMHE: prepare() after the first update(); call reset() first")
        m = self.model
        return self._solve_predicted(m.output(self.x0, self.mhe.arrival.u0)[0], None)

    def background(self, u: np.ndarray) -> dict:
        """The NLP of the next window with the predicted measurement, and its sensitivity (after u_k is applied)."""
        if self._xhat is None:
            raise ControllerError("AdvancedStepMHE: background() before the first update()")
        m = self.model
        u = np.asarray(u, dtype=float).reshape(m.nu)
        return self._solve_predicted(m.output(m.advance(self._xhat, u), u)[0], u)

    def _solve_predicted(self, y_pred: np.ndarray, u: np.ndarray | None) -> dict:
        """The window with y_pred as its newest measurement (taken under the input u, None at k = 0) solved, and
        the sensitivity of its last node to that measurement."""
        t0 = time.perf_counter()
        self.mhe.push(y_pred, u)
        self._pending, self._pushed = True, None if u is None else u.copy()
        z_N, diag = self.mhe.solve()
        if diag["est_success"]:
            self._prepared = Prepared(self._pushed, y_pred, z_N, self.mhe.sensitivity(), diag)
        return {"est_bg_status": diag["est_status"], "est_bg_iterations": diag["est_iterations"],
                "est_bg_time": time.perf_counter() - t0}

    def drop_background(self) -> None:
        """The background result came too late: the next update solves the window itself."""
        self._prepared = None
