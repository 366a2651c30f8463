"""FMUs for the plant tests, built once per session: our CSTR, small C FMI2 ME models, a C FMI2 CS model that
segfaults on purpose, a pythonfmu FMI2 CS tank, and the OpenModelica/PythonFMU3 FMUs shipped inside the
gemseo-fmu wheel (downloaded, never installed).

`tests/conftest.py` re-exports the fixtures; the helpers (`c_fmu`, `rezip`) are for tests that need variants.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path
from typing import Any, Callable, Iterable
from xml.sax.saxutils import quoteattr

import fmpy
import pytest

__all__ = ["c_fmus", "c3_fmus", "crash_fmu", "cstr_fmu_file", "gemseo_fmus", "tank_fmu", "c_fmu", "c3_fmu",
           "crash_cs_fmu", "edited", "faults_fmu", "rezip", "in_fresh_process", "C_MODELS", "C3_MODELS", "COUPLED_MODELS",
           "coupled_me_fmu"]

SOURCES = Path(__file__).parent / "fmu_sources"

# Per variable: (name, type, causality, variability, initial, start, derivative of (index in this list), extra
# attributes). The value reference is the position in the list (Integers after the Reals), as the C file expects.
C_MODELS: dict[str, dict] = {
    "ball": {"macro": "MODEL_BALL", "nz": 1, "vars": [
        ("h", "Real", "output", "continuous", "exact", 1.0, None, {}),
        ("v", "Real", "output", "continuous", "exact", 0.0, None, {}),
        ("der(h)", "Real", "local", "continuous", None, None, 0, {}),
        ("der(v)", "Real", "local", "continuous", None, None, 1, {}),
        ("g", "Real", "parameter", "fixed", "exact", 9.81, None, {"unit": "m/s2"}),
        ("e", "Real", "parameter", "tunable", "exact", 0.7, None, {"min": 0.0, "max": 1.0})]},
    "timer": {"macro": "MODEL_TIMER", "nz": 0, "vars": [
        ("x", "Real", "output", "continuous", "exact", 0.0, None, {}),
        ("der(x)", "Real", "local", "continuous", None, None, 0, {}),
        ("u", "Real", "input", "continuous", None, 0.0, None, {}),
        ("a", "Real", "output", "discrete", "exact", 1.0, None, {}),
        ("period", "Real", "parameter", "fixed", "exact", 0.5, None, {}),
        ("gain", "Integer", "input", "discrete", None, 1, None, {})]},
    "blowup": {"macro": "MODEL_BLOWUP", "nz": 0, "vars": [
        ("x", "Real", "output", "continuous", "exact", 1.0, None, {}),
        ("der(x)", "Real", "local", "continuous", None, None, 0, {})]},
    "nanout": {"macro": "MODEL_NANOUT", "nz": 0, "vars": [
        ("x", "Real", "local", "continuous", "exact", 0.0, None, {}),
        ("der(x)", "Real", "local", "continuous", None, None, 0, {}),
        ("y", "Real", "output", "continuous", "calculated", None, None, {})]},
    "stopper": {"macro": "MODEL_STOPPER", "nz": 0, "vars": [
        ("x", "Real", "output", "continuous", "exact", 0.0, None, {}),
        ("der(x)", "Real", "local", "continuous", None, None, 0, {}),
        ("stop_at", "Real", "parameter", "fixed", "exact", 9.0, None, {})]},
}


def _model_description(name: str, spec: dict, sources: bool) -> str:
    """modelDescription.xml (FMI 2.0 ME) of a C test model, valid against fmpy's schema."""
    rows = []
    for name_, type_, causality, variability, initial, start, der_of, extra in spec["vars"]:
        attrs = f'name={quoteattr(name_)} valueReference="{len(rows)}" causality="{causality}" ' \
                f'variability="{variability}"' + (f' initial="{initial}"' if initial else "")
        inner = (f' start="{start}"' if start is not None else "") + \
                (f' derivative="{der_of + 1}"' if der_of is not None else "") + \
                "".join(f' {k}="{v}"' for k, v in extra.items())
        rows.append(f"    <ScalarVariable {attrs}><{type_}{inner}/></ScalarVariable>")
    index = {v[0]: i + 1 for i, v in enumerate(spec["vars"])}
    outputs = [index[v[0]] for v in spec["vars"] if v[2] == "output"]
    derivatives = [index[v[0]] for v in spec["vars"] if v[6] is not None]
    initial = sorted(derivatives + [index[v[0]] for v in spec["vars"] if v[2] == "output" and v[4] == "calculated"])
    units = {v[7]["unit"] for v in spec["vars"] if "unit" in v[7]}

    feedthrough = spec.get("feedthrough")  # output -> the inputs it depends on directly (absent: all)

    def unknowns(tag: str, idx: Iterable[int]) -> str:
        def deps(i: int) -> str:
            name_ = spec["vars"][i - 1][0]
            if tag != "Outputs" or feedthrough is None:
                return ""
            return f' dependencies="{" ".join(str(index[u]) for u in feedthrough[name_])}"'
        return f"    <{tag}>" + "".join(f'<Unknown index="{i}"{deps(i)}/>' for i in idx) + f"</{tag}>\n"

    src = f'<SourceFiles><File name="{name}.c"/></SourceFiles>' if sources else ""
    return (f'<?xml version="1.0" encoding="UTF-8"?>\n'
            f'<fmiModelDescription fmiVersion="2.0" modelName="{name}" guid="{{empc-cosim-test-{name}}}" '
            f'numberOfEventIndicators="{spec["nz"]}" variableNamingConvention="flat" generationTool="tests">\n'
            f'  <ModelExchange modelIdentifier="{name}">{src}</ModelExchange>\n'
            + ("  <UnitDefinitions>" + "".join(f'<Unit name="{u}"/>' for u in sorted(units))
               + "</UnitDefinitions>\n" if units else "")
            + "  <ModelVariables>\n" + "\n".join(rows) + "\n  </ModelVariables>\n  <ModelStructure>\n"
            + (unknowns("Outputs", outputs) if outputs else "") + unknowns("Derivatives", derivatives)
            + (unknowns("InitialUnknowns", initial) if initial else "") + "  </ModelStructure>\n"
            "</fmiModelDescription>\n")


