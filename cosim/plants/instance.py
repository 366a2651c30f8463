"""The instance layer: one FMU instance through FMPy's own class for its FMI version and interface (FMU2Model,
FMU2Slave, FMU3Model, FMU3Slave), the FMU log, and batches of values read or written with one call per type.

What differs between FMI 2.0 and 3.0 (instantiation, experiment setup, the event iteration, doStep's results,
the getter names) lives in `FMI2Instance` and `FMI3Instance`; the rest is FMPy's method of the same name.
"""
from __future__ import annotations

import abc
import contextlib
import ctypes
import weakref
from collections import deque
from functools import partial
from pathlib import Path
from typing import Callable, ClassVar, Mapping, NamedTuple, Sequence

import numpy as np
import fmpy.fmi2
import fmpy.fmi3
from fmpy import calloc, free, platform
from fmpy.fmi1 import FMICallException, printLogMessage
from fmpy.fmi2 import (FMU2Model, FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, fmi2LastSuccessfulTime, fmi2Terminated)
from fmpy.fmi3 import FMU3Model, FMU3Slave
from fmpy.logging import addLoggerProxy
from fmpy.model_description import ModelVariable
from fmpy.sundials import CVodeSolver

from cosim.errors import CosimError, FMUPlatformError, SimulationError
from cosim.plants.catalogue import FLOAT_TYPES, Catalogue, VariableInfo
from cosim.plants.cvode import free_solver
from cosim.plants.declared import Declared2Model, Declared2Slave, Declared3Model, Declared3Slave
from cosim.tempdirs import WorkDir

Logger = Callable[[str], None]
FMUStateHandle = ctypes.c_void_p  # fmi2FMUstate / fmi3FMUState as fmpy returns them
FMU = FMU2Model | FMU2Slave | FMU3Model | FMU3Slave

LOG_LENGTH = 20               # FMU log messages kept for error reports
MAX_CACHED_BATCHES = 256      # name tuples whose value references and buffers are kept (see ValueBatch)
_STATUS = ("OK", "WARNING", "DISCARD", "ERROR", "FATAL", "PENDING")
WARNING = 1                   # fmi2Warning = fmi3Warning: a status above it is a failed call


class FMULog:
    """Collects FMU log messages (the FMI 3 callback; FMI 2 through `_FMI2Logs`), keeps the last LOG_LENGTH, and
    passes each on to the user's logger and to any observer (`add_observer`; e.g. IsolatedPlant's worker)."""

    def __init__(self, user: Logger | None) -> None:
        self.user = user
        self.messages: deque[str] = deque(maxlen=LOG_LENGTH)
        self._observers: list[Logger] = []

    @property
    def logging_on(self) -> bool:
        """loggingOn for fmi*Instantiate: only when a user logger asked for every message."""
        return self.user is not None

    def add_observer(self, observer: Logger) -> None:
        """`observer` sees every later message, as one line, without turning the FMU's loggingOn on."""
        self._observers.append(observer)

    def add(self, status: int, category: bytes | None, message: bytes | None) -> None:
        """Keep one message (status, category, text), pass it to the user's logger and every observer."""
        label = _STATUS[status] if 0 <= status < len(_STATUS) else str(status)
        text = f"[{label}] {_decode(category)}: {_decode(message)}"
        self.messages.append(text)
        if self.user is not None:
            self.user(text)
        for observer in self._observers:
            observer(text)

    def fmi3(self, environment: object, status: int, category: bytes, message: bytes) -> None:
        """The FMI 3 logMessage callback: `add` the message (the instance environment is unused)."""
        self.add(status, category, message)

    def report(self) -> str:
        """The kept messages as a suffix for error messages ('' when the FMU logged nothing)."""
        return "; FMU log:\n  " + "\n  ".join(self.messages) if self.messages else ""


class _FMI2Logs:
    """The FMULog of each FMI 2 instance by the componentEnvironment given at instantiation. fmpy's logger proxy
    (which formats the variadic message in C) keeps ONE process-wide pointer to the last logger given to it, also
    used by fmpy's own default callbacks: so every FMI 2 instance gets the same logger, alive as long as the
    process, which passes each message to its instance's log (fmpy's printLogMessage for fmpy's instances)."""

    def __init__(self) -> None:
        self._logs: weakref.WeakValueDictionary[int, FMULog] = weakref.WeakValueDictionary()
        self._next = 0

    def key(self, log: FMULog) -> int:
        self._next += 1
        self._logs[self._next] = log
        return self._next

    def __call__(self, environment: int | None, instance_name: bytes, status: int, category: bytes,
                 message: bytes) -> None:
        log = self._logs.get(environment or 0)
        if log is None:
            printLogMessage(environment, instance_name, status, category, message)
        else:
            log.add(status, category, message)


