"""Semantic checks of a modelDescription.xml beyond fmpy's schema validation: what makes a model meaningless is
refused naming the variable or valueReference at fault; a start value outside [min, max] is a warning.

The references (valueReference, index, derivative, dependencies) are checked on the raw XML before fmpy
reads it, because fmpy resolves them by plain indexing and fails with a bare KeyError or IndexError.
"""
from __future__ import annotations

import math
import re
import warnings
import zipfile
from pathlib import Path
from typing import Iterator

from fmpy.model_description import ModelDescription, ModelVariable
from lxml import etree

from cosim.errors import FMUFileError, ModelDescriptionWarning

_FMI2_TYPES = ("Real", "Integer", "Boolean", "String", "Enumeration")
_WARNED: set[tuple[str, str]] = set()  # (FMU file, variable or check) warned about in this process


def check_references(path: Path) -> None:
    """FMUFileError for duplicate valueReferences (FMI 3; FMI 2 aliases whose start values disagree) and for
    references to variables that do not exist; run before fmpy parses the file."""
    try:
        with zipfile.ZipFile(path) as zf:
            root = etree.fromstring(zf.read("modelDescription.xml"), etree.XMLParser(resolve_entities=False))
    except (etree.XMLSyntaxError, KeyError, zipfile.BadZipFile, OSError, ValueError):
        return  # fmpy's reader reports unreadable or malformed XML with its own message
    version = root.get("fmiVersion", "")
    check_version(path, version)
    variables = root.find("ModelVariables")
    if variables is None:
        return
    if version == "2.0":
        _check_fmi2(path, root, list(variables))
    elif version.startswith("3."):
        _check_fmi3(path, root, list(variables))


def check_version(path: Path, version: str) -> None:
    """FMI 2.0 and 3.x run; a 3.x pre-release (e.g. '3.0-beta.2') runs as 3.x, as FMPy runs it, with a warning;
    anything else is refused naming the declared and the supported versions."""
    if version == "2.0" or re.fullmatch(r"3\.\d+", version):
        return
    release = re.match(r"\d+\.\d+", version)
    if version.startswith("3."):
        warn_once(path, "fmiVersion", f"{path.name}: fmiVersion={version!r} is a pre-release of FMI "
                                      f"{release.group() if release else '3'}; it is run as FMI 3 (as FMPy runs it)")
        return
    note = f" ({version!r} is a pre-release of FMI {release.group()})" if release and version != release.group() else ""
    raise FMUFileError(f"{path}: fmiVersion={version!r} is not supported; supported FMI versions: 2.0, 3.x{note}")


def warn_once(path: Path, key: str, message: str) -> None:
    """A ModelDescriptionWarning, once per process for this FMU file and `key` (a variable or a check)."""
    if (str(path), key) not in _WARNED:
        _WARNED.add((str(path), key))
        warnings.warn(message, ModelDescriptionWarning, stacklevel=5)


def _check_fmi2(path: Path, root: etree._Element, variables: list) -> None:
    n = len(variables)
    aliases: dict[tuple[str, str], tuple[str, str | None]] = {}
    for sv in variables:
        name = sv.get("name")
        typed = next((c for c in sv if c.tag in _FMI2_TYPES), None)
        if typed is None:
            continue
        key = (typed.tag, sv.get("valueReference"))
        start = typed.get("start")
        if key in aliases:
            other, other_start = aliases[key]
            if start is not None and other_start is not None and start != other_start:
                raise FMUFileError(f"{path}: variables {other!r} and {name!r} share {typed.tag} valueReference "
                                   f"{key[1]} (aliases) but declare different start values ({other_start} and "
                                   f"{start}); an alias set has at most one start value")
        else:
            aliases[key] = (name, start)
        derivative = typed.get("derivative")
        if derivative is not None and not _index_ok(derivative, n):
            raise FMUFileError(f"{path}: variable {name!r}: derivative={derivative!r} is not the index of a model "
                               f"variable (1..{n})")
    for element, attribute, index in _fmi2_references(root):
        if not _index_ok(index, n):
            raise FMUFileError(f"{path}: ModelStructure/{element} {attribute} {index!r} is not the index of a "
                               f"model variable (1..{n})")


def _fmi2_references(root: etree._Element) -> Iterator[tuple[str, str, str]]:
    for unknown in root.iterfind("ModelStructure/*/Unknown"):
        element = unknown.getparent().tag
        yield element, "index", unknown.get("index", "")
        for index in (unknown.get("dependencies") or "").split():
            yield element, f"(index {unknown.get('index')}) dependency", index


def _index_ok(text: str, n: int) -> bool:
    return text.isdigit() and 1 <= int(text) <= n


