"""A controller's internal model imported from an FMU with CasADi's DaeBuilder, and its check against the FMU.

CasADi-exported FMUs come back symbolically (their serialized oracle, expanded to SX: exact derivatives);
any other ME FMU becomes an FmuFunction (MX) with the FMU's own directional derivatives or finite
differences. The manipulated inputs are chosen by the user; the FMU's other inputs are held as parameters.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import casadi as ca
import fmpy
import numpy as np

from cosim.errors import FMUFileError, VariableError
from cosim.plants.base import Plant
from cosim.plants.archive import check_archive, read_description
from cosim.tempdirs import WorkDir
from cosim.variables import check_names
from fmus.model import ModelDefinition, Variable


def import_definition(path: str | Path, inputs: Sequence[str], *, held: Mapping[str, float] | None = None,
                      time_unit: str = "s") -> ModelDefinition:
    """The FMU's ODE as a ModelDefinition with `inputs` manipulated and every other FMU input held.

    `held` overrides the start values of the held inputs (they become the definition's parameters).
    """
    path = Path(path)
    check_archive(path)
    read_description(path)  # refuses a modelIdentifier that would load a library from outside the FMU
    workdir = WorkDir(prefix="empc-import-")
    unzipdir = workdir.path
    fmpy.extract(str(path), str(unzipdir))
    try:
        dae = ca.DaeBuilder(path.stem, str(unzipdir), {})
    except RuntimeError as e:
        workdir.remove()
        raise FMUFileError(f"CasADi cannot import {path.name} as a Model Exchange FMU: {e}") from e
    fmu_inputs = list(dae.u())
    check_names(inputs, fmu_inputs, f"manipulated input of {path.name}")
    held = dict(held or {})
    fixed = [n for n in fmu_inputs if n not in inputs]
    check_names(list(held), fixed, f"held input of {path.name}")
    f = dae.create("f", ["x", "u", "p"], ["ode"])
    outputs = [n for n in dae.y() if n not in dae.x()]  # the FMU's outputs beyond its states: sensors
    g = dae.create("g", ["x", "u", "p"], ["y"]) if outputs else None
    if f.class_name() == "FmuFunction":
        # MX keeps the FMU call one node with the FmuFunction's own Jacobian; expanding it into an SX call
        # node was measured to turn the exact collocation Newton (3 iterations) into a linear one (33)
        derivatives, symbolic = "FMU directional derivatives or finite differences", ca.MX
    else:
        derivatives, symbolic = "exact (symbolic, from the serialized CasADi model)", ca.SX
        f = f.expand()
        g = g.expand() if g is not None else None
    n_par = len(dae.p())

    def start(name: str) -> float:
        return float(np.asarray(dae.start(name)).ravel()[0])

    definition = ModelDefinition(
        name=f"{path.stem}_imported",
        description=f"imported from {path.name} with casadi.DaeBuilder; derivatives: {derivatives}",
        states=tuple(Variable(n, start(n)) for n in dae.x()),
        inputs=tuple(Variable(n, start(n)) for n in fmu_inputs),
        parameters=tuple(Variable(n, start(n)) for n in dae.p()[:n_par]),
        rhs=f, time_unit=time_unit, symbolic=symbolic, extra_outputs=None if g is None else _named(g, dae.y(), outputs),
    ).with_parameters({n: held.get(n, start(n)) for n in fixed})
    definition.hold(dae)  # the FmuFunction loads the binary from unzipdir: keep both alive
    weakref.finalize(definition, workdir.remove)
    return definition


def _named(g: ca.Function, names: Sequence[str], keep: Sequence[str]):
    """extra_outputs of a model: (x, u, p) -> {name: g's output of that name} for the `keep` of g's `names`."""
    def outputs(x, u, p):
        y = ca.vertsplit(g(x, u, p))
        return {n: y[names.index(n)] for n in keep}
    return outputs


def state_measurements(model: ModelDefinition, plant: Plant) -> tuple[str, ...]:
    """For each model state, the plant output that measures it: itself, or an alias output of it.

    An alias is an output whose ModelStructure dependencies are exactly that state (Modelica tools
    expose x1 for the state _D_outputAlias_x1); a state with neither raises VariableError naming it.
    """
    md = getattr(plant, "model_description", None)
    alias = {}
    for out in (md.outputs if md is not None else []):
        deps = [d.name for d in (out.dependencies or [])]
        if len(deps) == 1:
            alias.setdefault(deps[0], out.variable.name)
    names = []
    for state in model.state_names:
        if state in plant.output_names:
            names.append(state)
        elif alias.get(state) in plant.output_names:
            names.append(alias[state])
        else:
            raise VariableError(f"state '{state}' of {model.name} is not measured: no plant output is it or "
                                f"depends on it alone; outputs: {', '.join(plant.output_names)}; pass the "
                                f"measurements explicitly")
    return tuple(names)


@dataclass(frozen=True)
class ModelCheck:
    """Agreement of an imported model with its FMU over a test trajectory (max over all states and steps)."""

    max_abs_error: float
    max_rel_error: float
    n_steps: int

    def __str__(self) -> str:
        return (f"imported model vs FMU over {self.n_steps} steps: max abs error {self.max_abs_error:.2e}, "
                f"max rel error {self.max_rel_error:.2e}")


def check_against_plant(model: ModelDefinition, plant: Plant, u_sequence: np.ndarray, h: float,
                        measurements: Sequence[str] | None = None, rtol: float = 1e-10) -> ModelCheck:
    """Integrate `model` (casadi cvodes) and step `plant` under the same ZOH inputs and compare the states.

    u_sequence: (n_steps, n_inputs) in the order of model.input_names; the plant starts from its reset.
    """
    names = tuple(measurements or state_measurements(model, plant))
    x, u, p = model.symbols()
    F = ca.integrator("F", "cvodes", {"x": x, "p": ca.vertcat(u, p), "ode": model.ode_function()(x, u, p)},
                      0.0, h, {"abstol": rtol, "reltol": rtol, "max_num_steps": 100000})
    plant.reset()
    xk = plant.get_outputs(names)
    errs, rels = [0.0], [0.0]
    for k, uk in enumerate(np.atleast_2d(u_sequence)):
        plant.set_inputs(dict(zip(model.input_names, map(float, uk))))
        plant.advance(plant.time + h)
        x_model = np.asarray(F(x0=xk, p=np.r_[uk, model.p0])["xf"]).ravel()
        x_plant = plant.get_outputs(names)
        err = np.abs(x_model - x_plant)
        errs.append(float(err.max()))
        rels.append(float((err / np.maximum(np.abs(x_plant), 1e-12)).max()))
        xk = x_plant
    return ModelCheck(max(errs), max(rels), len(np.atleast_2d(u_sequence)))
