"""Hostile input, round 3 (issue 32), run as a user would: interrupted and timed-out sweeps, malformed grids and
case results, NaN in summaries, odd files for `cosim plot`, input files that are not UTF-8, formula-like names.

Each is exit 2 (bad input) or 1 (a failed run) with one line on stderr naming the culprit, no traceback, nothing
written outside --out, no process or temporary folder left, every finished case or row kept."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

import cosim.pool as pool
from cosim.errors import OptionError
from cosim.sweep import Case, grid, parse_grid, run_sweep
from tests.children import cosim, one_line, start, strict_json



def gone(pid: int) -> bool:
    """The process has ended (a zombie nobody reaps counts as ended: it runs no more)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def marked_pids(marks: Path) -> list[tuple[int, int, Path]]:
    rows = [p.read_text().split() for p in marks.glob("*.pids")]
    return [(int(w), int(c), Path(f)) for w, c, f in rows]


@pytest.fixture
def marks(tmp_path: Path):
    """The folder where lingering cases write their pids; what a failing test left running is ended after it."""
    folder = tmp_path / "marks"
    folder.mkdir()
    yield folder
    for worker, child, _ in marked_pids(folder):
        for pid in (worker, child):
            if not gone(pid):
                os.kill(pid, signal.SIGKILL)


