"""Resumable closed loops: a checkpoint after every finished sample, and a stopped run continued from it.

`run_closed_loop(..., out_dir=D, resume=True)` writes `checkpoint.npz` beside the run's rows (in
`D/.partial-run/` while it runs, moved into D with the other files at its end; docs/master.md "Resuming a run"):
the finished rows of the tables at full float64 precision, the plant's state at t_K, the controller's own state
(`Resumable`), the timing part's and what identifies the run (`identity`). A later call with the same options
continues from sample K; one that differs in what decides the numbers is refused, naming what differs.

While the run goes, the rows are appended to `checkpoint-rows.jsonl` (a JSON line per sample, `RowLog`) and
`checkpoint.npz` is only the head: the state at t_K and the length of the log's first K lines, replaced atomically
after the lines are written; so a sample's checkpoint costs the same after 100 samples as after 20,000, and a kill
at any moment leaves a head whose K lines are whole (what follows them is ignored). At the run's end, and when a
killed run's checkpoint is taken out of its partial folder, the checkpoint is written whole into `checkpoint.npz`.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, BinaryIO, Mapping, Protocol, runtime_checkable

import numpy as np

from cosim.errors import CosimError, OptionError
from cosim.paths import output_file
from cosim.plants.base import Plant
from cosim.record import RunTables

CHECKPOINT = "checkpoint.npz"
ROWS = "checkpoint-rows.jsonl"  # a running run's finished rows, beside its head checkpoint (RowLog)
PARTIAL = ".partial-run"  # where a running (or killed) run keeps its files: cosim.results.ResultWriter
State = dict[str, "np.ndarray | float | int | str"]
# what must be equal for a checkpoint to belong to this run (the manifest's keys); n_steps may grow, and the
# disturbance values of the finished steps are compared on their own (the realization's digest covers n_steps)
IDENTITY = ("fmu_sha256", "plant", "controller", "controller_settings", "sample_time", "substeps", "start_time",
            "timing", "start_values", "seed", "measurement_noise")


@runtime_checkable
class Resumable(Protocol):
    """A controller whose state between two samples can be saved and brought back: `checkpoint()` after step K-1's
    calls (control, and background for a BackgroundController), `restore(state)` after `reset()` in a new process,
    so that step K's calls return what they would have. Values: floats, ints, strings or float arrays; a key left
    out stands for "none" (e.g. no warm start yet). `checkpoint()` raises OptionError when the controller cannot
    be resumed (naming the part that cannot)."""

    def checkpoint(self) -> State:
        """The state after the last step's calls, by name."""

    def restore(self, state: Mapping[str, Any]) -> None:
        """Bring back a `checkpoint()` state (after `reset()`)."""


def prefixed(state: Mapping[str, Any], prefix: str) -> State:
    """`state` with every key under `prefix` ("mpc" -> "mpc.V"): a part's state inside its owner's."""
    return {f"{prefix}.{key}": value for key, value in state.items()}


def part_of(state: Mapping[str, Any], prefix: str) -> dict[str, Any]:
    """The keys of `state` under `prefix`, without it: the inverse of `prefixed`."""
    head = prefix + "."
    return {key[len(head):]: value for key, value in state.items() if key.startswith(head)}


def check_resumable(plant: Plant, controller: Any) -> None:
    """Refuse, before the first sample, a run that could not be resumed: a controller without `checkpoint`/`restore`
    (or one whose `checkpoint()` refuses) and a plant whose state cannot be restored (plant_state)."""
    if not isinstance(controller, Resumable):
        raise OptionError(f"resume=True: the controller {type(controller).__name__} has no checkpoint()/restore() "
                          f"(cosim.checkpoint.Resumable), so its state at a sample cannot be saved; give a "
                          f"controller that has them (controllers.mpc.MPC, controllers.advanced_step.AdvancedStepMPC)")
    controller.checkpoint()
    plant_state(plant)


