"""Hostile cases about writing results (issue 32), run as a user would (`python3 -m cosim` in a child process,
real signals): --out at a device, a FIFO or a link; Ctrl-C during a run and the rerun after it; runs too large
for memory; NaN in JSON; the units of every column.

Each is exit 2 (bad input) or 1 (a failed or stopped run) with one line on stderr, no traceback, nothing
written outside --out, no process or temporary folder left behind, every finished row kept."""
from __future__ import annotations

import csv
import os
import signal
import stat
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cosim.results import Result, json_text, write_json_atomic
from tests.children import cosim, one_line, start, strict_json

STEP = ["--stop-time", "3", "--step", "1"]
CSTR_ROWS = 4  # t = 0, 1, 2, 3


def rows(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        return list(csv.reader(f))


# -- 1. --out at a device, a FIFO, a symbolic link ---------------------------------------------------------

def test_out_at_dev_null_is_written_through(cstr_fmu: Path, tmp_path: Path) -> None:
    """`--out /dev/null` discards the CSV, as a user means it; the device stays a device."""
    out = cosim("--quiet", "simulate", cstr_fmu, *STEP, "--out", "/dev/null", tmp=tmp_path / "tmp",
                cwd=tmp_path / "cwd")
    assert out.returncode == 0 and out.stderr == "", out.stderr
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    assert list((tmp_path / "tmp").iterdir()) == [] and list((tmp_path / "cwd").iterdir()) == []


def test_out_at_a_fifo_is_written_through(cstr_fmu: Path, tmp_path: Path) -> None:
    """A FIFO's reader gets the whole CSV; the FIFO stays a FIFO (no regular file in its place)."""
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()))
    reader.start()
    out = cosim("--quiet", "simulate", cstr_fmu, *STEP, "--out", fifo, tmp=tmp_path / "tmp", cwd=tmp_path / "cwd")
    reader.join(timeout=60)
    assert out.returncode == 0 and out.stderr == "", out.stderr
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    lines = got[0].decode().splitlines()
    assert lines[0] == "time,cA,cB,u:q" and len(lines) == 1 + CSTR_ROWS  # q at its declared start
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cwd", "pipe.csv", "tmp"]


@pytest.mark.parametrize("target_exists", [True, False], ids=["link", "dangling link"])
def test_out_at_a_link_writes_its_target(cstr_fmu: Path, tmp_path: Path, target_exists: bool) -> None:
    """A symbolic link is followed, as the shell's `>` does: the target gets the CSV (atomically, in its folder),
    the link stays a link."""
    (tmp_path / "data").mkdir()
    target = tmp_path / "data" / "target.csv"
    if target_exists:
        target.write_text("old\n")
    link = tmp_path / "link.csv"
    link.symlink_to(target)
    out = cosim("--quiet", "simulate", cstr_fmu, *STEP, "--out", link, tmp=tmp_path / "tmp", cwd=tmp_path / "cwd")
    assert out.returncode == 0 and out.stderr == "", out.stderr
    assert link.is_symlink() and os.readlink(link) == str(target)
    table = rows(target)
    assert table[0] == ["time", "cA", "cB", "u:q"] and len(table) == 1 + CSTR_ROWS
    assert [p.name for p in (tmp_path / "data").iterdir()] == ["target.csv"]  # no temporary file left


@pytest.mark.parametrize("kind", ["socket", "block device"])
def test_out_at_a_socket_or_block_device_is_refused(cstr_fmu: Path, tmp_path: Path, kind: str) -> None:
    """What cannot take a CSV (a socket), or must not (a disk), is refused up front, naming option and path."""
    if kind == "socket":
        import socket
        node = tmp_path / "sock"
        server = socket.socket(socket.AF_UNIX)
        server.bind(str(node))
    else:
        node = next((Path(p) for p in ("/dev/loop0", "/dev/sda", "/dev/vda") if Path(p).is_block_device()), None)
        if node is None:
            pytest.skip("no block device to point at")
    out = cosim("simulate", cstr_fmu, *STEP, "--out", node, tmp=tmp_path / "tmp", cwd=tmp_path / "cwd")
    assert out.returncode == 2
    one_line(out.stderr, f"--out '{node}' is a {kind}; give a regular file, a FIFO or a character device such as "
                         f"/dev/null")
    assert not stat.S_ISREG(os.stat(node).st_mode)


