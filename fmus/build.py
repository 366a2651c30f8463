"""Export a `ModelDefinition` as an FMI 3.0 Model Exchange FMU with CasADi, compiled by the system C compiler.

FMUs are cached in a folder by a digest of the model definition, the casadi version and the compiler
flags; a rebuild happens only when one of them changes. The FMU keeps its `sources/`.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
import threading
import xml.etree.ElementTree as ET
from pathlib import Path

import casadi as ca
import fmpy

from fmus.errors import FMUBuildError
from fmus.model import ModelDefinition
from fmus.paths import check_output_dir

DEFAULT_BUILD_DIR = Path(os.environ.get("EMPC_COSIM_FMU_DIR", Path(__file__).resolve().parent / "build"))
COMPILER_FLAGS = ("-O2",)
_CWD_LOCK = threading.Lock()  # export_fmu writes into the current working directory


def fmi_headers_dir() -> Path:
    """fmpy's `c-code` folder, which holds the FMI 3 headers the casadi wheel does not ship."""
    return Path(fmpy.__file__).resolve().parent / "c-code"


def build_fmu(model: ModelDefinition, out_dir: Path | str | None = None, force: bool = False) -> Path:
    """Return the path of `model`'s FMU in `out_dir`, exporting and compiling it unless cached."""
    out = Path(out_dir) if out_dir is not None else DEFAULT_BUILD_DIR
    check_output_dir(out, "out_dir")
    out.mkdir(parents=True, exist_ok=True)
    target = out / f"{model.name}.fmu"
    stamp = out / f"{model.name}.build.json"
    key = {"digest": model.digest(), "casadi": ca.__version__, "flags": list(COMPILER_FLAGS)}
    if not force and target.exists() and stamp.exists():
        with contextlib.suppress(ValueError, OSError):
            if json.loads(stamp.read_text()) == key:
                return target
    with tempfile.TemporaryDirectory(prefix=f"fmu-{model.name}-", dir=out) as tmp:
        packed = _export_compile_pack(model, Path(tmp).resolve())  # absolute: the export runs in that folder
        os.replace(packed, target)
    tmp_stamp = stamp.with_suffix(".tmp")
    tmp_stamp.write_text(json.dumps(key))
    os.replace(tmp_stamp, stamp)
    return target


def _export_compile_pack(model: ModelDefinition, workdir: Path) -> Path:
    dae = model.dae_builder()
    with _CWD_LOCK:
        cwd = os.getcwd()
        os.chdir(workdir)
        try:
            files = dae.export_fmu({"no_warning": True})
            _patch_model_description(workdir / "modelDescription.xml", model)
            try:
                files = dae.compile_fmu(files, {"include_dirs": [str(fmi_headers_dir())],
                                                "compiler_options": {"flags": list(COMPILER_FLAGS)}})
            except RuntimeError as e:
                raise FMUBuildError(f"compiling the FMU of model '{model.name}' failed (is a C "
                                    f"compiler on PATH?): {e}") from e
            packed = dae.pack_fmu(files, {})
        finally:
            os.chdir(cwd)
    return workdir / packed


def _patch_model_description(path: Path, model: ModelDefinition) -> None:
    """Make the exported XML valid for fmpy.validation: flat names, declared units, a default experiment.

    CasADi's helper variables `__assign__der(x)__` break the structured naming convention.
    """
    text = path.read_text()
    text = text.replace('variableNamingConvention="structured"', 'variableNamingConvention="flat"')
    ET.register_namespace("", "")
    root = ET.fromstring(text)
    units = {v.name: v.unit for v in (*model.states, *model.inputs, *model.parameters) if v.unit}
    variables = root.find("ModelVariables")
    for var in variables:
        if var.get("name") in units:
            var.set("unit", units[var.get("name")])
    children = list(root)
    index = children.index(variables)
    if units:
        unit_defs = ET.Element("UnitDefinitions")
        for unit in sorted(set(units.values())):
            ET.SubElement(unit_defs, "Unit", {"name": unit})
        root.insert(index, unit_defs)
        index += 1
    root.insert(index, ET.Element("DefaultExperiment", {"startTime": "0", "stopTime": "60"}))
    if model.description:
        root.set("description", model.description)
    ET.indent(root, space="    ")
    body = ET.tostring(root, encoding="unicode")
    path.write_text('<?xml version="1.0" encoding="UTF-8"?>\n' + re.sub(r"\s+xmlns=\"\"", "", body) + "\n")
