"""Corpus run: every FMU of a folder simulated by fmpy.simulate_fmu and by `cosim simulate`, and the numbers compared.

Each FMU is run on each interface it offers (ModelExchange, CoSimulation) with its DefaultExperiment (stop time,
step, tolerance; else stop 1, step stop/100, tolerance 1e-8), both runs in child processes (a crashing FMU ends
only its run) with the same relative tolerance. The outputs are compared on cosim's sampling grid by name: at an
instant fmpy records twice (an event), the closer of its two rows counts. The difference of a column is
max |cosim - fmpy| / max |fmpy| over the run (a column that is zero throughout: the absolute difference), and a
run agrees when every column's is within max(1e-6, the FMU's own tolerance).

Both run as a user runs them, fmpy's validation on; an FMU fmpy refuses as invalid is run again both ways without
it (fmpy's validate=False, cosim's --no-validate), as a row of its own ("..., not validated").

Two CVODEs at the FMU's own tolerance differ by their integration errors (global errors of 10 rtol and more, each
its own: fmpy caps the step at stop/50 and sets abstol = rtol * nominal, cosim does neither), so a Model Exchange
run that disagrees is run again both ways at rtol 1e-10: when those agree within 1e-6 the model's numbers are the
same, and the verdict says so ("same at rtol 1e-10"), with the difference at the FMU's tolerance kept in the table.

Verdicts: "same" (both completed, agree), "same at rtol 1e-10" (Model Exchange, as above), "differs" (both
completed, disagree), "both refuse" (neither completed; the table keeps each one's message), "cosim only fails",
"fmpy only fails".

    python benchmarks/corpus.py FOLDER [FOLDER ...] [--factory DIR] [--json corpus.json] [--timeout 120]
    python benchmarks/corpus.py --json corpus.json --markdown table.md     # the table of that run

--factory DIR builds the test factory's FMUs (tests/fmu_factory.py: handwritten C FMUs with the faults of real
ones) into DIR and adds them to the corpus.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
FLOOR = 1e-6          # relative agreement asked of every run, unless the FMU's own tolerance is looser
TIGHT = 1e-10         # the rtol of the second Model Exchange runs, where integration errors are below FLOOR
INTERFACES = ("ModelExchange", "CoSimulation")


def experiment(path: Path) -> tuple[Any, dict[str, float]]:
    """The model description and the run's settings from its DefaultExperiment (stop, step, rtol)."""
    import fmpy
    md = fmpy.read_model_description(str(path), validate=False)
    de = md.defaultExperiment
    stop = float(de.stopTime) if de is not None and de.stopTime else 1.0
    step = float(de.stepSize) if de is not None and de.stepSize else stop / 100
    rtol = float(de.tolerance) if de is not None and de.tolerance else 1e-8
    return md, {"stop": stop, "step": step, "rtol": rtol}


def run_fmpy(path: Path, interface: str, settings: dict[str, float], out: Path, timeout: float) -> dict[str, Any]:
    """fmpy.simulate_fmu in a child process (this script's --fmpy-one mode); the result rows go to `out` (.npy)."""
    args = [sys.executable, __file__, "--fmpy-one", str(path), interface, json.dumps(settings), str(out)]
    return _child(args, timeout, out)


def run_cosim(path: Path, interface: str, settings: dict[str, float], out: Path, timeout: float) -> dict[str, Any]:
    """`cosim simulate` as a user runs it, the same stop time, step and tolerance."""
    args = [sys.executable, "-m", "cosim", "--quiet", "simulate", str(path), "--interface", interface,
            "--stop-time", repr(settings["stop"]), "--step", repr(settings["step"]), "--rtol", repr(settings["rtol"]),
            "--max-steps", "10000000", "--out", str(out)] + ([] if settings.get("validate", True) else ["--no-validate"])
    return _child(args, timeout, out)


def _child(args: list[str], timeout: float, out: Path) -> dict[str, Any]:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    try:
        done = subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"completed": False, "message": f"no answer in {timeout:g} s", "invalid": False}
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    message = lines[-1] if lines else ""
    return {"completed": done.returncode == 0 and out.exists(), "exit": done.returncode, "message": message[:400],
            "invalid": "ValidationError" in done.stderr}  # fmpy's validation refused the model description


