"""SSP 1.0 (System Structure and Parameterization) in and out: `.ssp` archives and bare `.ssd` files read with
fmpy's SSD reader (`fmpy.ssp.ssd.read_ssd`, schema-validated) into a `SystemStructure` and a `System`; a structure
written back as an `.ssp` (SystemStructure.ssd plus the component FMUs under resources/).

fmpy's reader leaves out what a system needs beyond components, connectors, connections and parameter
bindings: a connection's LinearTransformation (fmpy looks for it in the ssd namespace; the schema puts it in ssc)
and suppressUnitConversion, a connector's type and unit, and the DefaultExperiment. Those are read here from the
same, already validated, XML. Component sources are archive entries (a bare .ssd: files relative to its folder):
relative paths without '..', URI schemes or drive letters. The .ssp archive gets the zip checks and limits of
an .fmu (cosim.plants.archive); each component FMU then gets its own.
"""
from __future__ import annotations

import io
import math
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, Mapping, Sequence

from fmpy import read_model_description
from fmpy.model_description import BaseUnit, ModelDescription
from fmpy.ssp.ssd import Component, ParameterSet, System as SSDSystem, ns, read_ssd
from lxml import etree

from cosim.errors import SSPFileError, VariableError
from cosim.paths import check_output_file
from cosim.plants.archive import ArchiveLimits, check_archive, check_zip, extract_entries
from cosim.plants.connections import EXPONENTS, TYPE_GROUPS, Connection, Interface
from cosim.plants.system import System
from cosim.tempdirs import WorkDir, one_orphan_scan
from cosim.variables import suggest

SSD_ENTRY = "SystemStructure.ssd"
FMU_TYPE = "application/x-fmu-sharedlibrary"
_CONNECTOR_TYPES = ("Real", "Integer", "Boolean", "String", "Enumeration", "Binary")


@dataclass(frozen=True)
class Connector:
    """A component connector as the SSD declares it: kind (input, output, parameter, ...), type, unit."""

    kind: str
    type: str = "Real"
    unit: str = ""


@dataclass
class SystemStructure:
    """What an SSD describes, in the terms of cosim.plants.system.

    sources: component -> its FMU (archive entry, or path relative to a bare .ssd). connectors: component ->
    connector name -> Connector. parameters: COMPONENT.VARIABLE -> value (SSV bindings, system level and
    component level). units: unit name -> BaseUnit (ssd:Units). start_time/stop_time: DefaultExperiment.
    """

    name: str
    sources: dict[str, str]
    connectors: dict[str, dict[str, Connector]] = field(default_factory=dict)
    connections: list[Connection] = field(default_factory=list)
    parameters: dict[str, float] = field(default_factory=dict)
    units: dict[str, BaseUnit] = field(default_factory=dict)
    start_time: float | None = None
    stop_time: float | None = None


def read_structure(path: str | os.PathLike, archive_limits: ArchiveLimits | None = None) -> SystemStructure:
    """The SystemStructure of an .ssp archive or a bare .ssd file, checked: SSPFileError naming the file."""
    path = Path(path)
    zipped = _ssd_archive(path, archive_limits)
    try:
        ssd = read_ssd(zipped, validate=True)
        root = etree.parse(io.BytesIO(zipfile.ZipFile(zipped).read(SSD_ENTRY))).getroot()
    except etree.XMLSyntaxError as e:
        raise SSPFileError(f"{path}: {SSD_ENTRY if zipped is path else 'the SSD'} is not well-formed XML: "
                           f"{e}") from e
    except KeyError as e:  # a ParameterBinding source that is not in the archive
        raise SSPFileError(f"{path}: {e.args[0] if e.args else e}") from e
    except Exception as e:  # fmpy raises a plain Exception for a schema violation
        raise SSPFileError(f"{path}: invalid SSD: {' '.join(str(e).split())}") from e
    system = ssd.system
    _refuse_unsupported(path, system)
    components = [e for e in system.elements if isinstance(e, Component)]
    xml_system = root.find("ssd:System", ns)
    structure = SystemStructure(name=system.name or path.stem, sources={},
                                units={u.name: BaseUnit(**{e: getattr(u, e) for e in (*EXPONENTS, "factor",
                                                                                       "offset")})
                                       for u in ssd.units})
    for component, xml in zip(components, xml_system.findall("ssd:Elements/ssd:Component", ns)):
        structure.sources[component.name] = _checked_source(path, component)
        structure.connectors[component.name] = _connectors(xml)
        for binding in component.parameterBindings:
            _bind(structure, binding.parameterValues, prefix=f"{component.name}.")
    for binding in system.parameterBindings:
        _bind(structure, binding.parameterValues, prefix="")
    for connection, xml in zip(system.connections, xml_system.findall("ssd:Connections/ssd:Connection", ns)):
        structure.connections.append(_connection(path, structure, connection, xml))
    experiment = root.find("ssd:DefaultExperiment", ns)
    if experiment is not None:
        start, stop = experiment.get("startTime"), experiment.get("stopTime")
        structure.start_time = float(start) if start is not None else None
        structure.stop_time = float(stop) if stop is not None else None
    return structure


