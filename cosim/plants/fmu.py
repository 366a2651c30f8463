"""`FMUPlant`: any FMI 2.0 or 3.0 FMU (Model Exchange or Co-Simulation) as a `Plant`, driven by FMPy's classes.

Model Exchange FMUs are integrated with FMPy's CVODE (`fmpy.sundials.CVodeSolver`) with time, state and step
events; Co-Simulation FMUs are advanced with `doStep`. The file itself is checked before anything is
extracted (`cosim.plants.archive`).
"""
from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import math
import os
import weakref
from collections import deque
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Callable, Iterator, Literal, Mapping, Sequence

import numpy as np
import fmpy.fmi2
import fmpy.fmi3
from fmpy import calloc, free, platform
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Model, FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, fmi2LastSuccessfulTime, fmi2Terminated)
from fmpy.fmi3 import FMU3Model, FMU3Slave
from fmpy.logging import addLoggerProxy
from fmpy.model_description import InterfaceType, ModelDescription, ModelVariable
from fmpy.simulation import settable_in_initialization_mode, settable_in_instantiated
from fmpy.sundials import CVodeSolver
from fmpy.sundials.cvode import CVodeFree
from fmpy.sundials.libraries import sundials_core, sundials_cvode
from fmpy.sundials.sundials_nvector import N_Vector
from fmpy.util import sha256_checksum

from cosim.errors import (CosimError, FMUFileError, FMUPlatformError, OptionError, SimulationError,
                          TerminationRequested, ValueRangeError, VariableError)
from cosim.plants.archive import (ArchiveLimits, check_archive, ensure_binary, extract_entries, needed_at_run_time, platforms,
                                  read_description)
from cosim.tempdirs import WorkDir
from cosim.variables import suggest

Interface = Literal["auto", "ModelExchange", "CoSimulation"]
Logger = Callable[[str], None]
FMUStateHandle = ctypes.c_void_p  # fmi2FMUstate / fmi3FMUState as fmpy returns them

MAX_NUM_STEPS = 100_000       # CVODE internal steps per communication interval (fmpy's default is 500)
LOG_LENGTH = 20               # FMU log messages kept for error reports
_STATUS = ("OK", "WARNING", "DISCARD", "ERROR", "FATAL", "PENDING")

# fmpy.sundials declares CVodeSVtolerances only; a scalar absolute tolerance needs CVodeSStolerances.
_CVodeSStolerances = sundials_cvode.CVodeSStolerances
_CVodeSStolerances.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double]
_CVodeSStolerances.restype = ctypes.c_int
# ... and its CVodeSolver.__del__ frees only the CVODE memory, leaking the dense matrix (nx^2 doubles: 0.5 MB for
# 246 states), the linear solver, two vectors and the SUNContext of every solver; _free_solver frees them.
_SUNLinSolFree = sundials_core.SUNLinSolFree
_SUNLinSolFree.argtypes, _SUNLinSolFree.restype = [ctypes.c_void_p], ctypes.c_int
_SUNMatDestroy = sundials_core.SUNMatDestroy
_SUNMatDestroy.argtypes, _SUNMatDestroy.restype = [ctypes.c_void_p], None
_N_VDestroy = sundials_core.N_VDestroy
_N_VDestroy.argtypes, _N_VDestroy.restype = [N_Vector], None
_SUNContext_Free = sundials_core.SUNContext_Free
_SUNContext_Free.argtypes, _SUNContext_Free.restype = [ctypes.POINTER(ctypes.c_void_p)], ctypes.c_int

# (getter, setter) method names of fmpy's FMU classes by variable type (FMI3 enumerations are Int64).
_ACCESSORS_FMI2 = {"Real": ("getReal", "setReal"), "Integer": ("getInteger", "setInteger"),
                   "Enumeration": ("getInteger", "setInteger"), "Boolean": ("getBoolean", "setBoolean")}
_ACCESSORS_FMI3 = {t: (f"get{t}", f"set{t}") for t in ("Float64", "Float32", "Int8", "UInt8", "Int16", "UInt16",
                                                      "Int32", "UInt32", "Int64", "UInt64", "Boolean")}
_ACCESSORS_FMI3["Enumeration"] = ("getInt64", "setInt64")
_FLOAT_TYPES = {"Real", "Float64", "Float32"}
MAX_CACHED_BATCHES = 256      # name tuples whose value references and buffers are kept (see _Batch)


@dataclass(frozen=True)
class VariableInfo:
    """One model variable as the model description declares it (FMI names), for `cosim info` and checks.

    `start` is the XML literal (None when the FMU declares none); `min`/`max` are -inf/inf when undeclared.
    """

    name: str
    type: str
    causality: str
    variability: str
    initial: str | None
    start: str | None
    unit: str
    min: float
    max: float
    description: str
    shape: tuple[int, ...]

    @property
    def numeric(self) -> bool:
        """Scalar and of a type `FMUPlant` exchanges as float (Real/Float*/Int*/Enumeration/Boolean)."""
        return not self.shape and (self.type in _ACCESSORS_FMI2 or self.type in _ACCESSORS_FMI3)


CAUSALITIES = ("input", "output", "parameter", "calculatedParameter", "structuralParameter", "local",
               "independent")


