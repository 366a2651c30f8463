"""What every verb of `cosim` shares: the exit codes and the argparse types of its options.

Each type turns one option's text into a value or raises argparse.ArgumentTypeError with a message that says
what was given and what would be valid (argparse prints it as the one-line usage error, exit 2).
"""
from __future__ import annotations

import argparse
import math
from typing import Callable

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def name_values(text: str) -> tuple[str, list[float]]:
    """Parse NAME=V or NAME=V1,V2,... (an FMI 3.0 array, row-major) with float values (argparse type)."""
    name, sep, values = text.partition("=")
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE or NAME=V1,V2,..., got {text!r}")
    try:
        numbers = [float(v) for v in values.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"value of {name!r} is not a number or a comma-separated list of "
                                         f"numbers: {values!r}") from None
    if not all(math.isfinite(x) for x in numbers):
        raise argparse.ArgumentTypeError(f"value of {name!r} must be a finite number, got {values!r}")
    return name.strip(), numbers


def finite(text: str) -> float:
    """argparse type: a finite number."""
    return _finite(text, "a finite number")


def positive(text: str) -> float:
    """argparse type: a finite number > 0."""
    value = _finite(text, "a finite number > 0")
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _finite(text: str, valid: str) -> float:
    """The number `text` names, or the ArgumentTypeError that says it must be `valid`."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be {valid}, got {text}")
    return value


def fraction(text: str) -> float:
    """argparse type: a number in (0, 1)."""
    value = positive(text)
    if not value < 1:
        raise argparse.ArgumentTypeError(f"must be < 1, got {text}")
    return value


def count(minimum: int) -> Callable[[str], int]:
    """argparse type: an integer >= minimum."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value
    return parse


def fmu_limit(text: str) -> tuple[str, str]:
    """Parse NAME=VALUE of --fmu-limit into (environment variable, value), NAME one of size, ratio, entries, elements."""
    from cosim.plants.archive import LIMIT_ENV
    name, sep, value = text.partition("=")
    if not sep or name.strip() not in LIMIT_ENV:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE with NAME one of {', '.join(LIMIT_ENV)}, got {text!r}")
    try:
        number = float(value)
    except ValueError:
        number = math.nan
    if not (math.isfinite(number) and number > 0):
        raise argparse.ArgumentTypeError(f"{name.strip()} must be a positive finite number, got {value!r}")
    return LIMIT_ENV[name.strip()], value.strip()

