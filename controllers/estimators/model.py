"""What every estimator shares: the controller's model over one sample, the sensors' measurement model y = h(x, u),
and covariances given by variable name.

The step is `controllers.radau.radau_step` with the OCP's own model, element length and parameters (the function
`CollocationOCP` predicts with), so an estimator and the controller it feeds see one discrete model. Its Jacobian
dF/dx comes from the implicit function theorem on the collocation equations G(Z, x) = 0 at the solved Z:
dZ/dx = -(dG/dZ)^-1 dG/dx, by CasADi's sparse QR (the train: 13 to 20 ms, against 120 to 180 ms for CasADi's
Jacobian through the Newton rootfinder, whose csparse LU is the slow part; the same A to 1e-14). Every numeric
call goes through `Evaluation` (CasADi's buffer interface), whose overhead is about 1 us against 30 to 60 us for a
Function called with numpy arrays: on the CSTR most of an EKF update's time was that overhead.
"""
from __future__ import annotations

import difflib
from typing import Mapping, Sequence

import casadi as ca
import numpy as np

from controllers.ocp import OCPProblem
from controllers.radau import element_residual, radau_step, symbol_type
from cosim.errors import ControllerError, OptionError, VariableError

Covariance = Mapping[str, float] | np.ndarray  # variances by name [unit^2], or a full symmetric matrix


def covariance(names: Sequence[str], given: Covariance | None, default: float, what: str) -> np.ndarray:
    """A symmetric positive definite matrix over `names`: a dict of variances by name (others `default`), or a
    full matrix in `names` order. OptionError names the entry at fault and what would be valid."""
    n = len(names)
    if isinstance(given, np.ndarray) or (given is not None and not isinstance(given, Mapping)):
        M = np.asarray(given, dtype=float)
        if M.shape != (n, n) or not np.allclose(M, M.T, rtol=0, atol=1e-14 * max(1.0, np.abs(M).max())):
            raise OptionError(f"{what}: a {M.shape} matrix; expected a symmetric ({n}, {n}) one over {list(names)}")
    else:
        unknown = sorted(set(given or {}) - set(names))
        if unknown:
            raise VariableError(f"{what}: no variable {unknown[0]!r}; valid: {', '.join(names)}")
        M = np.diag([float((given or {}).get(name, default)) for name in names])
    if not np.all(np.isfinite(M)) or np.linalg.eigvalsh(M).min() <= 0.0:
        raise OptionError(f"{what}: must be finite and positive definite (variances > 0), got {M.tolist()}")
    return M


class Evaluation:
    """Numeric evaluation of `f` through `Function.buffer()` on input and output arrays it owns (CasADi writes the
    outputs' nonzeros; they are returned as new dense arrays in f's shapes). Dense inputs only; not reentrant: one
    call at a time, as an estimator makes them."""

    def __init__(self, f: ca.Function) -> None:
        sparse = [f.name_in(i) for i in range(f.n_in()) if not f.sparsity_in(i).is_dense()]
        if sparse:
            raise ControllerError(f"Evaluation of {f.name()}: inputs {sparse} are sparse; dense inputs only")
        self._args = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self._res = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        self._out = [(f.size_out(i), np.asarray(f.sparsity_out(i).find(), dtype=np.intp)) for i in range(f.n_out())]
        self._buffer, self._eval = f.buffer()
        for i, a in enumerate(self._args):
            self._buffer.set_arg(i, memoryview(a))
        for i, r in enumerate(self._res):
            self._buffer.set_res(i, memoryview(r))

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        """f(*args) as dense arrays (column-major inputs, as CasADi reads them; vectors need no care)."""
        for a, v in zip(self._args, args, strict=True):
            a[:] = np.ravel(v, order="F")
        self._eval()
        outs = []
        for r, (shape, nz) in zip(self._res, self._out):
            dense = np.zeros(shape[0] * shape[1])
            dense[nz] = r
            outs.append(dense.reshape(shape, order="F"))
        return outs

    def stats(self) -> dict:
        """CasADi's statistics of the last call (a solver's return_status, iter_count, timings)."""
        return self._buffer.stats()


