"""The `Plant` protocol the master steps: any FMU adapter or model-based plant satisfies it.

Variables are addressed by name; time is in the model's unit. A plant owns its integration between
communication points; the master only sets inputs, advances and reads outputs. A plant a run may be resumed on
(cosim.checkpoint) also has `resume_refusal`: None when `reset(start_values, t)` followed by `set_state(x)` continues
it exactly from a `get_state()` array x taken at t, else the reason it cannot.
"""
from __future__ import annotations

from typing import Mapping, Protocol, Sequence, runtime_checkable

import numpy as np


@runtime_checkable
class Plant(Protocol):
    """A steppable process: set inputs, advance to t_next, read outputs; states where supported."""

    input_names: tuple[str, ...]       # every settable input (FMI causality="input")
    output_names: tuple[str, ...]      # every readable output (FMI causality="output")
    parameter_names: tuple[str, ...]   # tunable parameters
    state_names: tuple[str, ...]       # continuous states (empty when the plant does not expose them)
    time: float

    def reset(self, start_values: Mapping[str, float] | None = None, start_time: float = 0.0) -> None:
        """Return to the initial state at `start_time`, applying start values (parameters, states, inputs)."""

    def set_inputs(self, values: Mapping[str, float]) -> None:
        """Set inputs by name; they are held (ZOH) until changed."""

    def set_parameters(self, values: Mapping[str, float]) -> None:
        """Change tunable parameters by name between communication points."""

    def advance(self, t_next: float) -> None:
        """Integrate (or doStep) from `self.time` to `t_next`."""

    def get_outputs(self, names: Sequence[str] | None = None) -> np.ndarray:
        """Outputs by name (all `output_names` when None), as a float array."""

    def get_state(self) -> np.ndarray:
        """The continuous state vector, ordered as `state_names`."""

    def set_state(self, x: np.ndarray) -> None:
        """Overwrite the continuous states (the integrator is re-initialized)."""

    def close(self) -> None:
        """Free the instance and any extracted files."""


@runtime_checkable
class SampledPlant(Protocol):
    """A plant that advances through many sampling instants in one call (the master's open-loop path)."""

    def advance_sampled(self, times: np.ndarray, outputs: np.ndarray) -> None:
        """`advance` to each of `times` in turn, writing all outputs after each into the rows of `outputs`.

        Raises as `advance` does, with the number of rows filled as the error's `samples_done`."""
