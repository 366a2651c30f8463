"""Closed-loop results: named arrays, per-step controller diagnostics, and their files.

`ResultWriter` streams a CSV row per sampling instant and keeps a JSON manifest current, so an
interrupted run loses nothing already computed; NPZ and manifest are replaced atomically.
"""
from __future__ import annotations

import csv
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
from typing import Any, Mapping

import numpy as np

from cosim.errors import OptionError, TerminationRequested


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
                  "manifest": np.array(json.dumps(self.manifest, default=str))}
        arrays.update({f"diag:{k}": v for k, v in self.diagnostics.items()})
        arrays.update({f"pred:{k}": v for k, v in self.predictions.items()})
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)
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
        for name, array, names, rows in (("outputs", result.outputs, result.output_names, k),
                                         ("inputs", result.inputs, result.input_names, k - 1)):
            if array.ndim != 2 or array.shape != (rows, len(names)):
                raise ValueError(f"{name} has shape {array.shape}, not ({rows}, {len(names)}) for {k} times "
                                 f"and {len(names)} names")
        return result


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
    with open(path, newline="") as f:
        rows = [r for r in csv.reader(f) if r]
    if not rows or rows[0][:1] != ["time"] or len(rows) < 2:
        raise OptionError(f"{path}: not a result CSV (expected a 'time' column and at least one row)")
    header, data = rows[0], rows[1:]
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


def write_json_atomic(path: Path, data: Mapping[str, Any]) -> None:
    """Write JSON through a temporary file and os.replace, so readers never see half a file."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(data, indent=2, default=str))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class ResultWriter:
    """Streams a run into `out_dir`: result.csv (a row per step, flushed), manifest.json, result.npz.

    The manifest's `status` is "running" until `finish`, then "completed", "terminated" (the FMU asked to
    end the run; with `terminated_at`) or "failed" with the error.
    The run is written beside, in `out_dir/.partial-run/`, and its files replace those of a previous run in
    `out_dir` only at `finish` (the manifest last), so a killed rerun leaves the previous run whole and its own
    rows in `.partial-run/`: never the two mixed.
    """

    FILES = ("result.csv", "result.npz", "manifest.json")  # moved into out_dir in this order at finish

    def __init__(self, out_dir: str | Path, manifest: Mapping[str, Any]):
        from cosim.paths import check_output_dir
        self.out_dir = check_output_dir(out_dir, "out_dir")
        self.partial = self.out_dir / ".partial-run"
        shutil.rmtree(self.partial, ignore_errors=True)  # what a killed run left: superseded by this one
        self.partial.mkdir(parents=True)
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
            self._csv.writerow(self._header)
        self._csv.writerow([_fmt(row.get(k, "")) for k in self._header])
        self._file.flush()

    def finish(self, result: Result, error: BaseException | None = None) -> None:
        """Close the CSV, write the NPZ, mark the manifest completed or failed, and move the run into out_dir."""
        self._file.close()
        self.manifest.update(status="failed" if error else "completed",
                             finished=time.strftime("%Y-%m-%dT%H:%M:%S"), steps_done=result.n_steps)
        if isinstance(error, TerminationRequested):
            self.manifest.update(status="terminated", terminated_at=error.time, termination=str(error))
        elif error is not None:
            self.manifest["error"] = f"{type(error).__name__}: {error}"
        result.manifest = self.manifest
        result.to_npz(self.partial / "result.npz")
        write_json_atomic(self.partial / "manifest.json", self.manifest)
        for name in self.FILES:
            os.replace(self.partial / name, self.out_dir / name)
        self.partial.rmdir()


def _fmt(v: Any) -> Any:
    return repr(float(v)) if isinstance(v, (float, np.floating)) else v


def write_outputs_csv(result: Result, path: str | Path) -> Path:
    """Write `time`, every output and then every applied input as `u:NAME` (the `cosim simulate` format).

    Row k holds the outputs at t_k and the inputs applied on [t_k, t_k+1); the last row has no inputs (empty).
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    n_inputs = len(result.input_names)
    try:
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["time", *result.output_names, *(f"u:{n}" for n in result.input_names)])
            for k, (t, row) in enumerate(zip(result.time.tolist(), result.outputs.tolist())):
                applied = result.inputs[k].tolist() if k < len(result.inputs) else [""] * n_inputs
                w.writerow([repr(t), *map(repr, row), *(repr(v) if v != "" else "" for v in applied)])
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # nothing stray left behind (a full disk, an interrupt)
        raise
    return path