def c_fmu(name: str, out_dir: Path, binary: bool = True, sources: bool = False) -> Path:
    """Pack the C test model `name` as `<out_dir>/<name>.fmu`, with a gcc-built binary and/or its sources."""
    spec = C_MODELS[name]
    work = out_dir / f"{name}-tree"
    (work / "sources").mkdir(parents=True, exist_ok=True)
    (work / "modelDescription.xml").write_text(_model_description(name, spec, sources))
    wrapper = work / "sources" / f"{name}.c"  # one translation unit per model: FMI2 SourceFiles has no defines
    wrapper.write_text(f'#define {spec["macro"]}\n#include "fmi2_me_models.c"\n')
    shutil.copy(SOURCES / "fmi2_me_models.c", work / "sources")
    if binary:
        gcc = shutil.which("gcc")
        if gcc is None:
            pytest.skip("gcc is needed to compile the C test FMUs")
        lib = work / "binaries" / fmpy.platform / f"{name}{fmpy.sharedLibraryExtension}"
        lib.parent.mkdir(parents=True, exist_ok=True)
        headers = Path(fmpy.__file__).parent / "c-code"
        subprocess.run([gcc, "-O2", "-shared", "-fPIC", "-Wall", "-Werror", "-I", str(headers),
                        "-I", str(work / "sources"), str(wrapper), "-o", str(lib), "-lm"], check=True)
    fmu = out_dir / f"{name}.fmu"
    with zipfile.ZipFile(fmu, "w", zipfile.ZIP_DEFLATED) as zf:
        for f in sorted(work.rglob("*")):
            if f.is_file() and (sources or not f.is_relative_to(work / "sources")):
                zf.write(f, f.relative_to(work).as_posix())
    shutil.rmtree(work)
    return fmu


