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
from typing import NamedTuple

import numpy as np

from controllers.estimators.mhe import MHE
from cosim.errors import ControllerError


class Prepared(NamedTuple):
    """A background result: the input it assumed, the predicted measurement, the solution's z_N, K, diagnostics."""

    u: np.ndarray
    y_pred: np.ndarray
    z_N: np.ndarray
    K: np.ndarray
    diag: dict


class AdvancedStepMHE:
    """`mhe` split into a background call (`background(u_k)`, after u_k is applied) and an online update.

    Without a background result (k = 0, after `drop_background`, or a failed background solve) `update` solves the
    window with the measurement itself, as MHE does. Diagnostics as MHE's, plus `est_dy_max` (the largest
    |y - y_pred| corrected) and, from the background call, `est_bg_status`, `est_bg_iterations`, `est_bg_time` [s].
    """

    def __init__(self, mhe: MHE) -> None:
        self.mhe = mhe
        self.reset()

    @property
    def state_names(self) -> tuple[str, ...]:
        """The estimated states, in the model's order (the order of every estimate)."""
        return self.mhe.state_names

    @property
    def sensor_names(self) -> tuple[str, ...]:
        """The sensors, in the order `update` reads y."""
        return self.mhe.sensor_names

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
        self._pushed: np.ndarray | None = None   # the input of the predicted measurement in the window
        self._prepared: Prepared | None = None

    def update(self, y: np.ndarray, u_prev: np.ndarray | None) -> tuple[np.ndarray, dict]:
        """x_hat_k from y_k: the sensitivity update of the background result, else a full solve."""
        if self._pushed is None:
            xhat, diag = self.mhe.update(y, u_prev)
        else:
            if u_prev is None or not np.array_equal(np.asarray(u_prev, dtype=float).ravel(), self._pushed):
                raise ControllerError(f"AdvancedStepMHE: the background call assumed u={self._pushed.tolist()}, "
                                      f"the update was given u_prev={u_prev}")
            self.mhe.replace_newest(y)
            pr = self._prepared
            if pr is None:
                xhat, diag = self.mhe.solve()
            else:
                dy = self.mhe.model.checked(y, "AdvancedStepMHE") - pr.y_pred
                xhat = pr.z_N + pr.K @ dy
                diag = {**pr.diag, "est_status": "sensitivity update", "est_iterations": 0,
                        "est_dy_max": float(np.max(np.abs(dy)))}
        self._xhat, self._pushed, self._prepared = xhat, None, None
        return xhat.copy(), diag

    def background(self, u: np.ndarray) -> dict:
        """The NLP of the next window with the predicted measurement, and its sensitivity (after u_k is applied)."""
        if self._xhat is None:
            raise ControllerError("AdvancedStepMHE: background() before the first update()")
        t0 = time.perf_counter()
        m = self.mhe.model
        u = np.asarray(u, dtype=float).reshape(m.nu)
        y_pred = m.output(m.predict(self._xhat, u)[0], u)[0]
        self.mhe.push(y_pred, u)
        self._pushed = u.copy()
        z_N, diag = self.mhe.solve()
        if diag["est_success"]:
            self._prepared = Prepared(u.copy(), y_pred, z_N, self.mhe.sensitivity(), diag)
        return {"est_bg_status": diag["est_status"], "est_bg_iterations": diag["est_iterations"],
                "est_bg_time": time.perf_counter() - t0}

    def drop_background(self) -> None:
        """The background result came too late: the next update solves the window itself."""
        self._prepared = None
