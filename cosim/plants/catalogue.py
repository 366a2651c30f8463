"""The model description layer: what an FMU declares (names, causality, variability, value references, start
values, units, array elements), read with `fmpy.read_model_description`, and the checks of names and values
against it. Nothing here calls the FMU; `describe` is the text of `cosim info`.
"""
from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Literal, Mapping, Sequence

import numpy as np
from fmpy.model_description import InterfaceType, ModelDescription, ModelVariable
from fmpy.simulation import settable_in_initialization_mode, settable_in_instantiated

from cosim.errors import FMUFileError, OptionError, ValueRangeError, VariableError
from cosim.plants.archive import check_archive, platforms, read_description
from cosim.plants.description import check_states
from cosim.variables import suggest

Interface = Literal["auto", "ModelExchange", "CoSimulation"]
# the types FMUPlant exchanges as float (FMI 2 and FMI 3 names; enumerations are integers)
NUMERIC_TYPES = frozenset({"Real", "Integer", "Enumeration", "Boolean", "Float64", "Float32", "Int8", "UInt8",
                           "Int16", "UInt16", "Int32", "UInt32", "Int64", "UInt64"})
FLOAT_TYPES = frozenset({"Real", "Float64", "Float32"})
# FMI 3.0 array elements of one FMU: each is a named variable here (about 0.5 KB), so a declared size is checked
# against this before any is made; raise it with $EMPC_COSIM_FMU_MAX_ELEMENTS (cosim --fmu-limit elements=N)
MAX_ELEMENTS = 1_000_000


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
        return not self.shape and self.type in NUMERIC_TYPES

    @property
    def start_value(self) -> float | None:
        """The declared start as the float `FMUPlant` exchanges (a Boolean's 'true'/'false' as 1/0); None if the
        variable declares none."""
        if self.start is None:
            return None
        text = self.start.strip()
        return {"true": 1.0, "false": 0.0}[text] if text in ("true", "false") else float(text)


CAUSALITIES = ("input", "output", "parameter", "calculatedParameter", "structuralParameter", "local",
               "independent")


def describe(path: str | os.PathLike, *, everything: bool = False, causalities: Sequence[str] = (),
             validate: bool = True) -> str:
    """FMI version, interfaces, platforms and the variables table of an FMU, as text for `cosim info`.

    The table lists the interface by default (inputs, outputs, parameters and the continuous states, marked in
    their description), every variable with `everything`, or those of the given `causalities`. Reads only the
    model description (after the same archive checks as `FMUPlant`; `validate` as there); nothing is extracted.
    """
    path = Path(path)
    unknown = [c for c in causalities if c not in CAUSALITIES]
    if unknown:
        raise OptionError(f"unknown causality {unknown[0]!r}{suggest(unknown[0], CAUSALITIES)}; valid: "
                          f"{', '.join(CAUSALITIES)}")
    names = check_archive(path)
    md = read_description(path, validate)
    lines = [f"{path.name}: {md.modelName} (FMI {md.fmiVersion}, {md.generationTool or 'unknown tool'})"]
    if md.description:
        lines.append(f"  {md.description}")
    for kind in ("ModelExchange", "CoSimulation"):
        itf = interface_of(md, kind)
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
    states = {unknown.variable.derivative.name for unknown in md.derivatives  # (a derivative attribute is
              if unknown.variable.derivative is not None}                   # optional for Co-Simulation)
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


