"""Benchmark: a system of two FMI 2.0 Co-Simulation FMUs run by our System, libcosim and fmpy.ssp, from one SSP.

The system (tests/fmu_factory.py, cs_system_fmu): a Van der Pol oscillator `osc` (x' = v, v' = mu (1 - x^2) v
- x + u, one RK4 step per doStep) and a gain `fb` (y = k u, direct feedthrough) in a feedback: osc.x -> fb.u,
fb.y -> osc.u, k = -0.5 (an SSV binding), 1 ms communication steps. Written once as an .ssp by cosim.ssp.
Same exchange convention for all (Jacobi: every component steps from the outputs of the last communication
point; outputs read right after doStep): ours with algorithm="jacobi", libcosim's fixed-step algorithm
(`CosimExecution.from_ssp_file`, step in integer ns), `fmpy.ssp.simulation.simulate_ssp`. The connected outputs
are 0 at t0, so fmpy's connectors (which start at 0, ignoring initial outputs) agree with the initial exchange
of the other two. Work that fmpy's reader does not do is worked around, not counted: it ignores the SSD's
ParameterBindings (k is passed as its `parameter_set`) and wires an unconnected input connector to the previous
connection's source (the SSP lists only connected inputs).

us_per_step: wall time of one whole run from the .ssp file (load, initialize, all steps recording every
output, free) / steps, median of `--repeat` interleaved runs. stepping_us_per_step: the steps alone where a
peer allows it (ours, libcosim, and for reference: a bare Python loop of fmpy's setReal / doStep / getReal; the
same loop on arrays made once, fmpy_arrays, the FMI calls alone as our instance layer makes them; the two
FMUPlants' prepared path without a System, fmuplants).
max_abs_diff: largest difference from our Jacobi run over every output at every step.

`--parallel`: ours once more with System(parallel=True) (`ours_parallel`: the components' doSteps on a thread pool).
`--case slow`: the same Jacobi loop on two Van der Pol FMUs whose doStep makes 20000 RK4 steps (tests/fmu_factory.py's
`vdp_slow`, about 0.3 ms a doStep here), serial against parallel=True: the case where parallel stepping can pay;
us_per_step of the steps alone and max_abs_diff between the two.

`--case strong`: two Model Exchange FMUs strongly coupled (System(algorithm="strong"): tests/fmu_factory.py's
`lag` twice, b.x -> a.u and 0.5 a.y + 0.1 -> b.u, a.y feeding through from a.u) against the same linear system as
ONE FMU (`pair`), CVODE at rtol 1e-8, atol 1e-10 for both, 10 ms communication steps: max_abs_diff of the states
and us_per_step of each (the steps alone, median of interleaved runs).

    python benchmarks/system_step.py [--case cs|strong|slow] [--steps 2000] [--repeat 7] [--parallel] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave, fmi2Real, fmi2ValueReference
from fmpy.ssp.simulation import simulate_ssp
from fmpy.ssp.ssd import Parameter, ParameterSet

from cosim.plants.system import Connection, System
from cosim.ssp import load_ssp, structure_of, write_ssp
from cosim.plants.fmu import FMUPlant
from tests.fmu_factory import coupled_me_fmu, cs_system_fmu

H = 1e-3
K = -0.5
OUTPUTS = ("osc.x", "osc.v", "fb.y")
CONNECTIONS = (Connection("osc.x", "fb.u"), Connection("fb.y", "osc.u"))


def build_ssp(folder: Path) -> tuple[Path, dict[str, Path]]:
    """The two FMUs and the .ssp connecting them (inputs listed as connectors only where connected)."""
    fmus = {"osc": cs_system_fmu("vdp", folder), "fb": cs_system_fmu("gain", folder)}
    with System.from_fmus(fmus, CONNECTIONS) as system:
        structure = structure_of(system, {n: f"resources/{n}.fmu" for n in fmus}, name="vdp_feedback",
                                 parameters={"fb.k": K}, start_time=0.0)
    driven = {c.end for c in CONNECTIONS}
    structure.connectors = {n: {v: c for v, c in cs.items() if c.kind == "output" or f"{n}.{v}" in driven}
                            for n, cs in structure.connectors.items()}
    return write_ssp(folder / "vdp_feedback.ssp", structure, fmus), fmus


def run_ours(ssp: Path, steps: int, algorithm: str, parallel: bool = False) -> tuple[np.ndarray, float]:
    """(outputs after each step, seconds of the steps alone) of a whole run from the file."""
    system = load_ssp(ssp, algorithm=algorithm, step_size=H, parallel=parallel)
    columns = [system.output_names.index(n) for n in OUTPUTS]
    rows = np.empty((steps, len(system.output_names)))
    advance, get_outputs = system.advance, system.get_outputs
    t0 = time.perf_counter()
    for k in range(steps):
        advance((k + 1) * H)
        rows[k] = get_outputs()
    stepping = time.perf_counter() - t0
    system.close()
    return rows[:, columns], stepping


def run_libcosim(ssp: Path, steps: int) -> tuple[np.ndarray, float]:
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimObserver import CosimObserver
    execution = CosimExecution.from_ssp_file(str(ssp), step_size=round(H * 1e9))
    index = {info.name.decode(): info.index for info in execution.slave_infos()}
    refs = {n: {v.name.decode(): v.reference for v in execution.slave_variables(i)} for n, i in index.items()}
    observer = CosimObserver.create_time_series()
    execution.add_observer(observer)
    wanted = [(index[n.split(".")[0]], refs[n.split(".")[0]][n.split(".")[1]]) for n in OUTPUTS]
    for slave, ref in wanted:
        observer.start_time_series(slave, value_reference=ref, variable_type=CosimVariableType.REAL)
    t0 = time.perf_counter()
    execution.step(steps)
    stepping = time.perf_counter() - t0
    rows = np.empty((steps, len(OUTPUTS)))
    for j, (slave, ref) in enumerate(wanted):
        _, step_numbers, values = observer.time_series_real_samples(slave, ref, from_step=1, sample_count=steps)
        rows[np.asarray(step_numbers, dtype=int) - 1, j] = values
    return rows, stepping


def run_fmpy(ssp: Path, steps: int) -> tuple[np.ndarray, float]:
    pset = ParameterSet(name="k", parameters=[Parameter(name="fb.k", type="Real", value=K)])
    r = simulate_ssp(str(ssp), stop_time=steps * H - H / 2, step_size=H, parameter_set=pset)
    return np.column_stack([r[n] for n in OUTPUTS])[:steps], float("nan")


def run_bare(fmus: dict[str, Path], steps: int) -> tuple[np.ndarray, float]:
    """The Jacobi loop written directly on fmpy's FMU2Slave: the floor of a Python master."""
    slaves = _slaves(fmus)
    osc, fb = slaves["osc"], slaves["fb"]
    fb.setReal([2], [K])
    x, y, rows = [0.0], [0.0], np.empty((steps, 3))
    t0 = time.perf_counter()
    for k in range(steps):
        osc.setReal([2], y)
        fb.setReal([1], x)
        osc.doStep(k * H, H)
        fb.doStep(k * H, H)
        xv, y = osc.getReal([0, 1]), fb.getReal([0])
        x = xv[:1]
        rows[k] = (*xv, *y)
    stepping = time.perf_counter() - t0
    _free(slaves)
    return rows, stepping


