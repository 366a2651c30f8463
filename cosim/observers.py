"""Observers: parts of a run that see every completed sample and the run's end, and change nothing.

One interface (`Observer`): `observe(k0, k1, tables)` after samples k0..k1-1 are done (one sample per call in
the per-sample loop, a block in the open-loop path), reading them from the run's tables (cosim.record), and
`finish(result, error)` once. The master's own are `ResultFiles` (CSV rows as the run goes, then NPZ and
manifest) and `ProgressReport` (the progress callback or bar); a user passes theirs to `run_closed_loop`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Mapping, Protocol, Sequence, runtime_checkable

from cosim.errors import TerminationRequested
from cosim.interrupts import Checkpoints
from cosim.record import RunTables
from cosim.results import Result, ResultWriter


@runtime_checkable
class Observer(Protocol):
    """Sees the samples as they complete; must not change the tables."""

    def observe(self, k0: int, k1: int, tables: RunTables) -> None:
        """Samples k0..k1-1 are done: `tables.time[k]`, `.outputs[k]` (at t_k), `.inputs[k]` (on [t_k, t_k+1)),
        `.disturbance_columns[j][k]`, `.diagnostics_at(k)` hold them."""

    def finish(self, result: Result, error: BaseException | None) -> None:
        """The run ended: completed, `TerminationRequested` (the FMU ended it) or another error."""


class ResultFiles:
    """The run folder (cosim.results.ResultWriter): a CSV row per sample as it completes, the last instant's
    outputs at the end (unless a failure interrupted the run), then NPZ and manifest. A Ctrl-C stops the run
    at the end of the sample in progress (cosim.interrupts.Checkpoints), so that every row kept is whole."""

    def __init__(self, out_dir: str | Path, manifest: Mapping[str, Any]) -> None:
        self.writer = ResultWriter(out_dir, manifest)
        self.interrupt = Checkpoints()

    def observe(self, k0: int, k1: int, tables: RunTables) -> None:
        """A CSV row per sample: time, outputs, u:NAME inputs, disturbance columns, diagnostics, timing."""
        write_row = self.writer.write_row
        for k in range(k0, k1):
            write_row(self.row(k, tables))
        self.interrupt.check()

    @staticmethod
    def row(k: int, tables: RunTables, diagnostics: Sequence[str] | None = None) -> dict[str, Any]:
        """Sample k's CSV row by column; `diagnostics`: only these diagnostics (None: all there are)."""
        return {"time": tables.time[k], **dict(zip(tables.output_names, tables.outputs[k].tolist())),
                **{f"u:{n}": v for n, v in zip(tables.input_names, tables.inputs[k].tolist())},
                **{n: c[k] for n, c in zip(tables.disturbance_names, tables.disturbance_columns)},
                **tables.diagnostics_at(k, diagnostics)}

    def replay(self, k1: int, tables: RunTables, first_keys: Sequence[str]) -> None:
        """The rows of samples 0..k1-1 a resumed run restored into `tables` (cosim.checkpoint), the header as the
        stopped run's: the diagnostics `first_keys` there were after its first sample (then the timing columns)."""
        for k in range(k1):
            self.writer.write_row(self.row(k, tables, first_keys if k == 0 else None))

    def finish(self, result: Result, error: BaseException | None) -> None:
        """The last instant's row, then NPZ and manifest moved into the run folder (ResultWriter.finish)."""
        if (error is None or isinstance(error, TerminationRequested)) and len(result.time) > len(result.inputs):
            self.writer.write_row({"time": float(result.time[-1]),
                                   **dict(zip(result.output_names, result.outputs[-1].tolist()))})
        self.interrupt.release()
        self.writer.finish(result, error)


class ProgressReport:
    """Calls `progress(done, n_steps)` after every sample or block (cosim.progress.closed_loop_progress)."""

    def __init__(self, progress: Callable[[int, int], None], n_steps: int) -> None:
        self.progress, self.n_steps = progress, n_steps

    def observe(self, k0: int, k1: int, tables: RunTables) -> None:
        """Report k1 of n_steps done."""
        self.progress(k1, self.n_steps)

    def finish(self, result: Result, error: BaseException | None) -> None:
        """Nothing to close: the callback's owner closes its bar."""
