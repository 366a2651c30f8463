"""Extraction folders of killed processes are removed by the next one; live owners' folders are kept."""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from cosim.plants import FMUPlant
from cosim.tempdirs import LOCK, WorkDir, one_orphan_scan, remove_orphans

pytestmark = pytest.mark.skipif(os.name != "posix", reason="orphans are detected with flock (POSIX)")
ROOT = Path(__file__).resolve().parents[1]


def _python(code: str, temp: Path, **kw) -> subprocess.Popen:
    """A fresh interpreter running `code` with its temp root at `temp`; its stdout is a pipe."""
    return subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env={**os.environ, "TMPDIR": str(temp)},
                            stdout=subprocess.PIPE, text=True, **kw)


def _killed_owner(temp: Path, code: str) -> Path:
    """The folder that `code` (which prints it) made before the process killed itself with SIGKILL."""
    proc = _python(code + "\nimport os, signal; os.kill(os.getpid(), signal.SIGKILL)", temp)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == -9, out
    path = Path(out.split()[-1])
    assert path.parent == temp and (path / LOCK).is_file()  # left behind: nothing could run at SIGKILL
    return path


def test_only_folders_of_dead_owners_are_removed(tmp_path: Path) -> None:
    dead = _killed_owner(tmp_path, "from cosim.tempdirs import WorkDir; w = WorkDir('fmu-x-'); print(w.path)")
    live = _python("import sys; from cosim.tempdirs import WorkDir; w = WorkDir('fmu-y-'); print(w.path, "
                   "flush=True); sys.stdin.read()", tmp_path, stdin=subprocess.PIPE)
    live_path = Path(live.stdout.readline().strip())
    assert not dead.exists()  # the live process's WorkDir already removed the orphan when it was made
    foreign = tmp_path / "fmu-foreign"  # someone else's folder: no lock file, never touched
    foreign.mkdir()
    try:
        assert remove_orphans(tmp_path) == [] and live_path.is_dir()
    finally:
        live.communicate("", timeout=60)  # exits without remove(): its folder becomes an orphan
    assert remove_orphans(tmp_path) == [live_path]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fmu-foreign"]


def test_workdir_remove_is_idempotent(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    w = WorkDir("fmu-z-")
    assert remove_orphans(tmp_path) == []  # held by us
    w.remove()
    w.remove()
    assert not any(tmp_path.iterdir())


def test_fmu_plant_of_a_killed_process_is_cleaned_up_by_the_next(tmp_path: Path, cstr_fmu_file: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    dead = _killed_owner(tmp_path, f"from cosim.plants import FMUPlant; p = FMUPlant({str(cstr_fmu_file)!r}); "
                                   f"print(p._res.unzipdir)")
    assert (dead / "modelDescription.xml").is_file()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with FMUPlant(cstr_fmu_file) as plant:
        assert not dead.exists() and plant._res.unzipdir.is_dir()
    assert not any(tmp_path.iterdir())


def test_folders_made_in_one_orphan_scan_block_scan_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Inside one_orphan_scan the first folder removes the orphans and the next do not scan again; outside, each
    folder does (an orphan that appears in between is removed by the next folder made outside the block)."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    dead = _killed_owner(tmp_path, "from cosim.tempdirs import WorkDir; w = WorkDir('fmu-x-'); print(w.path)")
    with one_orphan_scan():
        first = WorkDir("fmu-a-")
        assert not dead.exists()
        late = _killed_owner(tmp_path, "from cosim.tempdirs import WorkDir; w = WorkDir('fmu-y-'); print(w.path)")
        with one_orphan_scan():  # nested: still the outer block's one scan
            second = WorkDir("fmu-b-")
        assert late.exists()
    third = WorkDir("fmu-c-")
    assert not late.exists()
    for w in (first, second, third):
        w.remove()
    assert not any(tmp_path.iterdir())