def test_out_folder_through_a_link_keeps_the_link(tmp_path: Path) -> None:
    """A run folder given as a link to a folder: the files land in the target, the link stays; a dangling link
    is refused naming it (its target may be an unmounted disk's folder)."""
    (tmp_path / "real").mkdir()
    (tmp_path / "runs").symlink_to(tmp_path / "real")
    out = cosim("--quiet", "run", "cstr_closed_loop", "--steps", "2", "--N", "20", "--out", tmp_path / "runs",
                tmp=tmp_path / "tmp", cwd=tmp_path / "cwd")
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "runs").is_symlink()
    assert sorted(p.name for p in (tmp_path / "real").iterdir()) == ["closed_loop.png", "manifest.json",
                                                                      "result.csv", "result.npz", "summary.json"]
    (tmp_path / "gone").symlink_to(tmp_path / "missing")
    out = cosim("run", "cstr_closed_loop", "--out", tmp_path / "gone", tmp=tmp_path / "tmp", cwd=tmp_path / "cwd")
    assert out.returncode == 2
    one_line(out.stderr, f"--out '{tmp_path / 'gone'}' is a symbolic link to '{tmp_path / 'missing'}', which does "
                         f"not exist")
    assert not (tmp_path / "missing").exists()


# -- 2. Ctrl-C ---------------------------------------------------------------------------------------------

