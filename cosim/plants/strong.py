"""Strong coupling: the continuous states of a system's Model Exchange components in ONE CVODE (fmpy's, through
cosim.plants.cvode), the connected inputs set from the outputs at every right-hand-side evaluation.

At each evaluation (states and time set in every component) the outputs are read, then each component's
connected inputs are set from them in direct-feedthrough order (the order the System gives), its outputs read
again, and the algebraic loops are solved by the System's fixed-point iteration. Events of every component are
handled together: CVODE stops at the earliest nextEventTime of all, finds the roots of the concatenated event
indicators and calls completedIntegratorStep of each after every step; at an event all components enter Event
Mode and iterate (inputs exchanged, updateDiscreteStates of each) until no component needs another update and
no connected input changes, then return to Continuous-Time Mode, and CVODE is re-initialized.
"""
from __future__ import annotations

import ctypes
import math
from typing import Callable, Mapping, Sequence

import numpy as np
from fmpy.fmi1 import FMICallException

from cosim.errors import OptionError, SimulationError, TerminationRequested
from cosim.plants.base import Plant
from cosim.plants.connections import Interface, Wire
from cosim.plants.cvode import ContinuousModel, free_solver, guarded, new_solver
from cosim.plants.graph import gauss_seidel_order
from cosim.plants.instance import ValueBatch
from cosim.plants.steppers import ModelExchangeStepper

MAX_EVENT_ITERATIONS = 100     # sweeps of the system's event iteration before it is called non-converging
_DOUBLE_P = ctypes.POINTER(ctypes.c_double)
Exchange = Callable[[int], float]