_FMI2_LOGS = _FMI2Logs()
_FMI2_LOGGER = fmi2CallbackLoggerTYPE(_FMI2_LOGS)


class StepOutcome(NamedTuple):
    """What a completed (not refused) doStep reported: termination, early return, the last successful time."""

    terminate: bool
    early_return: bool
    last_time: float | None
    note: str = ""  # how the FMU said it, for the termination message


COMPLETED = StepOutcome(False, False, None)   # a doStep that completed, with no request: the common outcome


class Instance(abc.ABC):
    """One instantiated FMU: `fmu` is FMPy's object; subclasses hold what FMI 2.0 and 3.0 do differently."""

    accessors: ClassVar[Mapping[str, tuple[str, str]]]   # variable type -> (getter, setter) of fmpy's classes
    module: ClassVar[object]                              # fmpy.fmi2 or fmpy.fmi3 (ctypes types)
    prefix: ClassVar[str]                                 # "fmi2" or "fmi3"
    classes: ClassVar[dict[str, type]]                    # interface -> fmpy's class (cosim.plants.declared)

    def __init__(self, fmu: FMU) -> None:
        self.fmu = fmu

    @classmethod
    def open(cls, path: Path, guid: str, interface: str, identifier: str, unzipdir: Path, library: Path,
             instance_name: str, log: FMULog) -> Instance:
        """Load the binary and instantiate it with `log` as callback (loggingOn when the log has a user)."""
        try:  # fmpy raises plain Exception when the shared library cannot be loaded
            fmu = cls.classes[interface](guid=guid, unzipDirectory=str(unzipdir), modelIdentifier=identifier,
                                         instanceName=instance_name, libraryPath=str(library))
        except Exception as e:
            raise FMUPlatformError(f"{path}: the binary {library.name} does not load on {platform}: {e}") from e
        try:  # ... and plain Exception when fmi*Instantiate returns NULL
            cls._instantiate(fmu, log, log.logging_on)
        except Exception as e:
            if log.messages or log.logging_on or not cls._instantiated_logging(fmu, log):
                fmu.freeLibrary()
                raise SimulationError(f"{path}: instantiating {identifier} ({interface}) failed: {e}"
                                      f"{log.report()}") from e
        return cls(fmu)

    @classmethod
    def _instantiated_logging(cls, fmu: FMU, log: FMULog) -> bool:
        """fmi*Instantiate once more, with loggingOn: some FMUs say why they fail only so (a PythonFMU whose Python
        lacks a module it imports); True if it succeeded this time."""
        try:
            cls._instantiate(fmu, log, True)
        except Exception:
            return False
        return True

    @staticmethod
    @abc.abstractmethod
    def _instantiate(fmu: FMU, log: FMULog, logging_on: bool) -> None:
        """fmi*Instantiate on fmpy's object, with `log` as the callback and `logging_on` as loggingOn."""

    def setup_experiment(self, tolerance: float | None, start_time: float) -> None:
        """fmi2SetupExperiment; FMI 3.0 passes these to enter_initialization_mode instead."""

    @abc.abstractmethod
    def enter_initialization_mode(self, tolerance: float | None, start_time: float) -> None:
        """fmi*EnterInitializationMode (FMI 3.0 takes the tolerance and start time here)."""

    @abc.abstractmethod
    def update_discrete_states(self) -> tuple:
        """One step of the event iteration: (needed, terminate, _, _, nextEventTimeDefined, nextEventTime)."""

    derivatives_name: ClassVar[str]                        # the FMI function of the state derivatives

    def derivatives(self) -> Callable[..., None]:
        """The status-checked getter of the state derivatives, called as f(dx, nx) (`vector_call`)."""
        return self.vector(self.derivatives_name)

    def vector(self, function: str) -> Callable[..., None]:
        """fmi*`function`(instance, values, n) as f(values, n): get or set the continuous states, their
        nominals, the event indicators (`vector_call`)."""
        return vector_call(self.fmu, self.prefix + function)

    def set_time(self) -> Callable[[float], None]:
        """fmi*SetTime as f(time), prepared (`prepared_call`); FMPy's method when an fmiCallLogger listens."""
        fmu, name = self.fmu, self.prefix + "SetTime"
        if fmu.fmiCallLogger is not None:
            return fmu.setTime
        t = ctypes.c_double()
        call = prepared_call(raw_function(fmu, name), fmu.component, t)

        def set_time(time: float) -> None:
            t.value = time
            _check(call(), name)
        return set_time

    def completed_integrator_step(self) -> Callable[[], tuple[bool, bool]]:
        """fmi*CompletedIntegratorStep (noSetFMUStatePriorToCurrentPoint true) as f() -> (enterEventMode,
        terminateSimulation), prepared; FMPy's method when an fmiCallLogger listens."""
        fmu, name = self.fmu, self.prefix + "CompletedIntegratorStep"
        if fmu.fmiCallLogger is not None:
            return lambda: tuple(map(bool, fmu.completedIntegratorStep()))
        boolean = getattr(self.module, self.prefix + "Boolean")
        enter, terminate = (boolean * 1)(), (boolean * 1)()
        call = prepared_call(raw_function(fmu, name), fmu.component, True, enter, terminate)

        def completed() -> tuple[bool, bool]:
            _check(call(), name)
            return bool(enter[0]), bool(terminate[0])
        return completed

    @abc.abstractmethod
    def do_step(self, t: float, h: float) -> StepOutcome:
        """doStep from t over h; FMICallException when the FMU refuses the step."""

    @abc.abstractmethod
    def step_error(self, e: FMICallException, where: str, t: float) -> str:
        """The text of a refused doStep, as this FMI version's plant has always said it."""

    def batch(self, variables: Sequence[ModelVariable], infos: Sequence[VariableInfo],
              elements: Sequence[int | None]) -> ValueBatch:
        """A `ValueBatch` of these variables on this instance."""
        return ValueBatch(self, variables, infos, elements)


