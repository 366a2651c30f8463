"""Connections of a system, checked and resolved once: each `Connection` (COMPONENT.OUTPUT -> COMPONENT.INPUT)
becomes a `Wire` that names its source by position, with the unit conversion and the SSP LinearTransformation
folded into one gain and bias (end = factor * convert(start) + offset; SSP 1.0, 5.3.2.1).

The checks run before any step: both ends exist (close-name suggestions), output to input, an input connected
once, types that connect (an Integer output may drive a Real input), units that convert, a finite transformation.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Mapping, Sequence

from fmpy import read_model_description
from fmpy.model_description import BaseUnit, ModelDescription

from cosim.errors import FMUFileError, ValueRangeError, VariableError
from cosim.plants.base import Plant
from cosim.variables import suggest

TYPE_GROUPS = {"Real": "Real", "Float64": "Real", "Float32": "Real", "Boolean": "Boolean", "Integer": "Integer",
               "Enumeration": "Integer", **{t: "Integer" for t in ("Int8", "UInt8", "Int16", "UInt16", "Int32",
                                                                   "UInt32", "Int64", "UInt64")}}
EXPONENTS = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")   # the SI base-unit exponents of a BaseUnit


@dataclass(frozen=True)
class Connection:
    """A wire from `start` ("COMPONENT.OUTPUT") to `end` ("COMPONENT.INPUT"): end = factor * convert(start) +
    offset, convert being the unit conversion (skipped with `suppress_unit_conversion`, SSP's attribute)."""

    start: str
    end: str
    factor: float = 1.0
    offset: float = 0.0
    suppress_unit_conversion: bool = False

    def __str__(self) -> str:
        return f"{self.start} -> {self.end}"


@dataclass(frozen=True)
class Interface:
    """What a system needs to know of a component beyond the `Plant` protocol, by variable name.

    types: FMI type ("Real" when absent). units: unit name ("" or absent: none). unit_definitions: unit name ->
    fmpy BaseUnit (SI exponents, factor, offset: SI value = factor * value + offset). feedthrough: output -> the
    inputs it depends on at the same instant; None declares nothing, so every output is taken to depend on every
    input (as FMI does for an <Unknown> without `dependencies`).
    """

    types: Mapping[str, str] = field(default_factory=dict)
    units: Mapping[str, str] = field(default_factory=dict)
    unit_definitions: Mapping[str, BaseUnit] = field(default_factory=dict)
    feedthrough: Mapping[str, frozenset[str]] | None = None

    @classmethod
    def of_fmu(cls, path: str | os.PathLike) -> Interface:
        """Types, units, unit definitions and direct feedthrough from an FMU's model description (fmpy)."""
        try:
            md = read_model_description(path, validate=False)
        except Exception as e:  # lxml and zipfile errors: the file is named, the cause kept
            raise FMUFileError(f"{path}: cannot read modelDescription.xml: {' '.join(str(e).split())}") from e
        return cls.of_description(md)

    @classmethod
    def of_description(cls, md: ModelDescription) -> Interface:
        """Types, units, unit definitions and direct feedthrough from a model description fmpy has read."""
        inputs = frozenset(v.name for v in md.modelVariables if v.causality == "input")
        feedthrough = {u.variable.name: inputs if u.dependencies is None
                       else frozenset(d.name for d in u.dependencies if d.name in inputs) for u in md.outputs}
        units = {v.name: v.unit or (v.declaredType.unit if v.declaredType is not None else None) or ""
                 for v in md.modelVariables}
        return cls(types={v.name: v.type for v in md.modelVariables}, units=units,
                   unit_definitions={u.name: u.baseUnit for u in md.unitDefinitions if u.baseUnit is not None},
                   feedthrough=feedthrough)

    @classmethod
    def of_plant(cls, plant: Plant) -> Interface:
        """What a plant declares itself: its `units`, `types`, `unit_definitions` and `feedthrough` if any."""
        declared = getattr(plant, "feedthrough", None)
        return cls(types=dict(getattr(plant, "types", {}) or {}), units=dict(getattr(plant, "units", {}) or {}),
                   unit_definitions=dict(getattr(plant, "unit_definitions", {}) or {}),
                   feedthrough=None if declared is None else {k: frozenset(v) for k, v in declared.items()})

    def depends(self, output: str, inputs: Sequence[str]) -> frozenset[str]:
        """The inputs `output` depends on directly."""
        if self.feedthrough is None:
            return frozenset(inputs)
        return self.feedthrough.get(output, frozenset())


@dataclass(frozen=True)
class Wire:
    """A checked connection: target input `end` of its component, source `start` (COMPONENT.OUTPUT) at
    (component index, output index), and end = gain * source + bias (unit conversion and transformation)."""

    start: str
    end: str
    source: int
    output: int
    gain: float
    bias: float

    def value(self, outputs: Sequence[Sequence[float]]) -> float:
        """The input this wire sets, from the outputs of every component (`outputs[component][output]`)."""
        return self.gain * outputs[self.source][self.output] + self.bias


def unit_conversion(start_unit: str, end_unit: str, definitions: Mapping[str, BaseUnit],
                    where: str) -> tuple[float, float]:
    """(scale, shift) with value_in_end_unit = scale * value_in_start_unit + shift; VariableError naming `where`
    when the units differ and do not convert (no definition, or other SI base-unit exponents)."""
    if start_unit == end_unit or not start_unit or not end_unit:
        return 1.0, 0.0
    a, b = definitions.get(start_unit), definitions.get(end_unit)
    if a is None or b is None:
        missing = start_unit if a is None else end_unit
        raise VariableError(f"connection {where}: units {start_unit!r} and {end_unit!r} differ and {missing!r} has "
                            f"no unit definition (BaseUnit) to convert with; declare it, use the same unit, or set "
                            f"suppressUnitConversion")
    if any(getattr(a, e) != getattr(b, e) for e in EXPONENTS):
        dims = {u: " ".join(f"{e}^{getattr(d, e)}" for e in EXPONENTS if getattr(d, e)) or "1"
                for u, d in ((start_unit, a), (end_unit, b))}
        raise VariableError(f"connection {where}: unit {start_unit!r} ({dims[start_unit]}) does not convert to "
                            f"{end_unit!r} ({dims[end_unit]}); connect variables of the same dimension")
    return a.factor / b.factor, (a.offset - b.offset) / b.factor


def split_name(name: str, components: Sequence[str], where: str) -> tuple[str, str]:
    """(component, variable) of "COMPONENT.VARIABLE"; VariableError naming `where` and the valid components."""
    component, dot, variable = name.partition(".")
    if not dot or component not in components:
        raise VariableError(f"{where} {name!r}: no component {component!r}{suggest(component, components)}; "
                            f"names are COMPONENT.VARIABLE with COMPONENT one of {', '.join(components)}")
    return component, variable


def resolve(connections: Sequence[Connection], components: Mapping[str, Plant],
            interfaces: Mapping[str, Interface]) -> list[list[Wire]]:
    """The checked wires into each component (in the order of `components`), from `connections`."""
    index = {n: i for i, n in enumerate(components)}
    wires: list[list[Wire]] = [[] for _ in components]
    for connection in connections:
        where = f"{connection.start} -> {connection.end}"
        source, output = _endpoint(connection.start, "output", components, f"connection {where}: start")
        target, end = _endpoint(connection.end, "input", components, f"connection {where}: end")
        into = wires[index[target]]
        for earlier in into:
            if earlier.end == end:
                raise VariableError(f"input {connection.end!r} is connected twice: from {earlier.start!r} and from "
                                    f"{connection.start!r}; an input takes one connection")
        gain, bias = _transformation(connection, interfaces[source], output, interfaces[target], end, where)
        position = components[source].output_names.index(output)
        into.append(Wire(connection.start, end, index[source], position, gain, bias))
    return wires


def _transformation(connection: Connection, a: Interface, output: str, b: Interface, end: str,
                    where: str) -> tuple[float, float]:
    """(gain, bias) of a connection from output `output` (interface a) to input `end` (interface b), after
    checking that the types connect, the units convert and the factor and offset are finite."""
    types = a.types.get(output, "Real"), b.types.get(end, "Real")
    groups = TYPE_GROUPS.get(types[0], types[0]), TYPE_GROUPS.get(types[1], types[1])
    if groups[0] != groups[1] and groups != ("Integer", "Real"):
        raise VariableError(f"connection {where}: type {types[0]} does not connect to {types[1]}; connect "
                            f"variables of the same type (an Integer output may drive a Real input)")
    scale, shift = 1.0, 0.0
    if not connection.suppress_unit_conversion:
        scale, shift = unit_conversion(a.units.get(output, ""), b.units.get(end, ""),
                                       {**a.unit_definitions, **b.unit_definitions}, where)
    if not all(math.isfinite(v) for v in (connection.factor, connection.offset)):
        raise ValueRangeError(f"connection {where}: factor={connection.factor!r} offset={connection.offset!r};"
                              f" both must be finite")
    return connection.factor * scale, connection.factor * shift + connection.offset


def _endpoint(name: str, causality: str, components: Mapping[str, Plant], where: str) -> tuple[str, str]:
    """The component and variable of a connection end, which must be an output (start) or an input (end)."""
    component, variable = split_name(name, tuple(components), where)
    plant = components[component]
    valid = plant.output_names if causality == "output" else plant.input_names
    if variable in valid:
        return component, variable
    other = "input" if causality == "output" else "output"
    if variable in (plant.input_names if causality == "output" else plant.output_names):
        raise VariableError(f"{where}: {name!r} is an {other}; a connection goes from an output to an input "
                            f"(outputs of {component}: {', '.join(plant.output_names) or 'none'}; inputs: "
                            f"{', '.join(plant.input_names) or 'none'})")
    raise VariableError(f"{where}: component {component!r} has no {causality} {variable!r}"
                        f"{suggest(variable, valid)}; its {causality}s: {', '.join(valid) or 'none'}")