def wait_for(condition, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out waiting"
        time.sleep(0.05)


# -- 1. sweeps stopped by a signal, and cases over their time ------------------------------------------------

@pytest.mark.parametrize("sig, to_group, presses", [(signal.SIGTERM, False, 1), (signal.SIGINT, True, 1),
                                                    (signal.SIGINT, True, 3)], ids=["SIGTERM", "ctrl-c", "ctrl-c x3"])
def test_a_stopped_sweep_ends_its_workers_and_keeps_finished_cases(tmp_path: Path, marks: Path, sig: int,
                                                                   to_group: bool, presses: int) -> None:
    """SIGTERM to the sweep, or Ctrl-C (SIGINT to the terminal's process group): one signal ends every worker and
    what its case started, within the grace; more presses meanwhile change nothing; the finished case stays
    stored; exit 1, one line naming the signal."""
    out, tmp, cwd = tmp_path / "out", tmp_path / "tmp", tmp_path / "cwd"
    proc = start("--quiet", "sweep", "tests.hostile_cases:lingering", "--grid", "seconds=0,300,301", "--grid",
                 f"marks={marks}", "--workers", "3", "--out", out, tmp=tmp, cwd=cwd, start_new_session=True)
    wait_for(lambda: len(marked_pids(marks)) == 3 and len(list((out / "cases").glob("*.json"))) == 1)
    pids = marked_pids(marks)
    t0 = time.monotonic()
    for _ in range(presses):
        os.killpg(proc.pid, sig) if to_group else proc.send_signal(sig)
        time.sleep(0.1)
    _, stderr = proc.communicate(timeout=60)
    assert time.monotonic() - t0 < pool.END_GRACE + 30
    assert proc.returncode == 1, stderr
    one_line(stderr, f"cosim sweep: error: stopped by {signal.Signals(sig).name}: 1 of 3 cases finished, kept in "
                     f"{out / 'cases'}", "the other 2")
    for worker, child, _ in pids:
        assert gone(worker) and gone(child), (worker, child)
    stored = [json.loads(p.read_text()) for p in (out / "cases").glob("*.json")]
    assert [(r["status"], r["result"]) for r in stored] == [("completed", {"slept": 0})]
    assert sorted(p.name for p in out.iterdir()) == [".sweep.lock", "cases"]
    assert list(tmp.iterdir()) == [] and list(cwd.iterdir()) == []


def test_workers_of_a_killed_sweep_end_with_it(tmp_path: Path, marks: Path) -> None:
    """SIGKILL of the sweep process alone (no handler can run): the kernel tells its workers (Linux), which end
    their cases (finally clauses run, temporary folders go) and what those started; finished cases stay."""
    if not sys.platform.startswith("linux"):
        pytest.skip("the parent-death signal is Linux's (prctl); elsewhere workers end at their next read")
    out = tmp_path / "out"
    proc = start("--quiet", "sweep", "tests.hostile_cases:lingering", "--grid", "seconds=0,300", "--grid",
                 f"marks={marks}", "--workers", "2", "--out", out, tmp=tmp_path / "tmp", cwd=tmp_path)
    wait_for(lambda: len(marked_pids(marks)) == 2 and len(list((out / "cases").glob("*.json"))) == 1)
    proc.kill()
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    wait_for(lambda: all(gone(w) and gone(c) for w, c, _ in marked_pids(marks)), timeout=30)
    assert "Traceback" not in stderr, stderr
    assert [json.loads(p.read_text())["status"] for p in (out / "cases").glob("*.json")] == ["completed"]
    assert list((tmp_path / "tmp").iterdir()) == []


def test_a_serial_sweep_stopped_by_sigterm_keeps_its_finished_cases(tmp_path: Path) -> None:
    """--workers 0: the signal stops the case running in the sweep's own process (its finally clauses run)."""
    out = tmp_path / "out"
    proc = start("--quiet", "sweep", "tests.sweep_cases:slow_sum", "--grid", "n=2", "--grid", "seed=0,1", "--grid",
                 "seconds=0,300", "--workers", "0", "--out", out, tmp=tmp_path / "tmp", cwd=tmp_path)
    wait_for(lambda: len(list((out / "cases").glob("*.json"))) == 1)
    time.sleep(0.5)  # into the sleep of the second case
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 1, stderr
    one_line(stderr, "stopped by SIGTERM: 1 of 4 cases finished", "the other 3")
    stored, = [json.loads(p.read_text()) for p in (out / "cases").glob("*.json")]
    assert stored["status"] == "completed" and stored["config"]["seconds"] == 0
    assert list((tmp_path / "tmp").iterdir()) == []


def test_case_timeout_fails_the_case_and_the_sweep_goes_on(tmp_path: Path, marks: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """A case over case_timeout is ended (SIGTERM; SIGKILL after the grace if it ignores that) and recorded as
    failed, "timed out after S s"; the cases queued behind it run; no process or temporary folder is left."""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setenv("TMPDIR", str(tmp))
    monkeypatch.setattr(tempfile, "tempdir", None)  # the sweep process looks for orphaned folders there too
    monkeypatch.setattr(pool, "END_GRACE", 1.0)
    cases = [Case("tests.hostile_cases:lingering", {"seconds": s, "marks": str(marks), "ignore_term": ignore})
             for s, ignore in ((300, False), (301, True), (0.1, False), (0.2, False))]
    t0 = time.monotonic()
    records = run_sweep(cases, tmp_path / "out", workers=2, case_timeout=3)
    elapsed = time.monotonic() - t0
    assert 3 <= elapsed < 60
    status = [(records[c.case_id]["status"], records[c.case_id].get("error")) for c in cases]
    assert status == [("failed", "timed out after 3 s")] * 2 + [("completed", None)] * 2
    assert 3 <= records[cases[0].case_id]["wall_time"] < 3 + 30
    for worker, child, folder in marked_pids(marks):
        assert gone(worker) and gone(child) and not folder.exists(), (worker, child, folder)
    assert list(tmp.iterdir()) == []
    again = run_sweep(cases, tmp_path / "out", workers=2, case_timeout=3)  # failed cases are kept, not rerun
    assert again == records


@pytest.mark.parametrize("timeout, workers, needle", [
    (0, 1, "case_timeout=0 (cosim sweep --case-timeout); it must be a positive finite number"),
    (float("inf"), 1, "case_timeout=inf"),
    (True, 1, "case_timeout=True"),
    (5, 0, "case_timeout cannot end a case run serially in this process (workers=0)"),
])
def test_case_timeout_refused_where_it_cannot_work(tmp_path: Path, timeout, workers: int, needle: str) -> None:
    with pytest.raises(OptionError) as e:
        run_sweep([Case("tests.hostile_cases:returns", {"kind": "list"})], tmp_path, workers=workers,
                  case_timeout=timeout)
    assert needle in str(e.value)
    assert not (tmp_path / "cases").exists()


# -- 2. malformed grids and case results; 3. NaN in records and summary.json ----------------------------------

@pytest.mark.parametrize("grid_args, needle", [
    (["--grid", "n", "--grid", "seed=0"], "--grid 'n': expected NAME=V1,V2,..."),
    (["--grid", "n=", "--grid", "seed=0"], "--grid 'n=': value 1 of 'n' is empty"),
    (["--grid", "n=1,,2", "--grid", "seed=0"], "--grid 'n=1,,2': value 2 of 'n' is empty"),
    (["--grid", "n=1", "--grid", "n=2", "--grid", "seed=0"], "--grid 'n=2': axis 'n' given twice"),
    (["--grid", "max_cases=3", "--grid", "seed=0"], "--grid 'max_cases=3': max_cases is the name of an option"),
    (["--grid", "n=1,1", "--grid", "seed=0"], "grid axis 'n' has the value 1 more than once"),
    (["--grid", "a b=1"], "grid axis 'a b' is not a valid parameter name"),
    (["--grid", "nn=1", "--grid", "seed=0"], "grid axis 'nn' is not a parameter of tests.sweep_cases:noisy_sum"),
    (["--grid", "n=1"], "tests.sweep_cases:noisy_sum needs seed (no default); give a grid axis for each"),
    (["--grid", "n=1", "--grid", "seed=0", "--case-timeout", "0"], "--case-timeout: must be > 0, got 0"),
    (["--grid", "n=1", "--grid", "seed=0", "--case-timeout", "5", "--workers", "0"],
     "case_timeout cannot end a case run serially in this process (workers=0)"),
])
def test_malformed_grid_is_one_line_before_any_case(tmp_path: Path, grid_args: list[str], needle: str) -> None:
    """A grid or a case timeout that cannot be run: exit 2, one line naming the option text and the key, before
    any case is stored."""
    out = cosim("sweep", "tests.sweep_cases:noisy_sum", *grid_args, "--out", tmp_path / "out", tmp=tmp_path / "tmp",
                cwd=tmp_path / "cwd")
    assert out.returncode == 2, out.stderr
    one_line(out.stderr, needle)
    assert out.stdout == ""
    assert not (tmp_path / "out" / "cases").exists() or not list((tmp_path / "out" / "cases").iterdir())
    assert list((tmp_path / "cwd").iterdir()) == [] and list((tmp_path / "tmp").iterdir()) == []


def test_case_timeout_from_the_command_line(tmp_path: Path, marks: Path) -> None:
    """`cosim sweep --case-timeout 2`: the case over it is ended and recorded as failed (its line on stderr), the
    other case completes, exit 1; stdout holds only the closing summary; nothing of the cases is left running."""
    out = cosim("sweep", "tests.hostile_cases:lingering", "--grid", "seconds=0.1,300", "--grid", f"marks={marks}",
                "--workers", "2", "--case-timeout", "2", "--out", tmp_path / "out", tmp=tmp_path / "tmp",
                cwd=tmp_path / "cwd", timeout=120)
    assert out.returncode == 1, out.stderr
    one_line(out.stderr, "case marks=", " failed: timed out after 2 s")
    assert out.stdout == f"1/2 cases completed; records in {tmp_path / 'out'}/cases, summary in " \
                         f"{tmp_path / 'out' / 'summary.json'}\n"
    stored = {r["config"]["seconds"]: r for r in map(strict_json, (p.read_text() for p in
                                                                   (tmp_path / "out" / "cases").glob("*.json")))}
    assert (stored[0.1]["status"], stored[0.1]["result"]) == ("completed", {"slept": 0.1})
    assert (stored[300]["status"], stored[300]["error"]) == ("failed", "timed out after 2 s")
    assert 2 <= stored[300]["wall_time"] < 2 + pool.END_GRACE + 30
    for worker, child, folder in marked_pids(marks):
        assert gone(worker) and gone(child) and not folder.exists(), (worker, child, folder)
    assert list((tmp_path / "cwd").iterdir()) == [] and list((tmp_path / "tmp").iterdir()) == []


@pytest.mark.parametrize("texts, needle", [
    (["n"], "--grid 'n': expected NAME=V1,V2,..."),
    (["=1"], "--grid '=1': expected NAME=V1,V2,..."),
    (["n=1,,2"], "--grid 'n=1,,2': value 2 of 'n' is empty"),
    (["n="], "--grid 'n=': value 1 of 'n' is empty"),
    (["n=1,"], "--grid 'n=1,': value 2 of 'n' is empty"),
    (["n=1", " n =2"], "--grid ' n =2': axis 'n' given twice"),
    (["max_cases=3"], "max_cases is the name of an option (--max-cases), not an axis"),
])
def test_parse_grid_names_the_option_at_fault(texts: list[str], needle: str) -> None:
    with pytest.raises(OptionError) as e:
        parse_grid(texts)
    assert needle in str(e.value)


def test_parse_grid_values_as_json_where_they_parse() -> None:
    assert parse_grid(["n=1, 2.5,x", "flag=true,null", "name=sc"]) == \
        {"n": [1, 2.5, "x"], "flag": [True, None], "name": ["sc"]}
    with pytest.raises(OptionError, match="grid axis 'n' has no values"):
        grid("tests.sweep_cases:noisy_sum", n=[], seed=[0])


@pytest.mark.parametrize("kind, needle", [
    ("list", "tests.hostile_cases:returns returned a list ([1, 2]), not a mapping of result names (strings)"),
    ("int_key", "tests.hostile_cases:returns returned key 7 (int) as the result; keys must be strings"),
    ("set_value", "tests.hostile_cases:returns returned a set ({1, 2}) at key 'cost'; a value must be a number"),
    ("nested", "returned a object (<object object at"),
])
def test_a_case_returning_what_it_must_not_fails_naming_the_key(tmp_path: Path, kind: str, needle: str) -> None:
    out = cosim("sweep", "tests.hostile_cases:returns", "--grid", f"kind={kind}", "--workers", "1",
                "--out", tmp_path / "out", tmp=tmp_path / "tmp", cwd=tmp_path / "cwd")
    assert out.returncode == 1, out.stderr
    one_line(out.stderr, f"case kind={kind}-", " failed: ", needle)  # on stderr, as the progress is
    assert out.stdout.startswith("0/1 cases completed; ") and out.stdout.count("\n") == 1, out.stdout
    record, = [json.loads(p.read_text()) for p in (tmp_path / "out" / "cases").glob("*.json")]
    assert record["status"] == "failed" and needle in record["error"] and "traceback" not in record
    assert list((tmp_path / "cwd").iterdir()) == [] and list((tmp_path / "tmp").iterdir()) == []
    if kind == "nested":
        assert "at key 'stats.steps[2]'" in record["error"]


def test_nonfinite_results_are_null_in_strict_json_and_said_so(tmp_path: Path) -> None:
    """NaN and infinities become null in the case record and summary.json, listed in the record's "nonfinite";
    numpy scalars and arrays are stored as Python numbers and lists."""
    out = cosim("--quiet", "sweep", "tests.hostile_cases:returns", "--grid", "kind=nonfinite,numpy", "--workers", "1",
                "--out", tmp_path / "out", tmp=tmp_path / "tmp", cwd=tmp_path / "cwd")
    assert out.returncode == 0 and out.stderr == "", out.stderr
    summary = strict_json((tmp_path / "out" / "summary.json").read_text())
    assert (summary["cases"], summary["completed"]) == (2, 2)
    by_kind = {r["config"]["kind"]: r for r in summary["records"].values()}
    assert by_kind["nonfinite"]["result"] == {"cost": None, "path": [1.0, None, None], "fine": 2.5}
    assert by_kind["nonfinite"]["nonfinite"] == {"result.cost": "nan", "result.path[1]": "inf",
                                                 "result.path[2]": "-inf"}
    assert by_kind["numpy"]["result"] == {"cost": 1.5, "n": 3, "flag": True, "q": [0.0, 1.0, 2.0]}
    assert "nonfinite" not in by_kind["numpy"]
    for path in (tmp_path / "out" / "cases").glob("*.json"):
        assert strict_json(path.read_text())["status"] == "completed"


# -- 4. `cosim plot` of odd result files --------------------------------------------------------------------

def _npz(path: Path, **changes) -> None:
    import numpy as np
    arrays = dict(time=np.array([0.0, 1.0, 2.0]), outputs=np.zeros((3, 1)), inputs=np.zeros((2, 1)),
                  disturbances=np.zeros((0, 0)), output_names=np.array(["y"]), input_names=np.array(["u"]),
                  disturbance_names=np.array([], dtype=str), manifest=np.array("{}"))
    arrays.update(changes)
    np.savez(path, **{k: v for k, v in arrays.items() if v is not None})


@pytest.mark.parametrize("name, content, needle", [
    ("header_only.csv", "time,y,u:u\n", "header_only.csv: not a result CSV (expected a 'time' column and at least "
                                        "one row)"),
    ("no_time.csv", "y,u:u\n1.0,2\n1.5,\n", "no_time.csv: not a result CSV (expected a 'time' column"),
    ("text.csv", "time,y,u:u\n0.0,1.0,2\n0.5,abc,\n", "text.csv: a time, output, input or disturbance value is "
                                                      "not a number (could not convert string to float: 'abc')"),
    ("no_inputs.npz", dict(inputs=None), "no_inputs.npz' is not a readable result.npz (written by Result.to_npz): "
                                         "KeyError: 'inputs is not a file in the archive'"),
    ("text_outputs.npz", dict(outputs=__import__("numpy").array([["a"], ["b"], ["c"]])),
     "outputs (y): text, not numbers; nothing to draw"),
])
def test_plot_of_an_odd_file_is_one_line_naming_it(tmp_path: Path, name: str, content, needle: str) -> None:
    path = tmp_path / "in" / name
    path.parent.mkdir()
    path.write_text(content) if isinstance(content, str) else _npz(path, **content)
    out = cosim("plot", path, "--out", tmp_path / "in" / "p.png", tmp=tmp_path / "tmp", cwd=tmp_path / "cwd")
    assert out.returncode == 2, out.stderr
    one_line(out.stderr, needle)
    assert sorted(p.name for p in path.parent.iterdir()) == [name]
    assert list((tmp_path / "cwd").iterdir()) == [] and list((tmp_path / "tmp").iterdir()) == []


@pytest.mark.parametrize("name, content, warning", [
    ("one_row.csv", "time,y,u:u\n0.0,1.5,\n", None),
    ("text_diagnostic.csv", "time,y,u:u,solve_time\n0.0,1.0,2,fast\n0.5,1.5,,\n",
     "text_diagnostic.csv: diagnostic 'solve_time' is not drawn: its values: text, not numbers"),
    ("short_diagnostic.npz", {"diag:V": __import__("numpy").ones(1)},
     "diagnostic 'V' is not drawn: its shape is (1,), not (2,), one value per step"),
])
def test_plot_draws_what_can_be_drawn(tmp_path: Path, name: str, content, warning: str | None) -> None:
    """One instant: drawn (as markers); a diagnostic that cannot be drawn: left out, with one warning naming it."""
    path = tmp_path / "in" / name
    path.parent.mkdir()
    path.write_text(content) if isinstance(content, str) else _npz(path, **content)
    out = cosim("plot", path, "--out", tmp_path / "in" / "p.png", tmp=tmp_path / "tmp", cwd=tmp_path / "cwd")
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "in" / "p.png").read_bytes()[:4] == b"\x89PNG"
    if warning is None:
        assert out.stderr == ""
    else:
        one_line(out.stderr, "cosim plot: warning: ", warning)
    assert list((tmp_path / "cwd").iterdir()) == [] and list((tmp_path / "tmp").iterdir()) == []


# -- 5. input files that are not UTF-8, or begin with a byte order mark -------------------------------------

def _simulate(fmu: Path, input_file: Path, tmp_path: Path) -> subprocess.CompletedProcess:
    return cosim("--quiet", "simulate", fmu, "--stop-time", "2", "--step", "0.5", "--input-file", input_file,
                 "--out", tmp_path / "out.csv", tmp=tmp_path / "tmp", cwd=tmp_path / "cwd")


def test_an_input_file_with_a_byte_order_mark_is_read(c3_fmus, tmp_path: Path) -> None:
    """A spreadsheet's 'CSV UTF-8' begins with a BOM: the first column is still 'time'."""
    path = tmp_path / "in.csv"
    path.write_bytes("time,u\r\n0,1.5\r\n1,-2\r\n".encode("utf-8-sig"))
    out = _simulate(c3_fmus["feedthrough"], path, tmp_path)
    assert out.returncode == 0, out.stderr
    rows = [line.split(",") for line in (tmp_path / "out.csv").read_text().splitlines()]
    assert rows[0] == ["time", "x", "y", "u:u"]
    assert [float(r[3]) for r in rows[1:-1]] == [1.5, 1.5, -2.0, -2.0]
    assert [float(r[2]) for r in rows[1:]] == [1.5, 1.5, 1.5, -2.0, -2.0]  # y(t_k) = u on [t_k-1, t_k)
    assert list((tmp_path / "tmp").iterdir()) == [] and list((tmp_path / "cwd").iterdir()) == []


@pytest.mark.parametrize("data, needle", [
    (b"time,u\n0,1\n1,2\xb0\n", "--input-file in.csv: not UTF-8 text: byte 0xb0 at byte offset 14 (line 3) "
                               "(save it as UTF-8 CSV)"),
    (b"\xef\xbb\xbftime,u\n0,1\xe9\n", "byte 0xe9 at byte offset 13 (line 2)"),
    ("time,u\n0,1\n".encode("utf-16"), "byte 0xff at byte offset 0 (line 1) (it is UTF-16: save it as UTF-8 CSV)"),
])
def test_an_input_file_that_is_not_utf8_is_refused_naming_the_byte(c3_fmus, tmp_path: Path, data: bytes,
                                                                   needle: str) -> None:
    path = tmp_path / "in.csv"
    path.write_bytes(data)
    out = _simulate(c3_fmus["feedthrough"], path, tmp_path)
    assert out.returncode == 2, out.stderr
    one_line(out.stderr, "cosim simulate: error: --input-file in.csv: not UTF-8 text: ", needle)
    assert not (tmp_path / "out.csv").exists()
    assert list((tmp_path / "tmp").iterdir()) == [] and list((tmp_path / "cwd").iterdir()) == []


# -- 6. names that a spreadsheet takes for formulas ---------------------------------------------------------

FORMULA_NAMES = {"x": "=HYPERLINK(\"http://x\")", "y": "@SUM(1)"}


@pytest.fixture
def formula_fmu(c3_fmus, tmp_path: Path) -> Path:
    """The feedthrough FMU (y = u) with its outputs renamed as formulas: '=HYPERLINK(...)' and '@SUM(1)'."""
    import zipfile
    from xml.sax.saxutils import quoteattr
    dst = tmp_path / "formula.fmu"
    with zipfile.ZipFile(c3_fmus["feedthrough"]) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info)
            if info.filename == "modelDescription.xml":
                text = data.decode().replace('variableNamingConvention="structured"', 'variableNamingConvention="flat"')
                for old, new in FORMULA_NAMES.items():
                    text = text.replace(f'name="{old}"', f"name={quoteattr(new)}")
                data = text.replace('name="der(x)"', 'name="der_x"').encode()
            zout.writestr(info, data)
    return dst