def _fmpy_one(path: str, interface: str, settings: str, out: str) -> None:
    """The --fmpy-one mode: one fmpy run, its structured array saved as .npy; then the process ends at once, as
    cosim's worker does, since some FMUs' libraries fault at interpreter exit (PythonFMU: "corrupted double-linked
    list"), after a run that completed."""
    import fmpy
    s = json.loads(settings)
    result = fmpy.simulate_fmu(path, fmi_type=interface, stop_time=s["stop"], output_interval=s["step"],
                               relative_tolerance=s["rtol"], validate=s.get("validate", True))
    np.save(out, result)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def compare(fmpy_file: Path, cosim_file: Path) -> dict[str, Any]:
    """max relative difference of the outputs both recorded, on cosim's grid (see the module docstring)."""
    from cosim.results import load_result
    ref = np.load(fmpy_file)
    ours = load_result(cosim_file)
    columns = {n: c for n in ours.output_names if (c := _fmpy_column(ref, n)) is not None}
    if not columns:
        return {"max_rel_diff": None, "columns": 0, "worst": None}
    worst, worst_name, names = 0.0, None, list(columns)
    for name, theirs in columns.items():
        mine = ours.output(name)
        diffs = []
        for t, value in zip(ours.time, mine):
            rows = np.flatnonzero(np.isclose(ref["time"], t, rtol=0, atol=1e-9 * max(1.0, abs(t))))
            if rows.size == 0:
                return {"max_rel_diff": None, "columns": len(names), "worst": f"no fmpy row at t={t:g}"}
            diffs.append(min(abs(value - theirs[r]) for r in (rows[0], rows[-1])))
        scale = float(np.max(np.abs(theirs))) or 1.0
        rel = float(np.nanmax(diffs)) / scale if len(diffs) else 0.0
        if rel > worst or worst_name is None:
            worst, worst_name = rel, name
    return {"max_rel_diff": worst, "columns": len(names), "worst": worst_name}


def _fmpy_column(ref: np.ndarray, name: str) -> np.ndarray | None:
    """fmpy's column of output `name`: an FMI 3 array element y[2] / A[1,2] is a slice of fmpy's column y / A."""
    if name in (ref.dtype.names or ()):
        return ref[name].astype(float)
    base, bracket, index = name.partition("[")
    if not bracket or base not in (ref.dtype.names or ()):
        return None
    column = ref[base]
    flat = np.ravel_multi_index(tuple(int(i) - 1 for i in index.rstrip("]").split(",")), column.shape[1:])
    return column.reshape(len(column), -1)[:, flat].astype(float)


def verdict(row: dict[str, Any]) -> str:
    """The row's verdict from what completed and the differences (see the module docstring)."""
    fm, co = row["fmpy"]["completed"], row["cosim"]["completed"]
    if fm and co:
        diff, tight = row.get("max_rel_diff"), row.get("tight_rel_diff")
        if diff is not None and diff <= row["tolerance"]:
            return "same"
        return "same at rtol 1e-10" if tight is not None and tight <= FLOOR else "differs"
    return {(False, False): "both refuse", (True, False): "cosim only fails", (False, True): "fmpy only fails"}[fm, co]


def run_both(path: Path, interface: str, settings: dict[str, float], stem: Path, timeout: float) -> dict[str, Any]:
    """Both runs of one FMU on one interface, and their comparison when both completed."""
    row: dict[str, Any] = {"fmpy": run_fmpy(path, interface, settings, stem.with_suffix(".npy"), timeout),
                           "cosim": run_cosim(path, interface, settings, stem.with_suffix(".csv"), timeout)}
    if row["fmpy"]["completed"] and row["cosim"]["completed"]:
        row.update(compare(stem.with_suffix(".npy"), stem.with_suffix(".csv")))
    return row


