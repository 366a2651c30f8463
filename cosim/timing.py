"""Computation time in the loop: when the controller's input reaches the plant, and the background deadline.

`ideal`: u_k is applied at t_k (the paper's tables). `delayed`: at t_k + tau_k, tau_k the measured wall time of
the controller's call (or a fixed latency), rounded up to the master's tick, u_{k-1} held until then.
`advanced-step`: as `delayed` for the online call, plus a background call after u_k is applied whose result
is dropped when it is not ready by t_{k+1} (the deadline); a call that ran past its deadline delays the next
one, which gets the rest of its own sample as its budget. The first input, u_0, is applied at t_0 in every mode:
the first solve is made before the plant starts (docs/advanced_step.md). `Timing` names the mode; `Timing.part`
gives the run loop (cosim.execution) the mode's part: IdealTiming, DelayedTiming or AdvancedStepTiming.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from cosim.errors import OptionError

TimingMode = Literal["ideal", "delayed", "advanced-step"]
MODES: tuple[str, ...] = ("ideal", "delayed", "advanced-step")


@runtime_checkable
class BackgroundController(Protocol):
    """A controller that splits its work: the online `control` call and a background call after u_k is applied.

    `prepare(t_0, y_0)`: the first solve, before the plant starts. `background(k, t_k, final, budget)`: the work
    for t_{k+1} (returns diagnostics of step k, e.g. its V); `final` when no step follows; `budget` the wall
    seconds left to the deadline (None without a clock: ideal timing, or final), which a controller may use to
    stop its work in time. `drop_background()`: the last background result came after its deadline and must not
    be used. An optional `lookahead` M (default 1) moves that deadline to t_{k+M}: the result of the call after
    u_k gives u_{k+M}. A late call also takes time from the next one on its processor (AdvancedStepTiming).
    """

    def prepare(self, t: float, y: Any) -> None:
        """The first solve at t_0 from the first measurement y_0, before the plant starts."""

    def background(self, k: int, t: float, final: bool, budget: float | None) -> dict:
        """Step k's background work for the next input; returns diagnostics of step k."""

    def drop_background(self) -> None:
        """Discard the last background result: it came after its deadline."""


@dataclass(frozen=True)
class Timing:
    """How computation time enters the loop (module docstring).

    mode: "ideal", "delayed" or "advanced-step". latency: a fixed controller latency in the model's time unit
    for the delayed modes (None: the measured wall time of each call). time_unit: wall seconds per unit of model
    time (60 for a model in minutes), to put measured seconds on the plant's clock.
    """

    mode: TimingMode = "ideal"
    latency: float | None = None
    time_unit: float = 1.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise OptionError(f"timing mode {self.mode!r}; valid: {', '.join(MODES)}")
        if self.latency is not None and not (math.isfinite(self.latency) and self.latency >= 0):
            raise OptionError(f"timing latency={self.latency!r} must be a finite number >= 0 (model time units)")
        if not (math.isfinite(self.time_unit) and self.time_unit > 0):
            raise OptionError(f"timing time_unit={self.time_unit!r} must be a finite number > 0 (s per unit)")

    @classmethod
    def of(cls, timing: "Timing | str | None") -> "Timing":
        """A Timing from itself, a mode name, or None (ideal)."""
        if timing is None:
            return cls()
        return timing if isinstance(timing, Timing) else cls(mode=timing)

    def delay_ticks(self, wall_seconds: float, tick: float, substeps: int) -> int:
        """Ticks of model time between t_k and the application of u_k, for a call that took `wall_seconds`.

        At most one sample: a controller busier than that applies its input at t_{k+1}, where its next call is due.
        """
        if self.mode == "ideal":
            return 0
        tau = self.latency if self.latency is not None else wall_seconds / self.time_unit
        return min(math.ceil(tau / tick - 1e-9), substeps)

    def part(self, tick: float, substeps: int, sample_time: float, lookahead: int = 1) -> "IdealTiming":
        """The run's timing part for this mode: `tick` and `sample_time` in model time, `lookahead` the
        background controller's M (1 without one)."""
        parts = {"ideal": IdealTiming, "delayed": DelayedTiming, "advanced-step": AdvancedStepTiming}
        return parts[self.mode](self, tick, substeps, sample_time, lookahead)