# FMI 3.0 models of fmu_sources/fmi3_models.c, ME and CS in one binary. Per variable: (name, type, value reference,
# causality, variability, initial, start (space-separated for arrays), dimensions (int: fixed size, str: the name of
# a structural parameter), extra attributes); value references are those of the C file.
C3_MODELS: dict[str, dict] = {
    "arrays": {"macro": "MODEL_ARRAYS", "vars": [
        ("n", "UInt64", 0, "structuralParameter", "fixed", "exact", "2", (), {}),
        ("x", "Float64", 1, "local", "continuous", "exact", "1 0.5", ("n",), {"unit": "m"}),
        ("der(x)", "Float64", 2, "local", "continuous", "calculated", None, ("n",), {"derivative": "1"}),
        ("A", "Float64", 3, "parameter", "tunable", "exact", "-1 0.5 0 -2", (2, 2), {}),
        ("u", "Float64", 4, "input", "continuous", None, "0 0", ("n",), {}),
        ("y", "Float64", 5, "output", "continuous", "calculated", None, (3,), {"unit": "m"})]},
    "counter": {"macro": "MODEL_COUNTER", "vars": [
        ("x", "Float64", 0, "output", "continuous", "exact", "0", (), {"unit": "s"}),
        ("der(x)", "Float64", 1, "local", "continuous", "calculated", None, (), {"derivative": "0"}),
        ("stop_at", "Float64", 2, "parameter", "fixed", "exact", "9", (), {}),
        ("fail_at", "Float64", 3, "parameter", "fixed", "exact", "1e300", (), {}),
        ("count", "Int32", 4, "output", "discrete", "calculated", None, (), {})]},
    "feedthrough": {"macro": "MODEL_FEEDTHROUGH", "vars": [
        ("x", "Float64", 0, "output", "continuous", "exact", "0", (), {}),
        ("der(x)", "Float64", 1, "local", "continuous", "calculated", None, (), {"derivative": "0"}),
        ("u", "Float64", 2, "input", "continuous", None, "0", (), {"unit": "m"}),
        ("y", "Float64", 3, "output", "continuous", "calculated", None, (), {"unit": "m"})]},
}


def _model_description3(name: str, spec: dict) -> str:
    """modelDescription.xml (FMI 3.0, ME and CS) of a C test model, valid against fmpy's schema."""
    vrs = {v[0]: v[2] for v in spec["vars"]}
    rows = ['    <Float64 name="time" valueReference="100" causality="independent" variability="continuous"/>']
    for name_, type_, vr, causality, variability, initial, start, dims, extra in spec["vars"]:
        attrs = f'name={quoteattr(name_)} valueReference="{vr}" causality="{causality}" ' \
                f'variability="{variability}"' + (f' initial="{initial}"' if initial else "") + \
                (f' start="{start}"' if start is not None else "") + "".join(f' {k}="{v}"' for k, v in extra.items())
        inner = "".join(f'<Dimension start="{d}"/>' if isinstance(d, int) else f'<Dimension valueReference="{vrs[d]}"/>'
                        for d in dims)
        rows.append(f"    <{type_} {attrs}>{inner}</{type_}>" if inner else f"    <{type_} {attrs}/>")
    units = sorted({v[8]["unit"] for v in spec["vars"] if "unit" in v[8]})
    structure = [f'    <Output valueReference="{v[2]}"/>' for v in spec["vars"] if v[3] == "output"]
    structure += [f'    <ContinuousStateDerivative valueReference="{v[2]}"/>' for v in spec["vars"]
                  if "derivative" in v[8]]
    structure += [f'    <InitialUnknown valueReference="{v[2]}"/>' for v in spec["vars"] if v[5] == "calculated"]
    return (f'<?xml version="1.0" encoding="UTF-8"?>\n'
            f'<fmiModelDescription fmiVersion="3.0" modelName="{name}" '
            f'instantiationToken="{{empc-cosim-test3-{name}}}" variableNamingConvention="structured" '
            f'generationTool="tests">\n'
            f'  <ModelExchange modelIdentifier="{name}"/>\n'
            f'  <CoSimulation modelIdentifier="{name}" canHandleVariableCommunicationStepSize="true"/>\n'
            + ("  <UnitDefinitions>" + "".join(f'<Unit name="{u}"/>' for u in units) + "</UnitDefinitions>\n"
               if units else "")
            + '  <DefaultExperiment startTime="0" stopTime="10" stepSize="1"/>\n'
            + "  <ModelVariables>\n" + "\n".join(rows) + "\n  </ModelVariables>\n  <ModelStructure>\n"
            + "\n".join(structure) + "\n  </ModelStructure>\n</fmiModelDescription>\n")