def describe(path: str | os.PathLike, *, everything: bool = False, causalities: Sequence[str] = ()) -> str:
    """FMI version, interfaces, platforms and the variables table of an FMU, as text for `cosim info`.

    The table lists the interface by default (inputs, outputs, parameters and the continuous states, marked in
    their description), every variable with `everything`, or those of the given `causalities`. Reads only the
    model description (after the same archive checks as `FMUPlant`); nothing is extracted.
    """
    path = Path(path)
    unknown = [c for c in causalities if c not in CAUSALITIES]
    if unknown:
        raise OptionError(f"unknown causality {unknown[0]!r}{suggest(unknown[0], CAUSALITIES)}; valid: "
                          f"{', '.join(CAUSALITIES)}")
    names = check_archive(path)
    md = read_description(path)
    lines = [f"{path.name}: {md.modelName} (FMI {md.fmiVersion}, {md.generationTool or 'unknown tool'})"]
    if md.description:
        lines.append(f"  {md.description}")
    for kind in ("ModelExchange", "CoSimulation"):
        itf = _interface_of(md, kind)
        if itf is not None:
            lines.append(f"  {kind}: modelIdentifier={itf.modelIdentifier} "
                         f"canGetAndSetFMUstate={itf.canGetAndSetFMUstate}")
    lines.append(f"  platforms: {', '.join(platforms(names)) or 'none'}")
    lines.append(f"  continuous states: {md.numberOfContinuousStates}, "
                 f"event indicators: {md.numberOfEventIndicators}")
    if md.defaultExperiment is not None:
        de = md.defaultExperiment
        lines.append(f"  default experiment: start={de.startTime} stop={de.stopTime} tolerance={de.tolerance} "
                     f"stepSize={de.stepSize}")
    states = {unknown.variable.derivative.name for unknown in md.derivatives}
    infos = list(_variable_infos(md).values())
    if causalities:
        shown = [v for v in infos if v.causality in causalities]
    elif everything:
        shown = infos
    else:
        shown = [v for v in infos if v.name in states or v.causality in ("input", "output", "parameter",
                                                                          "structuralParameter")]
    header = ("name", "causality", "variability", "type", "start", "unit", "description")
    rows = [(v.name, v.causality, v.variability, v.type + (str(list(v.shape)) if v.shape else ""),
             v.start if v.start is not None else "", v.unit,
             f"{v.description} (continuous state)".lstrip() if v.name in states else v.description) for v in shown]
    widths = [max(len(r[i]) for r in (header, *rows)) for i in range(len(header) - 1)]
    for row in (header, *rows):
        lines.append("  " + "  ".join(c.ljust(w) for c, w in zip(row, widths)) + "  " + row[-1])
    if len(shown) < len(infos):
        lines.append(f"  ({len(shown)} of {len(infos)} variables; --all lists every one)")
    return "\n".join(line.rstrip() for line in lines)


