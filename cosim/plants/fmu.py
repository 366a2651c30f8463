"""`FMUPlant`: any FMI 2.0 or 3.0 FMU (Model Exchange or Co-Simulation) as a `Plant`, driven by FMPy's classes.

Three layers, after FMPy's own split: the model description (`cosim.plants.catalogue`: names, causality, value
references, start values, units), the instance (`cosim.plants.instance`: FMPy's FMU2Model / FMU2Slave /
FMU3Model / FMU3Slave, values in batches by type) and the stepper chosen once (`cosim.plants.steppers`: Model
Exchange with CVODE and its events, Co-Simulation with doStep). The file itself is checked before anything is
extracted (`cosim.plants.archive`).
"""
from __future__ import annotations

import contextlib
import math
import os
import weakref
from functools import cached_property, partial
from pathlib import Path
from typing import Mapping, NamedTuple, Sequence

import numpy as np
from fmpy.fmi1 import FMICallException
from fmpy.model_description import ModelDescription
from fmpy.util import sha256_checksum

from cosim.errors import OptionError, SimulationError, TerminationRequested, ValueRangeError
from cosim.plants.archive import ArchiveLimits, check_archive, ensure_binary, extract_entries, needed_at_run_time, \
    read_description
from cosim.plants.catalogue import (CAUSALITIES, FLOAT_TYPES, Catalogue, Interface, VariableInfo, choose_interface,
                                    describe, element_values, interface_of, variable_units)
from cosim.plants.instance import (LOG_LENGTH, FMULog, FMUStateHandle, Logger, Resources, Values,
                                   instance_class)
from cosim.plants.steppers import STEPPERS, Stepper
from cosim.tempdirs import WorkDir

__all__ = ["CAUSALITIES", "FMUPlant", "InputPort", "Interface", "LOG_LENGTH", "Logger", "VariableInfo",
           "describe", "element_values", "variable_units"]


