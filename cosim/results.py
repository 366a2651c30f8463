"""Closed-loop results: named arrays, per-step controller diagnostics, and their files.

`ResultWriter` streams a CSV row per sampling instant and keeps a JSON manifest current, so an
interrupted run loses nothing already computed; NPZ and manifest are replaced atomically (cosim.paths.output_file:
a symbolic link is followed, a FIFO or device written through). JSON is strict: NaN and infinities are written
as null, and where they were is listed under "nonfinite" (cosim.records.json_safe). Every manifest maps each
CSV column to its unit ("units"; "" where none is declared); CSV headers stay bare names, for other tools.
"""
from __future__ import annotations

import csv
import io
import json
import os
import platform
import shutil
import sys
import time
import zipfile
import zlib
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from cosim.csvsafe import neutralize, restore
from cosim.errors import Interrupted, OptionError, TerminationRequested
from cosim.paths import output_file
from cosim.records import json_safe
from cosim.textfile import read_text


@dataclass
class Result:
    """Trajectories at the sampling instants t_0..t_K and per-step data for k = 0..K-1.

    `outputs[k]` is the measurement at t_k (K+1 rows); `inputs[k]` the input applied on [t_k, t_k+1).
    """

    time: np.ndarray
    output_names: tuple[str, ...]
    outputs: np.ndarray
    input_names: tuple[str, ...]
    inputs: np.ndarray
    disturbance_names: tuple[str, ...] = ()
    disturbances: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    diagnostics: dict[str, np.ndarray] = field(default_factory=dict)
    predictions: dict[str, np.ndarray] = field(default_factory=dict)
    manifest: dict[str, Any] = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        """K, the number of sampling intervals run (rows of `inputs`; `outputs` has K+1)."""
        return len(self.inputs)

    def output(self, name: str) -> np.ndarray:
        """The output `name` at t_0..t_K."""
        return self.outputs[:, _index(self.output_names, name, "output")]

    def input(self, name: str) -> np.ndarray:
        """The applied input `name` for k = 0..K-1."""
        return self.inputs[:, _index(self.input_names, name, "input")]

    def to_npz(self, path: str | Path) -> Path:
        """Write every array and the manifest to one NPZ file, atomically."""
        path = Path(path)
        arrays = {"time": self.time, "outputs": self.outputs, "inputs": self.inputs,
                  "disturbances": self.disturbances,
                  "output_names": np.array(self.output_names, dtype=str),
                  "input_names": np.array(self.input_names, dtype=str),
                  "disturbance_names": np.array(self.disturbance_names, dtype=str),
                  "manifest": np.array(json_text(self.manifest))}
        arrays.update({f"diag:{k}": v for k, v in self.diagnostics.items()})
        arrays.update({f"pred:{k}": v for k, v in self.predictions.items()})
        with output_file(path, "wb") as f:
            np.savez_compressed(f, **arrays)
        return path

    @classmethod
    def from_npz(cls, path: str | Path) -> "Result":
        """Read a result written by `to_npz`; a ResultFileError names a file that is missing, damaged or not one
        (arrays holding Python objects are never unpickled)."""
        try:
            return cls._from_npz(path)
        except (OSError, EOFError, ValueError, KeyError, TypeError, zipfile.BadZipFile, zlib.error) as e:
            from cosim.errors import ResultFileError
            detail = "holds Python objects (refused: never unpickled)" if "allow_pickle" in str(e) else \
                f"{type(e).__name__}: {' '.join(str(e).split())[:200]}"
            raise ResultFileError(f"{str(path)!r} is not a readable result.npz (written by Result.to_npz): "
                                  f"{detail}") from e

    @classmethod
    def _from_npz(cls, path: str | Path) -> "Result":
        with np.load(path, allow_pickle=False) as z:
            result = cls(time=z["time"], outputs=z["outputs"], inputs=z["inputs"],
                       disturbances=z["disturbances"],
                       output_names=tuple(str(s) for s in z["output_names"]),
                       input_names=tuple(str(s) for s in z["input_names"]),
                       disturbance_names=tuple(str(s) for s in z["disturbance_names"]),
                       manifest=json.loads(str(z["manifest"])),
                       diagnostics={k[5:]: z[k] for k in z.files if k.startswith("diag:")},
                       predictions={k[5:]: z[k] for k in z.files if k.startswith("pred:")})
        k = len(result.time)
        # a run that ended early (failed, interrupted) may have an input for each instant it has
        steps = len(result.inputs) if result.manifest.get("status") in ENDED_EARLY and len(result.inputs) == k \
            else k - 1
        for name, array, names, rows in (("outputs", result.outputs, result.output_names, k),
                                         ("inputs", result.inputs, result.input_names, steps)):
            if array.ndim != 2 or array.shape != (rows, len(names)):
                raise ValueError(f"{name} has shape {array.shape}, not ({rows}, {len(names)}) for {k} times "
                                 f"and {len(names)} names")
        return result


