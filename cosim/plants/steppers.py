"""The stepper layer: how an FMU instance is advanced between communication points, chosen once per plant.

Model Exchange: FMPy's CVODE with time events (stops at nextEventTime), state events (event indicators) and
step events (completedIntegratorStep), re-initialized after every input, parameter or state change and never
otherwise. Co-Simulation: one doStep per communication step. A stepper keeps the plant time, the events met and
the FMU's request to terminate. A Model Exchange stepper is also the component a strongly coupled system
integrates with others in one CVODE (cosim.plants.strong): its states, derivatives, event indicators and modes.
"""
from __future__ import annotations

import abc
import contextlib
import ctypes
import math
from typing import Callable, ClassVar, Iterator, Protocol

import numpy as np
from fmpy.fmi1 import FMICallException
from fmpy.model_description import ModelDescription

from cosim.errors import CosimError, SimulationError, TerminationRequested, ValueRangeError
from cosim.plants.catalogue import Catalogue, interface_of, state_names
from cosim.plants.cvode import ContinuousModel, guarded, new_solver
from cosim.plants.instance import COMPLETED, FMULog, FMUStateHandle, Resources, ValueBatch, Values

Outputs = Callable[[], list[float]]   # every output of the instance, read now


class Coupling(Protocol):
    """What a Model Exchange stepper asks of the system that integrates its states with others' (StrongCoupling)."""

    def invalidate(self) -> None:
        """The stepper's inputs, parameters, states or instance changed: re-initialize before the next step."""

    def advance(self, t_next: float, caller: "ModelExchangeStepper") -> None:
        """Integrate every coupled component to t_next (`caller`: the stepper whose advance asked)."""


class Stepper(abc.ABC):
    """What both interfaces share: the plant time, termination, and FMI failures as SimulationErrors."""

    tolerance: float | None          # the tolerance passed to the FMU at initialization
    state_names: tuple[str, ...] = ()
    restores_inputs: ClassVar[bool] = False  # set_state brings back the inputs held when the state was saved

    def __init__(self, res: Resources, log: FMULog, catalogue: Catalogue, md: ModelDescription, interface: str,
                 rtol: float, atol: float, max_step: float | None) -> None:
        self.name = catalogue.name
        self.time = 0.0
        self.terminated: TerminationRequested | None = None  # set once the FMU asks to end the simulation
        self.events: list[tuple[float, str]] = []  # ME events met while integrating: (time, "state"|"time"|"step")
        self._res, self._log, self._catalogue = res, log, catalogue
        self._interface = interface_of(md, interface)

    def restart(self, start_time: float) -> None:
        """Forget the previous run: time back to `start_time`, no events, no termination request."""
        self.time = start_time
        self.events.clear()
        self.terminated = None

    def initialize(self) -> None:
        """After fmi*ExitInitializationMode: make the instance ready to step."""

    def apply(self, action: Callable[[], None], event: bool) -> None:
        """Run `action` (setting inputs or parameters); `event`: it changes discrete variables."""
        action()

    def inputs_written(self) -> None:
        """Continuous inputs were just written outside Event Mode (FMUPlant.set_port): `apply` without the call."""

    def advance(self, t_next: float, outputs: Outputs) -> list[float] | None:
        """Step to t_next (time then t_next); raise the FMU's termination request if it came before t_next.

        Returns the outputs to keep at t_next when they must be read before a final event (else None)."""
        kept = self._step(t_next, outputs)
        if self.terminated is not None and self.terminated.time < t_next:
            self.time = self.terminated.time
            raise self.terminated
        self.time = t_next
        return kept

    @abc.abstractmethod
    def _step(self, t_next: float, outputs: Outputs) -> list[float] | None:
        """Step the FMU to t_next (the interface's way); the outputs to keep at t_next, or None."""

    def terminate(self, t: float, where: str) -> None:
        """Record the FMU's request to end the simulation at t (raised by `advance`)."""
        self.terminated = TerminationRequested(f"{self.name} requested termination at t={t!r} ({where})"
                                               f"{self._log.report()}", t)

    @contextlib.contextmanager
    def failure(self, what: str) -> Iterator[None]:
        """Turn an FMI call failure into a SimulationError naming the FMU, the action, the time and the log."""
        try:
            yield
        except FMICallException as e:
            raise self.fmi_error(e, what) from e

    def fmi_error(self, e: FMICallException, what: str) -> SimulationError:
        """A SimulationError naming the FMU, the failed call (`what`), the plant time and the FMU log."""
        return SimulationError(f"{self.name}: {e} during {what} at t={self.time!r}{self._log.report()}")


