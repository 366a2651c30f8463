"""Manipulators: parts of a run that change variables at the sampling instants (libcosim's term).

One interface (`Manipulator`), three hooks at the instants the run loop has, in this order at each t_k:
`measure` (the measurement y_k before the controller reads it), `apply` (the inputs about to be applied from
t_k, and anything else set then, e.g. parameters), `advanced` (the plant after the sample's advance, at
t_{k+1}). `columns` are its recorded per-step values (Result.disturbances, CSV columns), `added_inputs` the
inputs it sets that the controller does not (recorded as u:NAME). `Manipulation` is a base that does nothing,
so a part overrides only its hook. The disturbances of a `cosim.disturbances.Realization` are four of them.
"""
from __future__ import annotations

from types import MappingProxyType
from typing import Any, Callable, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from cosim.disturbances import Realization
from cosim.plants.base import Plant


@runtime_checkable
class Manipulator(Protocol):
    """Changes variables at t_k (module docstring)."""

    columns: Mapping[str, np.ndarray]
    added_inputs: tuple[str, ...]

    def measure(self, k: int, y: np.ndarray) -> np.ndarray:
        """The measurement the controller sees at t_k (in `controller.measurement_names` order)."""

    def apply(self, k: int, inputs: dict[str, float], plant: Plant) -> None:
        """Change `inputs` (by name, applied from t_k) in place; set what else changes at t_k on `plant`."""

    def advanced(self, k: int, plant: Plant) -> None:
        """Change the plant after its advance to t_{k+1}."""

    def resume(self, k: int, plant: Plant) -> None:
        """A run resumed at t_k (cosim.checkpoint): set on the freshly restored `plant` what this part set at
        t_{k-1} and still holds at t_k (a parameter), so that y_k is measured as in the unbroken run."""


class Manipulation:
    """A manipulator that changes nothing: subclass it and override the hooks you need."""

    columns: Mapping[str, np.ndarray] = MappingProxyType({})  # read-only: a subclass assigns its own
    added_inputs: tuple[str, ...] = ()

    def measure(self, k: int, y: np.ndarray) -> np.ndarray:
        """y_k unchanged."""
        return y

    def apply(self, k: int, inputs: dict[str, float], plant: Plant) -> None:
        """Nothing applied."""

    def advanced(self, k: int, plant: Plant) -> None:
        """Nothing changed."""

    def resume(self, k: int, plant: Plant) -> None:
        """Nothing held: a part indexed by k alone needs nothing to resume at t_k."""


class StateDisturbance(Manipulation):
    """x_{k+1} = f(x_k, u_k) + w_k: adds w_k to the named states after each sample's advance (columns w:NAME)."""

    def __init__(self, states: Mapping[str, np.ndarray], state_names: tuple[str, ...]) -> None:
        self.columns = {f"w:{n}": w for n, w in states.items()}
        self._states = [(state_names.index(n), w) for n, w in states.items()]

    def advanced(self, k: int, plant: Plant) -> None:
        """x_{k+1} += w_k on the named states."""
        x = plant.get_state()
        for i, w in self._states:
            x[i] += w[k]
        plant.set_state(x)


class InputDisturbance(Manipulation):
    """Noise on inputs held over each sample: added to the controller's value (columns d:NAME) or, for an input
    the controller does not set, the value itself (recorded as u:NAME)."""

    def __init__(self, inputs: Mapping[str, np.ndarray], additive: tuple[str, ...]) -> None:
        self._additive = [(n, inputs[n]) for n in additive]
        self._replacing = [(n, w) for n, w in inputs.items() if n not in additive]
        self.columns = {f"d:{n}": w for n, w in self._additive}
        self.added_inputs = tuple(n for n, _ in self._replacing)

    def apply(self, k: int, inputs: dict[str, float], plant: Plant) -> None:
        """Add w_k to the controller's inputs, set the others to their drawn values."""
        for n, w in self._additive:
            inputs[n] += float(w[k])
        for n, w in self._replacing:
            inputs[n] = float(w[k])

    def schedule(self, table: np.ndarray, names: tuple[str, ...]) -> None:
        """The same on a whole open-loop schedule (rows k = 0.., columns `names`), in place."""
        n = len(table)
        for name, w in self._additive:
            table[:, names.index(name)] += w[:n]
        for name, w in self._replacing:
            table[:, names.index(name)] = w[:n]


class ParameterDisturbance(Manipulation):
    """Sets tunable parameters to their trajectory's value at each t_k (columns p:NAME)."""

    def __init__(self, parameters: Mapping[str, np.ndarray]) -> None:
        self.columns = {f"p:{n}": v for n, v in parameters.items()}
        self._parameters = list(parameters.items())

    def apply(self, k: int, inputs: dict[str, float], plant: Plant) -> None:
        """Set each parameter to its value at t_k (before the plant advances)."""
        plant.set_parameters({n: float(v[k]) for n, v in self._parameters})

    def resume(self, k: int, plant: Plant) -> None:
        """The parameters as set at t_{k-1}, held until step k sets its own."""
        if k:
            self.apply(k - 1, {}, plant)


class MeasurementNoise(Manipulation):
    """y_k = h(x_k) + v_k: adds v_k to the named sensors of the measurement the controller reads (columns v:NAME).

    The plant's recorded outputs stay the true ones (the master records them apart), so KPIs see the true plant.
    """

    def __init__(self, sensors: Mapping[str, np.ndarray], measurement_names: Sequence[str]) -> None:
        self.columns = {f"v:{n}": v for n, v in sensors.items()}
        self._sensors = [(list(measurement_names).index(n), v) for n, v in sensors.items()]

    def measure(self, k: int, y: np.ndarray) -> np.ndarray:
        """y_k + v_k on the named sensors (a copy: the plant's value is not changed)."""
        y = np.array(y, dtype=float)
        for i, v in self._sensors:
            y[i] += v[k]
        return y


def hooks(manipulators: Sequence[Manipulator], name: str) -> list[Callable[..., Any]]:
    """The bound `name` hooks of `manipulators`, leaving out those a Manipulation subclass does not override
    (so the run loop calls no empty hook per step)."""
    default = getattr(Manipulation, name)
    return [getattr(m, name) for m in manipulators if getattr(type(m), name, None) is not default]


def disturbance_manipulators(w: Realization, plant: Plant, measurement_names: Sequence[str] = ()) -> list[Manipulation]:
    """The manipulators of a realization, in the order of its recorded columns (w:, d:, p:, v:); none if empty.
    `measurement_names`: the controller's, the order of the y its measurement noise is added to."""
    parts: list[Manipulation] = []
    if w.states:
        parts.append(StateDisturbance(w.states, tuple(plant.state_names)))
    if w.inputs:
        parts.append(InputDisturbance(w.inputs, w.additive_inputs))
    if w.parameters:
        parts.append(ParameterDisturbance(w.parameters))
    if w.measurements:
        parts.append(MeasurementNoise(w.measurements, measurement_names))
    return parts
