"""FMUPlant refuses bad files, names and values with the specific cosim.errors class and names the culprit."""
from __future__ import annotations

import re
import shutil
import stat
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cosim.errors import (FMUFileError, FMUPlatformError, OptionError, SimulationError, ValueRangeError,
                          VariableError)
from cosim.plants import FMUPlant
from cosim.plants.fmu import describe
from tests.fmu_factory import c_fmu, rezip

FMI1_XML = ('<?xml version="1.0" encoding="UTF-8"?>\n<fmiModelDescription fmiVersion="1.0" modelName="old" '
            'modelIdentifier="old" guid="{0}" numberOfContinuousStates="0" numberOfEventIndicators="0">'
            '<ModelVariables/></fmiModelDescription>\n')


@pytest.fixture
def scratch(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A folder for bad FMUs, with the temp dir redirected so 'nothing was extracted' can be checked."""
    temp = tmp_path / "temp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    (tmp_path / "fmus").mkdir()
    return tmp_path / "fmus"


def _zip(path: Path, entries: dict[str | zipfile.ZipInfo, str]) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
    return path


def _nothing_extracted(scratch: Path) -> bool:
    return not any((scratch.parent / "temp").iterdir()) and sorted(p.name for p in scratch.parent.iterdir()) == \
        ["fmus", "temp"]


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nowhere.fmu"
    with pytest.raises(FMUFileError, match=re.escape(str(path))):
        FMUPlant(path)


def test_not_a_zip(scratch: Path) -> None:
    path = scratch / "text.fmu"
    path.write_text("not an archive")
    with pytest.raises(FMUFileError, match="text.fmu.*not a zip"):
        FMUPlant(path)


def test_parent_dir_entry_refused_before_extracting(scratch: Path) -> None:
    path = _zip(scratch / "evil.fmu", {"modelDescription.xml": FMI1_XML, "../evil": "pwned"})
    with pytest.raises(FMUFileError, match=r"'\.\./evil'.*outside"):
        FMUPlant(path)
    with pytest.raises(FMUFileError, match=r"'\.\./evil'"):
        describe(path)
    assert not (scratch.parent / "evil").exists() and not (scratch / "evil").exists()
    assert _nothing_extracted(scratch)


def test_absolute_entry_refused(scratch: Path) -> None:
    path = _zip(scratch / "abs.fmu", {"modelDescription.xml": FMI1_XML, "/tmp/empc-abs-evil": "pwned"})
    with pytest.raises(FMUFileError, match="'/tmp/empc-abs-evil'.*absolute"):
        FMUPlant(path)
    assert not Path("/tmp/empc-abs-evil").exists() and _nothing_extracted(scratch)


def test_symlink_entry_refused(scratch: Path) -> None:
    link = zipfile.ZipInfo("resources/passwd")
    link.create_system = 3  # unix, so external_attr carries the mode
    link.external_attr = (stat.S_IFLNK | 0o777) << 16
    path = _zip(scratch / "link.fmu", {"modelDescription.xml": FMI1_XML, link: "/etc/passwd"})
    with pytest.raises(FMUFileError, match="'resources/passwd'.*symbolic link"):
        FMUPlant(path)
    assert _nothing_extracted(scratch)


def test_no_model_description(scratch: Path) -> None:
    path = _zip(scratch / "empty.fmu", {"resources/readme.txt": "hello"})
    with pytest.raises(FMUFileError, match="empty.fmu.*no modelDescription.xml"):
        FMUPlant(path)


def test_invalid_xml(scratch: Path) -> None:
    path = _zip(scratch / "broken.fmu", {"modelDescription.xml": "<fmiModelDescription fmiVersion='2.0'"})
    with pytest.raises(FMUFileError, match="broken.fmu: invalid modelDescription.xml"):
        FMUPlant(path)


def test_unsupported_fmi_version(scratch: Path) -> None:
    path = _zip(scratch / "old.fmu", {"modelDescription.xml": FMI1_XML})
    with pytest.raises(FMUFileError, match=r"old.fmu: fmiVersion='1.0' is not supported; supported FMI "
                                           r"versions: 2.0, 3.x"):
        FMUPlant(path)


def test_no_binary_for_this_platform(c_fmus: dict[str, Path], scratch: Path) -> None:
    """A binary for another platform only (and no sources): the error lists what the FMU has."""
    path = rezip(c_fmus["ball"], scratch / "ball.fmu",
                 rename=lambda n: n.replace("binaries/linux64/ball.so", "binaries/win64/ball.dll"))
    with pytest.raises(FMUPlatformError, match=r"ball.fmu: no binary for this platform \(binaries/linux64/"
                                               r"ball.so\); the FMU has: win64"):
        FMUPlant(path)


def test_source_fmu_is_built_with_cmake(c_fmus: dict[str, Path], tmp_path: Path) -> None:
    """Sources but no binary: fmpy's build_platform_binary (CMake) builds it; the plant then runs as usual."""
    if shutil.which("cmake") is None:
        pytest.skip("cmake is not on PATH (pip install cmake) to build the source FMU")
    source_only = c_fmu("ball", tmp_path, binary=False, sources=True)
    with FMUPlant(source_only) as built, FMUPlant(c_fmus["ball"]) as compiled:
        for plant in (built, compiled):
            plant.advance(1.0)
        np.testing.assert_allclose(built.get_outputs(), compiled.get_outputs(), rtol=1e-9)


def test_source_fmu_without_cmake(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    source_only = c_fmu("ball", tmp_path, binary=False, sources=True)
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(FMUPlatformError, match="ball.fmu: no binary .*needs cmake on PATH"):
        FMUPlant(source_only)


def test_unknown_variable_suggests(cstr_fmu_file: Path) -> None:
    with FMUPlant(cstr_fmu_file) as plant:
        with pytest.raises(VariableError, match="has no variable 'ca'; did you mean 'cA'"):
            plant.set_inputs({"ca": 1.0})
        with pytest.raises(VariableError, match="'kk'; did you mean 'k'"):
            plant.set_parameters({"kk": 1.0})
        with pytest.raises(VariableError, match="no variable 'qq'"):
            FMUPlant(cstr_fmu_file, start_values={"qq": 1.0})


def test_output_as_input(cstr_fmu_file: Path) -> None:
    with FMUPlant(cstr_fmu_file) as plant:
        with pytest.raises(VariableError, match="'cA' .* causality='output'.*not an input; inputs: q"):
            plant.set_inputs({"cA": 0.5})
        with pytest.raises(VariableError, match="'q' .*causality='input'.*not an output"):
            plant.get_outputs(["q"])


def test_fixed_parameter_after_init(c_fmus: dict[str, Path]) -> None:
    with FMUPlant(c_fmus["ball"]) as plant:
        with pytest.raises(VariableError, match="'g' .*variability='fixed'.*reset\\(start_values"):
            plant.set_parameters({"g": 1.62})
        plant.reset({"g": 1.62})  # the way to change it
        plant.advance(1.0)
        np.testing.assert_allclose(plant.get_outputs(["h"]), [1 - 1.62 / 2], rtol=1e-6)


def test_calculated_variable_has_no_start_value(c_fmus: dict[str, Path]) -> None:
    with pytest.raises(VariableError, match="'y' .*initial='calculated'"):
        FMUPlant(c_fmus["nanout"], start_values={"y": 1.0})


def test_values_out_of_range(c_fmus: dict[str, Path], cstr_fmu_file: Path) -> None:
    with FMUPlant(c_fmus["ball"]) as plant:
        with pytest.raises(ValueRangeError, match=r"'e' of ball.fmu: value 1.5 is outside its declared range "
                                                  r"\[0.0, 1.0\]"):
            plant.set_parameters({"e": 1.5})
    with FMUPlant(cstr_fmu_file) as plant:
        with pytest.raises(ValueRangeError, match="'q' .*value nan is not finite"):
            plant.set_inputs({"q": float("nan")})
        with pytest.raises(ValueRangeError, match=r"'q' .*-1.0 is outside .*\[0.0, inf\] L/min"):
            plant.set_inputs({"q": -1.0})
        with pytest.raises(ValueRangeError, match="'cA' .*-0.5 is outside"):
            plant.add_to_state([-0.6, 0.0])
        plant.advance(1.0)
        with pytest.raises(ValueRangeError, match="t_next=0.5.*before the plant time 1.0"):
            plant.advance(0.5)


def test_interface_not_offered(cstr_fmu_file: Path) -> None:
    with pytest.raises(OptionError, match="interface='CoSimulation', but cstr.fmu offers only ModelExchange"):
        FMUPlant(cstr_fmu_file, interface="CoSimulation")
    with pytest.raises(OptionError, match="interface='ME'; valid"):
        FMUPlant(cstr_fmu_file, interface="ME")


def test_cvode_failure_reports_time_and_log(c_fmus: dict[str, Path]) -> None:
    """x' = x^2, x(0) = 1 blows up at t = 1; from x > 1e5 the FMU's fmi2GetDerivatives fails, CVODE gives up
    just before t = 1, and the message has CVODE's time, the FMI error and the FMU's log.
    """
    with FMUPlant(c_fmus["blowup"]) as plant:
        plant.advance(0.5)
        with pytest.raises(SimulationError) as info:
            plant.advance(2.0)
    message = str(info.value)
    assert "blowup.fmu: CVODE failed advancing from t=0.5 to t=2.0" in message
    t_fail = float(re.search(r"At t = ([0-9.e+-]+)", message).group(1))
    assert 0.999 < t_fail < 1.0
    assert "fmi2GetDerivatives failed with status 3 (error)" in message
    assert "[ERROR] logStatusError: x = 1" in message and "has blown up" in message


def test_nan_output_named(c_fmus: dict[str, Path]) -> None:
    with FMUPlant(c_fmus["nanout"]) as plant:
        plant.advance(1.0)
        with pytest.raises(SimulationError, match=r"nanout.fmu: non-finite output\(s\) y=nan at t=1.25"):
            plant.advance(1.25)


def test_logger_receives_fmu_messages(c_fmus: dict[str, Path]) -> None:
    lines: list[str] = []
    with FMUPlant(c_fmus["ball"], logger=lines.append, instance_name="ball1") as plant:
        assert lines == ["[OK] logAll: instantiated ball1"] and plant.log == tuple(lines)