def c3_fmu(name: str, out_dir: Path) -> Path:
    """Pack the FMI 3.0 C test model `name` as `<out_dir>/<name>.fmu` with a gcc-built binary."""
    spec = C3_MODELS[name]
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("gcc is needed to compile the C test FMUs")
    work = out_dir / f"{name}-tree"
    lib = work / "binaries" / fmpy.platform_tuple / f"{name}{fmpy.sharedLibraryExtension}"
    lib.parent.mkdir(parents=True, exist_ok=True)
    (work / "modelDescription.xml").write_text(_model_description3(name, spec))
    headers = Path(fmpy.__file__).parent / "c-code"
    subprocess.run([gcc, "-O2", "-shared", "-fPIC", "-Wall", "-Werror", f"-D{spec['macro']}", "-I", str(headers),
                    str(SOURCES / "fmi3_models.c"), str(SOURCES / "fmi3_stubs.c"), "-o", str(lib), "-lm"], check=True)
    return _pack(work, out_dir / f"{name}.fmu")


CRASH_XML = """<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="crash" guid="{empc-cosim-test-crash}"
  variableNamingConvention="flat" generationTool="tests"
  description="x' = u; doStep from t >= crash_time dies of SIGSEGV, from t >= stop_time asks to terminate">
  <CoSimulation modelIdentifier="crash" canHandleVariableCommunicationStepSize="true"/>
  <ModelVariables>
    <ScalarVariable name="x" valueReference="0" causality="output" variability="continuous" initial="exact">
      <Real start="0"/></ScalarVariable>
    <ScalarVariable name="u" valueReference="1" causality="input" variability="continuous">
      <Real start="1"/></ScalarVariable>
    <ScalarVariable name="crash_time" valueReference="2" causality="parameter" variability="fixed"
      initial="exact"><Real start="5"/></ScalarVariable>
    <ScalarVariable name="stop_time" valueReference="3" causality="parameter" variability="fixed"
      initial="exact"><Real start="1e300"/></ScalarVariable>
  </ModelVariables>
  <ModelStructure><Outputs><Unknown index="1"/></Outputs></ModelStructure>
</fmiModelDescription>
"""


# The same binary with the importer faults declared (fmi2_cs_crash.c): y = 1/(t - pole), a fixed-step check, a
# faulty or failing fmi2Reset; ModelStructure lists a derivative (u, of no state: informative for CS).
FAULTS_VARIABLES = """    <ScalarVariable name="y" valueReference="4" causality="output" variability="continuous">
      <Real/></ScalarVariable>
    <ScalarVariable name="fixed_step" valueReference="5" causality="parameter" variability="fixed"
      initial="exact"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="reset_fault" valueReference="6" causality="parameter" variability="fixed"
      initial="exact"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="pole" valueReference="7" causality="parameter" variability="fixed"
      initial="exact"><Real start="1e300"/></ScalarVariable>
  </ModelVariables>
  <ModelStructure><Outputs><Unknown index="1"/><Unknown index="5"/></Outputs>
    <Derivatives><Unknown index="2"/></Derivatives></ModelStructure>"""
FAULTS_XML = CRASH_XML.replace('modelName="crash"', 'modelName="faults"').replace(
    "{empc-cosim-test-crash}", "{empc-cosim-test-faults}").replace(
    'modelIdentifier="crash"', 'modelIdentifier="faults"').replace(
    '  </ModelVariables>\n  <ModelStructure><Outputs><Unknown index="1"/></Outputs></ModelStructure>', FAULTS_VARIABLES)