class FMUPlant:
    """A `Plant` backed by an FMU file: variables by name, inputs held between `advance` calls (ZOH).

    Model Exchange: CVODE (BDF, dense LU) at `rtol`/`atol` with event handling, re-initialized after every
    input, parameter or state change and never otherwise. Co-Simulation: one `doStep` per `advance`.
    """

    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    parameter_names: tuple[str, ...]
    fixed_parameter_names: tuple[str, ...]
    state_names: tuple[str, ...]
    time: float

    def __init__(self, path: str | os.PathLike, *, interface: Interface = "auto", rtol: float = 1e-8,
                 atol: float = 1e-10, start_values: Mapping[str, float] | None = None,
                 instance_name: str = "plant", max_step: float | None = None,
                 logger: Logger | None = None, archive_limits: ArchiveLimits | None = None) -> None:
        """Open, check, extract and initialize the FMU at `path` (time 0, `start_values` applied).

        interface: "auto" takes ModelExchange when the FMU offers it (integrated here with CVODE at
            rtol/atol, events included), else CoSimulation. rtol/atol: CVODE tolerances (atol in the states'
            units; rtol is also the FMI2/FMI3 CS `tolerance`). max_step: CVODE's largest internal step in the
            model's time unit (None: unbounded). logger: receives every FMU log message as one line; when
            given the FMU is instantiated with loggingOn. The last 20 messages are kept in `log` regardless.
        archive_limits: what the archive may unpack to (default: ArchiveLimits.from_env(), see
            cosim.plants.archive); a trusted large FMU may need higher ones.
        """
        if interface not in ("auto", "ModelExchange", "CoSimulation"):
            raise OptionError(f"interface={interface!r}; valid: 'auto', 'ModelExchange', 'CoSimulation'")
        for name, value in (("rtol", rtol), ("atol", atol)):
            if not (math.isfinite(value) and value > 0):
                raise OptionError(f"{name}={value!r}; it must be a positive finite float")
        if max_step is not None and not max_step > 0:
            raise OptionError(f"max_step={max_step!r}; it must be positive or None")
        self.path = Path(path)
        names = check_archive(self.path, archive_limits)
        self.model_description: ModelDescription = read_description(self.path)
        md = self.model_description
        self.fmi_version: str = md.fmiVersion
        self.interface: str = _choose_interface(self.path, md, interface)
        self.rtol, self.atol, self.max_step = float(rtol), float(atol), max_step
        self.instance_name = instance_name
        self._mv: dict[str, ModelVariable] = {v.name: v for v in md.modelVariables}
        # FMI 3.0 arrays are exchanged element by element, as y[1], y[2], ... (row-major, A[1,2] for matrices)
        self._element: dict[str, tuple[str, int]] = {}    # element name -> (array name, row-major index)
        self._arrays: dict[str, tuple[str, ...]] = {}     # array name -> its element names
        infos: dict[str, VariableInfo] = {}
        for name, info in _variable_infos(md).items():
            infos[name] = info
            elements = _elements(info) if info.shape else {}
            if elements:
                self._arrays[name] = tuple(elements)
                for i, (element, element_info) in enumerate(elements.items()):
                    infos[element], self._element[element] = element_info, (name, i)
                    self._mv[element] = self._mv[name]
        self.variables: Mapping[str, VariableInfo] = infos
        numeric = [v for v in self.variables.values() if v.numeric]
        self.input_names = tuple(v.name for v in numeric if v.causality == "input")
        self.output_names = tuple(v.name for v in numeric if v.causality == "output")
        self.parameter_names = tuple(v.name for v in numeric
                                     if v.causality == "parameter" and v.variability == "tunable")
        self.fixed_parameter_names = tuple(v.name for v in numeric
                                           if v.causality == "parameter" and v.variability == "fixed")
        self._me = self.interface == "ModelExchange"
        self._fmi3 = not self.fmi_version.startswith("2.")
        self._accessors = _ACCESSORS_FMI3 if self._fmi3 else _ACCESSORS_FMI2
        self.state_names = _state_names(md) if self._me else ()
        self._nx = md.numberOfContinuousStates if self._me else 0
        self._log = _LogBuffer(logger)
        self._default_start = self._checked_start_values(start_values or {})
        self._output_index: dict[tuple[str, ...], np.ndarray] = {}  # names -> positions in output_names
        self._y: np.ndarray | None = None      # all outputs as last read; None once anything may have changed
        self._needs_step = self._me and bool(md.modelExchange.needsCompletedIntegratorStep)
        self._held: dict[str, float] = {}      # last values set of inputs and parameters, to skip repeats
        self._inputs_set: dict[str, float] | None = None  # the last values set_inputs accepted (all held)
        self.events: list[tuple[float, str]] = []  # ME events met while integrating: (time, "state"|"time"|"step")
        self.terminated: TerminationRequested | None = None  # set once the FMU asks to end the simulation
        self.time = 0.0
        self._next_event_time: float | None = None
        self._needs_reinit = False
        self._x = np.zeros(self._nx)

        workdir = WorkDir(prefix=f"fmu-{self.path.stem}-")  # removed on close, or after a crash by the next
        unzipdir = workdir.path
        self._res = _Resources(workdir)
        self._finalizer = weakref.finalize(self, self._res.release)
        try:
            extract_entries(self.path, unzipdir, needed_at_run_time)  # sources/ only if they must be built
            self._library = ensure_binary(self.path, md, self._identifier, unzipdir, names)
            self.reset()
        except BaseException:
            self.close()
            raise

    # -- public API --------------------------------------------------------------------------------------

    @property
    def log(self) -> tuple[str, ...]:
        """The last FMU log messages ("[STATUS] category: message"), oldest first."""
        return tuple(self._log.messages)

    @cached_property
    def units(self) -> dict[str, str]:
        """Unit of each input, output, parameter and state that declares one (and of `time`), for figures."""
        declared = variable_units(self.model_description)
        names = (*self.input_names, *self.output_names, *self.parameter_names, *self.state_names, "time")
        return {n: declared[n] for n in names if n in declared}

    @cached_property
    def sha256(self) -> str:
        """sha256 of the .fmu file, for result manifests."""
        return sha256_checksum(self.path)

    def reset(self, start_values: Mapping[str, float] | None = None, start_time: float = 0.0) -> None:
        """Return to the initial state at `start_time` with the constructor's start values updated by these.

        Reuses one instance (fmi*Reset) rather than re-instantiating (FMPy #343/#608); held inputs are dropped.
        """
        values = {**self._default_start, **self._checked_start_values(start_values or {})}
        self._held.clear()
        self._inputs_set = None
        self._y = None
        self.events.clear()
        self.terminated = None
        self._next_event_time = None
        self.time = float(start_time)
        with self._failure("initialization"):
            fmu = self._res.fmu
            if fmu is None:
                fmu = self._res.fmu = self._instantiate()
            else:
                fmu.reset()
            tolerance = None if self._me else self.rtol
            if not self._fmi3:
                fmu.setupExperiment(tolerance=tolerance, startTime=self.time)
            late = {n: v for n, v in values.items() if not settable_in_instantiated(self._mv[n])}
            self._write({n: v for n, v in values.items() if n not in late})
            if self._fmi3:
                fmu.enterInitializationMode(tolerance=tolerance, startTime=self.time)
            else:
                fmu.enterInitializationMode()
            self._write(late)
            fmu.exitInitializationMode()
            if self._me:
                try:
                    self._update_discrete_states()
                except TerminationRequested as e:  # as fmpy: there is no step to keep, so it is a failure
                    raise SimulationError(f"{e} (during initialization)") from None
                fmu.enterContinuousTimeMode()
        self._held.update((n, v) for n, v in values.items() if self._mv[n].causality in ("input", "parameter"))
        if self._me:
            if self._res.solver is None:
                with self._failure(f"creating the CVODE solver for the {self._nx} continuous states the model "
                                   f"description declares"):
                    self._res.solver = self._new_solver()
            else:
                self._res.solver.reset(self.time)
            self._needs_reinit = False

    def set_inputs(self, values: Mapping[str, float]) -> None:
        """Set inputs by name; they are held (ZOH) until changed. Unchanged values cost nothing.

        Names are checked once per distinct tuple of names; values are checked (finite, declared min/max,
        integral for integer types) whenever one of them differs from the held value.
        """
        if self.terminated is not None:
            raise self.terminated
        with contextlib.suppress(ValueError):  # arrays among the values do not compare as one bool
            if values == self._inputs_set:  # the values of the last accepted call, still held
                return
        values = self._whole_arrays(values)
        batch = self._batch(tuple(values), "input")
        if self._unchanged(values):
            self._inputs_set = dict(values)
            return
        x = self._checked_values(batch, values)
        checked = dict(zip(batch.names, x.tolist()))
        changed = {n: v for n, v in checked.items() if self._held.get(n) != v}
        if not changed:
            self._inputs_set = dict(values)
            return
        with self._failure("setting inputs " + ", ".join(changed)):
            if not batch.discrete:  # one raw fmi*Set per type; rewriting the unchanged ones is harmless
                batch.write(x)
            elif self._me and any(self._mv[n].variability != "continuous" for n in changed):
                self._event_update(lambda: self._write(changed))  # FMI: discrete inputs change in Event Mode
            else:
                self._write(changed)
        self._held.update(checked)
        self._inputs_set = dict(values)
        self._y = None
        self._needs_reinit = True

    def set_parameters(self, values: Mapping[str, float]) -> None:
        """Change tunable parameters by name between communication points (ME: through Event Mode)."""
        if self.terminated is not None:
            raise self.terminated
        values = self._whole_arrays(values)
        batch = self._batch(tuple(values), "parameter")
        if self._unchanged(values):
            return
        x = self._checked_values(batch, values)
        changed = {n: v for n, v in zip(batch.names, x.tolist()) if self._held.get(n) != v}
        if not changed:
            return
        with self._failure("setting parameters " + ", ".join(changed)):
            if self._me:
                self._event_update(lambda: self._write(changed))
            else:
                self._write(changed)
        self._held.update(changed)
        self._y = None
        self._needs_reinit = True

    def advance(self, t_next: float) -> None:
        """Integrate (ME) or doStep (CS) from `self.time` to exactly `t_next`; then check the outputs.

        When the FMU asks to terminate, the step that reached `t_next` is kept (its outputs read as the FMU
        left them) and the next `advance` raises TerminationRequested; a request before `t_next` raises at once.
        """
        t_next = float(t_next)
        if not t_next >= self.time:
            raise ValueRangeError(f"advance(t_next={t_next!r}) of {self.path.name}: t_next must not be before "
                                  f"the plant time {self.time!r}")
        if self.terminated is not None:
            raise self.terminated
        if t_next == self.time:
            return
        self._y = None
        if self._me:
            self._integrate(t_next)
        else:
            self._do_step(t_next)
        if self.terminated is not None and self.terminated.time < t_next:
            self.time = self.terminated.time
            raise self.terminated
        self.time = t_next
        self._check_outputs()

    def advance_sampled(self, times: np.ndarray, outputs: np.ndarray) -> None:
        """`advance` to each of `times` in turn, writing all outputs after each into the rows of `outputs`.

        The master's open-loop path (cosim.master.OpenLoop): a run of equal inputs in one call. On an error or a
        termination request it raises as `advance`, with the number of rows filled as the error's `samples_done`.
        """
        advance = self.advance
        for i, t in enumerate(np.asarray(times, dtype=float).tolist()):
            try:
                advance(t)
            except BaseException as e:
                e.samples_done = i
                raise
            outputs[i] = self._y

    def get_outputs(self, names: Sequence[str] | None = None) -> np.ndarray:
        """Outputs by name (all `output_names` when None), as a float array in that order.

        The outputs read after `advance` (to check them) are kept until an input, parameter or state changes,
        so reading them again, in full or by name, does not call the FMU.
        """
        if names is None:
            y = self._y
            if y is None:
                y = self._y = self._read(self.output_names)
            return y.copy()
        key = names if type(names) is tuple else tuple(names)
        index = self._output_index.get(key)
        if index is None:
            for name in key:
                self._role(name, "output")
            index = self._output_index[key] = np.array([self.output_names.index(n) for n in key], dtype=np.intp)
        if self._y is not None:
            return self._y[index]
        return self._read(key)

    def get_state(self) -> np.ndarray | FMUStateHandle:
        """ME: the continuous states ordered as `state_names`. CS: an FMU state handle (canGetAndSetFMUstate).

        CS handles are freed by `close()`; pass one back to `set_state` to roll the FMU back.
        """
        if self._me:
            with self._failure("getContinuousStates"):
                self._res.fmu.getContinuousStates(_ptr(self._x), self._nx)
            return self._x.copy()
        self._require_fmu_state()
        with self._failure("getFMUState"):
            handle = self._res.fmu.getFMUState()
        self._res.fmu_states[id(handle)] = (handle, self.time)
        return handle

    def set_state(self, x: np.ndarray | FMUStateHandle) -> None:
        """ME: overwrite the continuous states (CVODE is re-initialized). CS: roll back to a `get_state` handle.

        A CS rollback also restores the time at which the handle was taken.
        """
        if not self._me:
            self._require_fmu_state()
            handle, saved_time = self._res.fmu_states.get(id(x), (None, None))
            if handle is not x:
                raise CosimError(f"set_state of Co-Simulation FMU {self.path.name} takes a handle that this "
                                 f"plant's get_state returned (got {type(x).__name__})")
            self._y = None
            with self._failure("setFMUState"):
                self._res.fmu.setFMUState(x)
            self.time = saved_time
            self._held.clear()  # the restored state carries its own inputs and parameters
            self._inputs_set = None
            return
        x = np.array(x, dtype=float).reshape(-1)
        if x.shape != (self._nx,):
            raise ValueRangeError(f"set_state of {self.path.name}: expected {self._nx} values "
                                  f"{self.state_names}, got shape {x.shape}")
        for name, value in zip(self.state_names, x):
            self._check_value(name, value)
        self._y = None
        self._x[:] = x
        with self._failure("setContinuousStates"):
            self._res.fmu.setContinuousStates(_ptr(self._x), self._nx)
        self._needs_reinit = True

    def add_to_state(self, w: np.ndarray) -> None:
        """Additive state disturbance x += w (ME only), ordered as `state_names`; CVODE is re-initialized."""
        if not self._me:
            raise CosimError(f"add_to_state needs a Model Exchange FMU; {self.path.name} runs as Co-Simulation, "
                             f"whose states are internal (disturb its inputs or parameters instead)")
        self.set_state(self.get_state() + np.asarray(w, dtype=float).reshape(-1))

    def close(self) -> None:
        """Free FMU states, terminate and free the instance, and remove the extracted files (idempotent)."""
        self._y = None
        self._finalizer()

    def __enter__(self) -> FMUPlant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return (f"FMUPlant({str(self.path)!r}, interface={self.interface!r}, fmi_version={self.fmi_version!r}, "
                f"time={self.time!r})")

    # -- FMI plumbing ------------------------------------------------------------------------------------

    @property
    def _identifier(self) -> str:
        return _interface_of(self.model_description, self.interface).modelIdentifier

    def _instantiate(self) -> FMU2Model | FMU2Slave | FMU3Model | FMU3Slave:
        """Load the binary and instantiate it with our log callback (loggingOn when a logger was given)."""
        md = self.model_description
        cls = {(False, True): FMU2Model, (False, False): FMU2Slave,
               (True, True): FMU3Model, (True, False): FMU3Slave}[(self._fmi3, self._me)]
        try:  # fmpy raises plain Exception when the shared library cannot be loaded
            fmu = cls(guid=md.guid, unzipDirectory=str(self._res.unzipdir), modelIdentifier=self._identifier,
                      instanceName=self.instance_name, libraryPath=str(self._library))
        except Exception as e:
            raise FMUPlatformError(f"{self.path}: the binary {self._library.name} does not load on {platform}: "
                                   f"{e}") from e
        logging_on = self._log.user is not None
        try:  # ... and plain Exception when fmi*Instantiate returns NULL
            if not self._fmi3:
                callbacks = fmi2CallbackFunctions()
                callbacks.logger = fmi2CallbackLoggerTYPE(self._log.fmi2)
                callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
                callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
                addLoggerProxy(ctypes.byref(callbacks))  # formats the variadic message in C, as fmpy does
                fmu.instantiate(callbacks=callbacks, loggingOn=logging_on)
            elif self._me:
                fmu.instantiate(loggingOn=logging_on, logMessage=self._log.fmi3)
            else:
                fmu.instantiate(loggingOn=logging_on, eventModeUsed=False, earlyReturnAllowed=False,
                                logMessage=self._log.fmi3)
        except Exception as e:
            fmu.freeLibrary()
            raise SimulationError(f"{self.path}: instantiating {self._identifier} ({self.interface}) failed: {e}"
                                  f"{self._log.report()}") from e
        return fmu

    def _new_solver(self) -> CVodeSolver:
        """fmpy's CVodeSolver on this instance, with a real absolute tolerance and a large step budget."""
        res = self._res  # not self: the solver lives in _res, which the finalizer holds
        fmu = res.fmu
        # fmpy's own function (status checked), called without its getDerivatives wrapper: this runs per RHS
        get_dx, instance = (fmu.fmi3GetContinuousStateDerivatives if self._fmi3 else fmu.fmi2GetDerivatives,
                            fmu.component)

        def derivatives(dx: ctypes.POINTER(ctypes.c_double), nx: int) -> None:
            try:
                get_dx(instance, dx, nx)
            except FMICallException as e:  # raising inside a ctypes callback would be ignored: fail CVODE
                res.callback_error = e
                np.ctypeslib.as_array(dx, (nx,))[:] = np.nan

        solver = CVodeSolver.__new__(CVodeSolver)
        solver.cvode_mem = None  # fmpy's __del__ reads it: set before __init__ can fail (an FMI error in it)
        solver.__init__(nx=self._nx, nz=self.model_description.numberOfEventIndicators,
                        get_x=fmu.getContinuousStates, set_x=fmu.setContinuousStates, get_dx=derivatives,
                        get_z=fmu.getEventIndicators, get_nominals=fmu.getNominalsOfContinuousStates,
                        set_time=fmu.setTime, input=_HeldInputs(), startTime=self.time,
                        maxStep=self.max_step if self.max_step is not None else math.inf,
                        relativeTolerance=self.rtol, maxNumSteps=MAX_NUM_STEPS)
        if _CVodeSStolerances(solver.cvode_mem, self.rtol, self.atol) != 0:
            raise SimulationError(f"CVodeSStolerances(rtol={self.rtol}, atol={self.atol}) failed")
        return solver

    def _integrate(self, t_next: float) -> None:
        """CVODE to t_next, stopping at time events and handling state and step events on the way."""
        fmu, solver = self._res.fmu, self._res.solver
        t = self.time
        needs_step = self._needs_step
        if self._needs_reinit:
            solver.reset(t)
            self._needs_reinit = False
        while t < t_next:
            t_event = self._next_event_time
            time_event = t_event is not None and t < t_event <= t_next
            t_stop = t_event if time_event else t_next
            self._res.callback_error = None
            try:
                state_event, _, t = solver.step(t, t_stop)
            except RuntimeError as e:
                self._needs_reinit = True
                detail = str(e)
                if solver.error_info is not None:  # (code, function, file, message) from fmpy's handler
                    code, function, _, message = solver.error_info
                    detail = f"{function} (code {code}): {message}"
                cause = f" ({self._res.callback_error})" if self._res.callback_error else ""
                raise SimulationError(f"{self.path.name}: CVODE failed advancing from t={self.time!r} to "
                                      f"t={t_next!r}: {detail}{cause}{self._log.report()}") from e
            time_event = time_event and t == t_stop
            try:  # not self._failure(...): this runs at every communication step
                fmu.setTime(t)
                step_event = terminate = False
                if needs_step:
                    step_event, terminate = fmu.completedIntegratorStep()
                if terminate:
                    self._terminate(t, "completedIntegratorStep")
                    return
                if state_event or time_event or step_event:
                    self.time = t
                    self.events.append((t, "state" if state_event else "time" if time_event else "step"))
                    before = self._read(self.output_names) if t == t_next else None
                    try:
                        self._event_update(None)
                    except TerminationRequested as e:  # the outputs at t_next stay those before the event
                        self.terminated, self._y = e, before
                        return
                    solver.reset(t)
            except FMICallException as e:
                raise self._fmi_error(e, f"the step to t={t!r}") from e

    def _terminate(self, t: float, where: str) -> None:
        """Record the FMU's request to end the simulation at t (raised by `advance`)."""
        self.terminated = TerminationRequested(f"{self.path.name} requested termination at t={t!r} ({where})"
                                               f"{self._log.report()}", t)

    def _event_update(self, action: Callable[[], None] | None) -> None:
        """Enter Event Mode, apply `action` (inputs/parameters), iterate discrete states, back to continuous."""
        fmu = self._res.fmu
        fmu.enterEventMode()
        if action is not None:
            action()
        self._update_discrete_states()
        fmu.enterContinuousTimeMode()

    def _update_discrete_states(self) -> None:
        """The event iteration (newDiscreteStates / updateDiscreteStates until converged); records nextEventTime."""
        update = self._res.fmu.updateDiscreteStates if self._fmi3 else self._res.fmu.newDiscreteStates
        while True:
            needed, terminate, _, _, next_defined, next_time = update()
            if terminate:
                self._terminate(self.time, "event update")
                raise self.terminated
            if not needed:
                break
        self._next_event_time = float(next_time) if next_defined else None

    def _do_step(self, t_next: float) -> None:
        """One doStep over [time, t_next]; a refusal, early return or termination is a SimulationError."""
        fmu, h = self._res.fmu, t_next - self.time
        where = f"doStep(t={self.time!r}, h={h!r})"
        if self._fmi3:
            with self._failure(where):
                _, terminate, early_return, last_time = fmu.doStep(self.time, h)
            if early_return:
                raise SimulationError(f"{self.path.name}: {where} returned early (not allowed: "
                                      f"earlyReturnAllowed=false) at t={last_time!r}{self._log.report()}")
            if terminate:  # the step is complete (no early return): it ends at t_next
                self._terminate(t_next, where)
            return
        try:
            fmu.doStep(self.time, h)
        except FMICallException as e:
            last_time = None
            with contextlib.suppress(FMICallException):  # the status query itself may be refused
                if e.status == fmpy.fmi2.fmi2Discard and fmu.getBooleanStatus(fmi2Terminated):
                    last_time = fmu.getRealStatus(fmi2LastSuccessfulTime)
            if last_time is None:
                raise SimulationError(f"{self.path.name}: {where} failed: {e}{self._log.report()}") from e
            self._terminate(t_next if math.isclose(last_time, t_next) else last_time,
                            f"{where} returned fmi2Discard with fmi2Terminated")

    def _check_outputs(self) -> None:
        """Read all outputs after a step (kept for `get_outputs`); NaN/inf in any is a SimulationError naming them."""
        y = self._y
        if y is None:
            try:
                y = self._batch(self.output_names, None).read()
            except FMICallException as e:
                raise self._fmi_error(e, "reading outputs") from e
        if not math.isfinite(sum(y.tolist())) and not np.isfinite(y).all():  # a finite sum is the fast case
            bad = [f"{n}={v}" for n, v in zip(self.output_names, y.tolist()) if not math.isfinite(v)]
            raise SimulationError(f"{self.path.name}: non-finite output(s) {', '.join(bad)} at t={self.time!r}"
                                  f"{self._log.report()}")
        self._y = y

    @contextlib.contextmanager
    def _failure(self, what: str) -> Iterator[None]:
        """Turn an FMI call failure into a SimulationError naming the FMU, the action, the time and the log."""
        try:
            yield
        except FMICallException as e:
            raise self._fmi_error(e, what) from e

    def _fmi_error(self, e: FMICallException, what: str) -> SimulationError:
        return SimulationError(f"{self.path.name}: {e} during {what} at t={self.time!r}{self._log.report()}")

    def _require_fmu_state(self) -> None:
        if not _interface_of(self.model_description, self.interface).canGetAndSetFMUstate:
            raise CosimError(f"{self.path.name} ({self.interface}) has canGetAndSetFMUstate=false, so its state "
                             f"can be neither saved nor restored; reset() and replay the inputs instead")

    # -- values ------------------------------------------------------------------------------------------

    def _batch(self, names: tuple[str, ...], role: str | None) -> _Batch:
        """The cached `_Batch` of `names`, built (and the names checked against `role`) on first use."""
        batches = self._res.batches
        batch = batches.get((role, names))
        if batch is None:
            if role is not None:
                for name in names:
                    self._role(name, role)
            fmu = self._res.fmu
            if fmu is None:
                raise CosimError(f"{self.path.name}: the plant is closed (FMUPlant.close() was called)")
            if len(batches) >= MAX_CACHED_BATCHES:
                batches.clear()
            batch = batches[(role, names)] = _Batch(fmu, self._fmi3, [self._mv[n] for n in names],
                                                    [self.variables[n] for n in names], self._accessors,
                                                    [self._element.get(n, (n, None))[1] for n in names])
        return batch

    def _read(self, names: tuple[str, ...]) -> np.ndarray:
        batch = self._batch(names, None)
        try:
            return batch.read()
        except FMICallException as e:
            raise self._fmi_error(e, "reading outputs") from e

    def _unchanged(self, values: Mapping[str, float]) -> bool:
        """True when every value equals the one held (held values were checked when they were set)."""
        held = self._held
        try:
            return all(held[n] == v for n, v in values.items())
        except (KeyError, TypeError, ValueError):  # not held yet, or not comparable (e.g. an array)
            return False

    def _checked_values(self, batch: _Batch, values: Mapping[str, float]) -> np.ndarray:
        """The values as a float array in `batch` order, checked; the per-name check explains any refusal."""
        x = batch.check(values)
        if x is None:
            x = np.array([self._check_value(n, v) for n, v in values.items()], dtype=float)
        return x

    def _write(self, values: Mapping[str, float]) -> None:
        """Set checked values (any mix of names, array elements completed to whole arrays) with one raw fmi*Set
        call per type."""
        values = self._whole_arrays(values)
        if values:
            self._batch(tuple(values), None).write(np.fromiter(values.values(), dtype=float, count=len(values)))

    def _whole_arrays(self, values: Mapping[str, float]) -> Mapping[str, float]:
        """`values` with every array they touch complete (FMI sets an array as a whole): the other elements
        keep their held values, or their start values."""
        if not self._arrays or not any(n in self._element for n in values):
            return values
        out: dict[str, float] = {}
        for name, value in values.items():
            array = self._element.get(name)
            if array is None:
                out[name] = value
                continue
            for element in self._arrays[array[0]]:
                if element not in out:
                    start = self.variables[element].start
                    out[element] = values[element] if element in values else \
                        self._held.get(element, float(start) if start is not None else 0.0)
        return out

    def _checked(self, values: Mapping[str, float], role: str) -> dict[str, float]:
        """Validate names against `role` and values against finiteness and declared min/max."""
        out = {}
        for name, value in values.items():
            self._role(name, role)
            out[name] = self._check_value(name, value)
        return out

    def _checked_start_values(self, values: Mapping[str, float]) -> dict[str, float]:
        return self._checked(values, "start")

    def _role(self, name: str, role: str) -> None:
        """VariableError unless `name` is a scalar numeric variable usable as `role` (input, output, ...)."""
        info = self.variables.get(name)
        if info is None:
            kind, valid = self._role_names(role)
            shown = ", ".join(valid[:12]) + (", ..." if len(valid) > 12 else "")
            raise VariableError(f"{self.path.name} has no variable {name!r}{suggest(name, self.variables)}; "
                                f"{kind}: {shown or 'none'}")
        if name in self._arrays:
            elements = self._arrays[name]
            raise VariableError(f"{name!r} of {self.path.name} is an array {list(info.shape)}; use its elements "
                                f"{elements[0]} .. {elements[-1]} (row-major)")
        if not info.numeric:
            raise VariableError(f"{name!r} of {self.path.name} is a {info.type}"
                                f"{str(list(info.shape)) if info.shape else ''} variable; FMUPlant exchanges "
                                f"numeric variables only")
        problem = self._roles[role](self, info)
        if problem:
            raise VariableError(f"{name!r} of {self.path.name} has causality={info.causality!r}, "
                                f"variability={info.variability!r}: {problem}")

    def _role_names(self, role: str) -> tuple[str, list[str]]:
        """What `role` accepts, as (a label, the valid names), for error messages."""
        if role == "input":
            return "inputs", list(self.input_names)
        if role == "output":
            return "outputs", list(self.output_names)
        if role == "parameter":
            return "tunable parameters", list(self.parameter_names)
        return "settable start values", [n for n, v in self.variables.items()
                                         if v.numeric and self._start_role(v) is None]

    def _input_role(self, v: VariableInfo) -> str | None:
        return None if v.causality == "input" else f"it is not an input; inputs: {', '.join(self.input_names)}"

    def _output_role(self, v: VariableInfo) -> str | None:
        return None if v.causality == "output" else f"it is not an output; outputs: {', '.join(self.output_names)}"

    def _parameter_role(self, v: VariableInfo) -> str | None:
        if v.causality == "parameter" and v.variability == "tunable":
            return None
        if v.causality == "parameter" and v.variability == "fixed":
            return "a fixed parameter cannot change after initialization; pass it to reset(start_values=...)"
        return f"it is not a tunable parameter; tunable parameters: {', '.join(self.parameter_names) or 'none'}"

    def _start_role(self, v: VariableInfo) -> str | None:
        if v.causality == "structuralParameter":
            return "a structural parameter fixes array dimensions; FMUPlant uses its start value"
        mv = self._mv[v.name]
        if settable_in_instantiated(mv) or settable_in_initialization_mode(mv):
            return None
        return f"initial={v.initial!r} has no settable start value (only inputs and initial='exact'/'approx')"

    _roles: dict[str, Callable[[FMUPlant, VariableInfo], str | None]] = {
        "input": _input_role, "output": _output_role, "parameter": _parameter_role, "start": _start_role}

    def _check_value(self, name: str, value: float) -> float:
        """`value` as a float, or a ValueRangeError naming the variable, the value and what would be valid."""
        info = self.variables[name]
        unit = f" {info.unit}" if info.unit else ""
        valid = (f"valid: a finite {'number' if info.type in _FLOAT_TYPES else 'integer'} in "
                 f"[{info.min}, {info.max}]{unit}")
        try:
            x = float(value)
        except (TypeError, ValueError) as e:
            raise ValueRangeError(f"{name!r} of {self.path.name}: {value!r} is not a number; {valid}") from e
        if not math.isfinite(x):
            raise ValueRangeError(f"{name!r} of {self.path.name}: value {x!r} is not finite; {valid}")
        if not info.min <= x <= info.max:
            raise ValueRangeError(f"{name!r} of {self.path.name}: value {x!r} is outside its declared range "
                                  f"[{info.min}, {info.max}]{unit}")
        if info.type not in _FLOAT_TYPES and not x.is_integer():
            raise ValueRangeError(f"{name!r} of {self.path.name} is {info.type}; {x!r} is not an integer value; "
                                  f"{valid}")
        return x


