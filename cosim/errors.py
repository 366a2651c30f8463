"""The exceptions of empc-cosim: each names the file, variable or option at fault and what would be valid.

This is the module to import them from. The base class and the errors the model layer raises itself
(`CosimError`, `FMUBuildError`, `VariableError`, `OptionError`) are defined in `fmus.errors`, below every
layer that raises them, and re-exported here.
"""
from __future__ import annotations

from fmus.errors import CosimError, FMUBuildError, OptionError, VariableError

__all__ = ["CosimError", "FMUBuildError", "VariableError", "ValueRangeError", "FMUFileError", "SSPFileError",
           "FMUPlatformError", "SimulationError", "TerminationRequested", "Interrupted", "ControllerError",
           "OptionError", "ResultFileError", "ModelDescriptionWarning"]


class FMUFileError(CosimError):
    """The FMU file cannot be used: missing, not a zip, unsafe entries, no or invalid modelDescription.xml."""


class SSPFileError(FMUFileError):
    """The SSP file cannot be used: missing, not a zip, unsafe entries, no or invalid SystemStructure.ssd, a
    component source missing. An FMUFileError, so code that catches a bad model file catches this one too."""


class FMUPlatformError(CosimError):
    """The FMU has no binary for this platform and could not be built from its sources."""


class ValueRangeError(CosimError, ValueError):
    """A value is non-finite or outside the variable's declared min/max."""


class SimulationError(CosimError):
    """Stepping the FMU failed (doStep or CVode error, NaN/inf outputs); carries time and FMU log."""


class TerminationRequested(CosimError):
    """The FMU asked to end the simulation (FMI terminateSimulation / fmi2Terminated) at `time`: not a failure.

    The master ends the run there and keeps every row up to the last completed sampling step.
    """

    def __init__(self, message: str, time: float) -> None:
        super().__init__(message)
        self.time = time

    def __reduce__(self) -> tuple:  # pickled with its time (an isolated plant sends it across processes)
        return type(self), (str(self), self.time)


class Interrupted(SimulationError):
    """The user stopped the run (Ctrl-C, SIGINT; cosim.interrupts): the finished rows are kept, the run's manifest
    says "interrupted". An Exception, so that the master hands the completed steps on as its `partial_result`."""


class ControllerError(CosimError):
    """A controller returned an input of the wrong shape, or a non-finite value."""


class ResultFileError(CosimError):
    """A result file given as input is missing, damaged or of another kind."""


class ModelDescriptionWarning(UserWarning):
    """The model description is usable but suspect (e.g. a start value outside the variable's [min, max])."""
