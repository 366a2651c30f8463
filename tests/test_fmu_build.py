"""The FMU builder: valid FMI 3.0 ME FMUs with sources, cached by a digest of the model definition."""
from __future__ import annotations

import dataclasses
import zipfile

from fmpy import read_model_description
from fmpy.validation import validate_fmu

from fmus import build, cstr


def test_cstr_fmu_is_valid_fmi3_me_with_sources_and_units(tmp_path):
    path = build.build_fmu(cstr.definition(), tmp_path)
    assert validate_fmu(str(path)) == []
    names = zipfile.ZipFile(path).namelist()
    assert {"sources/cstr.c", "sources/buildDescription.xml", "binaries/x86_64-linux/cstr.so"} <= set(names)
    md = read_model_description(str(path))
    assert md.fmiVersion == "3.0" and md.modelExchange is not None and md.coSimulation is None
    units = {v.name: v.declaredType or v.unit for v in md.modelVariables}
    assert units["q"] == "L/min" and units["cA"] == "mol/L"
    causality = {v.name: (v.causality, v.variability) for v in md.modelVariables}
    assert causality["q"][0] == "input" and causality["V"] == ("parameter", "tunable")
    assert causality["cA"][0] == causality["cB"][0] == "output"


def test_cache_hits_when_unchanged_and_rebuilds_when_the_model_changes(tmp_path):
    model = cstr.definition()
    first = build.build_fmu(model, tmp_path)
    stamp = first.stat().st_mtime_ns
    assert build.build_fmu(cstr.definition(), tmp_path).stat().st_mtime_ns == stamp
    changed = dataclasses.replace(model, states=(dataclasses.replace(model.states[0], start=0.2),
                                                 model.states[1]))
    assert changed.digest() != model.digest()
    rebuilt = build.build_fmu(changed, tmp_path)
    assert rebuilt.stat().st_mtime_ns != stamp
    start = {v.name: v.start for v in read_model_description(str(rebuilt)).modelVariables}
    assert float(start["cA"]) == 0.2
    assert not [p for p in tmp_path.iterdir() if p.name.startswith("fmu-")]   # no build folders left