def crash_cs_fmu(out_dir: Path, name: str = "crash") -> Path:
    """Pack `fmu_sources/fmi2_cs_crash.c` as `<out_dir>/<name>.fmu` (FMI 2.0 CS, gcc-built binary only):
    "crash" declares the crash parameters, "faults" the importer faults too (FAULTS_XML)."""
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("gcc is needed to compile the C test FMUs")
    work = out_dir / f"{name}-tree"
    lib = work / "binaries" / fmpy.platform / f"{name}{fmpy.sharedLibraryExtension}"
    lib.parent.mkdir(parents=True, exist_ok=True)
    (work / "modelDescription.xml").write_text({"crash": CRASH_XML, "faults": FAULTS_XML}[name])
    headers = Path(fmpy.__file__).parent / "c-code"
    subprocess.run([gcc, "-O2", "-shared", "-fPIC", "-Wall", "-Werror", "-I", str(headers),
                    str(SOURCES / "fmi2_cs_crash.c"), "-o", str(lib)], check=True)
    return _pack(work, out_dir / f"{name}.fmu")


def in_fresh_process(func: Callable[..., Any], *args: Any, timeout: float = 120.0) -> Any:
    """func(*args) (importable, picklable result) in a spawned process that then ends without running its exit
    handlers; its exception is re-raised here.

    For FMUs that embed Python (pythonfmu 0.7, PythonFMU3): their library destructor
    (finalizePythonInterpreter) reads an instance freed earlier at exit (valgrind: invalid read in _dl_fini),
    which now and then corrupts the heap of the process that loaded them, seen as "corrupted double-linked
    list" and SIGABRT when pytest exits, after all tests passed. Loaded only here, they cannot.
    """
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_serve_once, args=(child, func, args), daemon=True)
    proc.start()
    child.close()
    try:
        if not parent.poll(timeout):
            raise TimeoutError(f"{func.__name__} did not finish within {timeout} s in its process")
        ok, value = parent.recv()
    except EOFError:
        proc.join(5)
        raise RuntimeError(f"{func.__name__}: its process died (exit code {proc.exitcode})") from None
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join()
        parent.close()
    if not ok:
        raise value
    return value


def _serve_once(conn: Any, func: Callable[..., Any], args: tuple) -> None:
    try:
        result = (True, func(*args))
    except BaseException as e:  # sent back to be raised in the test
        result = (False, e)
    conn.send(result)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)  # no atexit handlers or library destructors: see in_fresh_process


def rezip(src: Path, dst: Path, keep: Callable[[str], bool] = lambda n: True,
          rename: Callable[[str], str] = lambda n: n) -> Path:
    """Copy the FMU `src` to `dst`, keeping the entries `keep` accepts under the names `rename` gives."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            if keep(info.filename):
                zout.writestr(rename(info.filename), zin.read(info))
    return dst


@pytest.fixture(scope="session")
def c_fmus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The C test FMUs with binaries (no sources), compiled once: name -> path."""
    out = tmp_path_factory.mktemp("c_fmus")
    return {name: c_fmu(name, out) for name in C_MODELS}


@pytest.fixture(scope="session")
def c3_fmus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The FMI 3.0 C test FMUs (ME and CS), compiled once: name -> path."""
    out = tmp_path_factory.mktemp("c3_fmus")
    return {name: c3_fmu(name, out) for name in C3_MODELS}


@pytest.fixture(scope="session")
def crash_fmu(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The FMI 2.0 CS FMU whose doStep segfaults from t >= crash_time (5 unless set) and asks to terminate from
    t >= stop_time (never unless set), compiled once."""
    return crash_cs_fmu(tmp_path_factory.mktemp("crash"))


