"""FMUPlant refuses bad files, names and values with the specific cosim.errors class and names the culprit."""
from __future__ import annotations

import math
import os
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
        with pytest.raises(VariableError, match=r"has no variable 'ca' \(did you mean 'cA'\?\); inputs: q$"):
            plant.set_inputs({"ca": 1.0})
        with pytest.raises(VariableError, match=r"'kk' \(did you mean 'k'\?\); tunable parameters: .*\bk\b"):
            plant.set_parameters({"kk": 1.0})
        with pytest.raises(VariableError, match="has no variable 'y1'; outputs: cA, cB$"):
            plant.get_outputs(["y1"])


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


# -- unreadable, truncated and corrupt files -------------------------------------------------------------

def test_directory_as_path(cstr_fmu_file: Path, tmp_path: Path) -> None:
    """An extracted FMU folder is refused by name (FMUPlant takes the .fmu file)."""
    folder = tmp_path / "cstr_extracted"
    with zipfile.ZipFile(cstr_fmu_file) as zf:
        zf.extractall(folder)
    with pytest.raises(FMUFileError, match=r"cstr_extracted' is a directory; give the .fmu file itself \(a zip "
                                           r"archive\), not an extracted FMU folder"):
        FMUPlant(folder)


def test_unreadable_file(cstr_fmu_file: Path, scratch: Path) -> None:
    """Mode 000: refused before anything is read, naming the file, its mode and the remedy."""
    if os.geteuid() == 0:
        pytest.skip("running as root, which reads a mode-000 file anyway (the message is checked by "
                    "test_unreadable_file_message)")
    path = scratch / "locked.fmu"
    shutil.copy(cstr_fmu_file, path)
    path.chmod(0)
    try:
        with pytest.raises(FMUFileError, match=r"locked.fmu' is not readable by this process \(mode ----------"):
            FMUPlant(path)
    finally:
        path.chmod(0o644)
    assert _nothing_extracted(scratch)