class FMI2Instance(Instance):
    """FMI 2.0 through fmpy's FMU2Model / FMU2Slave; its logger routed per instance by componentEnvironment."""

    accessors = {"Real": ("getReal", "setReal"), "Integer": ("getInteger", "setInteger"),
                 "Enumeration": ("getInteger", "setInteger"), "Boolean": ("getBoolean", "setBoolean")}
    module, prefix, derivatives_name = fmpy.fmi2, "fmi2", "GetDerivatives"
    classes = {"ModelExchange": Declared2Model, "CoSimulation": Declared2Slave}

    def __init__(self, fmu: FMU) -> None:
        super().__init__(fmu)
        self._t, self._h = ctypes.c_double(), ctypes.c_double()   # doStep's arguments, set before each call
        self._do_step = prepared_call(raw_function(fmu, "fmi2DoStep"), fmu.component, self._t, self._h,
                                      fmpy.fmi2.fmi2True) if isinstance(fmu, FMU2Slave) else None

    @staticmethod
    def _instantiate(fmu: FMU, log: FMULog, logging_on: bool) -> None:
        callbacks = fmi2CallbackFunctions()
        callbacks.logger = _FMI2_LOGGER
        callbacks.componentEnvironment = _FMI2_LOGS.key(log)
        callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        addLoggerProxy(ctypes.byref(callbacks))  # formats the variadic message in C, as fmpy does
        fmu.instantiate(callbacks=callbacks, loggingOn=logging_on)

    def setup_experiment(self, tolerance: float | None, start_time: float) -> None:
        """fmi2SetupExperiment with the tolerance and start time (no stop time)."""
        self.fmu.setupExperiment(tolerance=tolerance, startTime=start_time)

    def enter_initialization_mode(self, tolerance: float | None, start_time: float) -> None:
        """fmi2EnterInitializationMode (the experiment was set up before)."""
        self.fmu.enterInitializationMode()

    def update_discrete_states(self) -> tuple:
        """fmi2NewDiscreteStates: one step of the event iteration."""
        return self.fmu.newDiscreteStates()


    def do_step(self, t: float, h: float) -> StepOutcome:
        """An fmi2Discard with fmi2Terminated set is a termination at fmi2LastSuccessfulTime."""
        fmu = self.fmu
        if fmu.fmiCallLogger is None:  # else through fmpy's wrapper, which logs the call
            self._t.value, self._h.value = t, h
            status = self._do_step()
        else:
            try:
                status = fmu.fmi2DoStep(fmu.component, t, h, fmpy.fmi2.fmi2True)
            except FMICallException as e:
                status = e.status
        if status <= WARNING:
            return COMPLETED
        last_time = None
        with contextlib.suppress(FMICallException):  # the status query itself may be refused
            if status == fmpy.fmi2.fmi2Discard and fmu.getBooleanStatus(fmi2Terminated):
                last_time = fmu.getRealStatus(fmi2LastSuccessfulTime)
        if last_time is None:
            raise FMICallException(function="fmi2DoStep", status=status)
        return StepOutcome(True, False, last_time, " returned fmi2Discard with fmi2Terminated")

    def step_error(self, e: FMICallException, where: str, t: float) -> str:
        """The refused doStep as FMI 2 plants have always said it: 'WHERE failed: ERROR'."""
        return f"{where} failed: {e}"


