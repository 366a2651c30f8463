"""Seeded disturbance realizations: drawn once from a `DisturbanceModel`, reused across controllers.

Common random numbers make controller comparisons fair: every case sees the same w_k. A `Realization`
is plain data (arrays by variable name) that the master applies at the sampling instants.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from cosim.errors import OptionError


@dataclass(frozen=True)
class InputDisturbance:
    """Gaussian noise on an FMU input, held over each sampling interval.

    With `nominal` None the noise is added to the controller's value (an actuator disturbance); with a
    nominal value the input is not manipulated and is set to nominal + noise (e.g. feed flow F).
    """

    std: float = 0.0
    nominal: float | None = None


@dataclass(frozen=True)
class ParameterDisturbance:
    """A tunable parameter's trajectory: `nominal`, optional steps [(time, value)], plus Gaussian noise."""

    nominal: float
    std: float = 0.0
    steps: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class DisturbanceModel:
    """What disturbs the plant: additive state noise w_k (x_{k+1} = f(x_k, u_k) + w_k), inputs, parameters, and
    the measurement noise v_k of the controller's sensors (y_k = h(x_k) + v_k).

    `states` maps state names to the standard deviation of w_k (units of the state); `measurements` maps sensor
    names (plant outputs the controller reads) to the standard deviation of v_k (units of the sensor).
    """

    states: Mapping[str, float] = field(default_factory=dict)
    inputs: Mapping[str, InputDisturbance] = field(default_factory=dict)
    parameters: Mapping[str, ParameterDisturbance] = field(default_factory=dict)
    measurements: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for kind, items in (("states", self.states), ("measurements", self.measurements),
                            ("inputs", {k: v.std for k, v in self.inputs.items()}),
                            ("parameters", {k: v.std for k, v in self.parameters.items()})):
            for name, std in items.items():
                if not (isinstance(std, (int, float)) and math.isfinite(std) and std >= 0):
                    raise OptionError(f"disturbance {kind}['{name}']: standard deviation must be a "
                                      f"finite number >= 0, got {std!r}")

    def realize(self, n_steps: int, sample_time: float, seed: int | None) -> "Realization":
        """Draw one realization for k = 0..n_steps-1 with `numpy.random.default_rng(seed)`.

        Draws happen in a fixed order (states, inputs, parameters, measurements; names as given), so a seed fixes
        all, and adding measurement noise leaves the other draws of the seed as they were (common random numbers
        between a full-state and an output-feedback loop).
        """
        if not isinstance(n_steps, int) or n_steps < 0:
            raise OptionError(f"n_steps must be an integer >= 0, got {n_steps!r}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
            raise OptionError(f"seed must be an integer >= 0 (or None), got {seed!r}")
        rng = np.random.default_rng(seed)
        states = {n: rng.normal(0.0, s, n_steps) for n, s in self.states.items()}
        inputs = {n: rng.normal(0.0, d.std, n_steps) + (d.nominal or 0.0) for n, d in self.inputs.items()}
        times = np.arange(n_steps) * sample_time
        parameters = {}
        for n, d in self.parameters.items():
            values = np.full(n_steps, d.nominal, dtype=float)
            for t_step, value in sorted(d.steps):
                values[times >= t_step - 1e-9 * max(1.0, abs(t_step))] = value
            parameters[n] = values + rng.normal(0.0, d.std, n_steps)
        measurements = {n: rng.normal(0.0, s, n_steps) for n, s in self.measurements.items()}
        additive = tuple(n for n, d in self.inputs.items() if d.nominal is None)
        return Realization(seed=seed, n_steps=n_steps, states=states, inputs=inputs, parameters=parameters,
                           additive_inputs=additive, measurements=measurements)


@dataclass(frozen=True)
class Realization:
    """The drawn disturbance sequences, arrays of length n_steps by variable name.

    `inputs` hold absolute values, except those named in `additive_inputs`, which add to the controller's;
    `measurements` the noise v_k added to the named sensors before the controller reads them.
    """

    seed: int | None
    n_steps: int
    states: Mapping[str, np.ndarray] = field(default_factory=dict)
    inputs: Mapping[str, np.ndarray] = field(default_factory=dict)
    parameters: Mapping[str, np.ndarray] = field(default_factory=dict)
    additive_inputs: tuple[str, ...] = ()
    measurements: Mapping[str, np.ndarray] = field(default_factory=dict)

    @classmethod
    def none(cls, n_steps: int) -> "Realization":
        """The nominal case: no disturbance at all."""
        return cls(seed=None, n_steps=n_steps)

    def digest(self) -> str:
        """sha256 over every array, so a manifest identifies the realization a run used."""
        h = hashlib.sha256(repr((self.seed, self.n_steps, self.additive_inputs)).encode())
        for group in self._groups().values():  # an empty group adds nothing: old digests stay valid
            for name in sorted(group):
                h.update(name.encode())
                h.update(np.ascontiguousarray(group[name], dtype=float).tobytes())
        return h.hexdigest()

    def _groups(self) -> dict[str, Mapping[str, np.ndarray]]:
        """The drawn arrays by group, in draw order (the NPZ keys' prefixes)."""
        return {"states": self.states, "inputs": self.inputs, "parameters": self.parameters,
                "measurements": self.measurements}

    def save(self, path: str | Path) -> None:
        """Write the realization to an NPZ file (reload with `Realization.load`)."""
        arrays = {f"{g}:{n}": np.asarray(v) for g, d in self._groups().items() for n, v in d.items()}
        np.savez(path, _seed=np.array(-1 if self.seed is None else self.seed), _n=np.array(self.n_steps),
                 _additive=np.array(self.additive_inputs, dtype=str), **arrays)

    @classmethod
    def load(cls, path: str | Path) -> "Realization":
        """Read a realization written by `save`."""
        with np.load(path) as z:
            groups: dict[str, dict[str, np.ndarray]] = {"states": {}, "inputs": {}, "parameters": {},
                                                        "measurements": {}}
            for key in z.files:
                if not key.startswith("_"):
                    g, n = key.split(":", 1)
                    groups[g][n] = z[key]
            seed = int(z["_seed"])
            return cls(seed=None if seed < 0 else seed, n_steps=int(z["_n"]),
                       additive_inputs=tuple(str(s) for s in z["_additive"]), **groups)
