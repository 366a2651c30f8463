"""Input files of `cosim simulate --input-file`: a `time` column and input columns, each value held until the next row.

The format is the CSV `cosim simulate` writes, so a run replays from its own file: applied inputs may be headed
`u:NAME`, columns of the FMU's outputs are skipped (also as cosim.csvsafe neutralized them), and an empty cell keeps
the value of the row before. The file is UTF-8, with or without the byte order mark a spreadsheet writes.
"""
from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Mapping, Sequence

from cosim.csvsafe import restore
from cosim.textfile import read_text
from cosim.errors import OptionError
from cosim.master import InputSequence
from cosim.variables import suggest


def read_input_file(path: str | Path, input_names: Sequence[str], output_names: Sequence[str] = (),
                    constants: Mapping[str, float] | None = None,
                    defaults: Mapping[str, float] | None = None) -> InputSequence:
    """The inputs of the CSV file `path` as an InputSequence, with `constants` (name -> value) added to every row
    and `defaults` (e.g. declared start values) for the inputs neither the file nor `constants` sets.

    Rows must be in increasing time and the first must set every input column; a bad file raises OptionError
    naming the file, the line and what is valid.
    """
    path = Path(path)
    constants = dict(constants or {})
    lines = list(csv.reader(io.StringIO(read_text(path), newline="")))
    where = f"--input-file {path.name}"
    if not lines or not lines[0]:
        raise OptionError(f"{where} line 1: no header; expected 'time' and input names ({', '.join(input_names)})")
    header = [restore(h.strip(), output_names) for h in lines[0]]
    if header[0] != "time":
        raise OptionError(f"{where} line 1: the first column must be 'time', got {header[0]!r}")
    columns: list[tuple[int, str]] = []  # (position, input name)
    for i, h in enumerate(header[1:], start=1):
        name = h[2:] if h.startswith("u:") else h
        if name in input_names:
            if name in constants:
                raise OptionError(f"{where} line 1: input {name!r} is both in the file and given by --input")
            if name in (n for _, n in columns):
                raise OptionError(f"{where} line 1: input {name!r} appears twice")
            columns.append((i, name))
        elif h not in output_names:
            raise OptionError(f"{where} line 1: {h!r} is not an input of the FMU{suggest(name, input_names)}; "
                              f"inputs: {', '.join(input_names) or 'none'}")
    in_file = {name for _, name in columns}
    constants = {**{n: v for n, v in (defaults or {}).items() if n not in in_file}, **constants}
    table: list[tuple[float, dict[str, float]]] = []
    previous = -math.inf
    for number, row in enumerate(lines[1:], start=2):
        if not row:
            continue
        if len(row) != len(header):
            raise OptionError(f"{where} line {number}: {len(row)} fields, the header has {len(header)}")
        t = _number(row[0], where, number, "time")
        if not t > previous:
            raise OptionError(f"{where} line {number}: time {t:g} is not after {previous:g} (rows must be in "
                              f"increasing time)")
        previous = t
        values = {name: _number(row[i], where, number, header[i]) for i, name in columns if row[i].strip()}
        if not table and len(values) < len(columns):
            missing = [name for _, name in columns if name not in values]
            raise OptionError(f"{where} line {number}: the first row must set every input; empty: "
                              f"{', '.join(missing)}")
        table.append((t, {**constants, **values} if not table else values))
    if not table:
        raise OptionError(f"{where}: no data rows after the header (line 1)")
    return InputSequence(table)


def _number(text: str, where: str, line: int, column: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise OptionError(f"{where} line {line}: {text!r} in column {column!r} is not a number") from None
    if not math.isfinite(value):
        raise OptionError(f"{where} line {line}: {text!r} in column {column!r} is not finite")
    return value