# -- helpers ----------------------------------------------------------------------------------------------

class _HeldInputs:
    """The `input` object fmpy's CVodeSolver calls in its root function: our inputs are held in the FMU (ZOH)."""

    def apply(self, time: float) -> None:
        """Nothing to apply: inputs were set with fmi*Set before the step and stay constant during it."""


class _Batch:
    """A fixed tuple of variables grouped by FMI type, with the value-reference arrays and value buffers built
    once, so that reading or writing all of them is one raw `fmi2Get*`/`fmi3Get*` (or Set) call per type,
    without fmpy's per-call list <-> ctypes conversions. Array elements (FMI 3.0) share their array's value
    reference; the buffer holds whole arrays (a write must cover every element: `FMUPlant._whole_arrays`).
    Holds fmpy's bound functions of one instance: it is kept in `_Resources.batches`, which is emptied when the
    instance is freed.
    """

    __slots__ = ("names", "n", "discrete", "_calls", "_lo", "_hi", "_integral", "_has_integral")

    def __init__(self, fmu: FMU2Model | FMU2Slave | FMU3Model | FMU3Slave, fmi3: bool,
                 variables: Sequence[ModelVariable], infos: Sequence[VariableInfo],
                 accessors: Mapping[str, tuple[str, str]], elements: Sequence[int | None] | None = None) -> None:
        self.names = tuple(i.name for i in infos)
        self.n = len(variables)
        self.discrete = any(v.variability not in (None, "continuous") for v in variables)
        elements = list(elements) if elements is not None else [None] * self.n
        module, prefix = (fmpy.fmi3, "fmi3") if fmi3 else (fmpy.fmi2, "fmi2")
        value_ref = module.fmi3ValueReference if fmi3 else module.fmi2ValueReference
        groups: dict[str, list[int]] = {}
        for i, v in enumerate(variables):
            groups.setdefault(accessors[v.type][0], []).append(i)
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
            args = (fmu.component, (value_ref * m)(*vrs), m, buffer) + ((n_values,) if fmi3 else ())
            where = slice(None) if positions == list(range(self.n)) else np.array(positions, dtype=np.intp)
            at = slice(None) if index == list(range(n_values)) else np.array(index, dtype=np.intp)
            self._calls.append((getattr(fmu, f"{prefix}Get{suffix}"), getattr(fmu, f"{prefix}Set{suffix}"), args,
                                np.ctypeslib.as_array(buffer) if n_values else np.empty(0), where, at))
        self._lo = np.array([i.min for i in infos], dtype=float)
        self._hi = np.array([i.max for i in infos], dtype=float)
        self._integral = np.array([i.type not in _FLOAT_TYPES for i in infos], dtype=bool)
        self._has_integral = bool(self._integral.any())

    def read(self) -> np.ndarray:
        """The current values as floats, in `names` order (FMICallException when the FMU refuses)."""
        out = np.empty(self.n)
        for get, _, args, view, where, at in self._calls:
            get(*args)
            out[where] = view[at]
        return out

    def write(self, x: np.ndarray) -> None:
        """Set checked values given in `names` order (converted to each type's C representation)."""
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