class Catalogue:
    """The variables of one model description by name, FMI 3.0 arrays also element by element (y[1], y[2],
    ..., row-major; A[1,2] for matrices), with the role checks that name the variable and what would be valid."""

    def __init__(self, name: str, md: ModelDescription) -> None:
        """`name` (the FMU's file name) is what error messages call the FMU."""
        self.name = name
        self.model_variables: dict[str, ModelVariable] = {v.name: v for v in md.modelVariables}
        self.element: dict[str, tuple[str, int]] = {}    # element name -> (array name, row-major index)
        self.arrays: dict[str, tuple[str, ...]] = {}     # array name -> its element names
        infos: dict[str, VariableInfo] = {}
        declared = _variable_infos(md)
        check_elements(self.name, declared)
        for name, info in declared.items():
            infos[name] = info
            elements = _elements(info) if info.shape else {}
            if elements:
                self.arrays[name] = tuple(elements)
                for i, (element, element_info) in enumerate(elements.items()):
                    infos[element], self.element[element] = element_info, (name, i)
                    self.model_variables[element] = self.model_variables[name]
        self.variables: Mapping[str, VariableInfo] = infos
        self._units = variable_units(md)
        numeric = [v for v in infos.values() if v.numeric]
        self.input_names = tuple(v.name for v in numeric if v.causality == "input")
        self.output_names = tuple(v.name for v in numeric if v.causality == "output")
        self.parameter_names = tuple(v.name for v in numeric
                                     if v.causality == "parameter" and v.variability == "tunable")
        self.fixed_parameter_names = tuple(v.name for v in numeric
                                           if v.causality == "parameter" and v.variability == "fixed")

    def units(self, names: Sequence[str]) -> dict[str, str]:
        """The unit of each of `names` that declares one ('time': the independent variable's)."""
        return {n: self._units[n] for n in names if n in self._units}

    def checked(self, values: Mapping[str, float], role: str) -> dict[str, float]:
        """Validate names against `role` and values against finiteness and declared min/max."""
        out = {}
        for name, value in values.items():
            self.role(name, role)
            out[name] = self.check_value(name, value)
        return out

    def settable_before_initialization(self, name: str) -> bool:
        """True when `name` may be set in Instantiated (before fmi*EnterInitializationMode)."""
        return settable_in_instantiated(self.model_variables[name])

    def whole_arrays(self, values: Mapping[str, float], held: Mapping[str, float]) -> Mapping[str, float]:
        """`values` with every array they touch complete (FMI sets an array as a whole): the other elements
        keep their `held` values, or their start values."""
        if not self.arrays or not any(n in self.element for n in values):
            return values
        out: dict[str, float] = {}
        for name, value in values.items():
            array = self.element.get(name)
            if array is None:
                out[name] = value
                continue
            for element in self.arrays[array[0]]:
                if element not in out:
                    start = self.variables[element].start_value
                    out[element] = values[element] if element in values else \
                        held.get(element, start if start is not None else 0.0)
        return out

    def role(self, name: str, role: str) -> None:
        """VariableError unless `name` is a scalar numeric variable usable as `role` (input, output, ...)."""
        info = self.variables.get(name)
        if info is None:
            kind, valid = self.role_names(role)
            shown = ", ".join(valid[:12]) + (", ..." if len(valid) > 12 else "")
            raise VariableError(f"{self.name} has no variable {name!r}{suggest(name, self.variables)}; "
                                f"{kind}: {shown or 'none'}")
        if name in self.arrays:
            elements = self.arrays[name]
            raise VariableError(f"{name!r} of {self.name} is an array {list(info.shape)}; use its elements "
                                f"{elements[0]} .. {elements[-1]} (row-major)")
        if not info.numeric:
            raise VariableError(f"{name!r} of {self.name} is a {info.type}"
                                f"{str(list(info.shape)) if info.shape else ''} variable; FMUPlant exchanges "
                                f"numeric variables only")
        problem = self._roles[role](self, info)
        if problem:
            raise VariableError(f"{name!r} of {self.name} has causality={info.causality!r}, "
                                f"variability={info.variability!r}: {problem}")

    def role_names(self, role: str) -> tuple[str, list[str]]:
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
        mv = self.model_variables[v.name]
        if settable_in_instantiated(mv) or settable_in_initialization_mode(mv):
            return None
        return f"initial={v.initial!r} has no settable start value (only inputs and initial='exact'/'approx')"

    _roles: dict[str, Callable[[Catalogue, VariableInfo], str | None]] = {
        "input": _input_role, "output": _output_role, "parameter": _parameter_role, "start": _start_role}

    def check_value(self, name: str, value: float) -> float:
        """`value` as a float, or a ValueRangeError naming the variable, the value and what would be valid."""
        info = self.variables[name]
        unit = f" {info.unit}" if info.unit else ""
        valid = (f"valid: a finite {'number' if info.type in FLOAT_TYPES else 'integer'} in "
                 f"[{info.min}, {info.max}]{unit}")
        try:
            x = float(value)
        except (TypeError, ValueError) as e:
            raise ValueRangeError(f"{name!r} of {self.name}: {value!r} is not a number; {valid}") from e
        if not math.isfinite(x):
            raise ValueRangeError(f"{name!r} of {self.name}: value {x!r} is not finite; {valid}")
        if not info.min <= x <= info.max:
            raise ValueRangeError(f"{name!r} of {self.name}: value {x!r} is outside its declared range "
                                  f"[{info.min}, {info.max}]{unit}")
        if info.type not in FLOAT_TYPES and not x.is_integer():
            raise ValueRangeError(f"{name!r} of {self.name} is {info.type}; {x!r} is not an integer value; "
                                  f"{valid}")
        return x


