"""The errors the model layer raises itself, and the base class of every error of empc-cosim.

They are defined here, on the ground floor, because fmus/ imports nothing above it; `cosim.errors` re-exports
them beside the co-simulation's own classes, and that is the one place users import errors from.
"""
from __future__ import annotations


class CosimError(Exception):
    """Base class of every error empc-cosim raises on purpose (the CLI prints these as one line)."""


class FMUBuildError(CosimError):
    """Exporting or compiling an FMU from a model definition failed."""


class VariableError(CosimError, KeyError):
    """A variable name is unknown, or used against its causality or variability."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class OptionError(CosimError, ValueError):
    """A scenario, sweep or CLI option has the wrong type or value."""