class _LogBuffer:
    """Collects FMU log messages (FMI2 and FMI3 callback signatures), keeps the last ones, forwards to a logger."""

    def __init__(self, user: Logger | None) -> None:
        self.user = user
        self.tap: Logger | None = None  # also sees every message, without turning loggingOn on (IsolatedPlant)
        self.messages: deque[str] = deque(maxlen=LOG_LENGTH)

    def add(self, status: int, category: bytes | None, message: bytes | None) -> None:
        label = _STATUS[status] if 0 <= status < len(_STATUS) else str(status)
        text = f"[{label}] {_decode(category)}: {_decode(message)}"
        self.messages.append(text)
        if self.user is not None:
            self.user(text)
        if self.tap is not None:
            self.tap(text)

    def fmi2(self, component: object, instance_name: bytes, status: int, category: bytes, message: bytes) -> None:
        self.add(status, category, message)

    def fmi3(self, environment: object, status: int, category: bytes, message: bytes) -> None:
        self.add(status, category, message)

    def report(self) -> str:
        """The kept messages as a suffix for error messages ('' when the FMU logged nothing)."""
        return "; FMU log:\n  " + "\n  ".join(self.messages) if self.messages else ""


class _Resources:
    """What an FMUPlant owns outside Python (instance, CVODE memory, FMU states, extracted files), for release."""

    def __init__(self, workdir: WorkDir) -> None:
        self.workdir = workdir
        self.unzipdir = workdir.path
        self.fmu: FMU2Model | FMU2Slave | FMU3Model | FMU3Slave | None = None
        self.solver: CVodeSolver | None = None
        self.fmu_states: dict[int, tuple[FMUStateHandle, float]] = {}  # id(handle) -> (handle, its time)
        self.callback_error: FMICallException | None = None  # an FMI error inside a CVODE callback
        self.batches: dict[tuple[str | None, tuple[str, ...]], _Batch] = {}  # (role, names) -> _Batch of fmu

    def release(self) -> None:
        """Free in dependency order; an FMU that refuses terminate (e.g. after an error) is still freed."""
        if self.solver is not None:
            solver, self.solver = self.solver, None
            _free_solver(solver)
        self.batches.clear()
        if self.fmu is not None:
            fmu, self.fmu = self.fmu, None
            for state, _ in self.fmu_states.values():
                with contextlib.suppress(FMICallException):
                    fmu.freeFMUState(state)
            self.fmu_states.clear()
            with contextlib.suppress(FMICallException):
                fmu.terminate()
            fmu.freeInstance()
        self.workdir.remove()