class InputPort(NamedTuple):
    """Inputs of one FMUPlant prepared once for `FMUPlant.set_port` (a system's connected inputs of one
    component): the checked names, (min, max, integral) of each (None: all unbounded floats), and whether they
    take the general path of `set_inputs` (discrete inputs change in Event Mode; FMI 3.0 array elements are set
    as whole arrays)."""

    names: tuple[str, ...]
    bounds: tuple[tuple[float, float, bool], ...] | None
    general: bool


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

    def __init__(self, path: str | os.PathLike, *, interface: Interface = "auto", rtol: float = 1e-8,
                 atol: float = 1e-10, start_values: Mapping[str, float] | None = None,
                 instance_name: str = "plant", max_step: float | None = None,
                 logger: Logger | None = None, archive_limits: ArchiveLimits | None = None, validate: bool = True,
                 allow_nonfinite: bool = False, model_description: ModelDescription | None = None) -> None:
        """Open, check, extract and initialize the FMU at `path` (time 0, `start_values` applied).

        interface: "auto" takes ModelExchange when the FMU offers it (integrated here with CVODE at
            rtol/atol, events included), else CoSimulation. rtol/atol: CVODE tolerances (atol in the states'
            units; rtol is also the FMI2/FMI3 CS `tolerance`). max_step: CVODE's largest internal step in the
            model's time unit (None: unbounded). logger: receives every FMU log message as one line; when
            given the FMU is instantiated with loggingOn. The last 20 messages are kept in `log` regardless.
        archive_limits: what the archive may unpack to (default: ArchiveLimits.from_env(), see
            cosim.plants.archive); a trusted large FMU may need higher ones.
        validate: False skips fmpy's schema and model description validation (as FMPy's validate=False); the
            checks the numbers depend on still run. allow_nonfinite: non-finite outputs are recorded as NaN
            (counted in `nonfinite_steps`) instead of ending the run with a SimulationError.
        model_description: what `cosim.plants.archive.read_description(path, validate)` returned for this file,
            when the caller has read it already (load_ssp checks the connectors against it); None: read here.
        """
        _check_options(interface, rtol, atol, max_step)
        self.path = Path(path)
        names = check_archive(self.path, archive_limits)
        md = self.model_description = model_description or read_description(self.path, validate)
        self.fmi_version: str = md.fmiVersion
        self.interface: str = choose_interface(self.path, md, interface)
        self.rtol, self.atol, self.max_step = float(rtol), float(atol), max_step
        self.instance_name, self.validate, self.allow_nonfinite = instance_name, validate, allow_nonfinite
        self.nonfinite_steps = 0  # steps after which an output was non-finite (recorded as NaN; allow_nonfinite)
        catalogue = self._catalogue = Catalogue(self.path.name, md)
        self.variables: Mapping[str, VariableInfo] = catalogue.variables
        self.input_names, self.output_names, self.parameter_names, self.fixed_parameter_names = (
            catalogue.input_names, catalogue.output_names, catalogue.parameter_names, catalogue.fixed_parameter_names)
        self._log = FMULog(logger)
        self._default_start = catalogue.checked(start_values or {}, "start")
        self._output_index: dict[tuple[str, ...], np.ndarray] = {}  # names -> positions in output_names
        self._y: list[float] | None = None     # all outputs as last read; None once anything may have changed
        self._held: dict[str, float] = {}      # last values set of inputs and parameters, to skip repeats
        self._inputs_set: dict[str, float] | None = None  # the last values set_inputs accepted (all held)
        self._pristine: tuple | None = None  # (start values, start time) while the instance is as initialized
        workdir = WorkDir(prefix=f"fmu-{self.path.stem}-")  # removed on close, or after a crash by the next
        self._res = Resources(workdir)
        self._finalizer = weakref.finalize(self, self._res.release)
        self._values = Values(self._res, catalogue, self._held)
        self._stepper = STEPPERS[self.interface](self._res, self._log, catalogue, md, self.interface, self.rtol,
                                                 self.atol, max_step)
        self.state_names = self._stepper.state_names
        try:
            extract_entries(self.path, workdir.path, needed_at_run_time)  # sources/ only if they must be built
            identifier = interface_of(md, self.interface).modelIdentifier
            library = ensure_binary(self.path, md, identifier, workdir.path, names)
            self._open_instance = partial(instance_class(self.fmi_version).open, self.path, md.guid, self.interface,
                                          identifier, workdir.path, library, instance_name, self._log)
            self.reset()
        except BaseException:
            self.close()
            raise

    @property
    def log(self) -> tuple[str, ...]:
        """The last FMU log messages ("[STATUS] category: message"), oldest first."""
        return tuple(self._log.messages)

    def add_log_observer(self, observer: Logger) -> None:
        """`observer` receives every later FMU log message as one line, without turning loggingOn on (the
        messages so far are in `log`); IsolatedPlant's worker forwards them so."""
        self._log.add_observer(observer)

    @property
    def time(self) -> float:
        """The plant time, in the model's time unit."""
        return self._stepper.time

    @property
    def events(self) -> list[tuple[float, str]]:
        """Model Exchange events met while integrating since the last reset: (time, "state"|"time"|"step")."""
        return self._stepper.events

    @property
    def stepper(self) -> Stepper:
        """How the instance is advanced: a ModelExchangeStepper (a strong System's component API) or CoSimulation."""
        return self._stepper

    @property
    def terminated(self) -> TerminationRequested | None:
        """The FMU's request to end the simulation, once it asked (the next `advance` raises it)."""
        return self._stepper.terminated

    @cached_property
    def units(self) -> dict[str, str]:
        """Unit of each input, output, parameter and state that declares one (and of `time`), for figures."""
        return self._catalogue.units((*self.input_names, *self.output_names, *self.parameter_names,
                                      *self.state_names, "time"))

    @cached_property
    def sha256(self) -> str:
        """sha256 of the .fmu file, for result manifests."""
        return sha256_checksum(self.path)

    @cached_property
    def resume_refusal(self) -> str | None:
        """Why a run on this plant cannot be resumed from a file (cosim.checkpoint), None when it can. A resumed run
        resets the FMU at t_K and writes the continuous states (get_state/set_state) over the initialized ones, so
        it needs Model Exchange (a Co-Simulation FMU's state is an FMU state handle living in this process only) and
        no discrete variables (local or output: a when-equation's memory, a counter, a sample-and-hold), which would
        restart from their initial values."""
        name = self.path.name
        if self.interface == "CoSimulation":
            return (f"{name} runs as Co-Simulation: its state is internal to the FMU, saved only as an FMU state "
                    f"handle (canGetAndSetFMUstate) that lives in this process, so it cannot be written to a file and "
                    f"brought back; open it with interface='ModelExchange' if it has that interface")
        discrete = [n for n, v in self.variables.items() if v.variability == "discrete"
                    and v.causality in ("local", "output")]
        if discrete:
            return (f"{name} has discrete variables ({', '.join(discrete[:5])}{', ...' if len(discrete) > 5 else ''}) "
                    f"that get_state/set_state do not cover (the continuous states only): a resumed run would "
                    f"restart them from their initial values")
        return None

    def reset(self, start_values: Mapping[str, float] | None = None, start_time: float = 0.0) -> None:
        """Return to the initial state at `start_time` with the constructor's start values updated by these.

        Reuses one instance (fmi*Reset) rather than re-instantiating (FMPy #343/#608), once it has run; a fresh
        instance is never reset. Held inputs are dropped.
        """
        catalogue, stepper = self._catalogue, self._stepper
        values = {**self._default_start, **catalogue.checked(start_values or {}, "start")}
        start = (values, float(start_time))
        if start == self._pristine:  # nothing has run since the same initialization
            return
        self._held.clear()
        self._inputs_set = None
        self._y = None
        stepper.restart(float(start_time))
        with stepper.failure("initialization"):
            instance = self._res.instance_for_run(self._open_instance, used=self._pristine is None)
            instance.setup_experiment(stepper.tolerance, stepper.time)
            late = {n: v for n, v in values.items() if not catalogue.settable_before_initialization(n)}
            self._values.write({n: v for n, v in values.items() if n not in late})
            instance.enter_initialization_mode(stepper.tolerance, stepper.time)
            self._values.write(late)
            instance.fmu.exitInitializationMode()
            stepper.initialize()
        variables = catalogue.model_variables
        # held: what was written (an input's declared start is not trusted to be what the instance holds: an
        # exporter's bug, or a start computed in initialization), so the first value set is always written
        self._held.update((n, v) for n, v in values.items() if variables[n].causality in ("input", "parameter"))
        self._pristine = start

    def set_inputs(self, values: Mapping[str, float]) -> None:
        """Set inputs by name; they are held (ZOH) until changed. Unchanged values cost nothing.

        Names are checked once per distinct tuple of names; values are checked (finite, declared min/max,
        integral for integer types) whenever one of them differs from the held value.
        """
        stepper = self._stepper
        if stepper.terminated is not None:
            raise stepper.terminated
        with contextlib.suppress(ValueError):  # arrays among the values do not compare as one bool
            if values == self._inputs_set:  # the values of the last accepted call, still held
                return
        values = self._values.whole_arrays(values)
        batch = self._values.batch(tuple(values), "input")
        if not self._values.unchanged(values):
            x = self._values.checked(batch, values)
            checked = dict(zip(batch.names, x.tolist()))
            changed = {n: v for n, v in checked.items() if self._held.get(n) != v}
            if changed:
                variables = self._catalogue.model_variables
                with stepper.failure("setting inputs " + ", ".join(changed)):
                    if not batch.discrete:  # one raw fmi*Set per type; rewriting the unchanged ones is harmless
                        stepper.apply(lambda: batch.write(x), event=False)
                    else:  # FMI: discrete inputs change in Event Mode
                        stepper.apply(lambda: self._values.write(changed),
                                      event=any(variables[n].variability != "continuous" for n in changed))
                self._held.update(checked)
                self._y = self._pristine = None
        self._inputs_set = dict(values)

    def input_port(self, names: Sequence[str]) -> InputPort:
        """These inputs prepared for `set_port`: each name checked (an input of this FMU) once, here."""
        names = tuple(names)
        batch = self._values.batch(names, "input")
        bounds = tuple((float(i.min), float(i.max), i.type not in FLOAT_TYPES) for i in map(self.variables.get, names))
        return InputPort(names, None if all(b == (-math.inf, math.inf, False) for b in bounds) else bounds,
                         batch.discrete or any(n in self._catalogue.element for n in names))

    def set_port(self, port: InputPort, values: Sequence[float]) -> None:
        """Set the inputs of `port` (from `input_port`) to `values`, in its order: `set_inputs` without the name
        lookups, the values still checked (finite, declared min/max, integral) whenever one of them changed."""
        stepper = self._stepper
        if stepper.terminated is not None:
            raise stepper.terminated
        names, held = port.names, self._held
        if port.general:  # discrete inputs (Event Mode) or FMI 3.0 array elements: the general path
            self.set_inputs(dict(zip(names, values)))
            return
        if list(map(held.get, names)) == values:
            return
        if port.bounds is None:  # no declared range, no integral type: finite is all there is to check
            if not math.isfinite(sum(values)):
                for n, v in zip(names, values):
                    self._catalogue.check_value(n, v)  # raises at a non-finite value, naming it
        else:
            for n, v, (low, high, integral) in zip(names, values, port.bounds):
                if not (low <= v <= high and math.isfinite(v)) or (integral and v != round(v)):
                    self._catalogue.check_value(n, v)  # raises, naming the variable and what would be valid
        try:
            self._values.batch(names, "input").write(values)
        except FMICallException as e:
            changed = [n for n, v in zip(names, values) if held.get(n) != v]
            raise stepper.fmi_error(e, "setting inputs " + ", ".join(changed)) from e
        stepper.inputs_written()
        held.update(zip(names, values))
        self._y = self._pristine = self._inputs_set = None

    def set_parameters(self, values: Mapping[str, float]) -> None:
        """Change tunable parameters by name between communication points (ME: through Event Mode)."""
        stepper = self._stepper
        if stepper.terminated is not None:
            raise stepper.terminated
        values = self._values.whole_arrays(values)
        batch = self._values.batch(tuple(values), "parameter")
        if self._values.unchanged(values):
            return
        x = self._values.checked(batch, values)
        changed = {n: v for n, v in zip(batch.names, x.tolist()) if self._held.get(n) != v}
        if not changed:
            return
        with stepper.failure("setting parameters " + ", ".join(changed)):
            stepper.apply(lambda: self._values.write(changed), event=True)
        self._held.update(changed)
        self._y = self._pristine = None

    def advance(self, t_next: float) -> None:
        """Integrate (ME) or doStep (CS) from `self.time` to exactly `t_next`; then check the outputs.

        When the FMU asks to terminate, the step that reached `t_next` is kept (its outputs read as the FMU
        left them) and the next `advance` raises TerminationRequested; a request before `t_next` raises at once.
        """
        t_next = float(t_next)
        stepper = self._stepper
        if not t_next >= stepper.time:
            raise ValueRangeError(f"advance(t_next={t_next!r}) of {self.path.name}: t_next must not be before "
                                  f"the plant time {stepper.time!r}")
        if stepper.terminated is not None:
            raise stepper.terminated
        if t_next == stepper.time:
            return
        self._y = self._pristine = None
        y = stepper.advance(t_next, self._all_outputs)
        if y is None:
            y = self._all_outputs()
        self._y = y if math.isfinite(sum(y)) else self._nonfinite(y)  # all outputs, read and checked

    def advance_outputs(self, t_next: float) -> list[float]:
        """`advance` to t_next, then every output (as `get_outputs()` gives them) as a list: one communication
        step of a system's component. The list is the plant's own (a new one after each step): do not modify."""
        self.advance(t_next)
        y = self._y
        if y is None:  # no step was made (t_next is the plant time) and an input changed since the last read
            y = self._y = self._all_outputs()
        return y

    def advance_sampled(self, times: np.ndarray, outputs: np.ndarray, count: np.ndarray | None = None) -> None:
        """`advance` to each of `times` in turn, writing all outputs after each into the rows of `outputs`.

        The master's open-loop path (cosim.master.OpenLoop): a run of equal inputs in one call. On an error or a
        termination request it raises as `advance`, with the number of rows filled as the error's `samples_done`.
        `count`: a one-element array set to the rows filled after each row (IsolatedPlant's worker shares it).
        """
        advance = self.advance
        for i, t in enumerate(np.asarray(times, dtype=float).tolist()):
            try:
                advance(t)
            except BaseException as e:
                e.samples_done = i
                raise
            outputs[i] = self._y
            if count is not None:
                count[0] = i + 1

    def get_outputs(self, names: Sequence[str] | None = None) -> np.ndarray:
        """Outputs by name (all `output_names` when None), as a float array in that order.

        The outputs read after `advance` (to check them) are kept until an input, parameter or state changes,
        so reading them again, in full or by name, does not call the FMU.
        """
        if names is None:
            y = self._y
            if y is None:
                y = self._y = self._all_outputs()
            return np.array(y)
        key = names if type(names) is tuple else tuple(names)
        index = self._output_index.get(key)
        if index is None:
            for name in key:
                self._catalogue.role(name, "output")
            index = self._output_index[key] = np.array([self.output_names.index(n) for n in key], dtype=np.intp)
        if self._y is not None:
            return np.array(self._y)[index]
        return self._read(key)

    def get_state(self) -> np.ndarray | FMUStateHandle:
        """ME: the continuous states ordered as `state_names`. CS: an FMU state handle (canGetAndSetFMUstate).

        CS handles are freed by `close()`; pass one back to `set_state` to roll the FMU back.
        """
        return self._stepper.get_state()

    def set_state(self, x: np.ndarray | FMUStateHandle) -> None:
        """ME: overwrite the continuous states (CVODE is re-initialized). CS: roll back to a `get_state` handle.

        A CS rollback also restores the time at which the handle was taken.
        """
        self._y = self._pristine = None
        self._stepper.set_state(x)
        if self._stepper.restores_inputs:  # the restored state carries its own inputs and parameters
            self._held.clear()
            self._inputs_set = None

    def add_to_state(self, w: np.ndarray) -> None:
        """Additive state disturbance x += w (ME only), ordered as `state_names`; CVODE is re-initialized."""
        self._y = self._pristine = None
        self._stepper.add_to_state(w)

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

    def _nonfinite(self, y: list[float]) -> list[float]:
        """The outputs `y` after a step whose sum is not finite: NaN/inf in any is a SimulationError naming them,
        or (allow_nonfinite) recorded as NaN; `y` itself when only the sum overflowed."""
        bad = [f"{n}={v}" for n, v in zip(self.output_names, y) if not math.isfinite(v)]
        if not bad:
            return y
        if self.allow_nonfinite:  # recorded as missing values
            self.nonfinite_steps += 1
            return [v if math.isfinite(v) else math.nan for v in y]
        raise SimulationError(f"{self.path.name}: non-finite output(s) {', '.join(bad)} at t={self.time!r}"
                              f"{self._log.report()}")

    def _all_outputs(self) -> list[float]:
        batch = self._values.batch(self.output_names, None)
        try:
            return batch.read_list()
        except FMICallException as e:
            raise self._stepper.fmi_error(e, "reading outputs") from e

    def _read(self, names: tuple[str, ...]) -> np.ndarray:
        batch = self._values.batch(names, None)
        try:
            return batch.read()
        except FMICallException as e:
            raise self._stepper.fmi_error(e, "reading outputs") from e


def _check_options(interface: str, rtol: float, atol: float, max_step: float | None) -> None:
    """OptionError naming the first FMUPlant option out of its domain."""
    if interface not in ("auto", "ModelExchange", "CoSimulation"):
        raise OptionError(f"interface={interface!r}; valid: 'auto', 'ModelExchange', 'CoSimulation'")
    for name, value in (("rtol", rtol), ("atol", atol)):
        if not (math.isfinite(value) and value > 0):
            raise OptionError(f"{name}={value!r}; it must be a positive finite float")
    if max_step is not None and not max_step > 0:
        raise OptionError(f"max_step={max_step!r}; it must be positive or None")
