"""Single-token mutation testing of the core modules: does a fast test subset fail on each deliberate bug?

Each mutant changes one token of one line (an arithmetic or comparison operator, a number, a boolean or
`and`/`or`), found with `tokenize`, so strings, comments and docstrings are never touched. Mutants are
drawn with a seed from every candidate of the chosen modules, applied one at a time to a copy of the
repository, and the test subset runs on that copy (`pytest -x`, FMUs cached by digest in a copied
build folder). A mutant is "killed" when the subset fails or times out, "survived" when it passes.
Survivors are printed with file, line and the changed line: each is a missing test or an equivalent mutant.

    python benchmarks/mutants.py --per-module 6 --seed 0
    python benchmarks/mutants.py --modules controllers/ocp.py --per-module 20 --tests tests/test_golden_loops.py
    python benchmarks/mutants.py --only controllers/mpc.py:137:56 --tests tests/test_controllers_cstr.py
"""
from __future__ import annotations

import argparse
import io
import json
import keyword
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
import tokenize
from dataclasses import asdict, dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODULES = ("cosim/master.py", "cosim/execution.py", "cosim/algorithms.py", "cosim/timing.py", "cosim/manipulators.py",
           "cosim/plants/fmu.py", "cosim/plants/steppers.py", "cosim/plants/catalogue.py", "controllers/ocp.py",
           "controllers/formulations.py", "controllers/mpc.py", "controllers/recursion.py", "fmus/cstr.py",
           "fmus/distillation.py")
# the fast subset: the master alone, the CSTR FMU against cvodes, the CSTR golden loops, the settings end to end
TESTS = ("tests/test_master.py", "tests/test_plant_references.py::test_cstr_fmu_under_piecewise_input_matches_cvodes",
         "tests/test_golden_loops.py::test_cstr_loop_matches_its_golden", "tests/test_settings_end_to_end.py")
# modules the CSTR loops do not reach get their own subset instead (a train FMU rebuild is ~1 min per mutant)
MODULE_TESTS = {"fmus/distillation.py": ("tests/test_golden_loops.py::test_distillation_loop_matches_its_golden",)}
SWAPS = {"+": "-", "-": "+", "*": "/", "/": "*", "**": "*", "<": "<=", "<=": "<", ">": ">=", ">=": ">",
         "==": "!=", "!=": "==", "+=": "-=", "-=": "+="}
WORDS = {"True": "False", "False": "True", "and": "or", "or": "and"}
BINARY = {"+", "-", "*", "/", "**"}


@dataclass(frozen=True)
class Mutant:
    """One token of `path` (relative to the repository) at (line, col) replaced: `old` -> `new`."""

    path: str
    line: int
    col: int
    old: str
    new: str

    def apply(self, source: str) -> str:
        lines = source.splitlines(keepends=True)
        text = lines[self.line - 1]
        assert text[self.col:self.col + len(self.old)] == self.old, (self, text)
        lines[self.line - 1] = text[:self.col] + self.new + text[self.col + len(self.old):]
        return "".join(lines)


def _number(text: str) -> str | None:
    """A different literal: ints + 1 (0 -> 1), floats x 1.1 (0.0 -> 1.0); None for complex or odd forms."""
    try:
        value = int(text, 0)
        return str(value + 1)
    except ValueError:
        pass
    try:
        value = float(text)
    except ValueError:
        return None
    return repr(value * 1.1) if value else "1.0"


def candidates(path: str) -> list[Mutant]:
    """Every single-token mutant of the module at `path` that still compiles."""
    source = (ROOT / path).read_text()
    tokens = [t for t in tokenize.generate_tokens(io.StringIO(source).readline)
              if t.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.COMMENT, tokenize.INDENT, tokenize.DEDENT)]
    out = []
    for i, tok in enumerate(tokens):
        new = None
        if tok.type == tokenize.OP and tok.string in SWAPS:
            prev = tokens[i - 1] if i else None
            operand = prev is not None and ((prev.type == tokenize.NAME and not keyword.iskeyword(prev.string))
                                            or prev.type == tokenize.NUMBER or prev.string in (")", "]"))
            if tok.string in BINARY and not operand:
                continue  # unary minus, *args, **kwargs, keyword-only marker
            new = SWAPS[tok.string]
        elif tok.type == tokenize.NUMBER:
            new = _number(tok.string)
        elif tok.type == tokenize.NAME and tok.string in WORDS:
            new = WORDS[tok.string]
        if new is None:
            continue
        m = Mutant(path, tok.start[0], tok.start[1], tok.string, new)
        try:
            compile(m.apply(source), path, "exec")
        except SyntaxError:
            continue
        out.append(m)
    return out


