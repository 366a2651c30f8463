"""Test doubles: a first-order plant with an exact discrete solution, to check the master's timing."""
from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np


class FirstOrderPlant:
    """x' = -a x + b u + c, integrated exactly over each advance (inputs held), so the master is checked alone."""

    input_names = ("u", "c")
    output_names = ("x", "y2")
    parameter_names = ("a",)
    state_names = ("x",)

    def __init__(self, a: float = 0.5, b: float = 2.0, x0: float = 1.0):
        self.a0, self.b, self.x0 = a, b, x0
        self.reset()

    def reset(self, start_values: Mapping[str, float] | None = None, start_time: float = 0.0) -> None:
        sv = dict(start_values or {})
        self.a, self.x, self.time = sv.get("a", self.a0), sv.get("x", self.x0), start_time
        self.u, self.c = 0.0, 0.0
        self.log: list[tuple[float, float, float]] = []

    def set_inputs(self, values: Mapping[str, float]) -> None:
        self.u = values.get("u", self.u)
        self.c = values.get("c", self.c)

    def set_parameters(self, values: Mapping[str, float]) -> None:
        self.a = values.get("a", self.a)

    def advance(self, t_next: float) -> None:
        h = t_next - self.time
        self.log.append((self.time, t_next, self.u))
        e = math.exp(-self.a * h)
        self.x = e * self.x + (1 - e) * (self.b * self.u + self.c) / self.a
        self.time = t_next

    def get_outputs(self, names: Sequence[str] | None = None) -> np.ndarray:
        values = {"x": self.x, "y2": 2 * self.x}
        return np.array([values[n] for n in (names or self.output_names)])

    def get_state(self) -> np.ndarray:
        return np.array([self.x])

    def set_state(self, x: np.ndarray) -> None:
        self.x = float(x[0])

    def close(self) -> None:
        pass


class RecordingPlant(FirstOrderPlant):
    """FirstOrderPlant that records every call the master makes, in order: what the plant received and when.

    `calls` holds (method, plant time at the call, argument): ("set_inputs", t, {name: value}),
    ("advance", t, t_next), ("get_outputs", t, names), ("set_state", t, x), ("set_parameters", t, values).
    """

    def reset(self, start_values: Mapping[str, float] | None = None, start_time: float = 0.0) -> None:
        super().reset(start_values, start_time)
        self.calls: list[tuple[str, float, object]] = [("reset", start_time, dict(start_values or {}))]

    def set_inputs(self, values: Mapping[str, float]) -> None:
        self.calls.append(("set_inputs", self.time, dict(values)))
        super().set_inputs(values)

    def set_parameters(self, values: Mapping[str, float]) -> None:
        self.calls.append(("set_parameters", self.time, dict(values)))
        super().set_parameters(values)

    def advance(self, t_next: float) -> None:
        self.calls.append(("advance", self.time, t_next))
        super().advance(t_next)

    def get_outputs(self, names: Sequence[str] | None = None) -> np.ndarray:
        self.calls.append(("get_outputs", self.time, tuple(names or self.output_names)))
        return super().get_outputs(names)

    def set_state(self, x: np.ndarray) -> None:
        self.calls.append(("set_state", self.time, np.array(x)))
        super().set_state(x)