class ModelExchangeStepper(Stepper):
    """CVODE (BDF, dense LU) at rtol/atol over the instance's continuous states, with its event handling."""

    tolerance = None

    def __init__(self, res: Resources, log: FMULog, catalogue: Catalogue, md: ModelDescription, interface: str,
                 rtol: float, atol: float, max_step: float | None) -> None:
        super().__init__(res, log, catalogue, md, interface, rtol, atol, max_step)
        self.state_names = state_names(md)
        self._nx, self._nz = md.numberOfContinuousStates, md.numberOfEventIndicators
        self._cvode = (rtol, atol, max_step)
        self._needs_step = bool(self._interface.needsCompletedIntegratorStep)
        self._calls: tuple | None = None  # (instance, its set_time, completed step, get_x, set_x), prepared
        self._x = np.zeros(self._nx)
        self._x_ptr = _ptr(self._x)   # _x is only ever written in place
        self.next_event_time: float | None = None  # the FMU's nextEventTime after its last event iteration
        self._needs_reinit = False
        self._coupling: Coupling | None = None  # the system that integrates these states, if any

    def restart(self, start_time: float) -> None:
        """As Stepper.restart, and no time event pending."""
        super().restart(start_time)
        self.next_event_time = None

    def initialize(self) -> None:
        """The initial event iteration, Continuous-Time Mode, and CVODE created (or re-initialized) at time."""
        try:
            self.event_iteration()
        except TerminationRequested as e:  # as fmpy: there is no step to keep, so it is a failure
            raise SimulationError(f"{e} (during initialization)") from None
        res = self._res
        res.fmu.enterContinuousTimeMode()
        if self._coupling is not None:
            self._coupling.invalidate()
        if res.solver is None:  # also when coupled: uncoupled (System.close), the plant steps alone again
            with self.failure(f"creating the CVODE solver for the {self._nx} continuous states the model "
                              f"description declares"):
                model = self.continuous_model()
                res.solver = new_solver(model._replace(get_dx=guarded(model.get_dx, _on_error(res))), self._nx,
                                        self._nz, self.time, *self._cvode)
        else:
            res.solver.reset(self.time)
        self._needs_reinit = False

    def apply(self, action: Callable[[], None], event: bool) -> None:
        """Discrete variables change in Event Mode (FMI); CVODE is re-initialized at the next step."""
        if event:
            self.event_update(action)
        else:
            action()
        self._changed()

    def inputs_written(self) -> None:
        """Continuous inputs were just written: CVODE is re-initialized at the next step."""
        self._changed()

    def _step(self, t_next: float, outputs: Outputs) -> list[float] | None:
        """CVODE to t_next, stopping at time events and handling state and step events on the way (the
        system's CVODE when strongly coupled)."""
        if self._coupling is not None:
            self._coupling.advance(t_next, self)
            return None
        res = self._res
        solver, set_time = res.solver, self._prepared()[1]
        t = self.time
        if self._needs_reinit:
            solver.reset(t)
            self._needs_reinit = False
        while t < t_next:
            t_event = self.next_event_time
            time_event = t_event is not None and t < t_event <= t_next
            t_stop = t_event if time_event else t_next
            res.callback_error = None
            try:
                state_event, _, t = solver.step(t, t_stop)
            except RuntimeError as e:
                self._needs_reinit = True
                raise self._cvode_error(e, solver, t_next) from e
            time_event = time_event and t == t_stop
            try:  # not self.failure(...): this runs at every communication step
                set_time(t)
                step_event, terminate = self.completed_integrator_step()
                if terminate:
                    self.terminate(t, "completedIntegratorStep")
                    return None
                if state_event or time_event or step_event:
                    self.time = t
                    self.events.append((t, "state" if state_event else "time" if time_event else "step"))
                    before = outputs() if t == t_next else None
                    try:
                        self.event_update(None)
                    except TerminationRequested:  # the outputs at t_next stay those before the event
                        return before
                    solver.reset(t)
            except FMICallException as e:
                raise self.fmi_error(e, f"the step to t={t!r}") from e
        return None

    def _cvode_error(self, e: RuntimeError, solver: object, t_next: float) -> SimulationError:
        detail = str(e)
        if solver.error_info is not None:  # (code, function, file, message) from fmpy's handler
            code, function, _, message = solver.error_info
            detail = f"{function} (code {code}): {message}"
        cause = f" ({self._res.callback_error})" if self._res.callback_error else ""
        return SimulationError(f"{self.name}: CVODE failed advancing from t={self.time!r} to t={t_next!r}: "
                               f"{detail}{cause}{self._log.report()}")

    def event_update(self, action: Callable[[], None] | None) -> None:
        """Enter Event Mode, apply `action` (inputs/parameters), iterate discrete states, back to continuous."""
        self.enter_event_mode()
        if action is not None:
            action()
        self.event_iteration()
        self.enter_continuous_time_mode()

    def event_iteration(self) -> None:
        """The event iteration (newDiscreteStates / updateDiscreteStates until converged); records nextEventTime,
        raises the FMU's termination request (kept as `terminated`)."""
        while True:
            needed, terminate = self.update_discrete_states()
            if terminate:
                self.terminate(self.time, "event update")
                raise self.terminated
            if not needed:
                return

    # -- the Model Exchange component API (this stepper's own CVODE, and a strongly coupled system's) --------

    @property
    def number_of_states(self) -> int:
        """numberOfContinuousStates of the model description."""
        return self._nx

    @property
    def number_of_event_indicators(self) -> int:
        """numberOfEventIndicators of the model description."""
        return self._nz

    def continuous_model(self) -> ContinuousModel:
        """The instance's continuous-time callbacks for CVODE (fmpy's methods; the raw, status-checked
        derivatives getter, as it runs per right-hand side); valid until the instance is opened anew."""
        instance = self._res.instance
        _, set_time, _, get_x, set_x = self._prepared()
        return ContinuousModel(get_x, set_x, instance.derivatives(), instance.vector("GetEventIndicators"),
                               instance.vector("GetNominalsOfContinuousStates"), set_time)

    def _prepared(self) -> tuple:
        """The per-step calls of the current instance (cosim.plants.instance: prepared once per instance)."""
        instance = self._res.instance
        calls = self._calls
        if calls is None or calls[0] is not instance:
            calls = self._calls = (instance, instance.set_time(), instance.completed_integrator_step(),
                                   instance.vector("GetContinuousStates"), instance.vector("SetContinuousStates"))
        return calls

    def values(self, names: tuple[str, ...]) -> ValueBatch:
        """The batch that reads or writes these variables with one raw fmi*Get/Set call per type."""
        return Values(self._res, self._catalogue, {}).batch(names, None)

    def enter_event_mode(self) -> None:
        """fmi*EnterEventMode: discrete variables may change, inputs may be set, the event iteration follows."""
        self._res.fmu.enterEventMode()

    def enter_continuous_time_mode(self) -> None:
        """fmi*EnterContinuousTimeMode: back to integrating, after the event iteration converged."""
        self._res.fmu.enterContinuousTimeMode()

    def update_discrete_states(self) -> tuple[bool, bool]:
        """One step of the event iteration: (newDiscreteStatesNeeded, terminateSimulation); records
        nextEventTime."""
        needed, terminate, _, _, next_defined, next_time = self._res.instance.update_discrete_states()
        self.next_event_time = float(next_time) if next_defined else None
        return bool(needed), bool(terminate)

    def completed_integrator_step(self) -> tuple[bool, bool]:
        """(enterEventMode, terminateSimulation) of completedIntegratorStep; (False, False) when the FMU does
        not need the call (needsCompletedIntegratorStep=false)."""
        if not self._needs_step:
            return False, False
        return self._prepared()[2]()

    def couple(self, coupling: Coupling | None) -> None:
        """Let `coupling` integrate these states (a strongly coupled system): `advance` then advances it, and
        every change of inputs, parameters or states re-initializes its CVODE. None: this stepper's own again."""
        self._coupling = coupling
        self._needs_reinit = True

    def _changed(self) -> None:
        """Inputs, parameters or states changed outside the integrator: re-initialize it before the next step."""
        self._needs_reinit = True
        if self._coupling is not None:
            self._coupling.invalidate()

    def get_state(self) -> np.ndarray:
        """The continuous states ordered as `state_names`."""
        try:  # not self.failure(...): a system reads its components' states at every step
            self._prepared()[3](self._x_ptr, self._nx)
        except FMICallException as e:
            raise self.fmi_error(e, "getContinuousStates") from e
        return self._x.copy()

    def set_state(self, x: np.ndarray) -> None:
        """Overwrite the continuous states (checked against their declared ranges); CVODE is re-initialized."""
        x = np.array(x, dtype=float).reshape(-1)
        if x.shape != (self._nx,):
            raise ValueRangeError(f"set_state of {self.name}: expected {self._nx} values "
                                  f"{self.state_names}, got shape {x.shape}")
        for name, value in zip(self.state_names, x):
            self._catalogue.check_value(name, value)
        self._x[:] = x
        with self.failure("setContinuousStates"):
            self._prepared()[4](self._x_ptr, self._nx)
        self._changed()

    def add_to_state(self, w: np.ndarray) -> None:
        """x += w, ordered as `state_names`."""
        self.set_state(self.get_state() + np.asarray(w, dtype=float).reshape(-1))


