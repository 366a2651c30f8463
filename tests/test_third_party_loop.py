"""A third-party FMU (OpenModelica) in the NMPC loop, with the controller model imported from the FMU."""
from __future__ import annotations

import numpy as np
import pytest

from controllers.fmu_model import check_against_plant, import_definition, state_measurements
from cosim.plants.fmu import FMUPlant
from cosim.pytest_plugin import assert_constraints
from scenarios import third_party_fmu as scenario


@pytest.fixture(scope="module")
def mass_spring(gemseo_fmus):
    return gemseo_fmus["MassSpringSubSystem1"]


@pytest.mark.parametrize("model_kind", ["fmu", "user"])
def test_nmpc_keeps_the_third_party_fmu_within_bounds(mass_spring, tmp_path, model_kind):
    result, summary = scenario.run(mass_spring, model_kind, steps=30, out_dir=tmp_path)
    assert result.n_steps == 30 and bool(np.all(result.diagnostics["success"]))
    assert_constraints(result, {"x2": scenario.X2_BOUNDS}, tol=1e-9)            # hard input bounds
    # the speed limit is soft and the FMU starts at v1 = 1 m/s: within it once the first move acted
    v1 = result.output("v1")[2:]
    assert np.abs(v1).max() <= scenario.V1_MAX + 1e-3
    assert result.output("x1")[-1] == pytest.approx(scenario.SETPOINT, abs=1e-3)
    if model_kind == "fmu":
        assert "max rel error" in summary


def test_imported_models_agree_with_their_fmus(mass_spring, cstr_fmu):
    """CasADi's own FMU comes back symbolically: agreement 1e-6 (measured 2e-9, the integrators' error).

    The OpenModelica FMU is an FmuFunction with finite-difference Jacobians; its derivative values are
    the FMU's own, so the stated tolerance is the same 1e-6 (measured 9e-9).
    """
    rng = np.random.default_rng(1)
    for path, inputs, u, h, unit in ((cstr_fmu, ["q"], rng.uniform(10, 20, (10, 1)), 1.0, "min"),
                                     (mass_spring, ["x2"], rng.uniform(-1, 2, (10, 1)), 0.25, "s")):
        model = import_definition(path, inputs, time_unit=unit)
        plant = FMUPlant(path, rtol=1e-10, atol=1e-12)
        check = check_against_plant(model, plant, u, h, state_measurements(model, plant))
        plant.close()
        assert check.max_rel_error < 1e-6, str(check)
