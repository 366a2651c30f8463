"""The run's tables in memory: allocated once, a row per sample, and the Result they make.

Every observer reads the samples from here (cosim.observers); the algorithms write the plant's outputs and the
applied inputs into them, the run loop the controller's diagnostics and the timing columns.
"""
from __future__ import annotations

import os
from typing import Any, Mapping, Sequence

import numpy as np

from cosim.errors import ControllerError, OptionError
from cosim.results import Result, column_units

# The tables may take at most this share of physical memory: the Result is copied from them at the end (twice
# the tables), and the plant, the solver and the interpreter need the rest.
MEMORY_SHARE = 0.25


class RunTables:
    """`time`/`outputs` rows t_0..t_K (`measured` filled) and `inputs` (applied), disturbance columns, diagnostics
    and the timing columns for k = 0..K-1 (`done` filled). The manifest's "units" gets every column's unit
    (cosim.results.column_units; the diagnostics' are added by the run folder's writer, which sees them)."""

    def __init__(self, n_steps: int, output_names: Sequence[str], input_names: Sequence[str],
                 disturbances: Mapping[str, np.ndarray], timing_columns: Sequence[str], deadline: bool,
                 manifest: dict[str, Any]) -> None:
        self.output_names, self.input_names = tuple(output_names), tuple(input_names)
        check_memory(n_steps, 1 + len(self.output_names), len(self.input_names) + len(timing_columns))
        self.disturbance_names = tuple(disturbances)
        self.disturbance_columns = list(disturbances.values())  # the manipulators' arrays, read at t_k
        self.time, self.outputs = np.empty(n_steps + 1), np.empty((n_steps + 1, len(self.output_names)))
        self.inputs = np.empty((n_steps, len(self.input_names)))
        self.timing = {key: np.full(n_steps, np.nan) for key in timing_columns}
        self.deadline_met = np.zeros(n_steps, dtype=bool) if deadline else None
        self.diagnostics: dict[str, np.ndarray] = {}
        self.predictions: dict[str, list] = {}
        self.manifest = manifest
        manifest["units"] = column_units(("time", *self.output_names, *(f"u:{n}" for n in self.input_names),
                                          *self.disturbance_names, *timing_columns), manifest.get("units") or {},
                                         self.output_names)
        self.n_steps, self.measured, self.done = n_steps, 0, 0

    def step_names(self) -> tuple[str, ...]:
        """The per-step columns after inputs and disturbances: diagnostics (no predictions), then timing."""
        return (*self.diagnostics, *self.timing, *(("deadline_met",) if self.deadline_met is not None else ()))

    def diagnostics_at(self, k: int, keys: Sequence[str] | None = None) -> dict[str, Any]:
        """Step k's scalar diagnostics (only `keys`, in the tables' order, when given) and timing values by name
        ('' where a diagnostic is missing)."""
        row = {key: ("" if k >= len(v) or v[k] is None else v[k]) for key, v in self.diagnostics.items()
               if keys is None or key in keys}
        row.update({key: v[k] for key, v in self.timing.items()})
        if self.deadline_met is not None:
            row["deadline_met"] = bool(self.deadline_met[k])
        return row

    def add_diagnostics(self, diag: Mapping[str, Any], k: int) -> None:
        """Store step k's diagnostics; a key absent at a step reads None there (columns grow by doubling)."""
        for key, value in diag.items():
            if key.startswith("pred_"):
                self._add_prediction(key, np.asarray(value, dtype=float), k)
                continue
            column = self.diagnostics.get(key)
            if column is None or k >= len(column):
                grown = np.full(max(16, 2 * k), None, dtype=object)
                if column is not None:
                    grown[: len(column)] = column
                column = self.diagnostics[key] = grown
            column[k] = value

    def _add_prediction(self, key: str, value: np.ndarray, k: int) -> None:
        stored = self.predictions.setdefault(key, [])
        if stored and stored[0].shape != value.shape:
            raise ControllerError(f"diagnostic '{key}' changed shape at k={k}: {stored[0].shape} -> {value.shape}")
        stored.append(value)

    def result(self, trim: bool = False) -> Result:
        """The completed samples as a Result (copies); `trim` drops a measurement without its applied input."""
        done = self.done
        measured = min(self.measured, done + 1) if trim else self.measured
        diagnostics = {key: _column(v[:done]) for key, v in self.diagnostics.items()}
        diagnostics.update({key: v[:done].copy() for key, v in self.timing.items()})
        if self.deadline_met is not None:
            diagnostics["deadline_met"] = self.deadline_met[:done].copy()
        disturbances = (np.column_stack([c[:done] for c in self.disturbance_columns]).astype(float)
                        if self.disturbance_columns else np.empty((done, 0)))
        return Result(time=self.time[:measured].copy(), output_names=self.output_names,
                      outputs=self.outputs[:measured].copy(), input_names=self.input_names,
                      inputs=self.inputs[:done].copy(), disturbance_names=self.disturbance_names,
                      disturbances=disturbances, diagnostics=diagnostics,
                      predictions={key: np.stack(v) for key, v in self.predictions.items()}, manifest=self.manifest)


def check_memory(n_steps: int, per_instant: int, per_step: int) -> None:
    """Refuse, before allocating, tables of `per_instant` floats at t_0..t_K and `per_step` for k < K that would
    take more than MEMORY_SHARE of physical memory (os.sysconf; unchecked where it is not known)."""
    try:
        physical = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):  # not POSIX: no figure to check against
        return
    need = 8 * ((n_steps + 1) * per_instant + n_steps * per_step)
    if physical > 0 and need > MEMORY_SHARE * physical:
        raise OptionError(f"a run of {n_steps} steps needs {need / 2**30:.3g} GiB for its tables ({per_instant} "
                          f"values per instant, {per_step} per step), more than the limit of "
                          f"{MEMORY_SHARE * physical / 2**30:.3g} GiB ({MEMORY_SHARE:g} of this machine's "
                          f"{physical / 2**30:.3g} GiB of memory: the result is copied from them at the end); run "
                          f"fewer steps (a larger step, an earlier stop time) or split the run")


def _column(values: np.ndarray) -> np.ndarray:
    """One diagnostics column: bool, str ('' for missing) or float (nan for missing)."""
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, (bool, np.bool_)) for v in present) and len(present) == len(values):
        return np.array(values.tolist(), dtype=bool)
    if present and all(isinstance(v, str) for v in present):
        return np.array(["" if v is None else v for v in values], dtype=str)
    return np.array([np.nan if v is None else float(v) for v in values], dtype=float)