def _slaves(fmus: dict[str, Path]) -> dict[str, FMU2Slave]:
    """Each FMU as an initialized fmpy FMU2Slave at t = 0."""
    slaves = {}
    for name, path in fmus.items():
        md = read_model_description(path)
        slave = FMU2Slave(guid=md.guid, unzipDirectory=extract(path), modelIdentifier=md.coSimulation.modelIdentifier,
                          instanceName=name)
        slave.instantiate()
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        slave.exitInitializationMode()
        slaves[name] = slave
    return slaves


def _free(slaves: dict[str, FMU2Slave]) -> None:
    """Terminate and free each slave and remove the folder fmpy's extract made for it (as simulate_ssp does)."""
    for slave in slaves.values():
        slave.terminate()
        slave.freeInstance()
        shutil.rmtree(slave.unzipDirectory, ignore_errors=True)


def run_plants(fmus: dict[str, Path], steps: int) -> tuple[np.ndarray, float]:
    """The Jacobi loop on the two FMUPlants' prepared path (input_port, set_port, advance_outputs), no System."""
    osc = FMUPlant(fmus["osc"], instance_name="osc")
    fb = FMUPlant(fmus["fb"], instance_name="fb", start_values={"k": K})
    to_osc, to_fb = osc.input_port(["u"]), fb.input_port(["u"])
    x, y, rows = osc.get_outputs().tolist(), fb.get_outputs().tolist(), np.empty((steps, 3))
    t0 = time.perf_counter()
    for k in range(steps):
        t = (k + 1) * H
        osc.set_port(to_osc, y[:1])
        fb.set_port(to_fb, x[:1])
        x, y = osc.advance_outputs(t), fb.advance_outputs(t)
        rows[k] = (*x, *y)
    stepping = time.perf_counter() - t0
    osc.close()
    fb.close()
    return rows, stepping


