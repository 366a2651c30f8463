"""The distillation train as a system of two column FMUs (issue 30, item 4): components, connections, names.

Components col1 and col2 are `fmus.distillation.column_definition(1)` and `(2)` exported by `fmus.build`.
Column 1's bottoms stream (outputs bottoms.F, bottoms.xA, bottoms.xB) is column 2's feed (inputs F, zA, zB),
as `fmus.distillation.SERIES_FEED` says; column 2's qF is SERIES_QF (saturated liquid), fixed in its model.
A system's variables are COMPONENT.VARIABLE; `train_names` maps the single train FMU's names onto them.
This is model data only (fmus/ imports nothing above it): the SSP is written by `cosim build-fmus` and
scenarios.distillation_system, both with cosim.ssp.write_fmus_ssp.
"""
from __future__ import annotations

from pathlib import Path

from fmus.build import build_fmu
from fmus.distillation import (COLUMNS, DISTURBANCES, MANIPULATED, NT, SERIES_FEED, column_definition,
                               definition)

SSP_NAME = "distillation_train"   # the system's name, and its .ssp file's stem next to the column FMUs
EXPERIMENT = (0.0, 60.0)          # the SSP's default experiment [min]: an hour, 60 samples of Table 4


def connections() -> list[tuple[str, str]]:
    """(start, end) of each wire: col1.bottoms.F -> col2.F, col1.bottoms.xA -> col2.zA, col1.bottoms.xB -> col2.zB."""
    return [(f"{COLUMNS[0]}.{output}", f"{COLUMNS[1]}.{feed}") for feed, output in SERIES_FEED.items()]


def build_column_fmus(out_dir: Path | str | None = None, force: bool = False) -> dict[str, Path]:
    """Component name -> FMU path of each column (FMI 3.0 ME, built or taken from the cache in `out_dir`)."""
    return {c: build_fmu(column_definition(i), out_dir, force) for i, c in enumerate(COLUMNS, start=1)}


def train_names() -> dict[str, str]:
    """The single train FMU's variables (states, inputs, parameter, extra outputs) -> the system's names.

    States keep their names (col1.xA[1] is component col1's xA[1]); LT1 -> col1.LT, F -> col1.F, qF -> col1.qF;
    the purities are column outputs: xD1_A -> col1.xA[41], xD2_B -> col2.xB[41], xB2_C -> col2.bottoms.xC.
    """
    names = {n: n for n in definition().state_names}
    names.update({n: f"col{n[-1]}.{n[:-1]}" for n in MANIPULATED})
    names.update({n: f"{COLUMNS[0]}.{n}" for n in (*DISTURBANCES, "qF")})
    names.update({"xD1_A": f"col1.xA[{NT}]", "xD2_B": f"col2.xB[{NT}]", "xB2_C": "col2.bottoms.xC",
                  "col1.holdup": "col1.holdup", "col2.holdup": "col2.holdup"})
    return names