def load_ssp(path: str | os.PathLike, *, archive_limits: ArchiveLimits | None = None,
             plant_options: Mapping[str, Any] | None = None, **system_options: Any) -> System:
    """A System of FMUPlants from an .ssp or bare .ssd: parameter bindings as start values, connections as
    declared; `system_options` go to System.from_fmus (isolated, algorithm, step_size, algebraic_loops, ...)."""
    path = Path(path)
    structure = read_structure(path, archive_limits)
    with one_orphan_scan():  # the archive's folder and each component's: one scan of the temp root
        return _load(path, structure, archive_limits, plant_options, system_options)


def _load(path: Path, structure: SystemStructure, archive_limits: ArchiveLimits | None,
          plant_options: Mapping[str, Any] | None, system_options: Mapping[str, Any]) -> System:
    """load_ssp's System from the read `structure`: the component FMUs extracted from the archive (or next to a
    bare .ssd), their connectors checked, their FMUPlants opened."""
    work = WorkDir(prefix=f"ssp-{path.stem}-")
    try:
        if zipfile.is_zipfile(path):
            wanted = set(structure.sources.values())
            extract_entries(path, work.path, lambda n: n in wanted, "SSP")
            folder = work.path
        else:
            folder = path.parent
        fmus = {name: folder / source for name, source in structure.sources.items()}
        for name, fmu in fmus.items():
            if not fmu.is_file():
                raise SSPFileError(f"{path}: component {name!r} source {structure.sources[name]!r} is missing"
                                   f"{' from the archive' if folder is work.path else f' (no file {fmu})'}")
        interfaces = _check_connectors(path, structure, fmus, archive_limits)
        system = System.from_fmus(fmus, structure.connections, start_values=structure.parameters,
                                  plant_options={"archive_limits": archive_limits, **(plant_options or {})},
                                  interfaces=interfaces, **system_options)
        try:
            system.sha256  # each component digests its file now (and keeps it), before the file goes with `work`
        except BaseException:
            system.close()
            raise
        return system
    finally:
        work.remove()  # each FMUPlant has extracted what it needs into a folder of its own


def describe(path: str | os.PathLike, archive_limits: ArchiveLimits | None = None) -> str:
    """Components (source, connectors with kind, type and unit), connections, parameter bindings and default
    experiment of an .ssp or .ssd, as text for `cosim info`; reads the SSD only (nothing is extracted)."""
    structure = read_structure(path, archive_limits)
    lines = [f"{Path(path).name}: system {structure.name!r} (SSP 1.0), {len(structure.sources)} components, "
             f"{len(structure.connections)} connections"]
    if structure.start_time is not None or structure.stop_time is not None:
        lines.append(f"  default experiment: start={structure.start_time} stop={structure.stop_time}")
    for name, source in structure.sources.items():
        lines.append(f"  component {name}: {source}")
        for cname, c in structure.connectors.get(name, {}).items():
            lines.append(f"    {c.kind:<9} {name}.{cname}  {c.type}{f' [{c.unit}]' if c.unit else ''}")
    for c in structure.connections:
        transform = f"  (factor {c.factor:g}, offset {c.offset:g})" if (c.factor, c.offset) != (1.0, 0.0) else ""
        lines.append(f"  connection {c.start} -> {c.end}{transform}"
                     f"{'  (no unit conversion)' if c.suppress_unit_conversion else ''}")
    lines.extend(f"  parameter {name} = {value:g}" for name, value in structure.parameters.items())
    return "\n".join(lines)