def run_corpus(paths: list[Path], timeout: float) -> list[dict[str, Any]]:
    """Every FMU of `paths` on every interface it offers, both ways; one row each."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="corpus-") as work:
        for i, path in enumerate(paths):
            try:
                md, settings = experiment(path)
            except Exception as e:  # an unreadable description: both will refuse it, said once
                md, settings = None, {"stop": 1.0, "step": 0.01, "rtol": 1e-8}
                print(f"{path.name}: fmpy cannot read its description: {e}", file=sys.stderr)
            offered = [k for k in INTERFACES if md is None or getattr(md, k[0].lower() + k[1:]) is not None]
            for interface in offered:
                row = one_row(path, md, interface, settings, Path(work, f"{i}-{interface}"), timeout)
                rows.append(row)
                if row["fmpy"]["invalid"]:
                    rows.append(one_row(path, md, interface, {**settings, "validate": False},
                                        Path(work, f"{i}-{interface}-nv"), timeout))
    return rows


def one_row(path: Path, md: Any, interface: str, settings: dict[str, Any], stem: Path, timeout: float) -> dict:
    """The table row of one FMU on one interface (validated or not, as `settings` say)."""
    kind = interface if settings.get("validate", True) else f"{interface}, not validated"
    row = {"fmu": path.name, "exporter": (md.generationTool if md else None) or "unknown",
           "fmi": md.fmiVersion if md else "?", "kind": kind, **settings, "tolerance": max(FLOOR, settings["rtol"])}
    row.update(run_both(path, interface, settings, stem, timeout))
    if interface == "ModelExchange" and verdict(row) == "differs":
        tight = run_both(path, interface, {**settings, "rtol": TIGHT}, stem.with_name(stem.name + "-t"), timeout)
        row["tight_rel_diff"] = tight.get("max_rel_diff")
    row["verdict"] = verdict(row)
    print(f"{row['fmu']} {kind}: {row['verdict']} {row.get('max_rel_diff', '')}", file=sys.stderr)
    return row


def markdown(rows: list[dict[str, Any]]) -> str:
    """The table of docs/notes/corpus.md: one line per run, the refusals' messages cut to their first clause."""
    lines = ["| FMU | exporter | FMI | kind | fmpy | cosim | max rel. diff | verdict |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        said = [("completed" if r[k]["completed"] else _short(r[k]["message"])) for k in ("fmpy", "cosim")]
        diff = r.get("max_rel_diff")
        shown = "" if diff is None else f"{diff:.1e}"
        if r.get("tight_rel_diff") is not None:
            shown += f" ({r['tight_rel_diff']:.1e} at rtol 1e-10)"
        lines.append(f"| {r['fmu']} | {r['exporter']} | {r['fmi']} | {r['kind']} | {said[0]} | {said[1]} | {shown} "
                     f"| {r['verdict']} |")
    return "\n".join(lines) + "\n"


def _short(message: str) -> str:
    text = message.replace("cosim simulate: error: ", "").replace("|", "/")
    return text if len(text) <= 160 else text[:157] + "..."


def factory(out: Path) -> list[Path]:
    """The test factory's FMUs (C, FMI 2 and 3, ME and CS; the faults FMU), built into `out`."""
    sys.path.insert(0, str(ROOT))
    from tests import fmu_factory as f
    out.mkdir(parents=True, exist_ok=True)
    built = [f.c_fmu(name, out) for name in f.C_MODELS] + [f.c3_fmu(name, out) for name in f.C3_MODELS]
    return built + [f.crash_cs_fmu(out, "faults"), f.crash_cs_fmu(out)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="*", type=Path, help="folders whose *.fmu files make the corpus")
    ap.add_argument("--factory", type=Path, default=None, metavar="DIR", help="also build the factory's FMUs here")
    ap.add_argument("--json", type=Path, default=Path("corpus.json"), help="the table to write")
    ap.add_argument("--timeout", type=float, default=120.0, help="seconds for one run")
    ap.add_argument("--markdown", type=Path, default=None, metavar="FILE",
                    help="write the table of an earlier --json run as Markdown, and run nothing")
    ap.add_argument("--fmpy-one", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.fmpy_one:
        _fmpy_one(*args.fmpy_one)
        return 0
    if args.markdown is not None:
        args.markdown.write_text(markdown(json.loads(args.json.read_text())))
        return 0
    paths = sorted(p for folder in args.folders for p in folder.glob("*.fmu"))
    if args.factory is not None:
        paths += factory(args.factory)
    rows = run_corpus(paths, args.timeout)
    args.json.write_text(json.dumps(rows, indent=1, default=str) + "\n")
    counts = {v: sum(r["verdict"] == v for r in rows) for v in sorted({r["verdict"] for r in rows})}
    print(f"{len(rows)} runs of {len(paths)} FMUs: {counts}; table in {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