def run_arrays(fmus: dict[str, Path], steps: int) -> tuple[np.ndarray, float]:
    """The bare loop with value-reference arrays and value buffers made once (fmpy's fmi2SetReal / fmi2DoStep /
    fmi2GetReal on them, statuses checked by fmpy): the FMI calls alone, as our instance layer makes them."""
    slaves = _slaves(fmus)
    osc, fb = slaves["osc"], slaves["fb"]
    fb.setReal([2], [K])
    vr = {n: (fmi2ValueReference * len(r))(*r) for n, r in (("u", [2]), ("x", [0, 1]), ("fb_u", [1]), ("y", [0]))}
    u, xv, fu, yv = (fmi2Real * 1)(), (fmi2Real * 2)(), (fmi2Real * 1)(), (fmi2Real * 1)()
    rows = np.empty((steps, 3))
    t0 = time.perf_counter()
    for k in range(steps):
        u[0], fu[0] = yv[0], xv[0]
        osc.fmi2SetReal(osc.component, vr["u"], 1, u)
        fb.fmi2SetReal(fb.component, vr["fb_u"], 1, fu)
        osc.fmi2DoStep(osc.component, k * H, H, 1)
        fb.fmi2DoStep(fb.component, k * H, H, 1)
        osc.fmi2GetReal(osc.component, vr["x"], 2, xv)
        fb.fmi2GetReal(fb.component, vr["y"], 1, yv)
        rows[k] = (*xv, *yv)
    stepping = time.perf_counter() - t0
    _free(slaves)
    return rows, stepping


STRONG_H = 0.01
STRONG = {"k1": 1.0, "b1": 0.8, "d1": 0.5, "k2": 2.0, "b2": 1.5, "d2": 0.0, "f": 0.5, "o": 0.1, "x1": 1.0, "x2": -0.5}
ME = {"interface": "ModelExchange", "rtol": 1e-8, "atol": 1e-10}


def run_states(plant: System | FMUPlant, steps: int) -> tuple[np.ndarray, float]:
    """(states after each step, seconds of the steps)."""
    rows = np.empty((steps, len(plant.state_names)))
    t0 = time.perf_counter()
    for k in range(steps):
        plant.advance((k + 1) * STRONG_H)
        rows[k] = plant.get_state()
    stepping = time.perf_counter() - t0
    plant.close()
    return rows, stepping


def strong_case(args: argparse.Namespace) -> dict:
    """Two ME FMUs strongly coupled against the same model as one FMU (module docstring)."""
    p = STRONG
    start = {"a.x": p["x1"], "b.x": p["x2"], **{f"{c}.{v}": p[v + i] for c, i in (("a", "1"), ("b", "2"))
                                                for v in ("k", "b", "d")}}
    with tempfile.TemporaryDirectory(prefix="system-strong-") as folder:
        lag, pair = coupled_me_fmu("lag", Path(folder)), coupled_me_fmu("pair", Path(folder))
        runners = {
            "strong": lambda: run_states(System.from_fmus(
                {"a": lag, "b": lag}, [("b.x", "a.u"), Connection("a.y", "b.u", factor=p["f"], offset=p["o"])],
                start_values=start, plant_options=ME, algorithm="strong", step_size=STRONG_H), args.steps),
            "one_fmu": lambda: run_states(FMUPlant(pair, start_values=p, **ME), args.steps)}
        stepping: dict[str, list[float]] = {n: [] for n in runners}
        results: dict[str, np.ndarray] = {}
        for _ in range(args.repeat):
            for name, run in runners.items():
                results[name], seconds = run()
                stepping[name].append(seconds)
    per_step = {n: round(statistics.median(v) / args.steps * 1e6, 2) for n, v in stepping.items()}
    return {"case": "strong", "steps": args.steps, "components": 2, "step_size": STRONG_H,
            "max_abs_diff": {"one_fmu": float(np.max(np.abs(results["strong"] - results["one_fmu"])))},
            "us_per_step": per_step, "ratio": round(per_step["strong"] / per_step["one_fmu"], 2),
            "repeat": args.repeat, "load_average": os.getloadavg()}