def plant_state(plant: Plant) -> np.ndarray:
    """The plant's state at its time as float64, what `restore_plant` needs; OptionError for a plant that cannot be
    brought back to it: one that does not say it can (`resume_refusal` None), says why not (FMUPlant's Co-Simulation
    or discrete states) or whose `get_state` gives no array of its `state_names`."""
    if not hasattr(plant, "resume_refusal"):
        raise OptionError(f"resume=True: {type(plant).__name__} does not say whether get_state() holds all of its "
                          f"state (an attribute resume_refusal: None when a reset at t_K and set_state continue it "
                          f"exactly, else why not); FMUPlant, IsolatedPlant and CollocationPlant say it")
    if plant.resume_refusal:  # type: ignore[attr-defined]
        raise OptionError(f"resume=True: {plant.resume_refusal}")  # type: ignore[attr-defined]
    try:
        x = plant.get_state()
    except CosimError as e:
        raise OptionError(f"resume=True: the state of {type(plant).__name__} cannot be saved: {e}") from None
    if not isinstance(x, np.ndarray) or x.shape != (len(plant.state_names),):
        raise OptionError(f"resume=True: {type(plant).__name__}.get_state() gave {type(x).__name__}, not an array of "
                          f"its {len(plant.state_names)} states {list(plant.state_names)}, so its state at a sample "
                          f"cannot be written to a file and brought back")
    return np.array(x, dtype=float)


def identity(manifest: Mapping[str, Any]) -> dict[str, Any]:
    """What of a run's manifest a checkpoint must share with the run that continues it (IDENTITY), as JSON data."""
    return json.loads(json.dumps({key: manifest.get(key) for key in IDENTITY}, default=str))