class FMI3Instance(Instance):
    """FMI 3.0 through fmpy's FMU3Model / FMU3Slave (Co-Simulation without event mode or early return)."""

    accessors = {**{t: (f"get{t}", f"set{t}") for t in ("Float64", "Float32", "Int8", "UInt8", "Int16", "UInt16",
                                                         "Int32", "UInt32", "Int64", "UInt64", "Boolean")},
                 "Enumeration": ("getInt64", "setInt64")}
    module, prefix, derivatives_name = fmpy.fmi3, "fmi3", "GetContinuousStateDerivatives"
    classes = {"ModelExchange": Declared3Model, "CoSimulation": Declared3Slave}

    @staticmethod
    def _instantiate(fmu: FMU, log: FMULog, logging_on: bool) -> None:
        # FMU3Slave.instantiate takes the Co-Simulation options (no event mode, no early return) besides
        options = {"eventModeUsed": False, "earlyReturnAllowed": False} if isinstance(fmu, FMU3Slave) else {}
        fmu.instantiate(loggingOn=logging_on, logMessage=log.fmi3, **options)

    def enter_initialization_mode(self, tolerance: float | None, start_time: float) -> None:
        """fmi3EnterInitializationMode with the tolerance and start time."""
        self.fmu.enterInitializationMode(tolerance=tolerance, startTime=start_time)

    def update_discrete_states(self) -> tuple:
        """fmi3UpdateDiscreteStates: one step of the event iteration."""
        return self.fmu.updateDiscreteStates()


    def do_step(self, t: float, h: float) -> StepOutcome:
        """fmi3DoStep; an early return or a termination request comes back in the StepOutcome."""
        _, terminate, early_return, last_time = self.fmu.doStep(t, h)
        if not (terminate or early_return):
            return COMPLETED
        return StepOutcome(bool(terminate), bool(early_return), last_time if early_return else None)

    def step_error(self, e: FMICallException, where: str, t: float) -> str:
        """The refused doStep as FMI 3 plants have always said it: 'ERROR during WHERE at t=T'."""
        return f"{e} during {where} at t={t!r}"


def raw_function(fmu: FMU, name: str) -> Callable[..., int]:
    """The C function `name` of the FMU's library as FMPy loaded it (its ctypes argtypes and restype declared by
    FMPy), for the calls made at every communication step: the caller checks the returned status as FMPy's own
    wrapper does (above WARNING: FMICallException), without the wrapper's per-call lookups."""
    function = getattr(fmu.dll, name)
    if function.restype is not ctypes.c_int or function.argtypes is None:
        raise CosimError(f"{name}: FMPy did not declare this FMI function's C signature; cannot call it")
    return function


