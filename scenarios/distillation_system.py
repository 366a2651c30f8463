"""The distillation train as a system of two column FMUs (an SSP), open loop beside the single train FMU.

`write_train_ssp` writes the train as an SSP of the column FMUs of fmus.train_system. The study runs that system
with Gauss-Seidel or Jacobi at communication steps h under `schedule`, next to the single train FMU (FMUPlant),
and prints the largest state difference per h: first order in h. Column 1, upstream, equals the train up to the
CVode tolerance; column 2 sees column 1's bottoms once per step. Equality with the train comes with strong
coupling (one CVode over both columns' states).

    python -m scenarios.distillation_system [--steps 1,0.5,0.25,0.125] [--algorithm gauss-seidel]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from cosim.errors import VariableError
from cosim.plants.base import Plant
from cosim.plants.fmu import FMUPlant
from cosim.plants.system import ALGORITHMS, System
from cosim.ssp import load_ssp, write_fmus_ssp
from fmus import distillation as dist
from fmus.build import build_fmu
from cosim.variables import suggest
from fmus.train_system import EXPERIMENT, SSP_NAME, build_column_fmus, connections, train_names

T_END, SAMPLE = 10.0, 1.0   # min: states compared at t = 0, 1, ..., 10
STEP_TIME = 5.0             # min: the inputs change once, here
N_COL = dist.N_STATES // 2  # 123 states per column


def write_train_ssp(path: str | os.PathLike | None = None, out_dir: Path | str | None = None) -> Path:
    """Write the train as an SSP of the two column FMUs (default: next to them, distillation_train.ssp).

    out_dir: where the column FMUs are built or cached (fmus.build's default folder when None). The FMUs are
    stored as resources/distillation_col{1,2}.fmu; the default experiment is 0..60 min.
    """
    fmus = build_column_fmus(out_dir)
    target = Path(path) if path is not None else next(iter(fmus.values())).parent / f"{SSP_NAME}.ssp"
    return write_fmus_ssp(target, fmus, connections(), name=SSP_NAME, start_time=EXPERIMENT[0],
                          stop_time=EXPERIMENT[1])


class RenamedPlant:
    """A `Plant` whose variables also answer to other names, `names`: outer name -> the plant's name.

    Inputs, parameters and states are listed under their outer name (one name each, as a controller sets them);
    outputs under the plant's name and, besides it, each outer name of theirs (the train FMU has both
    col1.xA[41] and xD1_A). A plant name that is an outer name too (n -> n), or that `names` leaves out, is
    kept. Everything else is the plant's own.
    """

    def __init__(self, plant: Plant, names: Mapping[str, str]) -> None:
        self.plant = plant
        self._inner = dict(names)
        outer = {inner: o for o, inner in names.items() if inner not in names}  # n -> n: n keeps its name
        self.input_names = tuple(outer.get(n, n) for n in plant.input_names)
        self.parameter_names = tuple(outer.get(n, n) for n in plant.parameter_names)
        self.state_names = tuple(outer.get(n, n) for n in plant.state_names)
        known = set(plant.output_names)
        self.output_names = tuple(plant.output_names) + tuple(
            o for o, inner in names.items() if o != inner and inner in known and o not in known)
        self._settable = {*self.input_names, *self.parameter_names, *self.state_names}

    @property
    def time(self) -> float:
        """The plant's time."""
        return self.plant.time

    @property
    def sha256(self) -> str | None:
        """The plant's digest, for manifests."""
        return getattr(self.plant, "sha256", None)

    @property
    def units(self) -> dict[str, str]:
        """The plant's units under the names listed here."""
        units = getattr(self.plant, "units", {})
        names = (*self.input_names, *self.parameter_names, *self.state_names, *self.output_names)
        return {n: units[self._inner.get(n, n)] for n in names if self._inner.get(n, n) in units}

    def _to_plant(self, values: Mapping[str, float], valid: Sequence[str], what: str) -> dict[str, float]:
        """`values` by the plant's names; VariableError naming an unknown `what` and the close valid names."""
        for n in values:
            if n not in valid:
                raise VariableError(f"{what} {n!r} of the renamed {type(self.plant).__name__} does not "
                                    f"exist{suggest(n, valid)}; valid: {', '.join(valid[:12])}"
                                    f"{', ...' if len(valid) > 12 else ''}")
        return {self._inner.get(n, n): v for n, v in values.items()}

    def reset(self, start_values: Mapping[str, float] | None = None, start_time: float = 0.0) -> None:
        """Reset the plant, start values by the names listed here."""
        self.plant.reset(self._to_plant(start_values or {}, sorted(self._settable), "start value"), start_time)

    def set_inputs(self, values: Mapping[str, float]) -> None:
        """Set inputs by the names listed here."""
        self.plant.set_inputs(self._to_plant(values, self.input_names, "input"))

    def set_parameters(self, values: Mapping[str, float]) -> None:
        """Set parameters by the names listed here."""
        self.plant.set_parameters(self._to_plant(values, self.parameter_names, "parameter"))

    def advance(self, t_next: float) -> None:
        """Advance the plant to t_next."""
        self.plant.advance(t_next)

    def get_outputs(self, names: Sequence[str] | None = None) -> np.ndarray:
        """Outputs by the names listed here (all `output_names` when None)."""
        wanted = self.output_names if names is None else names
        return self.plant.get_outputs([self._inner.get(n, n) for n in wanted])

    def get_state(self) -> np.ndarray:
        """The plant's continuous states, ordered as `state_names`."""
        return self.plant.get_state()

    def set_state(self, x: np.ndarray) -> None:
        """Overwrite the plant's continuous states."""
        self.plant.set_state(x)

    def close(self) -> None:
        """Close the plant."""
        self.plant.close()

    def __enter__(self) -> RenamedPlant:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def train_plant(algorithm: str = "strong", step_size: float | None = None) -> RenamedPlant:
    """The train as the system of its two column FMUs, loaded from the SSP (`write_train_ssp`, written to a
    folder of its own), under the train FMU's names (`train_names`): the study's plant kind "system".

    algorithm, step_size: the System's (default: strong coupling, one CVode over both columns, as the FMU's).
    """
    with tempfile.TemporaryDirectory(prefix="empc-train-ssp-") as folder:
        system = load_ssp(write_train_ssp(Path(folder) / f"{SSP_NAME}.ssp"), algorithm=algorithm,
                          step_size=step_size)
    return RenamedPlant(system, train_names())