def test_unreadable_file_message(cstr_fmu_file: Path, scratch: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The same check as root (os.access is what a non-root user would get)."""
    path = scratch / "locked.fmu"
    shutil.copy(cstr_fmu_file, path)
    path.chmod(0)
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if Path(p) == path else real_access(p, mode, **kw))
    with pytest.raises(FMUFileError, match=r"locked.fmu' is not readable by this process \(mode ----------, "
                                           r"owner uid \d+\); it must be readable, e.g. chmod u\+r"):
        FMUPlant(path)
    assert _nothing_extracted(scratch)


def test_truncated_fmu(cstr_fmu_file: Path, scratch: Path) -> None:
    """A valid FMU cut in half has lost its central directory: 'truncated or corrupt', not 'not a zip'."""
    data = cstr_fmu_file.read_bytes()
    path = scratch / "half.fmu"
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(FMUFileError, match=rf"half.fmu' is truncated or corrupt: it starts like a zip archive "
                                           rf"but has no central directory at its end \({len(data) // 2} bytes\); "
                                           rf"copy or build the FMU again"):
        FMUPlant(path)
    assert _nothing_extracted(scratch)


def test_corrupt_entry(cstr_fmu_file: Path, scratch: Path) -> None:
    """Bytes flipped inside the binary (the directory intact): extraction fails, the error names the file
    and the entry, and the half-extracted folder is removed."""
    path = scratch / "flipped.fmu"
    data = bytearray(cstr_fmu_file.read_bytes())
    with zipfile.ZipFile(cstr_fmu_file) as zf:
        info = next(i for i in zf.infolist() if i.filename.startswith("binaries/"))
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)  # local header, then data
    for i in range(start + info.compress_size // 3, start + info.compress_size // 3 + 64):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(FMUFileError, match=rf"flipped.fmu: the archive is corrupt, extracting entry "
                                           rf"'{re.escape(info.filename)}' failed: .*; copy or build the FMU again"):
        FMUPlant(path)
    assert _nothing_extracted(scratch)


# -- values and names ------------------------------------------------------------------------------------

@pytest.mark.parametrize("value, problem", [(math.inf, "value inf is not finite"),
                                            (-math.inf, "value -inf is not finite"),
                                            (math.nan, "value nan is not finite"),
                                            ("fast", "'fast' is not a number"),
                                            (np.array([1.0, 2.0]), r"array\(\[1., 2.\]\) is not a number")])
def test_non_finite_and_non_numeric_values(cstr_fmu_file: Path, value: object, problem: str) -> None:
    """Inputs, parameters and start values: each refusal names the variable and the valid range; a refused
    value is not applied (the held one stays, also on the fast path for unchanged values)."""
    with FMUPlant(cstr_fmu_file) as plant:
        plant.set_inputs({"q": 0.8})
        with pytest.raises(ValueRangeError, match=rf"'q' of cstr.fmu: {problem}; valid: a finite number in "
                                                  rf"\[0.0, inf\] L/min"):
            plant.set_inputs({"q": value})
        k = plant.variables["k"]
        with pytest.raises(ValueRangeError, match=rf"'k' of cstr.fmu: {problem}; valid: a finite number in "
                                                  rf"\[{k.min}, {k.max}\] {k.unit}"):
            plant.set_parameters({"k": value})
        with pytest.raises(ValueRangeError, match=rf"'cA' of cstr.fmu: {problem}"):
            plant.reset(start_values={"cA": value})
        plant.set_inputs({"q": 0.8})  # unchanged: accepted without a call
        assert plant._held["q"] == 0.8
    with pytest.raises(ValueRangeError, match=rf"'V' of cstr.fmu: {problem}"):
        FMUPlant(cstr_fmu_file, start_values={"V": value})


def test_out_of_range_and_non_integer_values(c_fmus: dict[str, Path], cstr_fmu_file: Path) -> None:
    with pytest.raises(ValueRangeError, match=r"'e' of ball.fmu: value 1.5 is outside its declared range "
                                              r"\[0.0, 1.0\]"):
        FMUPlant(c_fmus["ball"], start_values={"e": 1.5})
    with FMUPlant(c_fmus["ball"]) as plant:
        with pytest.raises(ValueRangeError, match=r"'e' of ball.fmu: value -0.1 is outside .*\[0.0, 1.0\]"):
            plant.reset({"e": -0.1})
        with pytest.raises(ValueRangeError, match=r"'e' of ball.fmu: value inf is not finite; valid: a finite "
                                                  r"number in \[0.0, 1.0\]"):
            plant.set_parameters({"e": math.inf})
    with FMUPlant(c_fmus["timer"]) as plant:
        with pytest.raises(ValueRangeError, match=r"'gain' of timer.fmu is Integer; 1.5 is not an integer value; "
                                                  r"valid: a finite integer in \[-inf, inf\]"):
            plant.set_inputs({"u": 0.0, "gain": 1.5})
        plant.set_inputs({"u": 0.0, "gain": 2})  # integral floats and ints are fine
    with FMUPlant(cstr_fmu_file) as plant:
        plant.set_inputs({"q": 1.0})
        with pytest.raises(ValueRangeError, match=r"'q' .*value -1e-09 is outside its declared range "
                                                  r"\[0.0, inf\] L/min"):
            plant.set_inputs({"q": -1e-9})  # changed after a valid value: checked again
        with pytest.raises(ValueRangeError, match=r"'cB' of cstr.fmu: value nan is not finite"):
            plant.set_state([0.5, math.nan])


def test_start_values_of_unknown_names(cstr_fmu_file: Path, c_fmus: dict[str, Path]) -> None:
    """Unknown start names, in the constructor and in reset: close names suggested, settable ones listed."""
    settable = r"settable start values: q, V, k, cAf, cA, cB$"
    with pytest.raises(VariableError, match=rf"cstr.fmu has no variable 'qq' \(did you mean 'q'\?\); {settable}"):
        FMUPlant(cstr_fmu_file, start_values={"qq": 1.0})
    with FMUPlant(cstr_fmu_file) as plant:
        with pytest.raises(VariableError, match=rf"has no variable 'CA0'; {settable}"):
            plant.reset(start_values={"CA0": 0.2})
        with pytest.raises(VariableError, match=r"'der\(cA\)' of cstr.fmu has causality='local'.*initial="):
            plant.reset(start_values={"der(cA)": 0.0})
        plant.advance(0.5)  # the plant is still usable after the refusals
    with pytest.raises(VariableError, match=r"ball.fmu has no variable 'G' \(did you mean 'g'\?\)"):
        FMUPlant(c_fmus["ball"], start_values={"G": 1.62})
