"""The time settings of `cosim simulate`: each option as given, else the model's DefaultExperiment (an FMU's
stopTime, stepSize and tolerance; an SSD's stopTime), else the command's own default (rtol 1e-8; the others are
then required); a run starts at --start-time, else the DefaultExperiment's startTime, else 0.
"""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cosim.errors import OptionError

DEFAULT_RTOL = 1e-8
SYSTEM_SUFFIXES = (".ssp", ".ssd")
# option -> (its dest in the parsed arguments, the DefaultExperiment attribute that stands in for it)
_DECLARED = {"--start-time": ("start_time", "startTime"), "--stop-time": ("stop_time", "stopTime"),
             "--step": ("step", "stepSize"), "--rtol": ("rtol", "tolerance")}


def is_system(path: Path) -> bool:
    """An .ssp archive or a bare .ssd file (a system of FMUs), by its name."""
    return path.suffix.lower() in SYSTEM_SUFFIXES


@dataclass(frozen=True)
class Experiment:
    """start_time, stop_time and step (model time unit) and rtol of a run, with where each came from (`origin`:
    option -> "command line", "DefaultExperiment" or "default"), for messages and the manifest."""

    stop_time: float
    step: float
    rtol: float
    start_time: float = 0.0
    origin: dict[str, str] = field(default_factory=dict)

    def label(self, option: str) -> str:
        """'--step 0.1', or 'stepSize 0.1 (the DefaultExperiment; --step overrides it)' when it is the model's."""
        dest, attribute = _DECLARED[option]
        value = getattr(self, dest)
        if self.origin[option] == "DefaultExperiment":
            return f"{attribute} {value:g} (the DefaultExperiment; {option} overrides it)"
        return f"{option} {value:g}"

    def n_steps(self, max_steps: int) -> int:
        """The number of steps from start_time to stop_time, refused when over `max_steps` or not a whole number."""
        if not self.stop_time > self.start_time:
            raise OptionError(f"{self.label('--stop-time')} is not after {self.label('--start-time')}")
        ratio = (self.stop_time - self.start_time) / self.step
        if not ratio <= max_steps + 0.5:
            raise OptionError(f"{self.label('--stop-time')} / {self.label('--step')} is {ratio:.3g} steps, more "
                              f"than --max-steps {max_steps}; use a larger --step or raise --max-steps")
        n_steps = round(ratio)
        span = self.stop_time - self.start_time
        if abs(n_steps * self.step - span) > 1e-9 * span:
            after = f" after {self.label('--start-time')}" if self.start_time else ""
            raise OptionError(f"{self.label('--stop-time')}{after} is not a multiple of {self.label('--step')}")
        return n_steps

    def manifest(self) -> dict[str, Any]:
        """The settings and their origins, as the manifest records them."""
        return {"start_time": self.start_time, "stop_time": self.stop_time, "step": self.step, "rtol": self.rtol,
                "from": {option.lstrip("-"): origin for option, origin in self.origin.items()}}


def declared_experiment(path: Path, validate: bool) -> dict[str, float]:
    """The DefaultExperiment of the FMU or system at `path` ({attribute: value}, only those it declares)."""
    if is_system(path):
        from cosim.ssp import read_structure
        structure = read_structure(path)
        attributes = {"startTime": structure.start_time, "stopTime": structure.stop_time}
    else:
        attributes = _fmu_experiment(path, validate)
    declared = {}
    for name, text in attributes.items():
        if text is None:
            continue
        try:
            declared[name] = float(text)
        except (TypeError, ValueError):
            raise OptionError(f"{path}: DefaultExperiment {name}={text!r} is not a number") from None
    return declared


def _fmu_experiment(path: Path, validate: bool) -> dict[str, Any]:
    """startTime, stopTime, stepSize and tolerance of the FMU's DefaultExperiment (None where not declared)."""
    from fmpy import read_model_description

    from cosim.plants.archive import check_archive, read_description
    check_archive(path)
    try:  # fmpy's reader alone: our checks (and their warnings) run once, when the plant opens the FMU
        experiment = read_model_description(path, validate=False).defaultExperiment
    except Exception:  # lxml's or fmpy's error on a damaged description: read as the plant does, which names it
        read_description(path, validate)
        raise
    names = ("startTime", "stopTime", "stepSize", "tolerance")
    return {n: getattr(experiment, n) if experiment is not None else None for n in names}


def resolve(args: argparse.Namespace, declared: dict[str, float]) -> Experiment:
    """The run's Experiment from the command line and the model's DefaultExperiment (module docstring), checked:
    a whole number of steps, at most --max-steps."""
    values, origin = {}, {}
    for option, (dest, attribute) in _DECLARED.items():
        given = getattr(args, dest)
        if given is not None:
            values[dest], origin[option] = given, "command line"
        elif attribute in declared:
            values[dest], origin[option] = _checked(args.model, option, attribute, declared[attribute]), \
                "DefaultExperiment"
        elif option in ("--rtol", "--start-time"):
            values[dest], origin[option] = (DEFAULT_RTOL if option == "--rtol" else 0.0), "default"
        elif option == "--step" and getattr(args, "step_size", None) is not None:
            values[dest], origin[option] = args.step_size, "--step-size"  # a system: one step per sample
        else:
            raise OptionError(f"{option} is required: {args.model.name} declares no DefaultExperiment {attribute}"
                              f"{' (SSP 1.0 has none; --step-size also sets it)' if is_system(args.model) else ''}")
    experiment = Experiment(values["stop_time"], values["step"], values["rtol"], values["start_time"], origin)
    experiment.n_steps(args.max_steps)
    return experiment


def _checked(path: Path, option: str, attribute: str, value: float) -> float:
    """A declared value where the option's own check would accept it: finite, > 0 (and < 1 for a tolerance)."""
    if option == "--start-time" and math.isfinite(value):
        return value
    if not (math.isfinite(value) and value > 0 and (option != "--rtol" or value < 1)):
        valid = {"--rtol": "in (0, 1)", "--start-time": "a finite number"}.get(option, "a finite number > 0")
        raise OptionError(f"{path.name}: DefaultExperiment {attribute}={value:g} cannot be the default of {option} "
                          f"(it must be {valid}); give {option}")
    return value