def _free_solver(solver: CVodeSolver) -> None:
    """Free all that fmpy's CVodeSolver allocated (its __del__ frees the CVODE memory only), in reverse order."""
    CVodeFree(ctypes.byref(ctypes.c_void_p(solver.cvode_mem)))
    solver.cvode_mem = None  # so that __del__ calls CVodeFree(NULL), which does nothing
    _SUNLinSolFree(solver.LS)
    _SUNMatDestroy(solver.A)
    _N_VDestroy(solver.x)
    _N_VDestroy(solver.abstol)
    _SUNContext_Free(ctypes.byref(solver.sunctx))


def _decode(b: bytes | None) -> str:
    return b.decode("utf-8", errors="replace") if b else ""


def _ptr(x: np.ndarray) -> ctypes.POINTER(ctypes.c_double):
    return x.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


def _interface_of(md: ModelDescription, kind: str) -> InterfaceType | None:
    return md.modelExchange if kind == "ModelExchange" else md.coSimulation


def _choose_interface(path: Path, md: ModelDescription, requested: Interface) -> str:
    offered = [k for k in ("ModelExchange", "CoSimulation") if _interface_of(md, k) is not None]
    if not offered:
        raise FMUFileError(f"{path}: the FMU offers neither ModelExchange nor CoSimulation")
    if requested == "auto":
        return offered[0]
    if requested not in offered:
        raise OptionError(f"interface={requested!r}, but {path.name} offers only {', '.join(offered)}")
    return requested