def structure_of(system: System, sources: Mapping[str, str], *, name: str = "system",
                 parameters: Mapping[str, float] | None = None, start_time: float | None = None,
                 stop_time: float | None = None) -> SystemStructure:
    """The SystemStructure of `system`: every component input and output as a connector (types and units from
    its interface), its connections, and the given parameter values and default experiment."""
    connectors: dict[str, dict[str, Connector]] = {}
    for n, plant in system.components.items():
        itf = system.interfaces[n]
        connectors[n] = {v: Connector(kind, itf.types.get(v, "Real"), itf.units.get(v, ""))
                         for kind, names in (("input", plant.input_names), ("output", plant.output_names))
                         for v in names}
    used = {c.unit for cs in connectors.values() for c in cs.values() if c.unit}
    return SystemStructure(name=name, sources=dict(sources), connectors=connectors,
                           connections=list(system.connections), parameters=dict(parameters or {}),
                           units={u: d for u, d in system.unit_definitions.items() if u in used},
                           start_time=start_time, stop_time=stop_time)


def write_fmus_ssp(path: str | os.PathLike, fmus: Mapping[str, str | os.PathLike],
                   connections: Sequence[tuple[str, str]], *, name: str = "system", start_time: float | None = None,
                   stop_time: float | None = None) -> Path:
    """Write the system of the component FMUs `fmus` (name -> .fmu) wired by `connections` (start, end) as an .ssp,
    each FMU stored as resources/FILE: how `cosim build-fmus` ships the distillation train; load_ssp reads it."""
    with System.from_fmus(fmus, connections) as system:
        structure = structure_of(system, {c: f"resources/{Path(f).name}" for c, f in fmus.items()}, name=name,
                                 start_time=start_time, stop_time=stop_time)
    return write_ssp(path, structure, fmus)


def write_ssp(path: str | os.PathLike, structure: SystemStructure, files: Mapping[str, str | os.PathLike]) -> Path:
    """Write `structure` as an .ssp: SystemStructure.ssd and, for each component, its FMU file from `files`
    stored as the entry `structure.sources[component]`."""
    out = check_output_file(path, "ssp file")
    missing = [n for n in structure.sources if n not in files]
    if missing:
        raise VariableError(f"write_ssp {str(out)!r}: no FMU file given for component {missing[0]!r}; files are "
                            f"needed for {', '.join(structure.sources)}")
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(SSD_ENTRY, ssd_xml(structure))
        for name, source in structure.sources.items():
            zf.write(files[name], source)
    return out


def ssd_xml(structure: SystemStructure) -> bytes:
    """SystemStructure.ssd (SSP 1.0) of `structure`, valid against fmpy's copy of the schema."""
    E = {k: f"{{{ns[k]}}}" for k in ("ssd", "ssc", "ssv")}
    root = etree.Element(E["ssd"] + "SystemStructureDescription", nsmap={k: ns[k] for k in ("ssd", "ssc", "ssv")},
                         version="1.0", name=structure.name, generationTool="empc-cosim")
    system = etree.SubElement(root, E["ssd"] + "System", name=structure.name)
    elements = etree.SubElement(system, E["ssd"] + "Elements")
    for name, source in structure.sources.items():
        component = etree.SubElement(elements, E["ssd"] + "Component", name=name, type=FMU_TYPE, source=source)
        connectors = etree.SubElement(component, E["ssd"] + "Connectors")
        for cname, c in structure.connectors.get(name, {}).items():
            xml = etree.SubElement(connectors, E["ssd"] + "Connector", name=cname, kind=c.kind)
            group = TYPE_GROUPS.get(c.type, c.type)  # FMI 3 Float64/Float32 are SSP's Real, units and all
            etree.SubElement(xml, E["ssc"] + group, **({"unit": c.unit} if c.unit and group == "Real" else {}))
        own = {k.split(".", 1)[1]: v for k, v in structure.parameters.items() if k.split(".", 1)[0] == name}
        if own:
            bindings = etree.SubElement(component, E["ssd"] + "ParameterBindings")
            values = etree.SubElement(etree.SubElement(bindings, E["ssd"] + "ParameterBinding"),
                                      E["ssd"] + "ParameterValues")
            pset = etree.SubElement(values, E["ssv"] + "ParameterSet", version="1.0", name=name)
            params = etree.SubElement(pset, E["ssv"] + "Parameters")
            for variable, value in own.items():
                p = etree.SubElement(params, E["ssv"] + "Parameter", name=variable)
                etree.SubElement(p, E["ssv"] + "Real", value=repr(float(value)))
    if structure.connections:
        connections = etree.SubElement(system, E["ssd"] + "Connections")
        for c in structure.connections:
            (se, sc), (ee, ec) = c.start.split(".", 1), c.end.split(".", 1)
            attrs = {"startElement": se, "startConnector": sc, "endElement": ee, "endConnector": ec}
            if c.suppress_unit_conversion:
                attrs["suppressUnitConversion"] = "true"
            xml = etree.SubElement(connections, E["ssd"] + "Connection", **attrs)
            if (c.factor, c.offset) != (1.0, 0.0):
                etree.SubElement(xml, E["ssc"] + "LinearTransformation", factor=repr(c.factor), offset=repr(c.offset))
    if structure.units:
        units = etree.SubElement(root, E["ssd"] + "Units")
        for uname, d in structure.units.items():
            base = {e: str(getattr(d, e)) for e in EXPONENTS if getattr(d, e)}
            base.update({k: repr(getattr(d, k)) for k, default in (("factor", 1.0), ("offset", 0.0))
                         if getattr(d, k) != default})
            etree.SubElement(etree.SubElement(units, E["ssc"] + "Unit", name=uname), E["ssc"] + "BaseUnit", **base)
    if structure.start_time is not None or structure.stop_time is not None:
        etree.SubElement(root, E["ssd"] + "DefaultExperiment",
                         **{k: repr(v) for k, v in (("startTime", structure.start_time),
                                                    ("stopTime", structure.stop_time)) if v is not None})
    return etree.tostring(root, xml_declaration=True, encoding="UTF-8", pretty_print=True)


