"""Name checks shared by plants, master and CLI: unknown names fail early, with close suggestions."""
from __future__ import annotations

import difflib
from typing import Iterable, Sequence

from cosim.errors import VariableError


def suggest(name: str, candidates: Iterable[str]) -> str:
    """' (did you mean 'a' or 'b'?)' for the closest candidates, or '' when none is close."""
    pool = list(candidates)
    close = difflib.get_close_matches(name, pool, n=3, cutoff=0.6)
    if not close:
        lowered = {c.lower(): c for c in pool}
        close = [lowered[name.lower()]] if name.lower() in lowered else []
    return f" (did you mean {' or '.join(repr(c) for c in close)}?)" if close else ""


def check_names(names: Sequence[str], valid: Sequence[str], kind: str) -> None:
    """Raise VariableError for the first of `names` not in `valid`, naming the kind and suggestions."""
    valid_set = set(valid)
    for name in names:
        if name not in valid_set:
            shown = ", ".join(list(valid)[:12]) + (", ..." if len(valid) > 12 else "")
            raise VariableError(f"unknown {kind} '{name}'{suggest(name, valid)}; valid: {shown or 'none'}")