def prepared_call(function: Callable[..., int], *args: object) -> Callable[[], int]:
    """`function(*args)` as a call without arguments, for the FMI calls of every communication step: the arguments
    converted once to the C types FMPy declared for `function` (`raw_function`), and the C function called through
    a prototype of the same address that declares none, so ctypes converts nothing per call (0.35 against 0.8 us
    a call here). A pointer argument must be a ctypes array or pointer of its type; the caller keeps the objects
    passed alive and may change their contents (value buffers, a c_double time) between calls."""
    converted = []
    for declared, arg in zip(function.argtypes, args, strict=True):
        if issubclass(declared, ctypes._Pointer):
            if not (isinstance(arg, declared) or isinstance(arg, ctypes.Array) and arg._type_ is declared._type_):
                raise CosimError(f"prepared_call: argument {arg!r} does not match the declared {declared.__name__}")
            converted.append(arg)
        else:
            converted.append(arg if type(arg) is declared else declared(arg))
    address = ctypes.cast(function, ctypes.c_void_p).value
    return partial(ctypes.CFUNCTYPE(function.restype)(address), *converted)


def vector_call(fmu: FMU, name: str) -> Callable[..., None]:
    """The FMI function `name`(instance, values, n) as f(values, n) for the calls of every CVODE step and right-hand
    side: values a ctypes double pointer, n a count (passed as size_t), the instance converted once and no ctypes
    conversion of the rest (`prepared_call`); a status above WARNING raises FMICallException as FMPy's wrapper does.
    FMPy's method when an fmiCallLogger listens."""
    if fmu.fmiCallLogger is not None:
        method = getattr(fmu, name)
        return lambda values, n: method(fmu.component, values, n)
    function = raw_function(fmu, name)
    if not issubclass(function.argtypes[1], ctypes._Pointer) or function.argtypes[2] is not ctypes.c_size_t:
        raise CosimError(f"{name}: FMPy declares {function.argtypes}; expected (instance, double*, size_t)")
    call = partial(ctypes.CFUNCTYPE(ctypes.c_int)(ctypes.cast(function, ctypes.c_void_p).value),
                   ctypes.c_void_p(fmu.component))
    size_t = ctypes.c_size_t

    def vector(values: ctypes.POINTER(ctypes.c_double), n: int) -> None:
        _check(call(values, size_t(n)), name)
    return vector


def _check(status: int, name: str) -> None:
    """FMPy's status check of an FMI call: above WARNING, FMICallException."""
    if status > WARNING:
        raise FMICallException(function=name, status=status)


def instance_class(fmi_version: str) -> type[Instance]:
    """The instance layer of this FMI version (the model description was refused unless 2.0 or 3.x)."""
    return FMI2Instance if fmi_version.startswith("2.") else FMI3Instance