def _state_names(md: ModelDescription) -> tuple[str, ...]:
    """The continuous states in FMI order: the variables named by the derivatives' `derivative` attributes."""
    names: list[str] = []
    for unknown in md.derivatives:
        state = unknown.variable.derivative
        size = int(np.prod(state.shape)) if state.shape else 1
        names += list(_element_names(state.name, tuple(state.shape))) if state.shape else [state.name]
    return tuple(names)


def _size(v: ModelVariable) -> int:
    """Number of values of a variable (1 for a scalar; the product of its dimensions for an FMI 3.0 array)."""
    return int(np.prod(v.shape)) if v.shape else 1


def _element_names(name: str, shape: tuple[int, ...]) -> Iterator[str]:
    """name[1], name[2], ... in row-major order (FMI 3.0 serializes arrays so); name[1,2] for matrices."""
    for index in np.ndindex(*shape):
        yield f"{name}[{','.join(str(i + 1) for i in index)}]"


def _elements(info: VariableInfo) -> dict[str, VariableInfo]:
    """The scalar elements of an array variable, each with its own start value from the array's literal."""
    size = int(np.prod(info.shape))
    starts = info.start.split() if info.start is not None else []
    if starts and len(starts) != size:  # a single start applies to every element
        starts = starts[:1] * size
    return {name: dataclasses.replace(info, name=name, shape=(), start=starts[i] if starts else None)
            for i, name in enumerate(_element_names(info.name, info.shape))}


