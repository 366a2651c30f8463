"""What a sweep case may return, and its record as strict JSON.

A case function returns a mapping of string keys to JSON data: numbers, strings, bools, None, and lists or
mappings of them (numpy scalars and arrays are taken as their Python numbers and lists). Anything else fails
the case with a message naming the key. NaN and infinities are not JSON: a record stores them as null and
lists where they were in its "nonfinite" mapping (path -> "nan", "inf" or "-inf").
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from cosim.errors import OptionError

JSON_SCALARS = (str, bool, int, float, type(None))


def check_result(value: Any) -> dict[str, Any]:
    """`value` as a case result (a dict of JSON data); an OptionError naming the key at fault and what it holds."""
    if not isinstance(value, Mapping):
        raise OptionError(f"returned {_what(value)}, not a mapping of result names (strings) to values")
    return _json_data(value, "")


def _json_data(value: Any, where: str) -> Any:
    """`value` as JSON data; `where` is its path in the result ('' for the result itself)."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    elif isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, JSON_SCALARS):
        return value
    if isinstance(value, (list, tuple)):
        return [_json_data(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        for key in value:
            if not isinstance(key, str):
                raise OptionError(f"returned key {key!r} ({type(key).__name__}) {_at(where)}; keys must be strings")
        return {k: _json_data(v, f"{where}.{k}" if where else k) for k, v in value.items()}
    raise OptionError(f"returned {_what(value)} {_at(where)}; a value must be a number, string, bool, None, or a "
                      f"list or mapping of them")


def _at(where: str) -> str:
    return f"at key {where!r}" if where else "as the result"


def _what(value: Any) -> str:
    text = repr(value)
    return f"a {type(value).__name__} ({text[:60] + '...' if len(text) > 60 else text})"


def json_safe(record: Mapping[str, Any]) -> dict[str, Any]:
    """`record` with every NaN or infinity replaced by None, and where they were (path -> 'nan', 'inf' or '-inf')
    added to its "nonfinite" mapping, so that it is strict JSON (json.dumps(allow_nan=False) accepts it)."""
    found: dict[str, str] = dict(record.get("nonfinite") or {})
    clean = {k: _finite(v, k, found) for k, v in record.items() if k != "nonfinite"}
    if found:
        clean["nonfinite"] = found
    return clean


def _finite(value: Any, where: str, found: dict[str, str]) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        found[where] = str(value)
        return None
    if isinstance(value, (list, tuple)):
        return [_finite(v, f"{where}[{i}]", found) for i, v in enumerate(value)]
    if isinstance(value, dict):
        return {k: _finite(v, f"{where}.{k}", found) for k, v in value.items()}
    return value
