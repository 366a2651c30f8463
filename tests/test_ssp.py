"""cosim.ssp: a System written as .ssp and read back (structure and results equal), bare .ssd files with SSV
bindings, what fmpy's reader skips (LinearTransformation, units, DefaultExperiment), and bad SSPs refused."""
from __future__ import annotations

import shutil
import zipfile
from pathlib import Path

import attrs
import numpy as np
import pytest
from fmpy.ssp.ssd import read_ssd

from cosim.errors import FMUFileError, VariableError
from cosim.plants.archive import ArchiveLimits
from cosim.plants.system import Connection, System
from cosim.ssp import SSD_ENTRY, describe, load_ssp, read_structure, ssd_xml, structure_of, write_ssp
from tests.fmu_factory import cs_system_fmu


@pytest.fixture(scope="module")
def fmus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("ssp_fmus")
    return {"osc": cs_system_fmu("vdp", out), "fb": cs_system_fmu("gain", out)}


CONNECTIONS = [Connection("osc.x", "fb.u", factor=2.0, offset=0.25), Connection("fb.y", "osc.u")]


@pytest.fixture(scope="module")
def ssp(fmus: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    with System.from_fmus(fmus, CONNECTIONS) as s:
        structure = structure_of(s, {n: f"resources/{n}.fmu" for n in fmus}, name="vdp_feedback",
                                 parameters={"fb.k": -0.5, "osc.mu": 1.5}, start_time=0.0, stop_time=2.0)
    return write_ssp(tmp_path_factory.mktemp("ssp") / "vdp.ssp", structure, fmus)


def run(s: System, n: int = 300, h: float = 1e-3) -> np.ndarray:
    rows = []
    for k in range(1, n + 1):
        s.advance(k * h)
        rows.append(s.get_outputs())
    s.close()
    return np.array(rows)


def as_tuple(structure: object) -> tuple:
    """A structure's fields with fmpy's BaseUnit (compared by identity) as plain values."""
    d = dict(vars(structure))
    d["units"] = {u: attrs.asdict(b) for u, b in d["units"].items()}
    return tuple(sorted(d.items()))


def test_round_trip_keeps_structure_and_results(ssp: Path, fmus: dict[str, Path], tmp_path: Path) -> None:
    read_ssd(ssp, validate=True)   # fmpy's schema accepts what we write
    structure = read_structure(ssp)
    assert structure.name == "vdp_feedback" and structure.sources == {"osc": "resources/osc.fmu",
                                                                      "fb": "resources/fb.fmu"}
    assert structure.connections == CONNECTIONS    # incl. the LinearTransformation fmpy's reader skips
    assert structure.parameters == {"fb.k": -0.5, "osc.mu": 1.5}
    assert (structure.start_time, structure.stop_time) == (0.0, 2.0)
    assert structure.connectors["osc"]["v"].unit == "m/s" and structure.connectors["fb"]["hold"].type == "Boolean"
    assert attrs.asdict(structure.units["m/s"])["s"] == -1
    again = write_ssp(tmp_path / "again.ssp", structure, fmus)
    assert as_tuple(read_structure(again)) == as_tuple(structure)
    loaded = run(load_ssp(again, step_size=1e-3))
    direct = run(System.from_fmus(fmus, CONNECTIONS, start_values={"fb.k": -0.5, "osc.mu": 1.5}, step_size=1e-3))
    np.testing.assert_array_equal(loaded, direct)
    plain = run(System.from_fmus(fmus, CONNECTIONS, step_size=1e-3))
    assert np.max(np.abs(plain - direct)) > 1e-3   # the bindings did change the run


def test_bare_ssd_with_an_ssv_file(ssp: Path, fmus: dict[str, Path], tmp_path: Path) -> None:
    structure = read_structure(ssp)
    structure.parameters = {}
    xml = ssd_xml(structure).decode().replace(
        "<ssd:Elements>", '<ssd:ParameterBindings><ssd:ParameterBinding source="params/k.ssv"/>'
        "</ssd:ParameterBindings><ssd:Elements>")
    (tmp_path / "resources").mkdir()
    (tmp_path / "params").mkdir()
    for n, f in fmus.items():
        shutil.copy(f, tmp_path / "resources" / f"{n}.fmu")
    (tmp_path / "params" / "k.ssv").write_text(
        '<?xml version="1.0" encoding="UTF-8"?>\n<ssv:ParameterSet xmlns:ssv='
        '"http://ssp-standard.org/SSP1/SystemStructureParameterValues" version="1.0" name="k"><ssv:Parameters>'
        '<ssv:Parameter name="fb.k"><ssv:Real value="-0.5"/></ssv:Parameter></ssv:Parameters></ssv:ParameterSet>')
    bare = tmp_path / "system.ssd"
    bare.write_text(xml)
    assert read_structure(bare).parameters == {"fb.k": -0.5}    # a system-level binding: COMPONENT.VARIABLE
    s = load_ssp(bare, step_size=1e-3)
    s.set_parameters({"osc.mu": 1.5})
    direct = System.from_fmus(fmus, CONNECTIONS, start_values={"fb.k": -0.5}, step_size=1e-3)
    direct.set_parameters({"osc.mu": 1.5})
    np.testing.assert_array_equal(run(s), run(direct))


def rewrite(ssp: Path, out: Path, edit=lambda xml: xml, drop: str | None = None, extra: dict | None = None) -> Path:
    """A copy of `ssp` with its SSD edited, an entry dropped, or entries added."""
    with zipfile.ZipFile(ssp) as zin, zipfile.ZipFile(out, "w") as zout:
        for info in zin.infolist():
            if info.filename == drop:
                continue
            data = zin.read(info)
            zout.writestr(info.filename, edit(data.decode()).encode() if info.filename == SSD_ENTRY else data)
        for name, data in (extra or {}).items():
            zout.writestr(name, data)
    return out


@pytest.mark.parametrize("edit, drop, error, message", [
    (lambda x: x, "resources/fb.fmu", FMUFileError, r"component 'fb' source 'resources/fb.fmu' is missing from "
                                                    r"the archive"),
    (lambda x: x.replace("</ssd:System>", "<ssd:System"), None, FMUFileError, "is not well-formed XML"),
    (lambda x: x.replace('kind="output"', 'kind="sideways"', 1), None, FMUFileError, "invalid SSD: .*sideways"),
    (lambda x: x.replace('source="resources/fb.fmu"', 'source="../fb.fmu"'), None, FMUFileError,
     r"component 'fb' source '../fb.fmu' is not a relative path inside the SSP"),
    (lambda x: x.replace('source="resources/fb.fmu"', 'source="file:///tmp/fb.fmu"'), None, FMUFileError,
     "is not a relative path"),
    (lambda x: x.replace('endConnector="u"', 'endConnector="uu"', 1), None, VariableError,
     r"connection osc.x -> fb.uu: component 'fb' declares no connector 'uu' \(did you mean 'u'\?\)"),
    (lambda x: x.replace('name="hold"', 'name="halt"'), None, VariableError,
     r"component 'fb' connector 'halt' is not a variable of resources/fb.fmu"),
    (lambda x: x.replace('<ssd:Connector name="v" kind="output">', '<ssd:Connector name="v" kind="input">'), None,
     VariableError, r"component 'osc' connector 'v' has kind 'input' but the FMU declares causality 'output'"),
    (lambda x: x.replace('endElement="fb" endConnector="u"', 'endConnector="u"'), None, FMUFileError,
     "uses a connector of the system itself, which is not supported yet"),
    (lambda x: x.replace('type="application/x-fmu-sharedlibrary" source="resources/fb.fmu"',
                         'type="application/x-ssp-package" source="resources/fb.fmu"'), None, FMUFileError,
     "component 'fb' has type 'application/x-ssp-package'; supported: application/x-fmu-sharedlibrary"),
])
def test_bad_ssp_is_refused_before_the_run(ssp: Path, tmp_path: Path, edit, drop, error, message) -> None:
    bad = rewrite(ssp, tmp_path / "bad.ssp", edit, drop)
    with pytest.raises(error, match=message):
        load_ssp(bad)


def test_archive_checks_of_an_fmu_apply(ssp: Path, tmp_path: Path) -> None:
    with pytest.raises(FMUFileError, match="archive entries, more than the limit of 2"):
        read_structure(ssp, ArchiveLimits(max_entries=2))
    with pytest.raises(FMUFileError, match=r"unsafe entry '../evil'"):
        read_structure(rewrite(ssp, tmp_path / "evil.ssp", extra={"../evil": b"x"}))
    with pytest.raises(FMUFileError, match=f"no {SSD_ENTRY} at the top level"):
        read_structure(rewrite(ssp, tmp_path / "empty.ssp", drop=SSD_ENTRY))
    (tmp_path / "text.ssp").write_text("not a zip")
    with pytest.raises(FMUFileError, match="not a zip archive"):
        read_structure(tmp_path / "text.ssp")
    with pytest.raises(FMUFileError, match="does not exist"):
        read_structure(tmp_path / "missing.ssd")


def test_write_needs_every_component_file(ssp: Path, fmus: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(VariableError, match="no FMU file given for component 'fb'"):
        write_ssp(tmp_path / "x.ssp", read_structure(ssp), {"osc": fmus["osc"]})


def test_describe_lists_components_connectors_and_connections(ssp: Path) -> None:
    text = describe(ssp)
    assert text.splitlines()[0] == "vdp.ssp: system 'vdp_feedback' (SSP 1.0), 2 components, 2 connections"
    for line in ("  default experiment: start=0.0 stop=2.0", "  component osc: resources/osc.fmu",
                 "    output    osc.v  Real [m/s]", "    input     fb.hold  Boolean",
                 "  connection osc.x -> fb.u  (factor 2, offset 0.25)", "  parameter fb.k = -0.5"):
        assert line in text.splitlines()


def test_fmi3_float64_connector_keeps_its_unit(c3_fmus: dict[str, Path], tmp_path: Path) -> None:
    """An FMI 3 component's Float64 connectors are written as ssc:Real with their unit, and read back so."""
    fmus = {"ft": c3_fmus["feedthrough"]}
    with System.from_fmus(fmus, plant_options={"interface": "CoSimulation"}) as s:
        assert s.interfaces["ft"].types["u"] == "Float64"
        structure = structure_of(s, {"ft": "resources/ft.fmu"}, name="fmi3")
    back = read_structure(write_ssp(tmp_path / "fmi3.ssp", structure, fmus))
    assert {n: (c.kind, c.type, c.unit) for n, c in back.connectors["ft"].items()} == {
        "u": ("input", "Real", "m"), "x": ("output", "Real", ""), "y": ("output", "Real", "m")}