def _interrupt(args: list[str | Path], tmp: Path, cwd: Path, ready, presses: int = 1) -> tuple[int, str, float]:
    """Start `cosim ARGS`, wait for `ready()`, press Ctrl-C `presses` times (SIGINT to the process group, as a
    terminal sends it); (exit code, stderr, seconds from the first press to the exit)."""
    proc = start(*args, tmp=tmp, cwd=cwd, stdout=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while not ready():
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "never ready"
            time.sleep(0.02)
        t0 = time.monotonic()
        for _ in range(presses):
            os.killpg(proc.pid, signal.SIGINT)
            time.sleep(0.05)
        _, stderr = proc.communicate(timeout=60)
        return proc.returncode, stderr, time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _group_gone(tmp: Path) -> None:
    """No process of ours and no temporary folder left (the worker's folder is under TMPDIR)."""
    assert list(tmp.iterdir()) == []


@pytest.mark.parametrize("presses", [1, 3], ids=["ctrl-c", "ctrl-c x3"])
def test_ctrl_c_during_simulate_keeps_every_finished_row(cstr_fmu: Path, tmp_path: Path, presses: int) -> None:
    """One press stops `cosim simulate` at once (more change nothing): exit 1, one line saying how many rows
    were kept; the CSV holds exactly those rows, consecutive from t = 0; no worker or folder left."""
    out, tmp = tmp_path / "run.csv", tmp_path / "tmp"

    def stepping() -> bool:  # the worker has its rows file: it steps; let it make some rows
        if not any(tmp.glob("isolated-*/sampled-rows.f64")):
            return False
        time.sleep(1.0)
        return True
    code, stderr, seconds = _interrupt(["--quiet", "simulate", cstr_fmu, "--stop-time", "1e6", "--step", "0.01",
                                        "--max-steps", "100000000", "--out", out], tmp, tmp_path / "cwd", stepping,
                                       presses)
    assert code == 1 and seconds < 20
    one_line(stderr, "cosim simulate: error: interrupted by SIGINT (Ctrl-C)")
    kept = int(stderr.split("; the ")[-1].split(" rows")[0])
    table = rows(out)
    assert table[0] == ["time", "cA", "cB", "u:q"] and len(table) == 1 + kept and kept > 10
    times = np.array([float(r[0]) for r in table[1:]])
    np.testing.assert_allclose(times, 0.01 * np.arange(kept), rtol=0, atol=1e-9)
    assert all(len(r) == 4 and all(v != "" for v in r[:3]) for r in table[1:])  # outputs at every kept instant
    _group_gone(tmp)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cwd", "run.csv", "tmp"]


def test_ctrl_c_during_a_closed_loop_then_a_rerun(tmp_path: Path) -> None:
    """A finished run, then a rerun into the same folder stopped by one Ctrl-C: exit 1, one line, no traceback;
    the folder holds the rerun alone: every finished step in result.csv and result.npz, the manifest "interrupted",
    the previous run's summary.json and figure gone (they describe another run), the user's files kept (other
    names are never judged); nothing beside."""
    folder, tmp = tmp_path / "D", tmp_path / "tmp"
    folder.mkdir()
    (folder / "notes.txt").write_text("the user's, older than any run: kept")
    first = cosim("--quiet", "run", "cstr_closed_loop", "--steps", "3", "--N", "20", "--out", folder, tmp=tmp,
                  cwd=tmp_path / "cwd")
    assert first.returncode == 0, first.stderr
    assert {"summary.json", "closed_loop.png"} <= {p.name for p in folder.iterdir()}
    (folder / "analysis.py").write_text("# the user's, written after the first run: never judged, kept")
    partial = folder / ".partial-run" / "result.csv"
    code, stderr, seconds = _interrupt(["--quiet", "run", "cstr_closed_loop", "--steps", "50", "--out", folder],
                                       tmp, tmp_path / "cwd",
                                       lambda: partial.is_file() and partial.read_text().count("\n") >= 4)
    assert code == 1 and seconds < 30
    one_line(stderr, "cosim run: error: interrupted by SIGINT (Ctrl-C); the finished rows are kept")
    assert sorted(p.name for p in folder.iterdir()) == ["analysis.py", "manifest.json", "notes.txt", "result.csv",
                                                        "result.npz"]
    manifest = strict_json((folder / "manifest.json").read_text())
    assert manifest["status"] == "interrupted" and manifest["n_steps"] == 50
    done = manifest["steps_done"]
    assert 3 <= done < 50
    table = rows(folder / "result.csv")
    assert len(table) == 1 + done  # a row per finished step, none of the first run's
    assert [float(r[0]) for r in table[1:]] == [float(k) for k in range(done)]
    assert all(r[table[0].index("status")] == "Solve_Succeeded" for r in table[1:])  # no solve cut short
    result = Result.from_npz(folder / "result.npz")
    assert result.n_steps == done and len(result.time) == done
    np.testing.assert_array_equal(result.inputs[:, 0], [float(r[table[0].index("u:q")]) for r in table[1:]])
    _group_gone(tmp)
    assert list((tmp_path / "cwd").iterdir()) == []


# -- 3. runs too large for memory ------------------------------------------------------------------------------

def test_a_run_too_large_for_memory_is_refused_before_allocating(cstr_fmu: Path, tmp_path: Path) -> None:
    """1e11 steps of 2 outputs and 1 input: the tables would need ~5200 GiB; refused with the number and the limit (a quarter
    of physical memory, os.sysconf), exit 2, instead of a MemoryError."""
    from cosim.record import MEMORY_SHARE
    out = cosim("simulate", cstr_fmu, "--stop-time", "1e11", "--step", "1", "--max-steps", "1000000000000",
                "--out", tmp_path / "big.csv", tmp=tmp_path / "tmp", cwd=tmp_path / "cwd")
    assert out.returncode == 2
    physical = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    need = 8 * ((10**11 + 1) * 3 + 10**11 * 4)  # time + 2 outputs per instant; u:q and 3 timing columns per step
    one_line(out.stderr, "a run of 100000000000 steps needs", f"{need / 2**30:.3g} GiB",
             f"more than the limit of {MEMORY_SHARE * physical / 2**30:.3g} GiB")
    assert not (tmp_path / "big.csv").exists()
    _group_gone(tmp_path / "tmp")


def test_memory_check_passes_what_fits(monkeypatch: pytest.MonkeyPatch) -> None:
    """The limit is MEMORY_SHARE of the machine's memory: a run just under it is allowed, just over refused."""
    from cosim.errors import OptionError
    from cosim.record import MEMORY_SHARE, check_memory
    pages = {"SC_PAGE_SIZE": 4096, "SC_PHYS_PAGES": 1024}  # a 4 MiB machine: tables up to 1 MiB
    monkeypatch.setattr(os, "sysconf", lambda name: pages[name])
    limit = MEMORY_SHARE * 4096 * 1024
    fits = int(limit // 16) - 1  # 8 bytes * (one value per instant + one per step)
    check_memory(fits - 1, 1, 1)
    with pytest.raises(OptionError, match="more than the limit of 0.000977 GiB"):
        check_memory(fits + 1, 1, 1)


# -- 4. NaN never in JSON -------------------------------------------------------------------------------------

def test_json_written_is_strict_and_says_where_nan_was(tmp_path: Path) -> None:
    path = tmp_path / "summary.json"
    write_json_atomic(path, {"max_margin": float("-inf"), "cost": float("nan"), "ok": 1.5,
                             "path": [1.0, float("inf")], "where": tmp_path})
    data = strict_json(path.read_text())
    assert data == {"max_margin": None, "cost": None, "ok": 1.5, "path": [1.0, None], "where": str(tmp_path),
                    "nonfinite": {"max_margin": "-inf", "cost": "nan", "path[1]": "inf"}}
    assert strict_json(json_text({"a": 1})) == {"a": 1}


def test_a_closed_loop_of_no_steps_writes_strict_json(tmp_path: Path) -> None:
    """With no step the descent margin's maximum is -inf: summary.json says null (and why), as does every file."""
    folder = tmp_path / "s0"
    out = cosim("--quiet", "run", "cstr_closed_loop", "--steps", "0", "--N", "20", "--out", folder,
                tmp=tmp_path / "tmp", cwd=tmp_path / "cwd")
    assert out.returncode == 0, out.stderr
    summary = strict_json((folder / "summary.json").read_text())
    assert summary["max_margin"] is None and summary["nonfinite"] == {"max_margin": "-inf"}
    manifest = strict_json((folder / "manifest.json").read_text())
    assert manifest["status"] == "completed"
    strict_json(str(np.load(folder / "result.npz")["manifest"]))


# -- 5. the units of every column ------------------------------------------------------------------------------

def test_closed_loop_manifest_has_the_unit_of_every_column(tmp_path: Path) -> None:
    """CSV headers stay bare names (other tools parse them); the manifest maps every column to its unit."""
    folder = tmp_path / "u"
    out = cosim("--quiet", "run", "cstr_closed_loop", "--steps", "2", "--N", "20", "--out", folder,
                tmp=tmp_path / "tmp", cwd=tmp_path / "cwd")
    assert out.returncode == 0, out.stderr
    header = rows(folder / "result.csv")[0]
    units = strict_json((folder / "manifest.json").read_text())["units"]
    assert set(header) <= set(units)
    assert (units["cA"], units["cB"], units["u:q"], units["q"]) == ("mol/L", "mol/L", "L/min", "L/min")
    assert (units["online_latency"], units["plant_time"], units["V"]) == ("s", "s", "")
    assert "cA" in header and not any("[" in h or "mol" in h for h in header)


def test_simulate_manifest_has_the_unit_of_every_column(cstr_fmu: Path, tmp_path: Path) -> None:
    """`cosim simulate --manifest`: every CSV column (time, outputs, u:NAME) has its unit; the header is bare."""
    out = cosim("--quiet", "simulate", cstr_fmu, *STEP, "--input", "q=10", "--out", tmp_path / "r.csv",
                "--manifest", tmp_path / "r.json", tmp=tmp_path / "tmp", cwd=tmp_path / "cwd")
    assert out.returncode == 0 and out.stderr == "", out.stderr
    header = rows(tmp_path / "r.csv")[0]
    assert header == ["time", "cA", "cB", "u:q"]
    units = strict_json((tmp_path / "r.json").read_text())["units"]
    assert {h: units[h] for h in header} == {"time": "", "cA": "mol/L", "cB": "mol/L", "u:q": "L/min"}


def test_column_units_by_what_the_column_is() -> None:
    """A diagnostic named like a plant parameter (the MPC's V, the reactor's V) has no unit; prefixed columns take
    their variable's; timing columns are seconds or model time."""
    from cosim.results import column_units
    units = column_units(["time", "cA", "u:q", "w:cA", "V", "online_latency", "applied_delay"],
                         {"time": "min", "cA": "mol/L", "q": "L/min", "V": "L"}, ["cA"])
    assert units == {"time": "min", "cA": "mol/L", "q": "L/min", "V": "", "u:q": "L/min", "w:cA": "mol/L",
                     "online_latency": "s", "applied_delay": "min"}


def test_output_file_leaves_nothing_on_an_error(tmp_path: Path) -> None:
    """A write cut short (here by an error in the block) leaves the previous file whole and no temporary file."""
    from cosim.paths import output_file
    path = tmp_path / "r.csv"
    path.write_text("previous\n")
    with pytest.raises(RuntimeError), output_file(path) as f:
        f.write("half")
        raise RuntimeError("disk full")
    assert path.read_text() == "previous\n" and [p.name for p in tmp_path.iterdir()] == ["r.csv"]