ENDED_EARLY = ("failed", "interrupted")  # manifest statuses of runs with no measurement after their last input
PER_STEP_PREFIXES = {"u:": "inputs", "w:": "disturbances", "d:": "disturbances", "p:": "disturbances",
                     "v:": "disturbances"}


def result_from_csv(path: str | Path) -> Result:
    """A Result from a CSV written by `cosim simulate` (time, outputs, u:NAME) or the master (result.csv).

    Columns left empty in the last row (the final instant, where no input is applied) are per-step data,
    the others outputs; without such a row (a run that failed mid-step), the outputs are the columns before
    the first prefixed one (u:, w:, d:, p:, v:). Per-step columns: u: inputs, w:/d:/p:/v: disturbances, the rest
    diagnostics (floats, or strings where a value is not a number).
    """
    path = Path(path)
    rows = [r for r in csv.reader(io.StringIO(read_text(path, "result CSV"), newline="")) if r]
    if not rows or rows[0][:1] != ["time"] or len(rows) < 2:
        raise OptionError(f"{path}: not a result CSV (expected a 'time' column and at least one row)")
    header, data = [restore(h) for h in rows[0]], rows[1:]  # the exact names behind neutralized cells
    if any(len(r) != len(header) for r in data):
        bad = next(i for i, r in enumerate(data, start=2) if len(r) != len(header))
        raise OptionError(f"{path} line {bad}: {len(data[bad - 2])} fields, the header has {len(header)}")
    final = data[-1]
    if any(v == "" for v in final[1:]):
        per_step = [i for i in range(1, len(header)) if final[i] == ""]
    else:
        first = next((i for i, h in enumerate(header) if h[:2] in PER_STEP_PREFIXES), len(header))
        per_step = list(range(first, len(header)))
    steps = data[:-1]  # K steps between the K + 1 instants
    outputs = [i for i in range(1, len(header)) if i not in per_step]
    groups: dict[str, list[int]] = {"inputs": [], "disturbances": [], "diagnostics": []}
    for i in per_step:
        groups[PER_STEP_PREFIXES.get(header[i][:2], "diagnostics")].append(i)

    def table(source: list[list[str]], columns: list[int]) -> np.ndarray:
        values = np.array([[float(r[i]) if r[i] != "" else np.nan for i in columns] for r in source], dtype=float)
        return values.reshape(len(source), len(columns))

    try:
        time_ = np.array([float(r[0]) for r in data])
        out, inputs, dists = table(data, outputs), table(steps, groups["inputs"]), table(steps, groups["disturbances"])
    except ValueError as e:
        raise OptionError(f"{path}: a time, output, input or disturbance value is not a number ({e})") from None
    diagnostics = {}
    for i in groups["diagnostics"]:
        column = [r[i] for r in steps]
        try:
            diagnostics[header[i]] = np.array([float(v) if v != "" else np.nan for v in column])
        except ValueError:
            diagnostics[header[i]] = np.array(column, dtype=str)
    return Result(time=time_, output_names=tuple(header[i] for i in outputs), outputs=out,
                  input_names=tuple(header[i][2:] for i in groups["inputs"]), inputs=inputs,
                  disturbance_names=tuple(header[i] for i in groups["disturbances"]), disturbances=dists,
                  diagnostics=diagnostics, manifest={"source": str(path)})