# -- reading the model description -------------------------------------------------------------------

def interface_of(md: ModelDescription, kind: str) -> InterfaceType | None:
    """The description's ModelExchange or CoSimulation element (`kind`), None when the FMU lacks it."""
    return md.modelExchange if kind == "ModelExchange" else md.coSimulation


def choose_interface(path: Path, md: ModelDescription, requested: Interface) -> str:
    """The interface to step the FMU with: `requested`, or for "auto" Model Exchange when offered (CVode and
    events under our control), else Co-Simulation; refused when the FMU offers neither or not the requested one.
    For Model Exchange the derivative list is checked: its states are the integrator's (informative for CS)."""
    offered = [k for k in ("ModelExchange", "CoSimulation") if interface_of(md, k) is not None]
    if not offered:
        raise FMUFileError(f"{path}: the FMU offers neither ModelExchange nor CoSimulation")
    if requested != "auto" and requested not in offered:
        raise OptionError(f"interface={requested!r}, but {path.name} offers only {', '.join(offered)}")
    chosen = offered[0] if requested == "auto" else requested
    if chosen == "ModelExchange":  # the derivatives are the integrator's states (informative for Co-Simulation)
        check_states(path, md)
    return chosen


def state_names(md: ModelDescription) -> tuple[str, ...]:
    """The continuous states in FMI order: the variables named by the derivatives' `derivative` attributes."""
    names: list[str] = []
    for unknown in md.derivatives:
        state = unknown.variable.derivative
        names += list(_element_names(state.name, tuple(state.shape))) if state.shape else [state.name]
    return tuple(names)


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


def check_elements(fmu: str, infos: Mapping[str, VariableInfo]) -> None:
    """FMUFileError, before any element is made, when the declared array sizes exceed the element limit
    (MAX_ELEMENTS or $EMPC_COSIM_FMU_MAX_ELEMENTS): naming the largest array, its dimensions and the limit."""
    from cosim.plants.archive import LIMIT_ENV
    variable = LIMIT_ENV["elements"]
    text = os.environ.get(variable)
    try:
        limit = int(float(text)) if text else MAX_ELEMENTS
    except (ValueError, OverflowError):
        raise OptionError(f"{variable}={text!r} is not a number; it sets the FMU array element limit") from None
    sizes = {n: math.prod(i.shape) for n, i in infos.items() if i.shape}
    total = sum(sizes.values())
    if total > limit:
        largest = max(sizes, key=sizes.__getitem__)
        raise FMUFileError(f"{fmu}: array {largest!r} declares dimensions {list(infos[largest].shape)} "
                           f"({sizes[largest]} elements; {total} in all its arrays), more than the limit of {limit} "
                           f"array elements; if the FMU is trusted, raise the limit with cosim --fmu-limit "
                           f"elements=N or ${variable}; nothing allocated")


def variable_units(md: ModelDescription) -> dict[str, str]:
    """Unit of every variable that declares one (array elements, y[1], ... too; `time` for the independent)."""
    units = {}
    infos = _variable_infos(md)
    check_elements(md.modelName, infos)
    for info in infos.values():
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