class StrongCoupling:
    """One CVODE over the components' states, ordered as the components (see the module docstring).

    names, steppers, outputs: the components, their Model Exchange steppers and output names.
    wires: per component, the System's checked connections into it (`value(outputs)` gives the input).
    order: the exchange order (feedthrough). solve_loops: the System's fixed-point iteration, given this
    coupling's exchange of one component. tolerance: the relative change of a connected input below which the
    event iteration counts the inputs as settled (the System's loop_tolerance).
    rtol, atol, max_step: CVODE's tolerances and largest step (None: unbounded).
    """

    def __init__(self, names: Sequence[str], steppers: Sequence[ModelExchangeStepper],
                 outputs: Sequence[Sequence[str]], wires: Sequence[Sequence], order: Sequence[int],
                 solve_loops: Callable[[Exchange], None], tolerance: float, rtol: float, atol: float,
                 max_step: float | None) -> None:
        self.names, self._steppers = tuple(names), tuple(steppers)
        self._tolerance = tolerance
        self._wires, self._order, self._solve_loops = [tuple(w) for w in wires], list(order), solve_loops
        self._terms = [tuple((w.source, w.output, w.gain, w.bias) for w in ws) for ws in self._wires]
        self._tolerances = (rtol, atol, max_step)
        used = [sorted({w.output for ws in self._wires for w in ws if w.source == i}) for i in range(len(names))]
        self._read_at = [np.array(u, dtype=np.intp) for u in used]   # the outputs wires read, per component
        self._read_names = [tuple(outputs[i][k] for k in u) for i, u in enumerate(used)]
        self._nx = [s.number_of_states for s in steppers]
        self._nz = [s.number_of_event_indicators for s in steppers]
        self._x_at = np.cumsum([0] + self._nx).tolist()
        self._z_at = np.cumsum([0] + self._nz).tolist()
        self._sources = sorted({w.source for ws in self._wires for w in ws})
        self._is_source = [i in self._sources for i in range(len(names))]
        self._models: list[ContinuousModel] = []
        self._inputs: list[ValueBatch | None] = []
        self._outputs_batch: list[ValueBatch] = []
        self.outputs = [np.zeros(len(o)) for o in outputs]   # per component: its wired outputs as last read
        self._held: list[list[float] | None] = [None] * len(names)   # connected inputs last written
        self._solver = None
        self._stale = True      # inputs, parameters or states changed: refresh and re-initialize CVODE
        self._fresh = False     # the inputs match the states and time last set
        self._where = ""        # the component being called, for an error inside a CVODE callback
        self._callback_error: Exception | None = None
        self._pending: dict[ModelExchangeStepper, tuple[float, str]] = {}  # termination requests at t_next
        self.time = 0.0
        for stepper in steppers:
            stepper.couple(self)

    def invalidate(self) -> None:
        """A component's inputs, parameters, states or instance changed: re-initialize before the next step."""
        self._stale = True

    def close(self) -> None:
        """Free CVODE and hand the components their own integrators back."""
        for stepper in self._steppers:
            stepper.couple(None)
        if self._solver is not None:
            solver, self._solver = self._solver, None
            free_solver(solver)

    # -- the step ------------------------------------------------------------------------------------------

    def advance(self, t_next: float, caller: ModelExchangeStepper | None = None) -> None:
        """Integrate every component to t_next, handling their events. A termination request before t_next
        raises; one at t_next keeps the step and is handed to its component when its own advance (`caller`)
        reaches t_next, so that its next advance raises it, as one FMU's does."""
        if self._stale:
            self._restart()
        if caller is not None and self._pending.get(caller) is not None:
            caller.terminate(*self._pending.pop(caller))
        if t_next <= self.time:
            return
        for stepper in self._steppers:
            if stepper in self._pending:
                stepper.terminate(*self._pending.pop(stepper))
            if stepper.terminated is not None:
                raise stepper.terminated
        t: float | None = self.time
        while t is not None and t < t_next:
            t = self._integrate(t, t_next)
        self.time = t_next if t is not None else self.time

    def _integrate(self, t: float, t_next: float) -> float | None:
        """One CVODE return from t (stopping at the earliest time event) and the events at the time reached;
        that time, or None when a component asked to terminate at t_next."""
        t_event = min((s.next_event_time for s in self._steppers if s.next_event_time is not None), default=None)
        time_event = t_event is not None and t < t_event <= t_next
        t_stop = t_event if time_event else t_next
        state_event, roots, t = self._cvode_step(t, t_stop, t_next)
        self.time = t
        self._call("setTime", lambda: self._set_time(t))
        self._call("the exchange of connected values", self._exchange_all)
        steps = [self._call("completedIntegratorStep", s.completed_integrator_step, i)
                 for i, s in enumerate(self._steppers)]
        request = next((i for i, (_, terminate) in enumerate(steps) if terminate), None)
        where = "completedIntegratorStep"
        time_event = time_event and t == t_stop
        if request is None and (state_event or time_event or any(step for step, _ in steps)):
            self._record(t, roots if state_event else None, time_event, steps)
            request, where = self._event_mode(t), "event update"
            self._solver.reset(t)
        if request is None:
            return t
        stepper = self._steppers[request]
        if t < t_next:
            stepper.terminate(t, where)
            raise stepper.terminated
        self._pending[stepper] = (t, where)
        return None

    def _restart(self) -> None:
        """Take the components' current instances, exchange the inputs, and (re-)initialize CVODE at their time."""
        steppers = self._steppers
        self.time = steppers[0].time
        self._models = [s.continuous_model() for s in steppers]
        self._inputs = [s.values(tuple(w.end for w in ws)) if ws else None for s, ws in zip(steppers, self._wires)]
        self._outputs_batch = [s.values(names) for s, names in zip(steppers, self._read_names)]
        self._held = [None] * len(steppers)
        self._fresh = False
        # a request at a time its component is no longer at (it was reset) is void
        self._pending = {s: r for s, r in self._pending.items() if s.time >= r[0]}
        self._call("the exchange of connected values", self._exchange_all)
        if self._solver is None:
            model = ContinuousModel(self._keeping(self._get_x), self._keeping(self._set_x),
                                    guarded(self._get_dx, self._keep, _ERRORS),
                                    guarded(self._get_z, self._keep, _ERRORS),
                                    self._keeping(self._get_nominals), self._keeping(self._set_time))
            rtol, atol, max_step = self._tolerances
            self._solver = new_solver(model, self._x_at[-1], self._z_at[-1], self.time, rtol, atol, max_step)
        else:
            self._solver.reset(self.time)
        self._stale = False

    def _cvode_step(self, t: float, t_stop: float, t_next: float) -> tuple[bool, np.ndarray, float]:
        """One CVODE return (a root, t_stop); its failure, or an FMI error in a callback, as a SimulationError."""
        self._callback_error = None
        try:
            state_event, roots, t = self._solver.step(t, t_stop)
        except RuntimeError as e:
            self._stale = True
            cause = f" ({self._callback_error})" if self._callback_error is not None else ""
            raise SimulationError(f"strong coupling of {', '.join(self.names)}: CVODE failed advancing from "
                                  f"t={self.time!r} to t={t_next!r}: {e}{cause}") from e
        if self._callback_error is not None:
            self._stale = True
            raise SimulationError(f"strong coupling: {self._callback_error} at t={t!r}")
        return state_event, roots, t

    def _record(self, t: float, roots: np.ndarray | None, time_event: bool, steps: list[tuple[bool, bool]]) -> None:
        """Each component's own events at t: "state" (its indicators crossed), "time" (its nextEventTime), "step"."""
        for i, stepper in enumerate(self._steppers):
            if roots is not None and roots[self._z_at[i]:self._z_at[i + 1]].any():
                stepper.events.append((t, "state"))
            elif time_event and stepper.next_event_time == t:
                stepper.events.append((t, "time"))
            elif steps[i][0]:
                stepper.events.append((t, "step"))

    def _event_mode(self, t: float) -> int | None:
        """Every component in Event Mode, the system's event iteration, back to Continuous-Time Mode; the index
        of a component that asked to terminate (the iteration then stops), else None."""
        steppers = self._steppers
        for i, stepper in enumerate(steppers):
            self._call("enterEventMode", stepper.enter_event_mode, i)
        for _ in range(MAX_EVENT_ITERATIONS):
            updates = [self._call("updateDiscreteStates", s.update_discrete_states, i) for i, s in enumerate(steppers)]
            request = next((i for i, (_, terminate) in enumerate(updates) if terminate), None)
            if request is not None:
                return request
            self._fresh = False
            change = self._call("the exchange of connected values", self._exchange_all)
            if change <= self._tolerance and not any(needed for needed, _ in updates):
                break
        else:
            raise SimulationError(f"strong coupling of {', '.join(self.names)}: the event iteration at t={t!r} did "
                                  f"not converge in {MAX_EVENT_ITERATIONS} sweeps (inputs or discrete states "
                                  f"keep changing)")
        for i, stepper in enumerate(steppers):
            self._call("enterContinuousTimeMode", stepper.enter_continuous_time_mode, i)
        return None

    def _call(self, what: str, call: Callable[[], object], i: int | None = None) -> object:
        """An FMI call of component i (else of the one the exchange reached), its failure a SimulationError
        naming the component (a termination request passes)."""
        if i is not None:
            self._where = self.names[i]
        try:
            return call()
        except FMICallException as e:
            raise SimulationError(f"component {self._where!r}: {e} during {what} at t={self.time!r}") from e

    # -- the exchange ------------------------------------------------------------------------------------

    def _exchange_all(self) -> float:
        """Inputs from the outputs: the sources' outputs read, each component's inputs set in order, the loops
        iterated; the largest change of a connected input relative to max(1, |u|)."""
        if self._fresh:
            return 0.0
        for i in self._sources:
            self._where = self.names[i]
            self.outputs[i][self._read_at[i]] = self._outputs_batch[i].read()
        change = max((self._exchange(i) for i in self._order), default=0.0)
        self._solve_loops(self._exchange)
        self._fresh = True
        return change

    def _exchange(self, i: int) -> float:
        """Set component i's connected inputs from the current outputs, and read its outputs again if they
        changed and others need them; the largest relative change of an input (inf when none was set before)."""
        batch = self._inputs[i]
        if batch is None:
            return 0.0
        self._where = self.names[i]
        outputs = self.outputs
        u = [g * outputs[s][k] + b for s, k, g, b in self._terms[i]]   # as Wire.value
        held = self._held[i]
        if u == held:   # e.g. CVODE's difference quotients perturbing states that feed nothing
            return 0.0
        change = math.inf if held is None else max(abs(a - b) / max(1.0, abs(a)) for a, b in zip(u, held))
        batch.write(u)
        self._held[i] = u
        if self._is_source[i]:
            outputs[i][self._read_at[i]] = self._outputs_batch[i].read()
        return change

    # -- CVODE's callbacks over the concatenated states and event indicators ----------------------------------

    def _set_time(self, t: float) -> None:
        for i, model in enumerate(self._models):
            self._where = self.names[i]
            model.set_time(t)
        self._fresh = False

    def _set_x(self, x: ctypes.POINTER(ctypes.c_double), n: int) -> None:
        for i, model in enumerate(self._models):
            if self._nx[i]:
                self._where = self.names[i]
                model.set_x(_at(x, self._x_at[i]), self._nx[i])
        self._fresh = False

    def _get_x(self, x: ctypes.POINTER(ctypes.c_double), n: int) -> None:
        for i, model in enumerate(self._models):
            if self._nx[i]:
                model.get_x(_at(x, self._x_at[i]), self._nx[i])

    def _get_nominals(self, x: ctypes.POINTER(ctypes.c_double), n: int) -> None:
        for i, model in enumerate(self._models):
            if self._nx[i]:
                model.get_nominals(_at(x, self._x_at[i]), self._nx[i])

    def _get_dx(self, dx: ctypes.POINTER(ctypes.c_double), n: int) -> None:
        self._exchange_all()
        for i, model in enumerate(self._models):
            if self._nx[i]:
                self._where = self.names[i]
                model.get_dx(_at(dx, self._x_at[i]), self._nx[i])

    def _get_z(self, z: ctypes.POINTER(ctypes.c_double), n: int) -> None:
        self._exchange_all()
        for i, model in enumerate(self._models):
            if self._nz[i]:
                self._where = self.names[i]
                model.get_z(_at(z, self._z_at[i]), self._nz[i])

    def _keeping(self, call: Callable[..., None]) -> Callable[..., None]:
        """`call` for CVODE, its error kept (raised after the step) rather than lost in the ctypes callback."""
        def kept(*args: object) -> None:
            try:
                call(*args)
            except _ERRORS as e:
                self._keep(e)
        return kept

    def _keep(self, e: Exception) -> None:
        """An error inside a CVODE callback, kept with the component it came from (raised after the step)."""
        if self._callback_error is None:
            self._callback_error = SimulationError(f"component {self._where!r}: {e}")