def copy_repository(dest: Path) -> None:
    """The tracked files of the repository (git ls-files) copied to dest."""
    files = subprocess.run(["git", "-C", str(ROOT), "ls-files"], capture_output=True, text=True, check=True).stdout
    for name in files.split():
        target = dest / name
        target.parent.mkdir(parents=True, exist_ok=True)
        if (ROOT / name).is_file():
            shutil.copy2(ROOT / name, target)


def run_tests(copy: Path, tests: list[str], env: dict, timeout: float) -> tuple[str, float]:
    """('passed' | 'failed' | 'timeout', seconds) of `pytest -x` over `tests` in the copy."""
    t0 = time.perf_counter()
    try:
        out = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
                             cwd=copy, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "timeout", time.perf_counter() - t0
    return ("passed" if out.returncode == 0 else "failed"), time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--modules", nargs="+", default=list(MODULES), help="modules to mutate (repository paths)")
    ap.add_argument("--tests", nargs="+", default=None,
                    help="the test subset run per mutant (default: MODULE_TESTS of its module, else TESTS)")
    ap.add_argument("--per-module", type=int, default=6, help="mutants drawn per module (0: all candidates)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the draw")
    ap.add_argument("--timeout-factor", type=float, default=3.0, help="timeout per mutant, x the clean run's time")
    ap.add_argument("--only", nargs="+", metavar="PATH:LINE:COL", default=None,
                    help="run just these mutants (e.g. the survivors of a run, against another --tests)")
    ap.add_argument("--out", type=Path, help="write every mutant and its outcome to this JSON file")
    args = ap.parse_args(argv)
    rng = random.Random(args.seed)
    drawn: list[Mutant] = []
    if args.only:
        args.modules = sorted({spec.split(":")[0] for spec in args.only})
    for module in args.modules:
        pool = candidates(module)
        if args.only:
            drawn += [m for m in pool if f"{m.path}:{m.line}:{m.col}" in args.only]
        else:
            drawn += pool if args.per_module == 0 else rng.sample(pool, min(args.per_module, len(pool)))
        print(f"{module}: {len(pool)} candidates", flush=True)
    with tempfile.TemporaryDirectory(prefix="mutants-") as tmp:
        copy = Path(tmp) / "repo"
        copy_repository(copy)
        cache = Path(tmp) / "fmus"
        if (ROOT / "fmus" / "build").is_dir():
            shutil.copytree(ROOT / "fmus" / "build", cache)
        env = dict(os.environ, EMPC_COSIM_FMU_DIR=str(cache), COSIM_QUIET="1", PYTHONPATH=str(copy))
        subsets = {module: args.tests or list(MODULE_TESTS.get(module, TESTS)) for module in args.modules}
        clean: dict[tuple[str, ...], float] = {}
        for tests in {tuple(t) for t in subsets.values()}:
            outcome, clean[tests] = run_tests(copy, list(tests), env, timeout=3600)
            if outcome != "passed":
                print(f"the unmutated test subset {list(tests)} does not pass ({outcome}); fix that first",
                      file=sys.stderr)
                return 1
            print(f"clean run of {len(tests)} test files: {clean[tests]:.0f} s", flush=True)
        print(f"{len(drawn)} mutants", flush=True)
        records = []
        for n, m in enumerate(drawn, 1):
            tests = tuple(subsets[m.path])
            original = (copy / m.path).read_text()
            (copy / m.path).write_text(m.apply(original))
            try:
                outcome, t = run_tests(copy, list(tests), env, timeout=args.timeout_factor * clean[tests] + 60)
            finally:
                (copy / m.path).write_text(original)
            line = original.splitlines()[m.line - 1].strip()
            verdict = "survived" if outcome == "passed" else "killed"
            records.append({**asdict(m), "outcome": outcome, "verdict": verdict, "seconds": t, "source": line})
            print(f"[{n}/{len(drawn)}] {verdict:8s} {m.path}:{m.line} {m.old!r} -> {m.new!r} ({t:.0f} s): {line}",
                  flush=True)
    survivors = [r for r in records if r["verdict"] == "survived"]
    print(f"\n{len(records)} mutants: {len(records) - len(survivors)} killed, {len(survivors)} survived")
    for r in survivors:
        print(f"  survived {r['path']}:{r['line']}:{r['col']} {r['old']!r} -> {r['new']!r}: {r['source']}")
    if args.out:
        args.out.write_text(json.dumps(records, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