# -- reading, piece by piece ---------------------------------------------------------------------------------

def _ssd_archive(path: Path, limits: ArchiveLimits | None) -> Path | io.BytesIO:
    """The .ssp itself after the zip checks of an .fmu, or a bare .ssd (with the SSV files its bindings name)
    packed in memory as the archive fmpy's reader expects."""
    if path.suffix.lower() != ".ssd":
        names = check_zip(path, limits, "SSP")
        if SSD_ENTRY not in names:
            raise SSPFileError(f"{path}: no {SSD_ENTRY} at the top level of the archive (an .ssp holds one); "
                               f"entries: {', '.join(names[:8]) or 'none'}")
        return path
    if not path.is_file():
        raise SSPFileError(f"SSD file {str(path)!r} does not exist" if not path.exists()
                           else f"SSD {str(path)!r} is not a regular file")
    text = path.read_bytes()
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as zf:
        zf.writestr(SSD_ENTRY, text)
        for source in _binding_sources(path, text):
            zf.write(path.parent / source, source)
    buffer.seek(0)
    return buffer


def _binding_sources(path: Path, text: bytes) -> list[str]:
    """The SSV/SSM files a bare .ssd's bindings name, each checked as a relative path in its folder."""
    try:
        root = etree.parse(io.BytesIO(text)).getroot()
    except etree.XMLSyntaxError as e:
        raise SSPFileError(f"{path}: not well-formed XML: {e}") from e
    sources = [b.get("source") for b in root.iter(f"{{{ns['ssd']}}}ParameterBinding", f"{{{ns['ssd']}}}"
                                                  "ParameterMapping") if b.get("source")]
    for source in sources:
        _check_relative(path, source, "parameter binding source")
        if not (path.parent / source).is_file():
            raise SSPFileError(f"{path}: parameter binding source {source!r} does not exist next to it")
    return sources


def _check_relative(path: Path, source: str, what: str) -> None:
    parts = PurePosixPath(source).parts
    if (not source or source.startswith("/") or "\\" in source or ":" in source or ".." in parts):
        raise SSPFileError(f"{path}: {what} {source!r} is not a relative path inside the SSP (no '..', URI "
                           f"scheme, drive letter or leading '/'); give it as e.g. resources/model.fmu")


def _refuse_unsupported(path: Path, system: SSDSystem) -> None:
    """Nested systems, signal dictionaries and the system's own connectors are not read yet: refused by name."""
    for element in system.elements:
        if isinstance(element, SSDSystem):
            raise SSPFileError(f"{path}: nested system {element.name!r} is not supported yet; flatten it into "
                               f"components of {system.name!r}")
        if not isinstance(element, Component):
            raise SSPFileError(f"{path}: element {element.name!r} ({type(element).__name__}) is not supported; "
                               f"a system here is made of FMU components")
    for c in system.connections:
        if c.startElement is None or c.endElement is None:
            raise SSPFileError(f"{path}: connection {c.startElement or system.name}.{c.startConnector} -> "
                               f"{c.endElement or system.name}.{c.endConnector} uses a connector of the system "
                               f"itself, which is not supported yet; the system's inputs are its components' "
                               f"unconnected inputs (COMPONENT.VARIABLE)")