def slow_case(args: argparse.Namespace) -> dict:
    """Jacobi on two components with a slow doStep, serial against parallel=True (module docstring)."""
    connections = [Connection("a.x", "b.u", factor=-0.5), Connection("b.x", "a.u", factor=0.5)]

    def run(fmu: Path, parallel: bool) -> tuple[np.ndarray, float]:
        with System.from_fmus({"a": fmu, "b": fmu}, connections, start_values={"b.v0": -1.0}, step_size=H,
                              parallel=parallel) as system:
            rows = np.empty((args.steps, len(system.output_names)))
            t0 = time.perf_counter()
            for k in range(args.steps):
                system.advance((k + 1) * H)
                rows[k] = system.get_outputs()
            return rows, time.perf_counter() - t0
    with tempfile.TemporaryDirectory(prefix="system-slow-") as folder:
        fmu = cs_system_fmu("vdp_slow", Path(folder))
        stepping: dict[str, list[float]] = {"serial": [], "parallel": []}
        results: dict[str, np.ndarray] = {}
        for _ in range(args.repeat):
            for name in stepping:
                results[name], seconds = run(fmu, name == "parallel")
                stepping[name].append(seconds)
    per_step = {n: round(statistics.median(v) / args.steps * 1e6, 2) for n, v in stepping.items()}
    return {"case": "slow", "steps": args.steps, "components": 2, "step_size": H,
            "max_abs_diff": {"parallel": float(np.max(np.abs(results["parallel"] - results["serial"])))},
            "us_per_step": per_step, "ratio": round(per_step["parallel"] / per_step["serial"], 2),
            "repeat": args.repeat, "cpus": os.cpu_count(), "load_average": os.getloadavg()}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=("cs", "strong", "slow"), default="cs",
                    help="cs: the Co-Simulation system against libcosim and fmpy.ssp; strong: strong coupling; "
                         "slow: serial against parallel Jacobi on components with a slow doStep")
    ap.add_argument("--parallel", action="store_true", help="cs: also run ours with System(parallel=True)")
    ap.add_argument("--steps", type=int, default=2000, help="communication steps (1 ms; strong: 10 ms)")
    ap.add_argument("--repeat", type=int, default=7, help="interleaved timed runs of each (median reported)")
    ap.add_argument("--json", type=Path, help="write the numbers to this JSON file")
    args = ap.parse_args(argv)
    out = {"strong": strong_case, "slow": slow_case, "cs": cs_case}[args.case](args)
    print(json.dumps(out, indent=2))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return out


def cs_case(args: argparse.Namespace) -> dict:
    """The Co-Simulation system run by us, libcosim and fmpy.ssp (module docstring)."""
    try:
        from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
        log_output_level(CosimLogLevel.ERROR)
        have_libcosim = True
    except ImportError:  # libcosimpy is a benchmark extra (pip install libcosimpy)
        have_libcosim = False
    with tempfile.TemporaryDirectory(prefix="system-step-") as folder:
        ssp, fmus = build_ssp(Path(folder))
        runners: dict[str, Callable[[], tuple[np.ndarray, float]]] = {
            "ours": lambda: run_ours(ssp, args.steps, "jacobi"),
            "ours_gauss_seidel": lambda: run_ours(ssp, args.steps, "gauss-seidel"),
            "fmpy_ssp": lambda: run_fmpy(ssp, args.steps),
            "bare_fmpy": lambda: run_bare(fmus, args.steps),
            "fmuplants": lambda: run_plants(fmus, args.steps),
            "fmpy_arrays": lambda: run_arrays(fmus, args.steps)}
        if have_libcosim:
            runners["libcosim"] = lambda: run_libcosim(ssp, args.steps)
        if args.parallel:
            runners["ours_parallel"] = lambda: run_ours(ssp, args.steps, "jacobi", parallel=True)
        whole: dict[str, list[float]] = {n: [] for n in runners}
        stepping: dict[str, list[float]] = {n: [] for n in runners}
        results: dict[str, np.ndarray] = {}
        for _ in range(args.repeat):
            for name, run in runners.items():
                t0 = time.perf_counter()
                results[name], steps_only = run()
                whole[name].append(time.perf_counter() - t0)
                stepping[name].append(steps_only)
    per_step = {n: round(statistics.median(v) / args.steps * 1e6, 2) for n, v in whole.items()}
    per_step_stepping = {n: round(statistics.median(v) / args.steps * 1e6, 2) for n, v in stepping.items()
                         if not np.isnan(v[0])}
    ours = results["ours"]
    compared = ("libcosim", "fmpy_ssp", "bare_fmpy", "fmuplants", "fmpy_arrays", "ours_gauss_seidel", "ours_parallel")
    diff = {n: float(np.max(np.abs(results[n] - ours))) for n in compared if n in results}
    out = {"steps": args.steps, "components": 2, "step_size": H, "max_abs_diff": {"libcosim": diff.get("libcosim"),
                                                                                  "fmpy_ssp": diff["fmpy_ssp"]},
           "us_per_step": {"ours": per_step["ours"], "libcosim": per_step.get("libcosim"),
                           "fmpy_ssp": per_step["fmpy_ssp"]},
           "reference": {"us_per_step": per_step, "stepping_us_per_step": per_step_stepping,
                         "max_abs_diff": diff, "final_osc_x": float(ours[-1, 0])},
           "repeat": args.repeat, "load_average": os.getloadavg()}
    return out


if __name__ == "__main__":
    main()
