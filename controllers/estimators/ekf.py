"""`EKF`: the discrete-time extended Kalman filter on the controller's model (do-mpc's `EKF` is the anchor).

Time update over one sample by the OCP's Radau step F (or `elements` Radau elements of h / elements), with
A = dF/dx from CasADi (Simon, Optimal State
Estimation, 2006, Sec. 13.2):
    x^-_k = F(x_{k-1}, u_{k-1}),   P^-_k = A P_{k-1} A' + Q
Measurement update with C = dh/dx at x^-_k, in Joseph form (symmetric and positive semi-definite by construction):
    S = C P^- C' + R,  K = P^- C' S^-1,  x_k = x^-_k + K (y_k - h(x^-_k)),  P_k = (I - K C) P^- (I - K C)' + K R K'
(the Joseph form evaluated as P^- - K C P^- - (K C P^-)' + K S K', the same matrix in O(nx^2 ny) instead of O(nx^3)).
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from controllers.estimators.model import Covariance, OnModel, SampledModel, covariance
from controllers.ocp import OCPProblem

Q_DEFAULT = 1e-4   # [unit^2] process-noise variance of a state Q leaves out
R_DEFAULT = 1e-4   # [unit^2] measurement-noise variance of a sensor R leaves out
P0_DEFAULT = 1e-2  # [unit^2] initial variance of a state P0 leaves out


class EKF(OnModel):
    """Extended Kalman filter for `problem`'s model from the named `sensors` (states or extra outputs).

    Q: variances of the state disturbance w_k per state [state unit^2] (or a full nx x nx matrix), default
    Q_DEFAULT; R: variances of the measurement noise v_k per sensor [sensor unit^2], default R_DEFAULT; P0: the
    covariance of the prior x0 [state unit^2], default P0_DEFAULT; x0: the prior mean at k = 0 (default: the
    model's start values); elements: Radau elements per sample in the prediction (SampledModel; 1: the OCP's
    step). `update(y, u_prev)` is one sample: time update with the input held since the last
    sample (None at k = 0), then the measurement update; it returns the estimate and its diagnostics.
    """

    def __init__(self, problem: OCPProblem, sensors: Sequence[str], *, Q: Covariance | None = None,
                 R: Covariance | None = None, P0: Covariance | None = None, x0: np.ndarray | None = None,
                 degree: int = 3, elements: int = 1) -> None:
        self.model = SampledModel(problem, sensors, degree, elements)
        m = self.model
        self.Q = covariance(m.state_names, Q, Q_DEFAULT, "EKF Q")
        self.R = covariance(m.sensor_names, R, R_DEFAULT, "EKF R")
        self.P0 = covariance(m.state_names, P0, P0_DEFAULT, "EKF P0")
        self.x0 = problem.model.x0 if x0 is None else np.asarray(x0, dtype=float).reshape(m.nx)
        self.u0 = problem.model.u0  # the input held at k = 0, when no u_prev is known
        self.reset()

    @property
    def x(self) -> np.ndarray:
        """The current mean (the prior after `predict`, the posterior after `correct`)."""
        return self._x.copy()

    @property
    def P(self) -> np.ndarray:
        """The current covariance, as `x`."""
        return self._P.copy()

    @property
    def manifest(self) -> dict:
        """The settings behind the estimates (sensors, Radau elements per sample, the diagonals of Q, R, P0 [unit^2],
        x0), for manifest.json."""
        return {"estimator": "EKF", "sensors": list(self.sensor_names), "elements": self.model.elements,
                "Q": np.diag(self.Q).tolist(), "R": np.diag(self.R).tolist(), "P0": np.diag(self.P0).tolist(),
                "x0": self.x0.tolist()}

    def reset(self) -> None:
        """Back to the prior (x0, P0) at k = 0."""
        self._x, self._P, self._u = self.x0.copy(), self.P0.copy(), self.u0.copy()

    def checkpoint(self) -> dict[str, np.ndarray]:
        """The mean, covariance and held input after the last update (cosim.checkpoint, through OutputFeedback)."""
        return {"x": self._x.copy(), "P": self._P.copy(), "u": self._u.copy()}

    def restore(self, state: Mapping[str, np.ndarray]) -> None:
        """Bring back a `checkpoint()`."""
        self._x, self._P, self._u = (np.array(state[k], dtype=float) for k in ("x", "P", "u"))

    def predict(self, u: np.ndarray) -> None:
        """Time update over one sample with u held: x <- F(x, u), P <- A P A' + Q."""
        self._u = np.asarray(u, dtype=float).reshape(self.model.nu)
        self._x, A = self.model.predict(self._x, self._u)
        self._P = A @ self._P @ A.T + self.Q

    def correct(self, y: np.ndarray, u: np.ndarray | None = None) -> np.ndarray:
        """Measurement update with y (sensor order; u: the input held when y was taken, default the last one);
        returns the innovation y - h(x^-)."""
        y = self.model.checked(y, "EKF")
        y_pred, C = self.model.output(self._x, self._u if u is None else u)
        G = C @ self._P                        # C P^- (ny x nx)
        S = G @ C.T + self.R
        K = np.linalg.solve(S, G).T            # S and P symmetric: K = P C' S^-1
        innovation = y - y_pred
        self._x = self._x + K @ innovation
        KG = K @ G                             # the Joseph form multiplied out in rank-ny products, O(nx^2 ny):
        self._P = self._P - KG - KG.T + K @ S @ K.T  # (I - KC) P (I - KC)' + K R K' = P - KCP - PC'K' + K S K'
        return innovation

    def update(self, y: np.ndarray, u_prev: np.ndarray | None) -> tuple[np.ndarray, dict]:
        """One sample: predict with u_prev (skipped at k = 0, None), correct with y; (x_k, diagnostics) with the
        covariance diagonal `P:NAME` [unit^2] and the innovations `innovation:SENSOR`."""
        if u_prev is not None:
            self.predict(u_prev)
        innovation = self.correct(y)
        diag = {f"P:{n}": float(v) for n, v in zip(self.state_names, np.diag(self._P))}
        diag.update({f"innovation:{n}": float(v) for n, v in zip(self.sensor_names, innovation)})
        return self.x, {**diag, "est_status": "ok", "est_success": True}