_ERRORS = (FMICallException, SimulationError, TerminationRequested)


def strong_coupling(components: Mapping[str, Plant], interfaces: Mapping[str, Interface],
                    wires: Sequence[Sequence[Wire]], solve_loops: Callable[[Exchange], None],
                    tolerance: float) -> StrongCoupling:
    """The one CVODE over the states of a system's components (all in-process Model Exchange FMUPlants, wired
    into continuous inputs; OptionError naming one that is not), exchanging in the order of the connections
    whose source output feeds through from a connected input of its component; CVODE at the smallest rtol,
    atol and max_step of theirs. wires[i]: the wires into the i-th component."""
    names, plants = tuple(components), list(components.values())
    steppers = []
    for n, plant in components.items():
        stepper = getattr(plant, "stepper", None)
        if not isinstance(stepper, ModelExchangeStepper):
            kind = f"{type(plant).__name__}, {getattr(plant, 'interface', 'no FMU interface')}"
            raise OptionError(f"algorithm='strong' integrates in-process Model Exchange FMUPlants together; "
                              f"component {n!r} ({kind}) is not one: open it with interface='ModelExchange' "
                              f"and isolated=False, or use algorithm='jacobi' or 'gauss-seidel'")
        steppers.append(stepper)
    for n, into in zip(names, wires):
        for w in into:
            if components[n].variables[w.end].variability != "continuous":
                raise OptionError(f"connection {w.start} -> {n}.{w.end}: a discrete input changes in Event Mode "
                                  f"only, and algorithm='strong' sets connected inputs at every right-hand side;"
                                  f" connect continuous inputs, or use algorithm='jacobi' or 'gauss-seidel'")

    def feeds(w: Wire) -> bool:
        driven = [x.end for x in wires[w.source]]
        return bool(interfaces[names[w.source]].depends(w.start.split(".", 1)[1], driven) & set(driven))
    order = gauss_seidel_order([[w for w in ws if feeds(w)] for ws in wires])
    steps = [p.max_step for p in plants if p.max_step is not None]
    return StrongCoupling(names, steppers, [p.output_names for p in plants], wires, order, solve_loops, tolerance,
                          min(p.rtol for p in plants), min(p.atol for p in plants), min(steps, default=None))


def _at(p: ctypes.POINTER(ctypes.c_double), k: int) -> ctypes.POINTER(ctypes.c_double):
    """The pointer k doubles past p (a component's part of CVODE's vectors)."""
    return ctypes.cast(ctypes.addressof(p.contents) + 8 * k, _DOUBLE_P) if k else p
