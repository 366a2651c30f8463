"""FMUPlant skips writing an input whose value it already holds, and holds only what it wrote: an FMU whose input
is not at its declared start after instantiation (an exporter's bug, or a start changed in initialization) gets
the first value set even when that value equals the declared start."""
from __future__ import annotations

import pytest

from cosim.plants.fmu import FMUPlant
from tests.fmu_factory import edited

DECLARED = ('name="u" valueReference="2" causality="input" variability="continuous"><Real start="0.0"/>',
            'name="u" valueReference="2" causality="input" variability="continuous"><Real start="1.0"/>')


@pytest.fixture(scope="module")
def misdeclared_timer(c_fmus, tmp_path_factory):
    """The timer FMU (x' = a gain + u, a = 1 until t = 0.5, gain = 1) declaring u's start 1.0 while its C code
    starts u at 0.0."""
    return edited(c_fmus["timer"], tmp_path_factory.mktemp("misdeclared") / "timer.fmu",
                  lambda xml: xml.replace(*DECLARED))


def test_a_first_input_equal_to_the_declared_start_is_written(misdeclared_timer):
    """u = 1.0 set at t = 0 (its declared start, not what the FMU holds) over 0.2: x = 0.2 (1 + 1) = 0.4, exact to
    CVODE's tolerance; with the write skipped it would be 0.2. The same after a reset (the instance re-used)."""
    with FMUPlant(misdeclared_timer) as plant:
        assert plant.variables["u"].start_value == 1.0
        for _ in range(2):
            plant.set_inputs({"u": 1.0})
            plant.advance(0.2)
            assert plant.get_outputs(["x"])[0] == pytest.approx(0.4, abs=1e-8)
            plant.reset()


def test_a_start_value_given_to_the_plant_is_held_as_written(c_fmus):
    """u = 0.7 as a start value is written in initialization: setting u = 0.7 again writes nothing and x grows at
    1 + 0.7 (the held value is what the FMU has)."""
    with FMUPlant(c_fmus["timer"], start_values={"u": 0.7}) as plant:
        plant.set_inputs({"u": 0.7})
        plant.advance(0.2)
        assert plant.get_outputs(["x"])[0] == pytest.approx(0.2 * 1.7, abs=1e-8)
