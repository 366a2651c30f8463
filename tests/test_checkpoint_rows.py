"""A resumable run's checkpoint (cosim.checkpoint) costs the same at every sample: its rows are appended to
checkpoint-rows.jsonl and only the head (the state and the log's length) is rewritten; what a kill leaves at any
moment resumes to the unbroken run's numbers, every diagnostic type exactly (NaN, -0.0, strings, None, predictions)."""
from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from cosim.checkpoint import CHECKPOINT, PARTIAL, ROWS, Checkpoint
from cosim.master import run_closed_loop
from tests.doubles import FirstOrderPlant

STEPS = 12


class ResumableFirstOrder(FirstOrderPlant):
    """The exact first-order plant, saying that its state x is all of it."""

    resume_refusal = None


class Odd:
    """A controller whose diagnostics are of every kind a checkpoint must keep exactly: its input u_k = 0.1 k + x/3,
    its state the last input."""

    input_names, measurement_names = ("u",), ("x",)
    u = 0.0

    def reset(self) -> None:
        self.u = 0.0

    def checkpoint(self) -> dict:
        return {"u": self.u}

    def restore(self, state) -> None:
        self.u = float(state["u"])

    def control(self, k: int, t: float, y: np.ndarray) -> tuple[np.ndarray, dict]:
        self.u = 0.1 * k + float(y[0]) / 3 + self.u * 1e-17
        diag = {"status": f"step {k}", "iterations": k, "ok": k % 2 == 0, "nan": math.nan, "minus_zero": -0.0,
                "inf": -math.inf, "tiny": 5e-324 * k, "third": 1 / 3 + k, "pred_x": np.full((3, 2), y[0] / 7 + k)}
        if k >= 4:
            diag["late"] = k * math.pi  # a key that appears at step 4
        if k == 6:
            diag["once"] = "only at k = 6"
        return np.array([self.u]), diag


class Sizes:
    """An observer after the checkpoint's: the head's and the row log's sizes [bytes] after each sample."""

    def __init__(self, folder: Path) -> None:
        self.partial, self.head, self.log = folder / PARTIAL, {}, {}

    def observe(self, k0: int, k1: int, tables) -> None:
        self.head[k1] = (self.partial / CHECKPOINT).stat().st_size
        self.log[k1] = (self.partial / ROWS).stat().st_size

    def finish(self, result, error) -> None:
        pass


class SnapshotAt:
    """An observer that copies the partial folder after sample k as a kill there would leave it (every file is
    written through to the operating system before the next observer runs), then cuts or adds to the row log what a
    kill in the next sample's append would leave after the head: `tail` bytes."""

    def __init__(self, k: int, folder: Path, target: Path, tail: bytes) -> None:
        self.k, self.folder, self.target, self.tail = k, folder, target, tail

    def observe(self, k0: int, k1: int, tables) -> None:
        if k1 == self.k:
            shutil.copytree(self.folder / PARTIAL, self.target / PARTIAL)
            with open(self.target / PARTIAL / ROWS, "ab") as f:
                f.write(self.tail)

    def finish(self, result, error) -> None:
        pass


def run(n_steps: int = STEPS, **extra):
    return run_closed_loop(ResumableFirstOrder(), Odd(), sample_time=1.0, n_steps=n_steps, **extra)


