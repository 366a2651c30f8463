"""CSV header cells that a spreadsheet cannot take for formulas (CSV injection), and the exact names back.

Names come from a file (an FMU's model description) and are untrusted. A cell that begins with '=', '+', '-',
'@', a tab or a carriage return is read by a spreadsheet as a formula; the OWASP rule is to prefix it with a
single quote. A name that begins with a quote gets one too, so that the rule is reversible: `restore` removes
exactly the one quote `neutralize` added. NPZ files and manifests keep the exact names.
"""
from __future__ import annotations

from typing import Collection

FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")
QUOTE = "'"


def neutralize(name: str) -> str:
    """`name` as a CSV header cell: prefixed with a single quote if it begins like a formula (or with a quote)."""
    return QUOTE + name if name.startswith(FORMULA_STARTS + (QUOTE,)) else name


def restore(cell: str, names: Collection[str] | None = None) -> str:
    """The exact name of a header `cell` that `neutralize` wrote: the quote it added removed. With `names` (the
    exact names, from the manifest, NPZ or FMU), only where the name without it is one of them (a CSV of
    someone else's, whose quotes are their own, keeps them)."""
    if not cell.startswith(QUOTE) or neutralize(cell[1:]) != cell:
        return cell
    return cell if names is not None and cell[1:] not in names else cell[1:]
