"""Where an IPOPT solve's work goes, read from its log: iterations, factorizations and why, and the timing table.

    python benchmarks/distillation_nlp.py --formulations sc --steps 3 --start-dir DIR --no-baseline \
        --variant print_level=6,print_timing_statistics=yes > LOG
    python benchmarks/ipopt_log.py LOG [--json F]

Needs print_level >= 6 (J_DETAILED), where IPOPT reports each new KKT system's "Number of trial factorizations
performed" and the perturbation delta_x it ended with; a trial is repeated when MUMPS reports the wrong inertia
(more negative eigenvalues than constraints: a Hessian not positive definite on the constraints' null space) or
too few (singular, or a pivot tolerance to raise: IPOPT's "q"). Per solve: iterations, restoration iterations,
backtracking line-search trials, factorizations per iteration, how many iterations needed a delta_x > 0 and its
range, and the timing statistics (wall seconds of linear algebra against function and derivative evaluations).
Iteration and factorization counts do not depend on the machine's load; the seconds do.
"""
from __future__ import annotations

import argparse
import json
import re
import statistics
from pathlib import Path

ITERATION = re.compile(r"^\s*(\d+)(r?)\s+[-+]?\d\.\d+e[+-]\d+\s+\S+\s+\S+\s+\S+\s+\S+\s+\S+\s+\S+\s+\S+\s+(\d+)")
TRIALS = re.compile(r"^Number of trial factorizations performed: (\d+)")
PERTURBATION = re.compile(r"^Perturbation parameters: delta_x=(\S+)")
INERTIA = re.compile(r"negevals_ = (\d+), but numberOfNegEVals = (\d+)")
TIMING = re.compile(r"^\s*([A-Za-z_ ]+?)\.*:\s+([\d.]+) \(sys:\s+([\d.]+) wall:\s+([\d.]+)\)")
END = re.compile(r"^EXIT: (.*)")
# IPOPT's timing rows: the whole of its primal-dual solves, the linear solver's part of it (MUMPS: analysis,
# factorization, solves; IPOPT's MUMPS interface times no LinearSystemFactorization of its own, so the numeric
# factorizations are what the linear solver's time leaves after the symbolic analysis and the back solves), and the
# model (CasADi's functions)
PD_SYSTEM, LINEAR_SOLVER = "PDSystemSolverTotal", "StdAugSystemSolverMultiSolve"
SYMBOLIC, BACKSOLVE, EVALUATIONS = "LinearSystemSymbolicFactorization", "LinearSystemBackSolve", "Function Evaluations"


def solves(lines: list[str]) -> list[list[str]]:
    """The log cut into solves at their EXIT lines, with what follows an EXIT before the next solve's first
    iteration (the timing table, when IPOPT prints it there) kept with the solve before."""
    out, current = [], []
    for line in lines:
        current.append(line)
        if END.match(line):
            out.append(current)
            current = []
    if current:
        out.append(current)
    return [part for part in _attach_timing(out) if any(END.match(line) for line in part)]


def _attach_timing(parts: list[list[str]]) -> list[list[str]]:
    """Move each solve's timing table (printed after its EXIT line) from the next part's head to it."""
    for i in range(1, len(parts)):
        head = 0
        while head < len(parts[i]) and not ITERATION.match(parts[i][head]) and not parts[i][head].startswith(
                "This is Ipopt") and "Beginning Iteration" not in parts[i][head]:
            head += 1
        parts[i - 1].extend(parts[i][:head])
        parts[i] = parts[i][head:]
    return parts


def summarize(lines: list[str]) -> dict:
    """One solve's counts and timing (module docstring)."""
    iterations, restoration, ls_extra, trials, deltas, too_many, too_few = 0, 0, 0, [], [], 0, 0
    timing, status = {}, None
    for line in lines:
        if m := ITERATION.match(line):
            if int(m.group(1)) > 0:
                iterations += 1
                restoration += m.group(2) == "r"
                ls_extra += max(int(m.group(3)) - 1, 0)
        elif m := TRIALS.match(line):
            trials.append(int(m.group(1)))
        elif m := PERTURBATION.match(line):
            deltas.append(float(m.group(1)))
        elif m := INERTIA.search(line):
            too_many += int(m.group(1)) > int(m.group(2))
            too_few += int(m.group(1)) < int(m.group(2))
        elif m := TIMING.match(line):
            timing[m.group(1).strip()] = {"cpu": float(m.group(2)), "wall": float(m.group(4))}
        elif m := END.match(line):
            status = m.group(1).strip()
    perturbed = [d for d in deltas if d > 0]
    return {"status": status, "iterations": iterations, "restoration_iterations": restoration,
            "line_search_backtracks": ls_extra, "kkt_systems": len(trials), "factorizations": sum(trials),
            "factorizations_per_system": dict(sorted(_count(trials).items())),
            "wrong_inertia_too_many_negative": too_many, "wrong_inertia_too_few_negative": too_few,
            "systems_with_delta_x": len(perturbed),
            "delta_x": {"min": min(perturbed), "median": statistics.median(perturbed), "max": max(perturbed)}
            if perturbed else None,
            "cpu_s": _split(timing, "cpu"), "wall_s": _split(timing, "wall"), "timing_table": timing}


def _split(timing: dict, clock: str) -> dict | None:
    """IPOPT's time on one clock ("cpu": user CPU, what a loaded machine stretches least; "wall") split into the
    linear solver's numeric factorizations, its symbolic analysis and back solves, the rest of the primal-dual
    solves (residuals, iterative refinement), the function and derivative evaluations, and IPOPT's own rest."""
    if "OverallAlgorithm" not in timing:
        return None
    t = {key: row[clock] for key, row in timing.items()}
    linear, pd, evals = t.get(LINEAR_SOLVER, 0.0), t.get(PD_SYSTEM, 0.0), t.get(EVALUATIONS, 0.0)
    return {"overall": t["OverallAlgorithm"], "factorizations": linear - t.get(SYMBOLIC, 0.0) - t.get(BACKSOLVE, 0.0),
            "symbolic": t.get(SYMBOLIC, 0.0), "back_solves": t.get(BACKSOLVE, 0.0), "pd_system_rest": pd - linear,
            "evaluations": evals, "ipopt_rest": t["OverallAlgorithm"] - pd - evals}


def _count(values: list[int]) -> dict[int, int]:
    """How often each value occurs."""
    out: dict[int, int] = {}
    for v in values:
        out[v] = out.get(v, 0) + 1
    return out


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path, help="IPOPT's output at print_level >= 6, several solves in a row")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    out = [summarize(s) for s in solves(args.log.read_text(errors="replace").splitlines())]
    text = json.dumps(out, indent=1)
    if args.json:
        args.json.write_text(text)
    print(text)
    return out


if __name__ == "__main__":
    main()
