"""Table 4 as a figure: each chosen row's accumulated cost over its 10 steps, nominal and uncertain.

The running sum of (Lec - Lss), with the paper's final values, drawn from a Table 4 sweep folder (its stored
cases): nothing is rerun.

    python3 scenarios/distillation_figures.py [--sweep docs/results/table4] [--out results] [--cases A,B,...]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cosim.errors import OptionError  # noqa: E402
from cosim.paths import check_output_dir  # noqa: E402
from scenarios import distillation_study as S  # noqa: E402
from scenarios import study  # noqa: E402

CASES = ("Tracking", "eMPC-reg 100%", "eMPC-sc 0.9", "eMPC-sc 0.01", "Economic")


def accumulated(rows: dict[str, dict], names: list[str]) -> dict[str, np.ndarray]:
    """name -> the running sum of its stored stage costs (Lec - Lss per step); its last value is the row's cost."""
    return {name: np.cumsum(rows[name]["stage_costs"]) for name in names if name in rows}


def figure(curves: dict[str, dict[str, np.ndarray]], path: Path) -> Path:
    """One panel per condition: each row's accumulated cost over k, the paper's value at the last step as a cross."""
    fig, axes = plt.subplots(1, len(curves), figsize=(6 * len(curves), 4.2), sharey=True, squeeze=False)
    for ax, (condition, rows) in zip(axes[0], curves.items()):
        column = study.CONDITIONS.index(condition)
        for name, y in rows.items():
            line, = ax.plot(np.arange(len(y)), y, marker="o", ms=3, label=name)
            ax.plot(len(y) - 1, study.DISTILLATION_TABLE4[name][column], "x", ms=9, mew=2, color=line.get_color())
        ax.set_title(f"{condition} (x: paper, Table 4)")
        ax.set_xlabel("k (samples of 1 min)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("sum_{j<=k} (Lec - Lss)")
    axes[0][-1].legend(fontsize=8)
    fig.suptitle("Distillation train, Table 4: accumulated economic cost (FMU plant, seed 7)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    """Read the stored rows, print each one's final accumulated cost beside the paper's, write the PNG; exit 0,
    2 on bad input (a row not in Table 4, or none of the chosen rows stored in --sweep)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sweep", type=Path, default=Path("docs/results/table4"),
                        help="the Table 4 sweep folder (default: the committed records)")
    parser.add_argument("--out", type=Path, default=Path("results"), help="where the PNG goes (default results)")
    parser.add_argument("--cases", default=",".join(CASES),
                        help="comma-separated rows (default " + ",".join(CASES).replace("%", "%%") + ")")
    args = parser.parse_args(argv)
    names = [n.strip() for n in args.cases.split(",") if n.strip()]
    try:
        unknown = [n for n in names if n not in study.DISTILLATION_TABLE4]
        if unknown:
            raise OptionError(f"--cases: {', '.join(map(repr, unknown))} not in Table 4; rows: "
                              f"{', '.join(study.DISTILLATION_TABLE4)}")
        if not (args.sweep / "cases").is_dir():
            raise OptionError(f"--sweep {str(args.sweep)!r}: no cases/ folder (a Table 4 sweep folder holds one)")
        stored = S.table4(names, args.sweep, report_only=True)["cases"]
        curves = {c: accumulated(rows, names) for c, rows in stored.items()}
        if not any(curves.values()):
            raise OptionError(f"--sweep {str(args.sweep)!r}: none of {', '.join(names)} is stored there")
        out = check_output_dir(args.out)
    except OptionError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    for condition, rows in curves.items():
        column = study.CONDITIONS.index(condition)
        for name, y in rows.items():
            print(f"{condition:9s} {name:14s} {y[-1]:9.4f}   paper {study.DISTILLATION_TABLE4[name][column]:9.3f}")
    print(f"wrote {figure(curves, out / 'distillation_table4.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