class SampledModel:
    """x_{k+1} = F(x_k, u_k) + w_k and y_k = h(x_k, u_k) + v_k on the controller's model, with Jacobians.

    F: `elements` 3-point Radau elements of length problem.h / elements, u held over them (1: the OCP's step;
    more: a finer integration of the same model over the sample, where one element's error is larger than the
    disturbance w_k, docs/notes/output-feedback-gap.md); h: the `sensors`, each a state or an extra output of
    problem.model (VariableError with close names otherwise). CasADi Functions, built once: `step(x, u) ->
    (x_next, dF/dx)` over one element, `measure(x, u) -> (y, dh/dx)`.
    """

    def __init__(self, problem: OCPProblem, sensors: Sequence[str], degree: int = 3, elements: int = 1) -> None:
        model = problem.model
        if isinstance(elements, bool) or not isinstance(elements, int) or elements < 1:
            raise OptionError(f"estimator elements={elements!r}: the Radau elements per sample must be an integer "
                              f">= 1")
        self.problem, self.degree, self.elements = problem, degree, elements
        self.state_names: tuple[str, ...] = tuple(model.state_names)
        self.sensor_names: tuple[str, ...] = tuple(sensors)
        if not self.sensor_names:
            raise OptionError(f"sensors: none given; valid: {', '.join(model.state_names + model.extra_output_names)}")
        self.nx, self.nu, self.ny = len(model.states), len(model.inputs), len(self.sensor_names)
        self.p = np.asarray(problem.p, dtype=float)
        h = problem.h / elements  # elements = 1: the OCP's step (CollocationOCP._step)
        self.radau = radau_step(model.ode_function(), h, degree)
        residual = element_residual(model.ode_function(), h, degree)
        sym = symbol_type(residual)
        x, Zc, u = sym.sym("x", self.nx), sym.sym("Zc", self.nx * degree), sym.sym("u", self.nu)
        G = residual(x, Zc, u, self.p)
        ift = ca.Function("radau_ift", [x, Zc, u], [ca.jacobian(G, Zc), ca.jacobian(G, x)])
        x, u = ca.MX.sym("x", self.nx), ca.MX.sym("u", self.nu)
        x_next, Zc = self.radau(x, u, self.p)
        G_Z, G_x = ift(x, Zc, u)
        A = -ca.solve(G_Z, G_x, "qr")[-self.nx:, :]  # sparse QR: csparse's LU (the rootfinder's) is 10x slower here
        self.step = ca.Function("estimator_step", [x, u], [x_next, A], ["x", "u"], ["x_next", "A"])
        xs, us, ps = model.symbols()
        y = measurement(model, self.sensor_names)(xs, us, ps)
        y = ca.substitute(y, ps, ca.DM(self.p)) if self.p.size else y
        self.h = ca.Function("h_sensors", [xs, us], [y], ["x", "u"], ["y"])  # symbolic use: the MHE's NLP
        self.measure = ca.Function("estimator_measure", [xs, us], [y, ca.jacobian(y, xs)], ["x", "u"], ["y", "C"])
        self._step, self._measure, self._radau = (Evaluation(f) for f in (self.step, self.measure, self.radau))

    def checked(self, y: np.ndarray, who: str) -> np.ndarray:
        """y as ny finite floats in sensor order (ControllerError naming `who` otherwise)."""
        y = np.asarray(y, dtype=float).reshape(-1)
        if y.shape != (self.ny,) or not np.all(np.isfinite(y)):
            raise ControllerError(f"{who}: measurement {y} must be {self.ny} finite values ordered as "
                                  f"{list(self.sensor_names)}")
        return y

    def advance(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """F(x, u) alone (the Newton solves of the elements, no Jacobian)."""
        for _ in range(self.elements):
            x = self.element(x, u)[0]
        return x

    def element(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One element from x under u (of the `elements` per sample; the MHE's take 1): its end state and its
        collocation states Zc (nx * degree, the points in order)."""
        x_next, Zc = self._radau(x, u, self.p)
        return x_next.ravel(), Zc.ravel(order="F")

    def predict(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """F(x, u) and its Jacobian A = dF/dx (nx x nx): per element its Newton solve, then the implicit function
        theorem on its collocation equations (module docstring), the elements' Jacobians chained."""
        x, A = self._step(x, u)
        for _ in range(self.elements - 1):
            x, A_element = self._step(x, u)
            A = A_element @ A
        return x.ravel(), A

    def output(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """h(x, u) and its Jacobian C = dh/dx (ny x nx)."""
        y, C = self._measure(x, u)
        return y.ravel(), C


class OnModel:
    """What an estimator on a `SampledModel` (its attribute `model`) says of itself: the states it estimates and the
    sensors it reads (the one home of these names for EKF, MHE and AdvancedStepMHE)."""

    model: SampledModel

    @property
    def state_names(self) -> tuple[str, ...]:
        """The estimated states, in the model's order (the order of every estimate)."""
        return self.model.state_names

    @property
    def sensor_names(self) -> tuple[str, ...]:
        """The sensors, in the order `update` reads y."""
        return self.model.sensor_names


def measurement(model, sensors: Sequence[str]) -> ca.Function:
    """Function (x, u, p) -> the sensors' values, each a state or an extra output of `model` (VariableError with
    close-name suggestions otherwise)."""
    x, u, p = model.symbols()
    outputs = model.output_function()(x, u, p)
    states, extra = model.state_names, model.extra_output_names
    rows = []
    for name in sensors:
        if name in states:
            rows.append(x[states.index(name)])
        elif name in extra:
            rows.append(outputs[extra.index(name)])
        else:
            valid = states + extra
            lowered = [v.lower() for v in valid]
            close = [valid[lowered.index(c)] for c in difflib.get_close_matches(name.lower(), lowered, n=3)]
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise VariableError(f"sensor {name!r} is neither a state nor an output of model {model.name!r} (valid: "
                                f"{', '.join(valid)}){hint}")
    if len(set(sensors)) != len(sensors):
        raise OptionError(f"sensors: {list(sensors)} names a sensor twice")
    return ca.Function("sensors", [x, u, p], [ca.vertcat(*rows)], ["x", "u", "p"], ["y"])