@pytest.fixture(scope="session")
def faults_fmu(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The FMI 2.0 CS FMU with the faults of real FMUs (y = 1 / (t - pole), a faulty or failing fmi2Reset, an exact
    fixed-step check: fmu_sources), compiled once."""
    return crash_cs_fmu(tmp_path_factory.mktemp("faults"), "faults")


def edited(src: Path, dst: Path, edit: Callable[[str], str]) -> Path:
    """`src` copied to `dst` with its modelDescription.xml passed through `edit` (which must change it)."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info)
            if info.filename == "modelDescription.xml":
                new = edit(data.decode())
                assert new != data.decode()
                data = new.encode()
            zout.writestr(info, data)
    return dst


@pytest.fixture(scope="session")
def cstr_fmu_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Our FMI 3.0 ME CSTR FMU (fmus.cstr exported by CasADi), built once."""
    from fmus import build, cstr
    return build.build_fmu(cstr.definition(), tmp_path_factory.mktemp("cstr"))


TANK_SOURCE = '''
"""First-order tank A dh/dt = q - h/R, FMI 2.0 Co-Simulation through pythonfmu, RK4 with 20 substeps."""
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real


class Tank(Fmi2Slave):
    author = "empc-cosim tests"
    description = "first-order tank"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.q, self.h, self.A, self.R = 1.0, 0.5, 2.0, 1.5
        self.register_variable(Real("q", causality=Fmi2Causality.input))
        self.register_variable(Real("h", causality=Fmi2Causality.output))
        self.register_variable(Real("A", causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable))
        self.register_variable(Real("R", causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed))

    def do_step(self, current_time, step_size):
        def f(h):
            return (self.q - h / self.R) / self.A
        s = step_size / 20
        for _ in range(20):
            k1 = f(self.h)
            k2 = f(self.h + s / 2 * k1)
            k3 = f(self.h + s / 2 * k2)
            k4 = f(self.h + s * k3)
            self.h += s / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return True
'''


@pytest.fixture(scope="session")
def tank_fmu(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An FMI 2.0 CS tank built with pythonfmu (with FMU state get/set and serialization)."""
    pytest.importorskip("pythonfmu")
    out = tmp_path_factory.mktemp("tank")
    script = out / "tank.py"
    script.write_text(textwrap.dedent(TANK_SOURCE))
    subprocess.run([sys.executable, "-m", "pythonfmu", "build", "-f", str(script), "-d", str(out),
                    "--handle-state", "--serialize-state"], check=True, capture_output=True)
    return out / "Tank.fmu"


@pytest.fixture(scope="session")
def gemseo_fmus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The linux FMUs inside the gemseo-fmu wheel: name -> path (the wheel is cached, never installed)."""
    if not sys.platform.startswith("linux"):
        pytest.skip("the gemseo-fmu test FMUs are used from their linux folder")
    from scenarios.third_party_fmu import CACHE, GEMSEO_FMU, gemseo_fmus as fetch
    try:
        return fetch(CACHE)
    except subprocess.CalledProcessError as e:
        pytest.skip(f"pip download {GEMSEO_FMU} failed: {(e.stderr or e.stdout or '').strip()[-300:]}")


def _pack(work: Path, fmu: Path) -> Path:
    """Zip the FMU folder `work` into `fmu` (entries relative to it, sorted) and remove the folder."""
    with zipfile.ZipFile(fmu, "w", zipfile.ZIP_DEFLATED) as zf:
        for f in sorted(work.rglob("*")):
            if f.is_file():
                zf.write(f, f.relative_to(work).as_posix())
    shutil.rmtree(work)
    return fmu


# FMI 2.0 Co-Simulation models of fmu_sources/fmi2_cs_system.c for systems of FMUs (cosim.plants.system). Per
# variable: (name, type, value reference, causality, variability, initial, start, unit); per output the inputs it
# depends on directly (ModelStructure <Outputs> dependencies).
CS_SYSTEM_MODELS: dict[str, dict] = {
    "vdp": {"macro": "MODEL_VDP", "vars": [
        ("x", "Real", 0, "output", "continuous", "exact", 0.0, "m"),
        ("v", "Real", 1, "output", "continuous", "exact", 2.0, "m/s"),
        ("u", "Real", 2, "input", "continuous", None, 0.0, "m"),
        ("mu", "Real", 3, "parameter", "tunable", "exact", 1.0, ""),
        ("x0", "Real", 4, "parameter", "fixed", "exact", 0.0, "m"),
        ("v0", "Real", 5, "parameter", "fixed", "exact", 2.0, "m/s")],
        "feedthrough": {"x": (), "v": ()}},
    "vdp_slow": {"macro": "MODEL_VDP", "defines": ["-DSUBSTEPS=20000"], "vars": [],   # vdp's variables (below)
        "feedthrough": {"x": (), "v": ()}},
    "gain": {"macro": "MODEL_GAIN", "vars": [
        ("y", "Real", 0, "output", "continuous", "calculated", None, "m"),
        ("u", "Real", 1, "input", "continuous", None, 0.0, "m"),
        ("k", "Real", 2, "parameter", "tunable", "exact", 1.0, ""),
        ("b", "Real", 3, "parameter", "tunable", "exact", 0.0, "m"),
        ("hold", "Boolean", 0, "input", "discrete", None, "false", "")],
        "feedthrough": {"y": ("u", "hold")}},
}
CS_SYSTEM_MODELS["vdp_slow"]["vars"] = CS_SYSTEM_MODELS["vdp"]["vars"]   # 20000 RK4 steps of h/20000 per doStep
# SI base-unit exponents, factor and offset of the units the system tests use (FMI <UnitDefinitions>).
SYSTEM_UNITS = {"m": 'm="1"', "cm": 'm="1" factor="0.01"', "m/s": 'm="1" s="-1"', "K": 'K="1"',
                "degC": 'K="1" offset="273.15"', "kg": 'kg="1"'}


def _cs_system_description(name: str, spec: dict, units: dict[str, str]) -> str:
    """modelDescription.xml (FMI 2.0 CS) of a system test model, its units replaced by `units` (name -> unit)."""
    rows, index = [], {}
    for name_, type_, vr, causality, variability, initial, start, unit in spec["vars"]:
        unit = units.get(name_, unit)
        index[name_] = len(rows) + 1
        attrs = f'name="{name_}" valueReference="{vr}" causality="{causality}" variability="{variability}"' + \
                (f' initial="{initial}"' if initial else "")
        inner = (f' start="{start}"' if start is not None else "") + (f' unit="{unit}"' if unit else "")
        rows.append(f"    <ScalarVariable {attrs}><{type_}{inner}/></ScalarVariable>")
    used = sorted({units.get(v[0], v[7]) for v in spec["vars"]} - {""})
    outputs = "".join(f'<Unknown index="{index[o]}" dependencies="{" ".join(str(index[i]) for i in deps)}"/>'
                      for o, deps in spec["feedthrough"].items())
    return (f'<?xml version="1.0" encoding="UTF-8"?>\n'
            f'<fmiModelDescription fmiVersion="2.0" modelName="{name}" guid="{{empc-cosim-system-{name}}}" '
            f'variableNamingConvention="flat" generationTool="tests">\n'
            f'  <CoSimulation modelIdentifier="{name}" canHandleVariableCommunicationStepSize="true"/>\n'
            + ("  <UnitDefinitions>" + "".join(f'<Unit name="{u}"><BaseUnit {SYSTEM_UNITS[u]}/></Unit>'
                                              for u in used) + "</UnitDefinitions>\n" if used else "")
            + "  <ModelVariables>\n" + "\n".join(rows) + "\n  </ModelVariables>\n"
            f"  <ModelStructure><Outputs>{outputs}</Outputs></ModelStructure>\n</fmiModelDescription>\n")


def cs_system_fmu(name: str, out_dir: Path, units: dict[str, str] | None = None, file_name: str | None = None) -> Path:
    """Pack the FMI 2.0 CS system test model `name` ("vdp", "vdp_slow", "gain") as `<out_dir>/<file_name or name>.fmu` with a
    gcc-built binary; `units` overrides the declared unit of some variables (to test unit conversion)."""
    spec = CS_SYSTEM_MODELS[name]
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("gcc is needed to compile the C test FMUs")
    work = out_dir / f"{file_name or name}-tree"
    lib = work / "binaries" / fmpy.platform / f"{name}{fmpy.sharedLibraryExtension}"
    lib.parent.mkdir(parents=True, exist_ok=True)
    (work / "modelDescription.xml").write_text(_cs_system_description(name, spec, units or {}))
    headers = Path(fmpy.__file__).parent / "c-code"
    subprocess.run([gcc, "-O2", "-shared", "-fPIC", "-Wall", "-Werror", f"-D{spec['macro']}", *spec.get("defines", ()),
                    "-I", str(headers), str(SOURCES / "fmi2_cs_system.c"), "-o", str(lib)], check=True)
    return _pack(work, out_dir / f"{file_name or name}.fmu")


# FMI 2.0 Model Exchange models of fmu_sources/fmi2_me_coupled.c for strongly coupled systems (cosim.plants.strong),
# as C_MODELS, with the direct feedthrough of each output (ModelStructure <Outputs> dependencies).
COUPLED_MODELS: dict[str, dict] = {
    "lag": {"macro": "MODEL_LAG", "nz": 0, "feedthrough": {"x": (), "y": ("u",)}, "vars": [
        ("x", "Real", "output", "continuous", "exact", 0.0, None, {}),
        ("der(x)", "Real", "local", "continuous", None, None, 0, {}),
        ("u", "Real", "input", "continuous", None, 0.0, None, {}),
        ("y", "Real", "output", "continuous", "calculated", None, None, {}),
        *((p, "Real", "parameter", "fixed", "exact", v, None, {}) for p, v in (("k", 1.0), ("b", 1.0), ("d", 0.0)))]},
    "held": {"macro": "MODEL_LAG", "nz": 0, "feedthrough": {"x": (), "y": ("u",)}, "vars": [  # u discrete
        ("x", "Real", "output", "continuous", "exact", 0.0, None, {}),
        ("der(x)", "Real", "local", "continuous", None, None, 0, {}),
        ("u", "Real", "input", "discrete", None, 0.0, None, {}),
        ("y", "Real", "output", "continuous", "calculated", None, None, {}),
        *((p, "Real", "parameter", "fixed", "exact", v, None, {}) for p, v in (("k", 1.0), ("b", 1.0), ("d", 0.0)))]},
    "pair": {"macro": "MODEL_PAIR", "nz": 0, "feedthrough": {"x1": (), "x2": (), "y1": (), "y2": ()}, "vars": [
        ("x1", "Real", "output", "continuous", "exact", 0.0, None, {}),
        ("x2", "Real", "output", "continuous", "exact", 0.0, None, {}),
        ("der(x1)", "Real", "local", "continuous", None, None, 0, {}),
        ("der(x2)", "Real", "local", "continuous", None, None, 1, {}),
        ("y1", "Real", "output", "continuous", "calculated", None, None, {}),
        ("y2", "Real", "output", "continuous", "calculated", None, None, {}),
        *((p, "Real", "parameter", "fixed", "exact", v, None, {}) for p, v in (
            ("k1", 1.0), ("b1", 1.0), ("d1", 0.0), ("k2", 1.0), ("b2", 1.0), ("d2", 0.0), ("f", 1.0), ("o", 0.0)))]},
}


def coupled_me_fmu(name: str, out_dir: Path) -> Path:
    """Pack the coupled-system test model `name` ("lag", "held": lag with a discrete input, "pair") as
    `<out_dir>/<name>.fmu`, gcc-built on the framework of fmi2_me_models.c."""
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("gcc is needed to compile the C test FMUs")
    spec = COUPLED_MODELS[name]
    work = out_dir / f"{name}-tree"
    lib = work / "binaries" / fmpy.platform / f"{name}{fmpy.sharedLibraryExtension}"
    lib.parent.mkdir(parents=True, exist_ok=True)
    (work / "modelDescription.xml").write_text(_model_description(name, spec, sources=False))
    headers = Path(fmpy.__file__).parent / "c-code"
    subprocess.run([gcc, "-O2", "-shared", "-fPIC", "-Wall", "-Werror", f"-D{spec['macro']}",
                    '-DMODEL_INCLUDE="fmi2_me_coupled.c"', "-I", str(headers), "-I", str(SOURCES),
                    str(SOURCES / "fmi2_me_models.c"), "-o", str(lib), "-lm"], check=True)
    return _pack(work, out_dir / f"{name}.fmu")