class Checkpoint:
    """A run's state after K finished samples: the tables' rows, the plant's state at t_K, the controller's and the
    timing part's state, the run's identity and manifest (`meta`). `save` writes it (atomically), `load` reads it:
    whole, or a head (`of_run`, meta["rows"]) whose rows are in a RowLog beside it."""

    def __init__(self, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        self.meta, self.arrays = meta, arrays

    @property
    def samples(self) -> int:
        """K, the finished samples."""
        return int(self.meta["samples"])

    def part(self, prefix: str) -> dict[str, Any]:
        """The arrays under `prefix` ("controller", "timing"), keys without it; 0-d arrays as Python scalars."""
        return {key: value.item() if value.ndim == 0 else value
                for key, value in part_of(self.arrays, prefix).items()}

    def save(self, path: Path) -> None:
        """Write to `path` through a temporary file and os.replace: a reader never sees half a checkpoint."""
        with output_file(path, "wb") as f:
            np.savez(f, meta=np.array(json.dumps(self.meta, default=str)), **self.arrays)

    @classmethod
    def load(cls, path: Path) -> "Checkpoint":
        """Read a checkpoint written by `save`, whole or a head with its RowLog beside it (OptionError naming the
        file when it is not one)."""
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {key: z[key] for key in z.files}
            meta = json.loads(str(arrays.pop("meta")))
            int(meta["samples"])
            if "rows" in meta:
                _read_rows(Path(path).parent, meta, arrays)
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise OptionError(f"{str(path)!r} is not a readable checkpoint (written by a run with resume=True): "
                              f"{type(e).__name__}: {e}") from None
        return cls(meta, arrays)

    @classmethod
    def of_run(cls, tables: RunTables, plant: Plant, controller: Resumable, timing: Mapping[str, Any],
               run: Mapping[str, Any], rows: "RowLog") -> "Checkpoint":
        """The head checkpoint after the samples done in `tables`, whose rows `rows` holds (appended first): the
        plant's, the controller's and the timing part's state (`timing`), `run` the identity, manifest and CSV keys
        (RunCheckpoints), and where the rows are (RowLog.reference)."""
        arrays = {"plant_state": plant_state(plant), **_arrays(controller.checkpoint(), "controller"),
                  **_arrays(timing, "timing")}
        return cls({**run, "samples": tables.done, "plant_time": float(plant.time), "rows": rows.reference()}, arrays)

    def check_matches(self, run_identity: Mapping[str, Any], tables: RunTables, where: Path, background: bool) -> None:
        """OptionError naming what differs between this checkpoint's run and the one asked for: an IDENTITY entry,
        the tables' names, the disturbance values of the finished steps, fewer steps than are finished, or more steps
        than a finished run of a `background` controller had (its final step prepared nothing for the next)."""
        stored = self.meta["identity"]
        for key in IDENTITY:
            if stored.get(key) != run_identity.get(key):
                path, there, here = _difference(stored.get(key), run_identity.get(key), key)
                raise OptionError(f"resume=True: {where} holds a checkpoint of another run: {path} is {there!r} "
                                  f"there, {here!r} here; give another out_dir, or resume=False to start this run "
                                  f"afresh there")
        names = {"output_names": tables.output_names, "input_names": tables.input_names,
                 "disturbance_names": tables.disturbance_names}
        for key, value in names.items():
            if self.meta[key] != list(value):
                raise OptionError(f"resume=True: {where} holds a checkpoint of another run: its {key} are "
                                  f"{self.meta[key]}, here {list(value)}")
        K = self.samples
        if K > tables.n_steps:
            raise OptionError(f"resume=True: {where} holds {K} finished samples, more than n_steps={tables.n_steps}; "
                              f"give n_steps >= {K}")
        if background and K == self.meta["manifest"].get("n_steps") and K < tables.n_steps:
            raise OptionError(f"resume=True: {where} holds a run of a background controller that ended at its "
                              f"n_steps={K}: the background call of its final step prepared no input for step {K}, so "
                              f"it cannot be extended to n_steps={tables.n_steps}; run those from the start (another "
                              f"out_dir, or resume=False)")
        if not np.array_equal(self.arrays["disturbances"], _disturbances(tables, K)):
            raise OptionError(f"resume=True: {where} holds a checkpoint of another run: the disturbance values of "
                              f"its {K} finished steps differ from this run's (another seed or realization)")

    def fill(self, tables: RunTables) -> None:
        """Write the finished rows back into fresh `tables` (measured = done = K): t_K is measured anew."""
        K, a = self.samples, self.arrays
        tables.time[:K], tables.outputs[:K], tables.inputs[:K] = a["time"], a["outputs"], a["inputs"]
        for key, column in tables.timing.items():
            column[:K] = a[f"timing_column.{key}"]
        if tables.deadline_met is not None:
            tables.deadline_met[:K] = a["deadline_met"]
        for k in range(K):
            tables.add_diagnostics({key: values[k] for key, values in self.meta["diagnostics"].items()}, k)
        for key in (key for key in a if key.startswith("pred.")):
            for row in a[key]:
                tables.add_diagnostics({key[5:]: row}, K - 1)
        tables.measured = tables.done = K


def restore_plant(plant: Plant, checkpoint: Checkpoint, start_values: Mapping[str, float] | None,
                  input_names: tuple[str, ...]) -> None:
    """The plant at t_K as the stopped run left it: reset there with the run's start values, the inputs held since
    t_{K-1} (the last applied row) set, the state of the checkpoint written over the initialized one."""
    K = checkpoint.samples
    plant.reset(start_values, start_time=checkpoint.meta["plant_time"])
    if K:
        plant.set_inputs(dict(zip(input_names, checkpoint.arrays["inputs"][K - 1].tolist())))
    plant.set_state(checkpoint.arrays["plant_state"])


def find(out_dir: Path) -> Path | None:
    """The newest checkpoint of `out_dir`: that of a run stopped while running (in .partial-run/), else that of a run
    that ended (beside its result files); None when there is none."""
    for path in (out_dir / PARTIAL / CHECKPOINT, out_dir / CHECKPOINT):
        if path.is_file():
            return path
    return None


class RowLog:
    """A running run's finished rows, a JSON line per sample in `path`, appended as the samples finish: what a head
    checkpoint refers to by the length of its first K lines (`reference`). The first `append` writes the file from
    row 0 (a resumed run's restored rows with it); every later one only the rows since."""

    def __init__(self, path: Path) -> None:
        self.path, self.rows, self.bytes = path, 0, 0
        self._predictions: dict[str, int] = {}  # the prediction entries written, by key
        self._file: BinaryIO | None = None

    def append(self, tables: RunTables) -> None:
        """Write rows self.rows..tables.done-1 (the predictions added since the last call with the last of them) and
        flush them to the operating system: a kill of the process after this loses none."""
        if self._file is None:
            self._file = open(self.path, "wb")
        done, written = tables.done, self._predictions
        new = {key: [v.tolist() for v in values[written.get(key, 0):]] for key, values in tables.predictions.items()
               if len(values) > written.get(key, 0)}
        text = b"".join(_row_line(tables, k, new if k == done - 1 else {}) for k in range(self.rows, done))
        self._file.write(text)
        self._file.flush()
        self._predictions = {key: len(values) for key, values in tables.predictions.items()}
        self.rows, self.bytes = done, self.bytes + len(text)

    def reference(self) -> dict[str, Any]:
        """Where a head checkpoint finds its rows: the log's file name and the length of its whole lines [bytes]."""
        return {"file": self.path.name, "bytes": self.bytes}

    def close(self) -> None:
        """Close the file (idempotent)."""
        if self._file is not None:
            self._file.close()
            self._file = None


class RunCheckpoints:
    """An observer: after each sample, the sample's row appended to `folder/checkpoint-rows.jsonl` (RowLog), then the
    head Checkpoint written to `folder/checkpoint.npz` (the run folder's partial folder); at the end the checkpoint
    written whole into checkpoint.npz, which ResultWriter.finish moves into the run folder with the other files."""

    def __init__(self, folder: Path, plant: Plant, controller: Resumable, timing: Any, run: dict[str, Any]) -> None:
        self.path, self.plant, self.controller, self.timing, self.run = folder / CHECKPOINT, plant, controller, \
            timing, run
        self.rows = RowLog(folder / ROWS)

    def observe(self, k0: int, k1: int, tables: RunTables) -> None:
        """Write the checkpoint of samples 0..k1-1 (the CSV keys are those after the first sample, as the run
        folder's header: cosim.observers.ResultFiles): the rows first, then the head that counts them."""
        if self.run.get("csv_keys") is None:
            self.run["csv_keys"] = list(tables.diagnostics)
        self.rows.append(tables)
        Checkpoint.of_run(tables, self.plant, self.controller, self.timing.checkpoint(), self.run,
                          self.rows).save(self.path)

    def finish(self, result: Any, error: BaseException | None) -> None:
        """The last checkpoint made whole (one file, O(K) once) and the row log removed."""
        self.rows.close()
        if self.rows.path.is_file():
            if self.path.is_file():
                Checkpoint.load(self.path).save(self.path)
            self.rows.path.unlink()


def _row_line(tables: RunTables, k: int, predictions: Mapping[str, list]) -> bytes:
    """Row k of the tables as one JSON line (floats as repr: exact; NaN and infinities as Python's JSON writes them),
    with the prediction entries `predictions` (lists) added since the last line."""
    row: dict[str, Any] = {"time": float(tables.time[k]), "outputs": tables.outputs[k].tolist(),
                           "inputs": tables.inputs[k].tolist(),
                           "disturbances": [float(c[k]) for c in tables.disturbance_columns],
                           "timing": {key: float(v[k]) for key, v in tables.timing.items()},
                           "diagnostics": {key: _scalar(v[k]) for key, v in tables.diagnostics.items() if k < len(v)},
                           "pred": predictions}
    if tables.deadline_met is not None:
        row["deadline_met"] = bool(tables.deadline_met[k])
    return json.dumps(row, default=str, separators=(",", ":")).encode() + b"\n"


def _read_rows(folder: Path, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """A head checkpoint made whole: the K rows of its RowLog (the first `bytes` of the file; a line written after
    the head is ignored) into `arrays` (the tables' columns) and meta["diagnostics"]; its `rows` entry dropped."""
    reference, K = meta.pop("rows"), int(meta["samples"])
    with open(folder / reference["file"], "rb") as f:
        lines = f.read(reference["bytes"]).split(b"\n")
    rows = [json.loads(line) for line in lines[:-1]]
    if len(rows) != K or lines[-1]:
        raise ValueError(f"{reference['file']} holds {len(rows)} whole rows in its first {reference['bytes']} bytes, "
                         f"where the checkpoint counts {K}")
    for key, names in (("outputs", "output_names"), ("inputs", "input_names"), ("disturbances", "disturbance_names")):
        arrays[key] = np.array([r[key] for r in rows], dtype=float).reshape(K, len(meta[names]))
    arrays["time"] = np.array([r["time"] for r in rows], dtype=float)
    for key in rows[0]["timing"] if rows else ():
        arrays[f"timing_column.{key}"] = np.array([r["timing"][key] for r in rows], dtype=float)
    if rows and "deadline_met" in rows[0]:
        arrays["deadline_met"] = np.array([r["deadline_met"] for r in rows], dtype=bool)
    predictions: dict[str, list] = {}
    for r in rows:
        for key, entries in r["pred"].items():
            predictions.setdefault(key, []).extend(entries)
    arrays.update({f"pred.{key}": np.array(entries, dtype=float) for key, entries in predictions.items()})
    keys = dict.fromkeys(key for r in rows for key in r["diagnostics"])  # first-seen order: the tables' order
    meta["diagnostics"] = {key: [r["diagnostics"].get(key) for r in rows] for key in keys}


def _difference(there: Any, here: Any, path: str) -> tuple[str, Any, Any]:
    """The first entry in which two JSON values differ, as (its dotted path, its value there, its value here)."""
    if isinstance(there, dict) and isinstance(here, dict):
        for key in (*there, *(k for k in here if k not in there)):
            if there.get(key) != here.get(key):
                return _difference(there.get(key), here.get(key), f"{path}.{key}")
    return path, there, here


def _arrays(state: Mapping[str, Any], prefix: str) -> dict[str, np.ndarray]:
    """A part's state as NPZ arrays under `prefix` (strings as unicode arrays, never pickled objects)."""
    out = {}
    for key, value in state.items():
        array = np.asarray(value)
        if array.dtype == object:
            raise OptionError(f"checkpoint entry {prefix}.{key} is {type(value).__name__}; give floats, ints, strings "
                              f"or float arrays")
        out[f"{prefix}.{key}"] = array
    return out


def _scalar(value: Any) -> Any:
    """A diagnostic value as JSON data of the same meaning (numpy scalars as Python ones; floats round-trip
    exactly, NaN and infinities as Python's JSON writes them)."""
    return value.item() if isinstance(value, np.generic) else value


def _disturbances(tables: RunTables, K: int) -> np.ndarray:
    """The manipulators' recorded values of steps 0..K-1 (K rows, a column each)."""
    return (np.column_stack([np.asarray(c[:K], dtype=float) for c in tables.disturbance_columns])
            if tables.disturbance_columns else np.empty((K, 0)))


def is_finished(out_dir: Path, checkpoint: Checkpoint, n_steps: int) -> bool:
    """Whether `out_dir` holds the run that `checkpoint` ended: completed with n_steps steps, or terminated by its
    FMU, with as many steps as the checkpoint; what `resume=True` reads back instead of running."""
    try:
        manifest = json.loads((out_dir / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    status, steps = manifest.get("status"), manifest.get("steps_done")
    return steps == checkpoint.samples and (status == "terminated" or (status == "completed" and steps == n_steps))


def open_checkpoint(out_dir: Path, run_identity: Mapping[str, Any], tables: RunTables,
                    background: bool = False) -> Checkpoint | None:
    """The newest checkpoint of `out_dir` (find), checked against this run (Checkpoint.check_matches); one of a run
    stopped while running is written whole beside the run folder's files first, where it is safe while the resumed
    run makes its own partial folder (cosim.results.ResultWriter). None when there is none: a fresh run.
    `background`: the controller is a BackgroundController (Checkpoint.check_matches)."""
    path = find(out_dir)
    if path is None:
        return None
    checkpoint = Checkpoint.load(path)
    checkpoint.check_matches(run_identity, tables, out_dir, background)
    if path != out_dir / CHECKPOINT:  # whole: the partial folder (its row log with it) is made anew
        checkpoint.save(out_dir / CHECKPOINT)
    return checkpoint


__all__ = ["CHECKPOINT", "Checkpoint", "IDENTITY", "ROWS", "Resumable", "RowLog", "RunCheckpoints", "State",
           "check_resumable", "find", "identity", "is_finished", "open_checkpoint", "part_of", "plant_state",
           "prefixed", "restore_plant"]
