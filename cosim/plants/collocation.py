"""`CollocationPlant`: the paper's own plant, one 3-point Radau element per sample solved exactly.

Griffith et al. simulate the process with the controller's discretized model (docs/models.md); this
plant reproduces that, so the printed closed-loop numbers can be matched. An FMU plant is the honest
"true process"; this one exists to compare against the paper.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from cosim.errors import OptionError, SimulationError, VariableError
from cosim.radau import radau_step
from fmus.model import ModelDefinition


class CollocationPlant:
    """A `Plant` that advances x by Radau IIA(3) elements of length h with inputs held (Newton, tol 1e-12).

    h is in the model's time unit; advance(t_next) must move time by a whole number of elements.
    States are the outputs; inputs and parameters are the model's.
    """

    resume_refusal: str | None = None  # its state is x alone: a resumed run (cosim.checkpoint) continues it exactly

    def __init__(self, model: ModelDefinition, h: float) -> None:
        if not h > 0:
            raise OptionError(f"CollocationPlant: element length h={h} must be > 0")
        self.model, self.h = model, float(h)
        self.state_names: tuple[str, ...] = tuple(model.state_names)
        self.output_names: tuple[str, ...] = self.state_names
        self.input_names: tuple[str, ...] = tuple(model.input_names)
        self.parameter_names: tuple[str, ...] = tuple(model.parameter_names)
        self._step = radau_step(model.ode_function(), self.h)
        self.reset()

    def reset(self, start_values: Mapping[str, float] | None = None, start_time: float = 0.0) -> None:
        """Return to the model's start values at `start_time`, then apply `start_values` by name."""
        self.time = float(start_time)
        self._x, self._u, self._p = self.model.x0, self.model.u0, self.model.p0
        values = dict(start_values or {})
        self._assign(values, self.state_names, self._x)
        self._assign(values, self.input_names, self._u)
        self._assign(values, self.parameter_names, self._p)
        if values:
            valid = self.state_names + self.input_names + self.parameter_names
            raise VariableError(f"CollocationPlant({self.model.name}): unknown start value(s) "
                                f"{sorted(values)}; valid: {valid}")

    def set_inputs(self, values: Mapping[str, float]) -> None:
        """Set inputs by name; they are held until changed."""
        self._set(values, self.input_names, self._u, "input")

    def set_parameters(self, values: Mapping[str, float]) -> None:
        """Change model parameters by name between communication points."""
        self._set(values, self.parameter_names, self._p, "parameter")

    def advance(self, t_next: float) -> None:
        """Take round((t_next - time)/h) Radau elements; t_next must lie on the element grid."""
        n = round((t_next - self.time) / self.h)
        if n < 0 or abs(self.time + n * self.h - t_next) > 1e-9 * max(1.0, abs(t_next)):
            raise OptionError(f"CollocationPlant: advance to t={t_next} from t={self.time} is not a "
                              f"non-negative multiple of h={self.h}")
        for _ in range(n):
            try:
                x = np.asarray(self._step(self._x, self._u, self._p)[0]).ravel()
            except RuntimeError as err:
                raise SimulationError(f"CollocationPlant({self.model.name}): Newton failed at t={self.time}: "
                                      f"{err}") from err
            if not np.all(np.isfinite(x)):
                raise SimulationError(f"CollocationPlant({self.model.name}): non-finite state {x} "
                                      f"at t={self.time}")
            self._x = x
            self.time += self.h
        self.time = float(t_next)

    def get_outputs(self, names: Sequence[str] | None = None) -> np.ndarray:
        """States by name (all `output_names` when None)."""
        if names is None:
            return self._x.copy()
        return np.array([self._x[self._index(n, self.output_names, "output")] for n in names])

    def get_state(self) -> np.ndarray:
        """The state vector, ordered as `state_names`."""
        return self._x.copy()

    def set_state(self, x: np.ndarray) -> None:
        """Overwrite the state (e.g. an additive disturbance)."""
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != self._x.shape or not np.all(np.isfinite(x)):
            raise SimulationError(f"CollocationPlant({self.model.name}): state {x} must be "
                                  f"{len(self.state_names)} finite values ordered as {self.state_names}")
        self._x = x

    def close(self) -> None:
        """Nothing to free."""

    def _set(self, values: Mapping[str, float], names: tuple[str, ...], target: np.ndarray,
             kind: str) -> None:
        """Write values into target by name, refusing names not in `names`."""
        for name, value in values.items():
            target[self._index(name, names, kind)] = float(value)

    def _assign(self, values: dict, names: tuple[str, ...], target: np.ndarray) -> None:
        """Move the entries of `values` named in `names` into target (start values)."""
        for i, name in enumerate(names):
            if name in values:
                target[i] = float(values.pop(name))

    def _index(self, name: str, names: tuple[str, ...], kind: str) -> int:
        """Position of `name` in `names`, or VariableError listing the valid ones."""
        if name not in names:
            raise VariableError(f"CollocationPlant({self.model.name}): no {kind} {name!r}; valid: {names}")
        return names.index(name)