def test_csvsafe_neutralizes_formula_cells_reversibly() -> None:
    from cosim.csvsafe import neutralize, restore
    names = ["=1+2", "+A1", "-x", "@SUM(1)", "\tx", "\rx", "'quoted", "''", "x", "u:=x", "", "-", "'"]
    cells = [neutralize(n) for n in names]
    assert cells == ["'=1+2", "'+A1", "'-x", "'@SUM(1)", "'\tx", "'\rx", "''quoted", "'''", "x", "u:=x", "", "'-",
                     "''"]
    assert [restore(c) for c in cells] == names
    assert [restore(c, names) for c in cells] == names
    assert len(set(cells)) == len(names)  # no two names share a cell
    assert restore("'x") == "'x" and restore("'x", ["x"]) == "'x"  # a quote neutralize would not have added
    assert restore("'=a", ["=b"]) == "'=a" and restore("'=a", ["'=a", "=a"]) == "=a"  # "'=a" is written "''=a"


def test_an_input_file_replays_with_neutralized_output_columns(tmp_path: Path) -> None:
    from cosim.inputs import read_input_file
    path = tmp_path / "in.csv"
    path.write_text("time,'=HYPERLINK(\"http://x\"),'@SUM(1),u:u\n0,1,2,3\n1,1,2,4\n")
    sequence = read_input_file(path, ["u"], list(FORMULA_NAMES.values()))
    assert [sequence.control(k, t, None).tolist() for k, t in enumerate([0.0, 1.0])] == [[3.0], [4.0]]
    with pytest.raises(OptionError, match=r"line 1: \"'@SUM\(1\)\" is not an input of the FMU"):
        read_input_file(path, ["u"], [list(FORMULA_NAMES.values())[0]])


def test_simulate_csv_headers_are_not_formulas_and_read_back_exact(formula_fmu: Path, tmp_path: Path) -> None:
    from cosim.results import load_result
    out = cosim("--quiet", "simulate", formula_fmu, "--stop-time", "1", "--step", "0.5", "--input", "u=2",
                "--out", tmp_path / "out.csv", tmp=tmp_path / "tmp", cwd=tmp_path / "cwd")
    assert out.returncode == 0, out.stderr
    header = (tmp_path / "out.csv").read_text().splitlines()[0]
    assert header == "time,\"'=HYPERLINK(\"\"http://x\"\")\",'@SUM(1),u:u"
    result = load_result(tmp_path / "out.csv")
    assert result.output_names == tuple(FORMULA_NAMES.values())
    assert result.output(FORMULA_NAMES["y"]).tolist() == [2.0, 2.0, 2.0]