def load_result(path: str | Path) -> Result:
    """A Result from result.npz, a run folder (its result.npz, else its result.csv) or a result CSV."""
    path = Path(path)
    if path.is_dir():
        for name in ("result.npz", "result.csv"):
            if (path / name).is_file():
                return load_result(path / name)
        raise OptionError(f"{str(path)!r} is a directory with neither result.npz nor result.csv (a run folder "
                          f"has them)")
    if not path.exists():
        raise OptionError(f"result file {str(path)!r} does not exist")
    if not path.is_file():
        raise OptionError(f"result file {str(path)!r} is not a regular file; give a result.npz, a run folder or "
                          f"a result CSV")
    if path.suffix == ".npz":
        return Result.from_npz(path)
    if path.suffix == ".csv":
        return result_from_csv(path)
    raise OptionError(f"{str(path)!r}: give a result.npz, a run folder or a CSV written by cosim simulate or "
                      f"the master")


def _index(names: tuple[str, ...], name: str, kind: str) -> int:
    try:
        return names.index(name)
    except ValueError:
        from cosim.errors import VariableError
        raise VariableError(f"no {kind} named '{name}' in this result; {kind}s: {', '.join(names)}") from None


def package_versions() -> dict[str, str]:
    """Versions of the packages that determine the numbers (recorded in every manifest)."""
    versions = {"python": sys.version.split()[0], "platform": platform.platform()}
    for dist in ("empc-cosim", "fmpy", "casadi", "numpy"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = "not installed"
    return versions


def json_text(data: Mapping[str, Any]) -> str:
    """`data` as strict JSON: NaN and infinities are not JSON, so they are null, listed under "nonfinite" (path ->
    'nan', 'inf' or '-inf') to say why; what JSON has no type for (a Path) is its text."""
    return json.dumps(json_safe(dict(data)), indent=2, default=str, allow_nan=False)


def write_json_atomic(path: Path, data: Mapping[str, Any]) -> None:
    """Write `data` as strict JSON (json_text) through a temporary file and os.replace (cosim.paths.output_file),
    so readers never see half a file."""
    with output_file(path, encoding="utf-8") as f:
        f.write(json_text(data))


TIMING_UNITS = {"online_latency": "s", "plant_time": "s", "background_time": "s", "background_budget": "s"}


def column_units(columns: Sequence[str], units: Mapping[str, str], outputs: Sequence[str]) -> dict[str, str]:
    """`units` (by variable name, "time" the model's time unit) and the unit of every CSV column, which wins where
    a name is both (a controller's diagnostic "V" is not the plant's parameter V): time and the `outputs` their
    own, u:/w:/d:/p:NAME that of NAME, the wall-clock timing columns seconds, applied_delay model time, the other
    columns (diagnostics) "" (none declared)."""
    plant = {"time", *outputs}

    def unit(column: str) -> str:
        if column in TIMING_UNITS:
            return TIMING_UNITS[column]
        name = "time" if column == "applied_delay" else column[2:] if column[:2] in PER_STEP_PREFIXES else column
        return str(units.get(name) or "") if name in plant or name != column else ""
    return {**units, **{column: unit(column) for column in columns}}


def run_status(error: BaseException | None) -> dict[str, Any]:
    """The manifest entries of a run's end: status "completed", "terminated" (the FMU ended it; `terminated_at`),
    "interrupted" (Ctrl-C) or "failed", with the error."""
    if error is None:
        return {"status": "completed"}
    if isinstance(error, TerminationRequested):
        return {"status": "terminated", "terminated_at": error.time, "termination": str(error)}
    interrupted = isinstance(error, (Interrupted, KeyboardInterrupt))
    return {"status": "interrupted" if interrupted else "failed", "error": f"{type(error).__name__}: {error}"}


class ResultWriter:
    """Streams a run into `out_dir`: result.csv (a row per step, flushed), manifest.json, result.npz.

    The manifest's `status` is "running" until `finish`, then "completed", "terminated" (the FMU asked to
    end the run; with `terminated_at`), "interrupted" (Ctrl-C: cosim.interrupts) or "failed" with the error.
    The run is written beside, in `out_dir/.partial-run/`, and its files replace those of a previous run in
    `out_dir` only at `finish` (the manifest last), so a killed rerun leaves the previous run whole and its own
    rows in `.partial-run/`: never the two mixed. What the previous run's study wrote after its manifest (its
    summary.json and figures not older than that manifest: DERIVED) goes at `finish` too: nothing stale is left.
    """

    FILES = ("result.csv", "result.npz", "manifest.json")  # moved into out_dir in this order at finish
    OPTIONAL = ("checkpoint.npz",)  # moved before them when the run wrote one, else removed from out_dir

    def __init__(self, out_dir: str | Path, manifest: Mapping[str, Any]):
        from cosim.paths import check_output_dir
        self.out_dir = Path(os.path.realpath(check_output_dir(out_dir, "out_dir")))  # a link: its folder
        self.partial = self.out_dir / ".partial-run"
        shutil.rmtree(self.partial, ignore_errors=True)  # what a killed run left: superseded by this one
        self.partial.mkdir(parents=True)
        self.previous = _written_after_manifest(self.out_dir)
        self.manifest = dict(manifest, status="running", started=time.strftime("%Y-%m-%dT%H:%M:%S"),
                             versions=package_versions())
        write_json_atomic(self.partial / "manifest.json", self.manifest)
        self._file = open(self.partial / "result.csv", "w", newline="")
        self._csv = csv.writer(self._file)
        self._header: list[str] | None = None

    def write_row(self, row: Mapping[str, Any]) -> None:
        """Append one sampling instant (the header comes from the first row's keys)."""
        if self._header is None:
            self._header = list(row)
            self._csv.writerow([neutralize(h) for h in self._header])
        self._csv.writerow([_fmt(row.get(k, "")) for k in self._header])
        self._file.flush()

    def finish(self, result: Result, error: BaseException | None = None) -> None:
        """Close the CSV, write the NPZ, mark the manifest's status (run_status), move the run into out_dir and
        remove what the previous run left there."""
        self._file.close()
        self.manifest.update(run_status(error), finished=time.strftime("%Y-%m-%dT%H:%M:%S"),
                             steps_done=result.n_steps,
                             units=column_units(self._header or ["time", *result.output_names],
                                                self.manifest.get("units") or {}, result.output_names))
        result.manifest = self.manifest
        result.to_npz(self.partial / "result.npz")
        write_json_atomic(self.partial / "manifest.json", self.manifest)
        for name in self.OPTIONAL:  # a resumable run's checkpoint (cosim.checkpoint), else none left of a previous
            if (self.partial / name).is_file():
                os.replace(self.partial / name, self.out_dir / name)
            else:
                (self.out_dir / name).unlink(missing_ok=True)
        for name in self.FILES:
            os.replace(self.partial / name, self.out_dir / name)
        self.partial.rmdir()
        for stale in self.previous:
            stale.unlink(missing_ok=True)


DERIVED = ("summary.json", "*.png", "*.pdf", "*.svg")  # what a study writes beside its run: summary, figures


def _written_after_manifest(folder: Path) -> list[Path]:
    """The files of `folder` named as a study's DERIVED files and not older than its manifest.json: what the study
    of the previous run wrote after it. [] without a manifest of a run (one with a "status"). Files of other names
    (a user's) are never judged."""
    manifest = folder / "manifest.json"
    try:
        if not manifest.is_file() or "status" not in json.loads(manifest.read_text(encoding="utf-8")):
            return []
        written = manifest.stat().st_mtime_ns
        return [p for pattern in DERIVED for p in folder.glob(pattern)
                if p.is_file() and not p.is_symlink() and p.stat().st_mtime_ns >= written]
    except (OSError, ValueError, TypeError):  # unreadable or not JSON: not a run's manifest, nothing to judge
        return []


def _fmt(v: Any) -> Any:
    return repr(float(v)) if isinstance(v, (float, np.floating)) else v


def write_outputs_csv(result: Result, path: str | Path) -> Path:
    """Write `time`, every output and then every applied input as `u:NAME` (the `cosim simulate` format), through
    cosim.paths.output_file (a regular file replaced atomically, a link followed, a FIFO or device written to).

    Row k holds the outputs at t_k and the inputs applied on [t_k, t_k+1); the last row has no inputs (empty).
    """
    path = Path(path)
    n_inputs = len(result.input_names)
    with output_file(path, newline="") as f:
        w = csv.writer(f)
        w.writerow([neutralize(h) for h in ("time", *result.output_names, *(f"u:{n}" for n in result.input_names))])
        for k, (t, row) in enumerate(zip(result.time.tolist(), result.outputs.tolist())):
            applied = result.inputs[k].tolist() if k < len(result.inputs) else [""] * n_inputs
            w.writerow([repr(t), *map(repr, row), *(repr(v) if v != "" else "" for v in applied)])
    return path