def _checked_source(path: Path, component: Component) -> str:
    if component.type not in (None, FMU_TYPE):
        raise SSPFileError(f"{path}: component {component.name!r} has type {component.type!r}; supported: "
                           f"{FMU_TYPE} (an FMU)")
    if not component.source:
        raise SSPFileError(f"{path}: component {component.name!r} has no source")
    _check_relative(path, component.source, f"component {component.name!r} source")
    return component.source


def _connectors(xml: etree._Element) -> dict[str, Connector]:
    out = {}
    for c in xml.findall("ssd:Connectors/ssd:Connector", ns):
        typed = next((t for t in (c.find(f"ssc:{name}", ns) for name in _CONNECTOR_TYPES) if t is not None), None)
        kind = etree.QName(typed).localname if typed is not None else "Real"
        out[c.get("name")] = Connector(c.get("kind"), kind, typed.get("unit", "") if typed is not None else "")
    return out


def _bind(structure: SystemStructure, sets: Sequence[ParameterSet], prefix: str) -> None:
    """SSV parameter values as COMPONENT.VARIABLE start values (Boolean true/false as 1/0)."""
    for pset in sets:
        for p in pset.parameters:
            if p.type in ("Real", "Integer", "Enumeration"):
                structure.parameters[prefix + p.name] = float(p.value)
            elif p.type == "Boolean":
                structure.parameters[prefix + p.name] = 1.0 if p.value in ("true", "1") else 0.0


def _connection(path: Path, structure: SystemStructure, c: Any, xml: etree._Element) -> Connection:
    where = f"{c.startElement}.{c.startConnector} -> {c.endElement}.{c.endConnector}"
    for element, connector in ((c.startElement, c.startConnector), (c.endElement, c.endConnector)):
        declared = structure.connectors.get(element, {})
        if connector not in declared:
            raise VariableError(f"{path}: connection {where}: component {element!r} declares no connector "
                                f"{connector!r}{suggest(connector, declared)} in the SSD; its connectors: "
                                f"{', '.join(declared) or 'none'}")
    t = xml.find("ssc:LinearTransformation", ns)
    factor, offset = (float(t.get("factor", 1.0)), float(t.get("offset", 0.0))) if t is not None else (1.0, 0.0)
    if not (math.isfinite(factor) and math.isfinite(offset)):
        raise SSPFileError(f"{path}: connection {where}: LinearTransformation factor={factor} offset={offset}")
    return Connection(f"{c.startElement}.{c.startConnector}", f"{c.endElement}.{c.endConnector}", factor, offset,
                      xml.get("suppressUnitConversion") == "true")


def _check_connectors(path: Path, structure: SystemStructure, fmus: Mapping[str, Path],
                      limits: ArchiveLimits | None) -> dict[str, Interface]:
    """Every declared connector is a variable of its FMU, of the same kind and type group; the interface of
    each component FMU so read."""
    interfaces = {}
    for name in structure.sources:
        md = _component_description(path, structure, name, fmus[name], limits)
        interfaces[name] = Interface.of_description(md)
        variables = {v.name: v for v in md.modelVariables}
        connectors = structure.connectors.get(name, {})
        for cname, c in connectors.items():
            v = variables.get(cname)
            if v is None:
                raise VariableError(f"{path}: component {name!r} connector {cname!r} is not a variable of "
                                    f"{structure.sources[name]}{suggest(cname, variables)}")
            if c.kind in ("input", "output", "parameter") and v.causality != c.kind:
                raise VariableError(f"{path}: component {name!r} connector {cname!r} has kind {c.kind!r} but the "
                                    f"FMU declares causality {v.causality!r}")
            if TYPE_GROUPS.get(v.type, v.type) != TYPE_GROUPS.get(c.type, c.type):
                raise VariableError(f"{path}: component {name!r} connector {cname!r} is declared {c.type} but the "
                                    f"FMU's variable is {v.type}")
    return interfaces


def _component_description(path: Path, structure: SystemStructure, name: str, fmu: Path,
                           limits: ArchiveLimits | None) -> ModelDescription:
    """The model description of component `name`'s FMU after the archive checks of an .fmu; an SSPFileError
    names the SSP, the component and its source (not the extraction folder)."""
    source = structure.sources[name]
    try:
        check_archive(fmu, limits)
        return read_model_description(fmu, validate=False)
    except Exception as e:  # our FMUFileError, or lxml's and fmpy's errors on a damaged model description
        detail = " ".join(str(e).replace(str(fmu), source).split()) or type(e).__name__
        raise SSPFileError(f"{path}: component {name!r} source {source!r} is not a usable FMU: {detail}") from e