def _check_fmi3(path: Path, root: etree._Element, variables: list) -> None:
    owner: dict[str, str] = {}
    for var in variables:
        if not isinstance(var.tag, str):
            continue  # comments
        vr, name = var.get("valueReference"), var.get("name")
        if vr in owner:
            raise FMUFileError(f"{path}: variables {owner[vr]!r} and {name!r} share valueReference {vr}; FMI 3 "
                               f"valueReferences are unique (aliases are <Alias> elements)")
        owner[vr] = name
    for where, vr in _fmi3_references(root, variables):
        if vr not in owner:
            raise FMUFileError(f"{path}: {where} references valueReference {vr}, which no variable has")


def _fmi3_references(root: etree._Element, variables: list) -> Iterator[tuple[str, str]]:
    for var in variables:
        if not isinstance(var.tag, str):
            continue
        for attribute in ("derivative", "clocks"):
            for vr in (var.get(attribute) or "").split():
                yield f"variable {var.get('name')!r} ({attribute})", vr
        for dim in var.iterfind("Dimension"):
            if dim.get("valueReference") is not None:
                yield f"a Dimension of variable {var.get('name')!r}", dim.get("valueReference")
    structure = root.find("ModelStructure")
    for unknown in structure if structure is not None else ():
        if not isinstance(unknown.tag, str):
            continue
        vr = unknown.get("valueReference", "")
        yield f"ModelStructure/{unknown.tag}", vr
        for dep in (unknown.get("dependencies") or "").split():
            yield f"the dependencies of ModelStructure/{unknown.tag} valueReference {vr}", dep


def check_semantics(path: Path, md: ModelDescription) -> None:
    """Refuse min > max (and, for a Model Exchange-only FMU, derivatives that do not match the states); warn
    with a ModelDescriptionWarning for each start value outside [min, max]."""
    for v in md.modelVariables:
        if v.alias is not None:  # an FMI 3 <Alias>: fmpy's copy of its variable, checked with it
            continue
        lo, hi = _bound(path, v, "min"), _bound(path, v, "max")
        if lo > hi:
            raise FMUFileError(f"{path}: variable {v.name!r} (valueReference {v.valueReference}): min={lo:g} > "
                               f"max={hi:g}; no value is valid")
        for start in _starts(v):
            if not lo <= start <= hi:
                warnings.warn(f"{path.name}: variable {v.name!r} (valueReference {v.valueReference}): start "
                              f"{start:g} is outside [min, max] = [{lo:g}, {hi:g}]", ModelDescriptionWarning,
                              stacklevel=4)
    if md.coSimulation is None:  # Model Exchange only: the states must be right whichever way it is opened
        check_states(path, md)


def check_states(path: Path, md: ModelDescription) -> None:
    """For Model Exchange, where they are the integrator's states: refuse derivatives that do not match the
    states (for Co-Simulation the standard makes the list informative, and it is not checked)."""
    listed = set()
    for unknown in md.derivatives:
        der = unknown.variable
        listed.add(id(der))
        if der.derivative is None:
            raise FMUFileError(f"{path}: ModelStructure lists {der.name!r} (valueReference {der.valueReference}) "
                               f"as a state derivative, but it has no derivative attribute naming its state")
    for v in md.modelVariables:
        if v.derivative is not None and id(v) not in listed and v.alias is None:
            raise FMUFileError(f"{path}: {v.name!r} (valueReference {v.valueReference}) is the derivative of state "
                               f"{v.derivative.name!r}, but ModelStructure does not list it among the derivatives "
                               f"(the state count would not match the FMU's)")


def _bound(path: Path, v: ModelVariable, which: str) -> float:
    """The variable's own min/max, else its declared type's, else -inf/inf."""
    text = getattr(v, which)
    if text is None and v.declaredType is not None:
        text = getattr(v.declaredType, which, None)
    if text is None:
        return -math.inf if which == "min" else math.inf
    try:
        return float(text)
    except (TypeError, ValueError):
        raise FMUFileError(f"{path}: variable {v.name!r} (valueReference {v.valueReference}): {which}={text!r} "
                           f"is not a number") from None


def _starts(v: ModelVariable) -> list[float]:
    """The numeric start values (arrays give several); none for strings, booleans or missing starts."""
    if v.start is None or v.type in ("String", "Binary", "Boolean", "Clock"):
        return []
    try:
        return [float(s) for s in str(v.start).split()]
    except ValueError:
        return []


def lenient(path: Path, problems: list[str]) -> list[str]:
    """fmpy's validation problems less those the standard's numbers do not depend on, each reported once as a
    ModelDescriptionWarning naming the FMU and the variable: an Enumeration declared continuous (exchanged as
    an integer all the same)."""
    refused = []
    for problem in problems:
        match = _ENUM_CONTINUOUS.fullmatch(problem)
        if match is None:
            refused.append(problem)
        else:
            warn_once(path, match[1], f"{path.name}: variable {match[1]!r} is an Enumeration declared "
                                      f"variability='continuous' (FMI: only Real/Float variables are "
                                      f"continuous); accepted, its values are exchanged as integers")
    return refused


_ENUM_CONTINUOUS = re.compile(r'The variable "(.*)" \(line \d+\) is of type Enumeration and must have variability '
                              r'!= "continuous"\.')
