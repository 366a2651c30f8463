"""The `cosim` command given bad numbers, bad paths and damaged files: each is a one-line error before any work
(exit 2), a failed run is exit 1, nothing stray is left behind; --debug anywhere; a closed stdout ends quietly."""
from __future__ import annotations

import csv
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cosim.errors import OptionError


def cosim(*args: str | Path, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cosim", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)


def one_line(out: subprocess.CompletedProcess, code: int, *needles: str) -> None:
    assert out.returncode == code, (out.returncode, out.stderr)
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr, out.stderr
    for needle in needles:
        assert needle in out.stderr, out.stderr


@pytest.mark.parametrize("option, value, needle", [
    ("--stop-time", "inf", "--stop-time: must be a finite number > 0, got inf"),
    ("--stop-time", "nan", "--stop-time: must be a finite number > 0, got nan"),
    ("--step", "inf", "--step: must be a finite number > 0, got inf"),
    ("--step", "-1", "--step: must be > 0"),
    ("--rtol", "2", "--rtol: must be < 1"),
    ("--input", "q=inf", "value of 'q' must be a finite number"),
    ("--start", "cA=nan", "value of 'cA' must be a finite number"),
    ("--max-steps", "0", "--max-steps: must be >= 1"),
])
def test_numbers_finite_and_in_range(cstr_fmu: Path, tmp_path: Path, option: str, value: str, needle: str) -> None:
    base = {"--stop-time": "5", "--step": "1", option: value}
    args = [a for k, v in base.items() for a in (k, v)]
    one_line(cosim("simulate", cstr_fmu, *args, "--out", tmp_path / "x.csv"), 2, needle)
    assert list(tmp_path.iterdir()) == []


def test_steps_bounded_up_front(cstr_fmu: Path, tmp_path: Path) -> None:
    """1e18 steps were run without limit: refused at once, the limit named; --max-steps lowers or raises it."""
    one_line(cosim("simulate", cstr_fmu, "--stop-time", "1e6", "--step", "1e-12", "--out", tmp_path / "x.csv",
                   timeout=60), 2, "is 1e+18 steps, more than --max-steps 1000000")
    one_line(cosim("simulate", cstr_fmu, "--stop-time", "30", "--step", "1", "--max-steps", "29",
                   "--out", tmp_path / "x.csv"), 2, "30 steps, more than --max-steps 29")
    ok = cosim("--quiet", "simulate", cstr_fmu, "--stop-time", "30", "--step", "1", "--max-steps", "30",
               "--out", tmp_path / "x.csv")
    assert ok.returncode == 0, ok.stderr
    assert len(list(csv.reader(open(tmp_path / "x.csv")))) == 32


@pytest.mark.parametrize("target, needle", [
    ("missing/x.csv", "its folder '{tmp}/missing' does not exist"),
    ("", "is a directory"),
    ("/proc/x.csv", "its folder '/proc' is not writable"),
])
def test_output_paths_checked_before_any_work(cstr_fmu: Path, tmp_path: Path, target: str, needle: str) -> None:
    path = target if target.startswith("/") else f"{tmp_path}/{target}".rstrip("/")
    out = cosim("simulate", cstr_fmu, "--stop-time", "5", "--step", "1", "--out", path, timeout=60)
    one_line(out, 2, f"--out '{path}'", needle.format(tmp=tmp_path))
    assert list(tmp_path.iterdir()) == []  # no .tmp file, no folder


def test_relative_output_paths(cstr_fmu: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Relative paths are relative to the current folder, for simulate and for the FMU build."""
    (tmp_path / "runs").mkdir()
    ok = cosim("--quiet", "simulate", cstr_fmu, "--stop-time", "2", "--step", "1", "--out", "runs/x.csv",
               cwd=tmp_path)
    assert ok.returncode == 0, ok.stderr
    assert (tmp_path / "runs" / "x.csv").is_file() and sorted(p.name for p in (tmp_path / "runs").iterdir()) == \
        ["x.csv"]
    from fmus import build, cstr
    monkeypatch.chdir(tmp_path)
    fmu = build.build_fmu(cstr.definition(), out_dir="rel_out")
    assert fmu == Path("rel_out/cstr.fmu") and fmu.is_file()
    assert sorted(p.name for p in (tmp_path / "rel_out").iterdir()) == ["cstr.build.json", "cstr.fmu"]
    (tmp_path / "afile").write_text("")
    with pytest.raises(OptionError, match="out_dir 'afile' is a file"):
        build.build_fmu(cstr.definition(), out_dir="afile")
    one_line(cosim("build-fmus", "--out", "afile/sub", cwd=tmp_path), 2, "--out 'afile/sub'", "is a file")


def test_debug_anywhere_on_the_command_line(tmp_path: Path) -> None:
    for args in (["--debug", "info", "missing.fmu"], ["info", "missing.fmu", "--debug"],
                 ["info", "--debug", "missing.fmu"]):
        out = cosim(*args, cwd=tmp_path)
        assert out.returncode != 0 and "Traceback" in out.stderr and "FMUFileError" in out.stderr, args
    one_line(cosim("info", "missing.fmu", cwd=tmp_path), 2, "missing.fmu")


def test_closed_stdout_ends_quietly(cstr_fmu: Path) -> None:
    """`cosim info X | head -0`: the reader is gone before the first line; no BrokenPipeError, no message, exit 1
    (what Python's docs recommend on EPIPE, and non-zero as a SIGPIPE death is: not all of it was delivered)."""
    proc = subprocess.Popen([sys.executable, "-m", "cosim", "info", str(cstr_fmu)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 1 and err == ""


def test_head_of_a_pipe_as_a_shell_runs_it(cstr_fmu: Path, tmp_path: Path) -> None:
    """`cosim info --all X | head -1` in a shell: the first line, nothing on stderr. The exit code is 0 when the
    whole listing fit in the pipe before head left, else 1 (the closed pipe); never a traceback or a message."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    whole = cosim("info", "--all", cstr_fmu)
    assert whole.returncode == 0 and whole.stdout.count("\n") > 1
    script = f'"{sys.executable}" -m cosim info --all "{cstr_fmu}" | head -1; echo "exit ${{PIPESTATUS[0]}}" >&2'
    piped = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path)
    assert piped.stdout == whole.stdout.splitlines(keepends=True)[0]
    assert piped.stderr in ("exit 0\n", "exit 1\n"), piped.stderr


def test_native_crash_is_a_run_failure(crash_fmu: Path, tmp_path: Path) -> None:
    """The FMU segfaults at t = 5: cosim simulate (FMU in a worker process) exits 1 naming the signal."""
    out = cosim("simulate", crash_fmu, "--stop-time", "8", "--step", "1", "--out", tmp_path / "x.csv")
    one_line(out, 1, "crash.fmu: the FMU worker process", "SIGSEGV", "at t=5.0", "the 6 rows up to t=5 are in")
    assert [float(r[1]) for r in list(csv.reader(open(tmp_path / "x.csv")))[1:]] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    ok = cosim("--quiet", "simulate", crash_fmu, "--stop-time", "4", "--step", "1", "--in-process",
               "--out", tmp_path / "x.csv")
    assert ok.returncode == 0, ok.stderr
    assert [float(r[1]) for r in list(csv.reader(open(tmp_path / "x.csv")))[1:]] == [0.0, 1.0, 2.0, 3.0, 4.0]


def _npz_with_objects(path: Path) -> None:
    np.savez(path, time=np.array([0.0]), outputs=np.array([[object()]], dtype=object))


@pytest.mark.parametrize("make, needle", [
    (lambda p: p.write_bytes(b"\x00garbage" * 10), "not a readable result.npz"),
    (lambda p: zipfile.ZipFile(p, "w").writestr("a.txt", "x"), "KeyError"),
    (_npz_with_objects, "holds Python objects (refused: never unpickled)"),
    (lambda p: np.savez(p, time=np.zeros(3), outputs=np.zeros((2, 1)), inputs=np.zeros((2, 1)),
                        disturbances=np.zeros((0, 0)), output_names=np.array(["y"]), input_names=np.array(["u"]),
                        disturbance_names=np.array([], dtype=str), manifest=np.array("{}")),
     "outputs has shape (2, 1), not (3, 1)"),
    (lambda p: p.mkdir(), "is a directory"),
])
def test_plot_of_damaged_or_unexpected_files(tmp_path: Path, make, needle: str) -> None:
    path = tmp_path / "result.npz"
    make(path)
    out = cosim("plot", path, "--out", tmp_path / "p.png")
    one_line(out, 2, str(path), needle)
    assert "allow_pickle" not in out.stderr and not (tmp_path / "p.png").exists()


def test_plot_of_a_device_or_missing_file(tmp_path: Path) -> None:
    one_line(cosim("plot", "/dev/zero"), 2, "'/dev/zero' is not a regular file")
    one_line(cosim("plot", tmp_path / "none.npz"), 2, "none.npz' does not exist")


def test_plot_output_checked_first(tmp_path: Path) -> None:
    from cosim.master import PIController, run_closed_loop
    from tests.doubles import FirstOrderPlant
    pi = PIController(input="u", measurement="x", setpoint=2.0, Kp=0.3, Ti=2.0, sample_time=0.5, u0=0.0)
    run_closed_loop(FirstOrderPlant(), pi, sample_time=0.5, n_steps=4, out_dir=tmp_path / "run")
    npz = tmp_path / "run" / "result.npz"
    one_line(cosim("plot", npz, "--out", tmp_path / "p.txt"), 2, "--out", "not .txt")
    one_line(cosim("plot", npz, "--out", tmp_path / "no" / "p.png"), 2, "does not exist")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


KILLED_RERUN = """
import os, sys
import numpy as np
from cosim.master import run_closed_loop
from tests.doubles import FirstOrderPlant

class DiesAtStep3:
    input_names, measurement_names = ("u",), ("x",)
    def reset(self): pass
    def control(self, k, t, y):
        if k == 3 and sys.argv[2] == "kill":
            os._exit(9)  # as SIGKILL would: no handler, no finish
        return np.array([2.0]), {}

run_closed_loop(FirstOrderPlant(), DiesAtStep3(), sample_time=1.0, n_steps=6, out_dir=sys.argv[1])
"""


def test_a_killed_rerun_never_mixes_with_the_previous_run(tmp_path: Path) -> None:
    """The rerun writes beside (.partial-run/) and replaces the previous run's files only when it ends."""
    from cosim.results import Result
    run = [sys.executable, "-c", KILLED_RERUN, str(tmp_path / "out")]
    assert subprocess.run([*run, "finish"], timeout=120, cwd=Path(__file__).parent.parent).returncode == 0
    before = {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir() if p.is_file()}
    assert sorted(before) == ["manifest.json", "result.csv", "result.npz"]
    assert subprocess.run([*run, "kill"], timeout=120, cwd=Path(__file__).parent.parent).returncode == 9
    after = {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir() if p.is_file()}
    assert after == before                                    # the previous run, whole
    partial = tmp_path / "out" / ".partial-run"
    assert len(list(csv.reader(open(partial / "result.csv")))) == 1 + 3  # the killed run's rows, kept beside
    assert Result.from_npz(tmp_path / "out" / "result.npz").n_steps == 6
    assert subprocess.run([*run, "finish"], timeout=120, cwd=Path(__file__).parent.parent).returncode == 0
    assert not partial.exists()


def test_cstr_closed_loop_with_no_steps(tmp_path: Path) -> None:
    out = cosim("--quiet", "run", "cstr_closed_loop", "--steps", "0", "--N", "20", "--out", tmp_path / "s0")
    assert out.returncode == 0, out.stderr
    assert "accumulated cost sum_(k=0..-1) (Lec - Lss) = 0.0000" in out.stdout
    assert sorted(p.name for p in (tmp_path / "s0").iterdir()) == ["closed_loop.png", "manifest.json",
                                                                   "result.csv", "result.npz", "summary.json"]


@pytest.mark.parametrize("scenario", ["cstr_closed_loop", "cstr_figures", "third_party_fmu"])
def test_scenario_output_folder_checked_first(tmp_path: Path, scenario: str) -> None:
    (tmp_path / "afile").write_text("")
    one_line(cosim("run", scenario, "--out", tmp_path / "afile"), 2, f"--out '{tmp_path / 'afile'}' is a file")


def test_negative_seed_refused() -> None:
    from cosim.disturbances import DisturbanceModel
    with pytest.raises(OptionError, match="seed must be an integer >= 0 .* got -5"):
        DisturbanceModel(states={"x": 0.1}).realize(3, 1.0, -5)
