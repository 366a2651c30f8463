"""FMPy's FMU classes with their C declarations made once per class (cosim.plants.declared): a later instance's
FMI functions carry exactly the declarations FMPy's own class gives them, without FMPy's inspection."""
from __future__ import annotations

import inspect
from pathlib import Path

import pytest
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Model, FMU2Slave
from fmpy.fmi3 import FMU3Model, FMU3Slave

from cosim.plants.declared import Declared2Model, Declared2Slave, Declared3Model, Declared3Slave
from tests.fmu_factory import coupled_me_fmu, cs_system_fmu


def _open(cls: type, fmu: Path, interface: str, unzipdir: Path) -> object:
    md = read_model_description(fmu)
    identifier = getattr(md, interface).modelIdentifier
    return cls(guid=md.guid, unzipDirectory=str(unzipdir), modelIdentifier=identifier, instanceName="x")


def _declarations(fmu: object) -> dict[str, tuple]:
    return {n: (list(f.argnames), tuple(f.argtypes), f.restype) for n, f in fmu._functions.items()}


@pytest.mark.parametrize("ours, theirs, interface, version", [
    (Declared2Slave, FMU2Slave, "coSimulation", 2), (Declared2Model, FMU2Model, "modelExchange", 2),
    (Declared3Slave, FMU3Slave, "coSimulation", 3), (Declared3Model, FMU3Model, "modelExchange", 3)])
def test_later_instances_get_fmpy_s_declarations_without_inspecting(
        ours: type, theirs: type, interface: str, version: int, tmp_path: Path, c3_fmus: dict[str, Path],
        monkeypatch: pytest.MonkeyPatch) -> None:
    fmu = c3_fmus["feedthrough"] if version == 3 else (
        cs_system_fmu("vdp", tmp_path) if interface == "coSimulation" else coupled_me_fmu("lag", tmp_path))
    unzipdir = Path(extract(fmu, str(tmp_path / "x")))
    reference = _open(theirs, fmu, interface, unzipdir)   # FMPy's own _loadFunctions
    first = _open(ours, fmu, interface, unzipdir)        # the class's first instance (or an earlier test's)
    assert ours.__name__ == theirs.__name__ and isinstance(first, theirs)

    def no_inspection(*args: object, **kw: object) -> None:
        raise AssertionError("a later instance must not inspect FMPy's methods again")

    monkeypatch.setattr(inspect, "signature", no_inspection)
    monkeypatch.setattr(inspect, "getmembers", no_inspection)
    later = _open(ours, fmu, interface, unzipdir)
    expected = _declarations(reference)
    assert len(expected) > 20 and _declarations(first) == expected and _declarations(later) == expected
    assert all(later._functions[n] is getattr(later.dll, n) for n in expected)  # this instance's own library
    for f in (reference, first, later):
        f.freeLibrary()