def schedule() -> np.ndarray:
    """The train's 11 inputs per sample (ZOH rows, `dist.definition().input_names` order).

    Reference inputs with zA = 0.45 (feed richer in A than the nominal 0.4) from t = 0; B1 +2 % and LT2 -2 % from
    STEP_TIME. The states start at the paper's x0.
    """
    ref = dist.reference_steady_state()
    u = np.r_[ref["u"], ref["d"][0], 0.45, ref["d"][2]]
    later = u.copy()
    later[dist.MANIPULATED.index("B1")] *= 1.02
    later[dist.MANIPULATED.index("LT2")] *= 0.98
    return np.array([u if t < STEP_TIME else later for t in np.arange(0.0, T_END, SAMPLE)])


def run_open_loop(plant: Plant, input_names: Sequence[str], h: float) -> np.ndarray:
    """States at t = 0, SAMPLE, ..., T_END of `plant` reset and advanced in steps h (SAMPLE/h an integer) under
    `schedule`, whose columns are set as `input_names` (the train's names, or the system's via `train_names`)."""
    plant.reset()
    per_sample = round(SAMPLE / h)
    xs = [np.array(plant.get_state(), dtype=float)]
    for k, row in enumerate(schedule()):
        plant.set_inputs(dict(zip(input_names, row.tolist())))
        for j in range(1, per_sample + 1):
            plant.advance(k * SAMPLE + j * h)
        xs.append(np.array(plant.get_state(), dtype=float))
    return np.array(xs)


def system_input_names() -> list[str]:
    """The system's names of the train's inputs, in the train's order (the columns of `schedule`)."""
    names = train_names()
    return [names[n] for n in dist.definition().input_names]


def step_study(ssp: Path, steps: Sequence[float], algorithm: str = "gauss-seidel") -> list[dict[str, float]]:
    """Per communication step h: the largest |x_system - x_train| over the samples, for column 1 and column 2
    (mole fractions and kmol together), and the system run's wall time (s)."""
    with FMUPlant(build_fmu(dist.definition())) as train:
        reference = run_open_loop(train, dist.definition().input_names, SAMPLE)
    rows = []
    for h in steps:
        start = time.perf_counter()
        with load_ssp(ssp, algorithm=algorithm, step_size=h) as system:
            diff = np.abs(run_open_loop(system, system_input_names(), h) - reference)
        rows.append({"h": h, "col1": float(diff[:, :N_COL].max()), "col2": float(diff[:, N_COL:].max()),
                     "seconds": time.perf_counter() - start})
    return rows


def _steps(text: str) -> list[float]:
    """--steps: comma-separated positive divisors of SAMPLE (argparse reports the error, exit 2)."""
    try:
        steps = [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        steps = []
    if not steps or not all(h > 0 and abs(SAMPLE / h - round(SAMPLE / h)) < 1e-9 for h in steps):
        raise argparse.ArgumentTypeError(f"{text!r}: give comma-separated steps in min that divide {SAMPLE:g}, "
                                         f"e.g. 1,0.5,0.25")
    return steps


def main(argv: list[str] | None = None) -> int:
    """Write the SSP, run the step study and print one row per h; exit 0 (2 on bad options, from argparse)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=_steps, default=[1.0, 0.5, 0.25, 0.125],
                        help="comma-separated communication steps in min, each dividing 1 (default 1,0.5,0.25,0.125)")
    parser.add_argument("--algorithm", choices=ALGORITHMS, default="gauss-seidel", help="master algorithm")
    args = parser.parse_args(argv)
    ssp = write_train_ssp()
    print(f"{ssp}: {args.algorithm}, {T_END:g} min open loop from x0, beside the single train FMU")
    print(f"{'h (min)':>8} {'col1 max|dx|':>13} {'col2 max|dx|':>13} {'ratio':>6} {'time (s)':>9}")
    previous = None
    for row in step_study(ssp, args.steps, args.algorithm):
        ratio = f"{previous / row['col2']:.2f}" if previous else ""
        print(f"{row['h']:>8g} {row['col1']:>13.2e} {row['col2']:>13.2e} {ratio:>6} {row['seconds']:>9.1f}")
        previous = row["col2"]
    return 0


if __name__ == "__main__":
    sys.exit(main())