class ValueBatch:
    """A fixed tuple of variables grouped by FMI type, with the value-reference arrays and value buffers built
    once, so that reading or writing all of them is one raw `fmi2Get*`/`fmi3Get*` (or Set) call per type,
    without fmpy's per-call list <-> ctypes conversions. Array elements (FMI 3.0) share their array's value
    reference; the buffer holds whole arrays (a write must cover every element: `Catalogue.whole_arrays`).
    Holds fmpy's bound functions of one instance: it is kept in `Resources.batches`, which is emptied when the
    instance is freed.
    """

    __slots__ = ("names", "n", "discrete", "_calls", "_split", "_whole", "_lo", "_hi", "_integral", "_has_integral")
    # _whole: (prepared get, prepared set, ctypes buffer, its numpy view, get's name, set's name, fmpy's object)
    # when the batch is one Float64/Real call whose buffer holds exactly `names` in order (the common case), called
    # raw (prepared_call) unless an fmiCallLogger listens (fmpy's wrapper logs the call then)

    def __init__(self, instance: Instance, variables: Sequence[ModelVariable], infos: Sequence[VariableInfo],
                 elements: Sequence[int | None]) -> None:
        fmu, module, prefix = instance.fmu, instance.module, instance.prefix
        sized = prefix == "fmi3"  # fmi3Get*/Set* take the number of values after the buffer
        self.names = tuple(i.name for i in infos)
        self.n = len(variables)
        self.discrete = any(v.variability not in (None, "continuous") for v in variables)
        value_ref = getattr(module, f"{prefix}ValueReference")
        groups: dict[str, list[int]] = {}
        for i, v in enumerate(variables):
            groups.setdefault(instance.accessors[v.type][0], []).append(i)
        self._calls = []
        for getter, positions in groups.items():
            suffix = getter[3:]  # "getFloat64" -> "Float64", "getReal" -> "Real"
            ctype = getattr(module, prefix + suffix)
            offsets: dict[int, int] = {}  # value reference -> its first value in the buffer
            n_values = 0
            index = []                    # position in the buffer of each name of this group
            for i in positions:
                v = variables[i]
                if v.valueReference not in offsets:
                    offsets[v.valueReference] = n_values
                    n_values += _size(v)
                index.append(offsets[v.valueReference] + (elements[i] or 0))
            vrs, m = list(offsets), len(offsets)
            buffer = (ctype * n_values)()
            args = (fmu.component, (value_ref * m)(*vrs), m, buffer) + ((n_values,) if sized else ())
            where = slice(None) if positions == list(range(self.n)) else np.array(positions, dtype=np.intp)
            at = slice(None) if index == list(range(n_values)) else np.array(index, dtype=np.intp)
            self._calls.append((getattr(fmu, f"{prefix}Get{suffix}"), getattr(fmu, f"{prefix}Set{suffix}"), args,
                                np.ctypeslib.as_array(buffer) if n_values else np.empty(0), where, at))
        self._split = any(type(where) is not slice for *_, where, _ in self._calls)  # types interleaved
        self._whole = None
        if len(self._calls) == 1 and not self._split and type(self._calls[0][5]) is slice and \
                self._calls[0][3].dtype == np.float64:
            _, _, args, view, _, _ = self._calls[0]
            get, set_ = f"{prefix}Get{suffix}", f"{prefix}Set{suffix}"
            self._whole = (prepared_call(raw_function(fmu, get), *args), prepared_call(raw_function(fmu, set_), *args),
                           args[3], view, get, set_, fmu)
        self._lo = np.array([i.min for i in infos], dtype=float)
        self._hi = np.array([i.max for i in infos], dtype=float)
        self._integral = np.array([i.type not in FLOAT_TYPES for i in infos], dtype=bool)
        self._has_integral = bool(self._integral.any())

    def read(self) -> np.ndarray:
        """The current values as floats, in `names` order (FMICallException when the FMU refuses)."""
        whole = self._whole
        if whole is not None and whole[6].fmiCallLogger is None:
            status = whole[0]()
            if status > WARNING:
                raise FMICallException(function=whole[4], status=status)
            return whole[3].copy()
        out = np.empty(self.n)
        for get, _, args, view, where, at in self._calls:
            get(*args)
            out[where] = view[at]
        return out

    def read_list(self) -> list[float]:
        """`read` as a list of floats: in the common case (one Float64/Real call) straight from the C buffer,
        without an array in between (the outputs a system's component returns at every step)."""
        whole = self._whole
        if whole is not None and whole[6].fmiCallLogger is None:
            status = whole[0]()
            if status > WARNING:
                raise FMICallException(function=whole[4], status=status)
            return whole[2][:]
        return self.read().tolist()

    def write(self, x: np.ndarray | list[float]) -> None:
        """Set checked values given in `names` order (converted to each type's C representation)."""
        whole = self._whole
        if whole is not None and whole[6].fmiCallLogger is None:
            if type(x) is list:
                whole[2][:] = x
            else:
                whole[3][:] = x
            status = whole[1]()
            if status > WARNING:
                raise FMICallException(function=whole[5], status=status)
            return
        if self._split and type(x) is list:
            x = np.array(x, dtype=float)
        for _, set_, args, view, where, at in self._calls:
            view[at] = x[where]
            set_(*args)

    def check(self, values: Mapping[str, float]) -> np.ndarray | None:
        """The values (in `names` order) as floats when all are finite, in range and integral where they must
        be; None otherwise, for the caller's per-name check to say why."""
        try:
            x = np.fromiter(values.values(), dtype=float, count=self.n)
        except (TypeError, ValueError):
            return None
        ok = np.isfinite(x) & (x >= self._lo) & (x <= self._hi)
        if self._has_integral:
            ok &= ~self._integral | (x == np.round(x))
        return x if ok.all() else None