class CoSimulationStepper(Stepper):
    """One doStep per communication step; states are the FMU's own, saved and restored as FMU state handles."""

    restores_inputs = True

    def __init__(self, res: Resources, log: FMULog, catalogue: Catalogue, md: ModelDescription, interface: str,
                 rtol: float, atol: float, max_step: float | None) -> None:
        super().__init__(res, log, catalogue, md, interface, rtol, atol, max_step)
        self.tolerance = rtol
        self._grid: tuple[float, float, int] | None = None  # (origin, h, n): time is origin + n * h

    def restart(self, start_time: float) -> None:
        """As Stepper.restart, and no communication grid yet (the next step starts one)."""
        super().restart(start_time)
        self._grid = None

    def step_size(self, t_next: float) -> float:
        """The communication step h to t_next: the same h at every step while the points lie on a grid
        origin + n * h, as the master's sampling instants start + n * tick do (float-exactly: the same
        operations), so an FMU that checks its fixed step sees it exactly; else t_next - time, written as
        its shortest decimal when that lands on t_next exactly (0.1, not 0.09999999999999998)."""
        t, grid = self.time, self._grid
        if grid is not None:
            origin, h, n = grid
            if origin + (n + 1) * h == t_next:
                self._grid = (origin, h, n + 1)
                return h
        h = float(f"{t_next - t:.12g}")
        if t + h != t_next:
            h = t_next - t
        self._grid = (t, h, 1)
        return h

    def _step(self, t_next: float, outputs: Outputs) -> None:
        """One doStep over [time, t_next]; a refusal or an early return is a SimulationError, a termination
        request is kept for `advance`."""
        instance, t = self._res.instance, self.time
        h = self.step_size(t_next)
        try:
            outcome = instance.do_step(t, h)
        except FMICallException as e:
            where = f"doStep(t={t!r}, h={h!r})"
            raise SimulationError(f"{self.name}: {instance.step_error(e, where, t)}{self._log.report()}") from e
        if outcome is COMPLETED:
            return
        where = f"doStep(t={t!r}, h={h!r})"
        if outcome.early_return:
            raise SimulationError(f"{self.name}: {where} returned early (not allowed: earlyReturnAllowed=false) "
                                  f"at t={outcome.last_time!r}{self._log.report()}")
        if outcome.terminate:  # a complete step ends at t_next (FMI 2: its last successful time, if earlier)
            last = outcome.last_time
            self.terminate(t_next if last is None or math.isclose(last, t_next) else last, where + outcome.note)

    def get_state(self) -> FMUStateHandle:
        """An FMU state handle (canGetAndSetFMUstate), freed by the plant's close()."""
        self._require_fmu_state()
        with self.failure("getFMUState"):
            handle = self._res.fmu.getFMUState()
        self._res.fmu_states[id(handle)] = (handle, self.time)
        return handle

    def set_state(self, x: FMUStateHandle) -> None:
        """Roll back to a `get_state` handle, and to the time at which it was taken."""
        self._require_fmu_state()
        handle, saved_time = self._res.fmu_states.get(id(x), (None, None))
        if handle is not x:
            raise CosimError(f"set_state of Co-Simulation FMU {self.name} takes a handle that this "
                             f"plant's get_state returned (got {type(x).__name__})")
        with self.failure("setFMUState"):
            self._res.fmu.setFMUState(x)
        self.time, self._grid = saved_time, None

    def add_to_state(self, w: np.ndarray) -> None:
        """Refused: a Co-Simulation FMU's states are internal to it."""
        raise CosimError(f"add_to_state needs a Model Exchange FMU; {self.name} runs as Co-Simulation, "
                         f"whose states are internal (disturb its inputs or parameters instead)")

    def _require_fmu_state(self) -> None:
        if not self._interface.canGetAndSetFMUstate:
            raise CosimError(f"{self.name} (CoSimulation) has canGetAndSetFMUstate=false, so its state "
                             f"can be neither saved nor restored; reset() and replay the inputs instead")


STEPPERS: dict[str, type[Stepper]] = {"ModelExchange": ModelExchangeStepper, "CoSimulation": CoSimulationStepper}


def _on_error(res: Resources) -> Callable[[FMICallException], None]:
    """Where CVODE's derivative callback leaves an FMI error (a closure over `res`, not the stepper)."""
    def keep(e: FMICallException) -> None:
        res.callback_error = e
    return keep


def _ptr(x: np.ndarray) -> ctypes.POINTER(ctypes.c_double):
    return x.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