def assert_same(a, b) -> None:
    for name in ("time", "outputs", "inputs"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert list(a.diagnostics) == list(b.diagnostics)
    for key in a.diagnostics.keys() - {"online_latency", "plant_time"}:
        np.testing.assert_array_equal(a.diagnostics[key], b.diagnostics[key], err_msg=key)
        assert [type(v) for v in a.diagnostics[key]] == [type(v) for v in b.diagnostics[key]], key
    np.testing.assert_array_equal(np.signbit(a.diagnostics["minus_zero"].astype(float)),
                                  np.signbit(b.diagnostics["minus_zero"].astype(float)))
    np.testing.assert_array_equal(a.predictions["pred_x"], b.predictions["pred_x"])


def test_a_checkpoint_writes_as_much_after_1000_samples_as_after_10(tmp_path):
    """The head's size does not grow with the samples done (the same within the digits of the numbers it holds: its
    count, time, state and the log's length, 3.3 kB here, where 990 more rows would add some 500 kB), and
    each sample adds one line of the same size to the row log: the work per checkpoint is O(1), not O(K). The run's
    end leaves one whole checkpoint.npz in the run folder (no row log), which holds all 1000 rows."""
    sizes = Sizes(tmp_path)
    res = run(1001, out_dir=tmp_path, resume=True, observers=[sizes])
    assert abs(sizes.head[1000] - sizes.head[10]) <= 64, (sizes.head[10], sizes.head[1000])
    added = [sizes.log[k + 1] - sizes.log[k] for k in (10, 1000)]
    assert 100 < added[0] < 1000 and abs(added[1] - added[0]) <= 32, added
    assert sizes.log[1000] > 900 * added[0]  # the rows are in the log, not in the head
    assert not (tmp_path / ROWS).exists() and not (tmp_path / PARTIAL).exists()
    whole = Checkpoint.load(tmp_path / CHECKPOINT)
    assert whole.samples == 1001 and "rows" not in whole.meta
    np.testing.assert_array_equal(whole.arrays["inputs"], res.inputs)
    np.testing.assert_array_equal(whole.arrays["pred.pred_x"], res.predictions["pred_x"])


@pytest.mark.parametrize("tail", [b"", b'{"time":5.0,"outp', b'{"time":5.0,"outputs":[1.0]}\n'],
                         ids=["between-samples", "in-an-append", "after-an-append"])
def test_what_a_kill_leaves_at_any_moment_resumes_to_the_unbroken_run(tmp_path, tail):
    """The partial folder as a kill after sample 5 leaves it, with nothing, half a line or a whole line after the
    head's rows (a kill in the next append, or between it and the next head): the checkpoint holds the 5 samples,
    and the run resumed from it is the unbroken one, every diagnostic equal in value and type."""
    ref = run()
    killed = tmp_path / "killed"
    run(out_dir=tmp_path / "first", resume=True, observers=[SnapshotAt(5, tmp_path / "first", killed, tail)])
    stored = Checkpoint.load(killed / PARTIAL / CHECKPOINT)
    assert stored.samples == 5 and stored.meta["diagnostics"]["status"] == [f"step {k}" for k in range(5)]
    res = run(out_dir=killed, resume=True)
    assert res.manifest["resumed_at"] == [5]
    assert_same(ref, res)
    again = run(out_dir=killed, resume=True)  # read back from the files of the finished run
    assert_same(ref, again)


def test_a_run_resumed_twice_keeps_every_row(tmp_path):
    """Stopped after 4 (by an error: the end makes the checkpoint whole) and then killed after 9 (the resumed run's
    log starts from row 0): resumed again, the run is the unbroken one."""
    ref = run()

    class Fail:
        def observe(self, k0, k1, tables):
            if k1 == 4:
                raise RuntimeError("stopped")

        def finish(self, result, error):
            pass
    with pytest.raises(RuntimeError):
        run(out_dir=tmp_path / "a", resume=True, observers=[Fail()])
    assert Checkpoint.load(tmp_path / "a" / CHECKPOINT).samples == 4 and not (tmp_path / "a" / PARTIAL).exists()
    run(out_dir=tmp_path / "a", resume=True, observers=[SnapshotAt(9, tmp_path / "a", tmp_path / "b", b"")])
    shutil.copy(tmp_path / "a" / CHECKPOINT, tmp_path / "b" / CHECKPOINT)  # the stopped run's, beside the killed one
    assert Checkpoint.load(tmp_path / "b" / PARTIAL / CHECKPOINT).samples == 9
    res = run(out_dir=tmp_path / "b", resume=True)
    assert res.manifest["resumed_at"] == [4, 9]
    assert_same(ref, res)