class Resources:
    """What an FMUPlant owns outside Python (instance, CVODE memory, FMU states, extracted files), for release.

    Kept apart from the plant so that its finalizer holds these and not the plant itself."""

    def __init__(self, workdir: WorkDir) -> None:
        self.workdir = workdir
        self.unzipdir = workdir.path
        self.instance: Instance | None = None
        self.solver: CVodeSolver | None = None
        self.fmu_states: dict[int, tuple[FMUStateHandle, float]] = {}  # id(handle) -> (handle, its time)
        self.callback_error: FMICallException | None = None  # an FMI error inside a CVODE callback
        self.batches: dict[tuple[str | None, tuple[str, ...]], ValueBatch] = {}  # (role, names) -> batch

    @property
    def fmu(self) -> FMU | None:
        """FMPy's object of the instance (None before instantiation and after release)."""
        return self.instance.fmu if self.instance is not None else None

    def instance_for_run(self, open_instance: Callable[[], Instance], used: bool) -> Instance:
        """The instance to initialize for a run. A used instance is reset (fmi*Reset), or opened anew where the
        FMU refuses its reset; an unused one is never reset (some exporters' reset is faulty): opened anew."""
        if self.instance is not None and used:
            try:
                self.instance.fmu.reset()
                return self.instance
            except FMICallException:
                pass
        self.free_instance()
        self.instance = open_instance()
        return self.instance

    def free_instance(self) -> None:
        """Free in dependency order (CVODE, batches, FMU states, the instance); an FMU that refuses terminate
        (e.g. after an error) is still freed."""
        if self.solver is not None:
            solver, self.solver = self.solver, None
            free_solver(solver)
        self.batches.clear()
        if self.instance is not None:
            fmu, self.instance = self.instance.fmu, None
            for state, _ in self.fmu_states.values():
                with contextlib.suppress(FMICallException):
                    fmu.freeFMUState(state)
            self.fmu_states.clear()
            with contextlib.suppress(FMICallException):
                fmu.terminate()
            fmu.freeInstance()

    def release(self) -> None:
        """Free the instance and remove the extracted files."""
        self.free_instance()
        self.workdir.remove()


class Values:
    """The variables of a plant's instance by name: a `ValueBatch` built once per tuple of names (and role),
    checked values, writes that complete FMI 3.0 arrays from the `held` values (the plant's, shared)."""

    def __init__(self, res: Resources, catalogue: Catalogue, held: Mapping[str, float]) -> None:
        self._res, self._catalogue, self._held = res, catalogue, held

    def batch(self, names: tuple[str, ...], role: str | None) -> ValueBatch:
        """The cached batch of `names`, built (and the names checked against `role`) on first use."""
        batches = self._res.batches
        batch = batches.get((role, names))
        if batch is None:
            catalogue = self._catalogue
            if role is not None:
                for name in names:
                    catalogue.role(name, role)
            instance = self._res.instance
            if instance is None:
                raise CosimError(f"{catalogue.name}: the plant is closed (FMUPlant.close() was called)")
            if len(batches) >= MAX_CACHED_BATCHES:
                batches.clear()
            batch = batches[(role, names)] = instance.batch(
                [catalogue.model_variables[n] for n in names], [catalogue.variables[n] for n in names],
                [catalogue.element.get(n, (n, None))[1] for n in names])
        return batch

    def unchanged(self, values: Mapping[str, float]) -> bool:
        """True when every value equals the one held (held values were checked when they were set)."""
        held = self._held
        try:
            return all(held[n] == v for n, v in values.items())
        except (KeyError, TypeError, ValueError):  # not held yet, or not comparable (e.g. an array)
            return False

    def checked(self, batch: ValueBatch, values: Mapping[str, float]) -> np.ndarray:
        """The values as a float array in `batch` order, checked; the per-name check explains any refusal."""
        x = batch.check(values)
        if x is None:
            x = np.array([self._catalogue.check_value(n, v) for n, v in values.items()], dtype=float)
        return x

    def whole_arrays(self, values: Mapping[str, float]) -> Mapping[str, float]:
        """`values` with every FMI 3.0 array they touch complete, from held or start values."""
        return self._catalogue.whole_arrays(values, self._held)

    def write(self, values: Mapping[str, float]) -> None:
        """Set checked values (any mix of names, array elements completed to whole arrays) with one raw fmi*Set
        call per type."""
        values = self.whole_arrays(values)
        if values:
            self.batch(tuple(values), None).write(np.fromiter(values.values(), dtype=float, count=len(values)))


def _size(v: ModelVariable) -> int:
    """Number of values of a variable (1 for a scalar; the product of its dimensions for an FMI 3.0 array)."""
    return int(np.prod(v.shape)) if v.shape else 1


def _decode(b: bytes | None) -> str:
    return b.decode("utf-8", errors="replace") if b else ""