class IdealTiming:
    """u_k applied at t_k, no clock: no deadline, and a background call gets no budget."""

    real_time = False

    def __init__(self, timing: Timing, tick: float, substeps: int, sample_time: float, lookahead: int) -> None:
        self.timing, self.tick, self.substeps, self.lookahead = timing, tick, substeps, lookahead
        self.wall_sample = sample_time * timing.time_unit  # [s] from t_k to t_k+1 on the wall clock

    def delay(self, k: int, latency: float) -> int:
        """Ticks from t_k until u_k is applied, for an online call of `latency` wall seconds."""
        return 0

    def budget(self, k: int, latency: float, final: bool) -> float | None:
        """Wall seconds step k's background call may take (None: no deadline to meet)."""
        return None

    def deadline(self, k: int, latency: float, background_time: float | None, budget: float | None,
                 final: bool) -> bool | None:
        """Whether step k met its deadline (None: no clock, not recorded)."""
        return None

    def checkpoint(self) -> dict[str, Any]:
        """What this part carries from one sample to the next, for a resumable run (cosim.checkpoint): nothing."""
        return {}

    def restore(self, state: dict[str, Any]) -> None:
        """Bring back a `checkpoint()` (nothing to bring back)."""


class DelayedTiming(IdealTiming):
    """u_k applied at t_k + tau_k (u_0 at t_0); the online call, and the background call of a controller with
    one, are due at t_{k+1} (t_{k+M})."""

    real_time = True

    def delay(self, k: int, latency: float) -> int:
        """Timing.delay_ticks of the call's latency; 0 for u_0 (its solve is made before t_0)."""
        return self.timing.delay_ticks(latency, self.tick, self.substeps) if k else 0

    def deadline(self, k: int, latency: float, background_time: float | None, budget: float | None,
                 final: bool) -> bool | None:
        """The online call within its sample; a background call within M samples less the online call."""
        if background_time is None:
            return latency <= self.wall_sample
        return final or background_time <= self.lookahead * self.wall_sample - latency


class AdvancedStepTiming(DelayedTiming):
    """As delayed, and each background call (but the final) gets a budget to its deadline t_{k+M}: it starts
    when the online call is done and the processor's previous background call (step k - M, due at t_k) has
    finished; a call past its budget is dropped and its overrun taken from the next on its processor."""

    def __init__(self, timing: Timing, tick: float, substeps: int, sample_time: float, lookahead: int) -> None:
        super().__init__(timing, tick, substeps, sample_time, lookahead)
        self.overrun = [0.0] * lookahead  # [s] past its deadline that the last background of each processor ran

    def budget(self, k: int, latency: float, final: bool) -> float | None:
        """M wall samples less the later of the online call's end and the processor's overrun (class docstring)."""
        if final:  # the final call has no deadline
            return None
        return self.lookahead * self.wall_sample - max(latency, self.overrun[k % self.lookahead])

    def deadline(self, k: int, latency: float, background_time: float | None, budget: float | None,
                 final: bool) -> bool | None:
        """The background call within its budget; its overrun is kept for the next call on its processor."""
        if budget is None or background_time is None:
            return super().deadline(k, latency, background_time, budget, final)
        self.overrun[k % self.lookahead] = max(0.0, background_time - budget)
        return background_time <= budget

    def checkpoint(self) -> dict[str, Any]:
        """The overrun [s] of each processor's last background call: it shortens the next one's budget."""
        return {"overrun": np.array(self.overrun, dtype=float)}

    def restore(self, state: dict[str, Any]) -> None:
        """Bring back the processors' overruns."""
        if "overrun" in state:
            self.overrun = [float(v) for v in np.atleast_1d(state["overrun"])]
