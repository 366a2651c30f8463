"""Closed-loop results: named arrays, per-step controller diagnostics, and their files.

`ResultWriter` streams a CSV row per sampling instant and keeps a JSON manifest current, so an
interrupted run loses nothing already computed; NPZ and manifest are replaced atomically.
"""
from __future__ import annotations

import csv
import json
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Mapping

import numpy as np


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
        """Read a result written by `to_npz`."""
        with np.load(path, allow_pickle=False) as z:
            return cls(time=z["time"], outputs=z["outputs"], inputs=z["inputs"],
                       disturbances=z["disturbances"],
                       output_names=tuple(str(s) for s in z["output_names"]),
                       input_names=tuple(str(s) for s in z["input_names"]),
                       disturbance_names=tuple(str(s) for s in z["disturbance_names"]),
                       manifest=json.loads(str(z["manifest"])),
                       diagnostics={k[5:]: z[k] for k in z.files if k.startswith("diag:")},
                       predictions={k[5:]: z[k] for k in z.files if k.startswith("pred:")})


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
    tmp.write_text(json.dumps(data, indent=2, default=str))
    os.replace(tmp, path)


class ResultWriter:
    """Streams a run into `out_dir`: result.csv (a row per step, flushed), manifest.json, result.npz.

    The manifest's `status` is "running" until `finish`, then "completed" or "failed" with the error.
    """

    def __init__(self, out_dir: str | Path, manifest: Mapping[str, Any]):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.manifest = dict(manifest, status="running", started=time.strftime("%Y-%m-%dT%H:%M:%S"),
                             versions=package_versions())
        write_json_atomic(self.out_dir / "manifest.json", self.manifest)
        self._file = open(self.out_dir / "result.csv", "w", newline="")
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
        """Close the CSV, write the NPZ, and mark the manifest completed or failed."""
        self._file.close()
        self.manifest.update(status="failed" if error else "completed",
                             finished=time.strftime("%Y-%m-%dT%H:%M:%S"), steps_done=result.n_steps)
        if error is not None:
            self.manifest["error"] = f"{type(error).__name__}: {error}"
        result.manifest = self.manifest
        result.to_npz(self.out_dir / "result.npz")
        write_json_atomic(self.out_dir / "manifest.json", self.manifest)


def _fmt(v: Any) -> Any:
    return repr(float(v)) if isinstance(v, (float, np.floating)) else v


def write_outputs_csv(result: Result, path: str | Path) -> Path:
    """Write `time` and every output at the sampling instants (the `cosim simulate` format)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", *result.output_names])
        for t, row in zip(result.time, result.outputs):
            w.writerow([repr(float(t)), *(repr(float(v)) for v in row)])
    os.replace(tmp, path)
    return path
