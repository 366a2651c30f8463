"""Hostile and careless FMUs: archive bombs, libraries from outside the FMU, meaningless model descriptions.
Each is refused before anything is extracted or loaded, in one line naming the entry, variable or reference."""
from __future__ import annotations

import re
import subprocess
import sys
import tempfile
import warnings
import zipfile
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from cosim.errors import FMUFileError, ModelDescriptionWarning, OptionError
from cosim.plants import FMUPlant
from cosim.plants.archive import ArchiveLimits, check_archive
from cosim.plants.fmu import describe
from cosim.plants.isolated import IsolatedPlant
from tests.fmu_factory import rezip


@pytest.fixture
def scratch(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A folder for bad FMUs, with the temp root redirected so 'nothing was extracted' can be checked."""
    temp = tmp_path / "temp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    for variable in ("EMPC_COSIM_FMU_MAX_SIZE", "EMPC_COSIM_FMU_MAX_RATIO", "EMPC_COSIM_FMU_MAX_ENTRIES"):
        monkeypatch.delenv(variable, raising=False)
    (tmp_path / "fmus").mkdir()
    return tmp_path / "fmus"


def _nothing_extracted(scratch: Path) -> bool:
    return not any((scratch.parent / "temp").iterdir())


def with_xml(src: Path, dst: Path, edit: Callable[[str], str], keep: Callable[[str], bool] = lambda n: True) -> Path:
    """Copy the FMU `src` to `dst` with its modelDescription.xml passed through `edit`."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_DEFLATED) as zout:
        for info in zin.infolist():
            if keep(info.filename):
                data = zin.read(info)
                if info.filename == "modelDescription.xml":
                    new = edit(data.decode())
                    assert new != data.decode(), "the edit changed nothing"
                    data = new.encode()
                zout.writestr(info.filename, data)
    return dst


def _bomb(path: Path, megabytes: int, base: Path) -> Path:
    """`base` plus resources/zeros: `megabytes` MiB of zeros, deflated about 1000:1."""
    rezip(base, path)
    with zipfile.ZipFile(path, "a", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("resources/zeros", bytes(megabytes << 20))
    return path


# -- archive limits --------------------------------------------------------------------------------------

def test_compression_bomb_refused_before_extracting(cstr_fmu_file: Path, scratch: Path) -> None:
    """4 MiB of zeros in about 4 KB: ratio ~1000 > the default 200, refused naming the entry."""
    path = _bomb(scratch / "bomb.fmu", 4, cstr_fmu_file)
    info = zipfile.ZipFile(path).getinfo("resources/zeros")
    assert info.file_size / info.compress_size > 500
    with pytest.raises(FMUFileError, match=r"bomb.fmu: entry 'resources/zeros' unpacks \d+ bytes to 4194304 "
                                           r"\(ratio \d+, limit 200\): an archive bomb\?.*"
                                           r"EMPC_COSIM_FMU_MAX_RATIO; nothing extracted"):
        FMUPlant(path)
    assert _nothing_extracted(scratch)
    with FMUPlant(path, archive_limits=ArchiveLimits(max_ratio=2000)) as plant:  # raised: it opens and runs
        plant.advance(1.0)
        assert np.isfinite(plant.get_outputs()).all()


def test_total_size_limit(cstr_fmu_file: Path, scratch: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The total uncompressed size, made small here by a low limit (the default is 2 GiB)."""
    total = sum(i.file_size for i in zipfile.ZipFile(cstr_fmu_file).infolist())
    with pytest.raises(FMUFileError, match=rf"cstr.fmu: the entries unpack to more than {total - 1} bytes "
                                           rf"\(the limit; reached at entry '[^']+'\).*nothing extracted"):
        FMUPlant(cstr_fmu_file, archive_limits=ArchiveLimits(max_size=total - 1))
    check_archive(cstr_fmu_file, ArchiveLimits(max_size=total))  # exactly at the limit is fine
    monkeypatch.setenv("EMPC_COSIM_FMU_MAX_SIZE", str(total - 1))  # the same limit from the environment
    with pytest.raises(FMUFileError, match="EMPC_COSIM_FMU_MAX_SIZE"):
        describe(cstr_fmu_file)
    assert _nothing_extracted(scratch)


def test_entry_count_limit(cstr_fmu_file: Path, scratch: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    n = len(zipfile.ZipFile(cstr_fmu_file).infolist())
    with pytest.raises(FMUFileError, match=rf"cstr.fmu: {n} archive entries, more than the limit of {n - 1}"):
        FMUPlant(cstr_fmu_file, archive_limits=ArchiveLimits(max_entries=n - 1))
    monkeypatch.setenv("EMPC_COSIM_FMU_MAX_ENTRIES", "many")
    with pytest.raises(OptionError, match="EMPC_COSIM_FMU_MAX_ENTRIES='many' is not a number"):
        FMUPlant(cstr_fmu_file)
    with pytest.raises(OptionError, match=r"max_ratio=-1"):
        ArchiveLimits(max_ratio=-1)
    assert _nothing_extracted(scratch)


def test_cli_fmu_limit_option(cstr_fmu_file: Path, tmp_path: Path) -> None:
    """`cosim --fmu-limit` raises (or lowers) a limit for the command, its workers and scenarios."""
    bomb = _bomb(tmp_path / "bomb.fmu", 2, cstr_fmu_file)
    base = [sys.executable, "-m", "cosim"]
    refused = subprocess.run([*base, "info", str(bomb)], capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and refused.stderr.count("\n") == 1 and "resources/zeros" in refused.stderr
    raised = subprocess.run([*base, "--fmu-limit", "ratio=5000", "info", str(bomb)], capture_output=True,
                            text=True, timeout=120)
    assert raised.returncode == 0, raised.stderr
    bad = subprocess.run([*base, "--fmu-limit", "speed=3", "info", str(bomb)], capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and "speed" in bad.stderr and "size, ratio, entries" in bad.stderr


# -- the shared library comes from inside the FMU ---------------------------------------------------------

@pytest.mark.parametrize("identifier", ["{outside}/ball", "../../ball", "sub/ball", "..", "C:ball"])
def test_model_identifier_must_be_a_plain_file_name(c_fmus: dict[str, Path], scratch: Path, identifier: str) -> None:
    """An absolute or relative path as modelIdentifier (and no binaries/) used to load a library from outside
    the FMU: it is refused before anything is extracted, and nothing from outside is loaded."""
    outside = scratch.parent / "outside"
    outside.mkdir()
    with zipfile.ZipFile(c_fmus["ball"]) as zf:
        (outside / "ball.so").write_bytes(zf.read("binaries/linux64/ball.so"))
    ident = identifier.format(outside=outside)
    path = with_xml(c_fmus["ball"], scratch / "elsewhere.fmu",
                    lambda xml: xml.replace('modelIdentifier="ball"', f'modelIdentifier="{ident}"'),
                    keep=lambda n: not n.startswith("binaries/"))
    message = rf"elsewhere.fmu: <ModelExchange modelIdentifier={re.escape(repr(ident))}> is not a plain file name"
    with pytest.raises(FMUFileError, match=message):
        FMUPlant(path)
    with pytest.raises(FMUFileError, match=message):
        describe(path)
    assert _nothing_extracted(scratch)


# -- modelDescription semantics ---------------------------------------------------------------------------

def test_min_greater_than_max(cstr_fmu_file: Path, scratch: Path) -> None:
    path = with_xml(cstr_fmu_file, scratch / "minmax.fmu",
                    lambda xml: xml.replace('name="V" start="10"', 'name="V" max="-1" start="10"'))
    with pytest.raises(FMUFileError, match=r"minmax.fmu: variable 'V' \(valueReference 2\): min=0 > max=-1; "
                                           r"no value is valid"):
        FMUPlant(path)
    assert _nothing_extracted(scratch)


def test_start_outside_min_max_warns(cstr_fmu_file: Path, scratch: Path) -> None:
    path = with_xml(cstr_fmu_file, scratch / "start.fmu",
                    lambda xml: xml.replace('name="V" start="10"', 'max="5" name="V" start="10"'))
    with pytest.warns(ModelDescriptionWarning, match=r"start.fmu: variable 'V' \(valueReference 2\): start 10 "
                                                     r"is outside \[min, max\] = \[0, 5\]"):
        describe(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        describe(cstr_fmu_file)  # our own FMU: no warning
    out = subprocess.run([sys.executable, "-m", "cosim", "info", str(path)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0 and out.stderr == ("cosim info: warning: start.fmu: variable 'V' (valueReference 2): "
                                                  "start 10 is outside [min, max] = [0, 5]\n")
    with pytest.warns(ModelDescriptionWarning, match="start 10 is outside"):  # from the worker process, here
        IsolatedPlant(path).close()


def test_duplicate_value_reference_fmi3(cstr_fmu_file: Path, scratch: Path) -> None:
    """cB given cA's valueReference 5: named, instead of fmpy's bare KeyError ('invalid ...: 6')."""
    path = with_xml(cstr_fmu_file, scratch / "dup.fmu",
                    lambda xml: xml.replace('name="cB" start="1" valueReference="6"',
                                            'name="cB" start="1" valueReference="5"'))
    with pytest.raises(FMUFileError, match=r"dup.fmu: variables 'cA' and 'cB' share valueReference 5; FMI 3 "
                                           r"valueReferences are unique"):
        FMUPlant(path)


def test_dangling_value_reference_fmi3(cstr_fmu_file: Path, scratch: Path) -> None:
    path = with_xml(cstr_fmu_file, scratch / "dangling.fmu",
                    lambda xml: xml.replace('<Output dependencies="6" valueReference="6" />',
                                            '<Output dependencies="6" valueReference="66" />'))
    with pytest.raises(FMUFileError, match=r"dangling.fmu: ModelStructure/Output references valueReference 66, "
                                           r"which no variable has"):
        FMUPlant(path)
    path = with_xml(cstr_fmu_file, scratch / "dep.fmu",
                    lambda xml: xml.replace('dependencies="5 6 1" valueReference="9"',
                                            'dependencies="5 60 1" valueReference="9"', 1))
    with pytest.raises(FMUFileError, match=r"the dependencies of ModelStructure/ContinuousStateDerivative "
                                           r"valueReference 9 references valueReference 60"):
        describe(path)


def test_dangling_and_alias_references_fmi2(c_fmus: dict[str, Path], scratch: Path) -> None:
    path = with_xml(c_fmus["ball"], scratch / "index.fmu",
                    lambda xml: xml.replace('<Unknown index="1"/>', '<Unknown index="17"/>', 1))
    with pytest.raises(FMUFileError, match=r"index.fmu: ModelStructure/Outputs index '17' is not the index of a "
                                           r"model variable \(1..6\)"):
        FMUPlant(path)
    path = with_xml(c_fmus["ball"], scratch / "alias.fmu",  # v shares h's valueReference 0 with another start
                    lambda xml: xml.replace('name="v" valueReference="1"', 'name="v" valueReference="0"'))
    with pytest.raises(FMUFileError, match=r"alias.fmu: variables 'h' and 'v' share Real valueReference 0 "
                                           r"\(aliases\) but declare different start values \(1.0 and 0.0\)"):
        FMUPlant(path)


def test_state_without_derivative_listed(cstr_fmu_file: Path, scratch: Path) -> None:
    """One ContinuousStateDerivative removed: the state count would be 1 where the binary has 2 (was an
    'internal error (FMICallException)' and a traceback from fmpy's CVodeSolver destructor)."""
    path = with_xml(cstr_fmu_file, scratch / "count.fmu",
                    lambda xml: xml.replace('<ContinuousStateDerivative dependencies="5 6 1" valueReference="9" />',
                                            ''))
    with pytest.raises(FMUFileError, match=r"count.fmu: 'der\(cB\)' \(valueReference 9\) is the derivative of "
                                           r"state 'cB', but ModelStructure does not list it"):
        FMUPlant(path)
    path = with_xml(cstr_fmu_file, scratch / "noattr.fmu",
                    lambda xml: xml.replace('<Float64 derivative="6" name="der(cB)"', '<Float64 name="der(cB)"'))
    with pytest.raises(FMUFileError, match=r"noattr.fmu: ModelStructure lists 'der\(cB\)' \(valueReference 9\) "
                                           r"as a state derivative, but it has no derivative attribute"):
        FMUPlant(path)
    assert _nothing_extracted(scratch)


def test_validation_problems_are_one_line(cstr_fmu_file: Path, scratch: Path) -> None:
    """fmpy's schema problems (a list) come back as one line."""
    path = with_xml(cstr_fmu_file, scratch / "unit.fmu", lambda xml: xml.replace('unit="L" />', 'unit="gal" />'))
    with pytest.raises(FMUFileError) as info:
        FMUPlant(path)
    assert "\n" not in str(info.value) and 'The unit "gal" of variable "V"' in str(info.value)


def test_no_destructor_traceback_on_a_bad_state_count(cstr_fmu_file: Path, tmp_path: Path) -> None:
    """`cosim simulate` on the mismatched FMU: exit 2, one line on stderr, no 'Exception ignored'."""
    path = with_xml(cstr_fmu_file, tmp_path / "count.fmu",
                    lambda xml: xml.replace('<ContinuousStateDerivative dependencies="5 6 1" valueReference="9" />',
                                            ''))
    out = subprocess.run([sys.executable, "-m", "cosim", "simulate", str(path), "--stop-time", "1", "--step", "1",
                          "--out", str(tmp_path / "x.csv")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "der(cB)" in out.stderr, out.stderr
    assert not (tmp_path / "x.csv").exists()


def test_no_destructor_traceback_when_the_binary_has_more_states(cstr_fmu_file: Path, tmp_path: Path) -> None:
    """A consistent description of one state over a binary of two: the FMU refuses getContinuousStates while
    fmpy's CVodeSolver is built; a run failure (exit 1) naming it, without fmpy's destructor traceback."""
    path = with_xml(cstr_fmu_file, tmp_path / "one.fmu", lambda xml: xml.replace(
        '<ContinuousStateDerivative dependencies="5 6 1" valueReference="9" />', '').replace(
        '<Float64 derivative="6" name="der(cB)"', '<Float64 name="der(cB)"').replace(
        '<InitialUnknown dependencies="5 6 1" valueReference="9" />', ''))
    out = subprocess.run([sys.executable, "-m", "cosim", "simulate", str(path), "--stop-time", "1", "--step", "1",
                          "--out", str(tmp_path / "x.csv")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 1 and out.stderr.count("\n") == 1, out.stderr
    assert "creating the CVODE solver for the 1 continuous states" in out.stderr
    assert "Exception ignored" not in out.stderr and not (tmp_path / "x.csv").exists()



def _patch_entry(path: Path, name: str, *, flag_bits: int | None = None, method: int | None = None) -> None:
    """Rewrite entry `name`'s general purpose flags or compression method in its local and central headers."""
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as zf:
        local, record = zf.getinfo(name).header_offset, zf.start_dir
    while data[record + 46:record + 46 + len(name)] != name.encode():  # central records, in order
        n, m, k = (int.from_bytes(data[record + i:record + i + 2], "little") for i in (28, 30, 32))
        record += 46 + n + m + k
    for flags_at in (local + 6, record + 8):  # the method follows the flags in both headers
        if flag_bits is not None:
            data[flags_at:flags_at + 2] = flag_bits.to_bytes(2, "little")
        if method is not None:
            data[flags_at + 2:flags_at + 4] = method.to_bytes(2, "little")
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("change, problem", [({"flag_bits": 1}, "is encrypted"),
                                             ({"method": 99}, "uses zip compression method 99, which cannot be read")])
def test_encrypted_or_unreadable_entries_refused(cstr_fmu_file: Path, scratch: Path, change: dict,
                                                 problem: str) -> None:
    for entry in ("modelDescription.xml", "binaries/x86_64-linux/cstr.so"):
        path = rezip(cstr_fmu_file, scratch / "odd.fmu")
        _patch_entry(path, entry, **change)
        with pytest.raises(FMUFileError, match=rf"odd.fmu: entry '{re.escape(entry)}' {problem}.*nothing extracted"):
            FMUPlant(path)
        with pytest.raises(FMUFileError, match=problem):
            describe(path)
        assert _nothing_extracted(scratch)