def element_values(variables: Mapping[str, VariableInfo], name: str, values: Sequence[float],
                   fmu: str) -> dict[str, float]:
    """{name: value} for a scalar, {element: value} for an FMI 3.0 array given all its values (row-major).

    `variables` is a plant's (`FMUPlant.variables`: arrays and their elements); `fmu` names it in errors.
    """
    shape = variables[name].shape
    if not shape:
        if len(values) != 1:
            raise ValueRangeError(f"{name!r} of {fmu} is a scalar; got {len(values)} values")
        return {name: values[0]}
    elements = list(_element_names(name, shape))
    if len(values) != len(elements):
        raise ValueRangeError(f"{name!r} of {fmu} is an array {list(shape)}: give {len(elements)} "
                              f"comma-separated values (row-major), got {len(values)}")
    return dict(zip(elements, values))


def variable_units(md: ModelDescription) -> dict[str, str]:
    """Unit of every variable that declares one (array elements, y[1], ... too; `time` for the independent)."""
    units = {}
    for info in _variable_infos(md).values():
        if info.unit:
            names = _element_names(info.name, info.shape) if info.shape else [info.name]
            units.update((n, info.unit) for n in names)
            if info.causality == "independent":
                units["time"] = info.unit
    return units


def _variable_infos(md: ModelDescription) -> dict[str, VariableInfo]:
    out = {}
    for v in md.modelVariables:
        dt = v.declaredType
        lo = v.min if v.min is not None else (dt.min if dt is not None else None)
        hi = v.max if v.max is not None else (dt.max if dt is not None else None)
        out[v.name] = VariableInfo(
            name=v.name, type=v.type, causality=v.causality or "local", variability=v.variability or "continuous",
            initial=v.initial, start=None if v.start is None else str(v.start),
            unit=v.unit or (dt.unit if dt is not None and dt.unit else "") or "",
            min=_bound(lo, -math.inf), max=_bound(hi, math.inf), description=v.description or "",
            shape=tuple(v.shape or ()))
    return out


def _bound(text: str | None, default: float) -> float:
    return float(text) if text is not None else default

