"""Standard figures of a closed loop and comparisons across cases (matplotlib, written as PNG).

Plant data only: states with their bounds, applied inputs, stage cost with its accumulated KPI, V_k with
the descent margin, and solve time per step (failed solves marked). A result whose time, outputs or inputs are
not numbers is refused (ResultFileError naming its file); a per-step diagnostic that cannot be drawn (text, the
wrong length) is left out with a PlotWarning naming it; a run of one instant is drawn as markers.
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cosim.errors import ResultFileError  # noqa: E402
from cosim.results import Result  # noqa: E402

Bounds = Mapping[str, tuple[float, float]]
MARKER_MAX = 60  # mark samples only on runs this short; longer ones read better as lines
DRAWN_DIAGNOSTICS = ("V", "descent_margin", "solve_time", "online_latency", "background_time", "background_budget",
                     "fallback", "deadline_met")


class PlotWarning(UserWarning):
    """Part of a result cannot be drawn (e.g. a diagnostic of text) and is left out of the figure."""


def plot_closed_loop(result: Result, path: str | Path, *, outputs: Sequence[str] | None = None,
                     bounds: Bounds | None = None, stage_cost: np.ndarray | None = None,
                     cost_label: str = "stage cost", time_unit: str = "", title: str = "",
                     units: Mapping[str, str] | None = None, source: str = "") -> Path:
    """Write the standard closed-loop figure set of `result` to `path` (PNG) and return the path.

    `stage_cost` (length K) is the economic stage cost on the plant data, e.g. Lec(x_k, u_k) - Lss, shown
    with its running sum; `time_unit` labels the time axis; `units` (name -> unit, as the FMU declares them)
    label each curve, and a panel's axis when its curves share one. `source` names the result's file in
    errors and warnings (default: the manifest's "source", as a result read from a CSV has).
    """
    source = source or _source(result)
    check_plottable(result, source)
    outputs = list(outputs or result.output_names[:6])
    bounds = dict(bounds or {})
    units = dict(units or {})
    inputs = list(result.input_names[:8])
    diag = drawable_diagnostics(result, source)
    panels = ["outputs"] + (["estimates"] if any(k.startswith("xhat:") for k in diag) else []) + ["inputs"]
    panels += ["cost"] if stage_cost is not None else []
    panels += (["lyapunov"] if "V" in diag else [])
    panels += ["time"] if "solve_time" in diag or "online_latency" in diag else []  # a simulate CSV has none
    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 2.3 * len(panels) + 0.6), sharex=True,
                             squeeze=False)
    axes = axes[:, 0]
    marker = "." if result.n_steps <= MARKER_MAX else None
    t, tk = result.time, result.time[:-1]
    for ax, panel in zip(axes, panels):
        twin = None
        if panel == "outputs":
            for name in outputs:
                line, = ax.plot(t, result.output(name), marker=marker, label=_labelled(name, units))
                _bounds(ax, bounds.get(name), line.get_color(), f"{name} bounds")
            ax.set_ylabel(_axis_label("outputs", outputs, units))
        elif panel == "estimates":
            _estimates(ax, result, diag, units, marker)
        elif panel == "inputs":
            for name in inputs:
                line, = _hold(ax, t, result.input(name), label=_labelled(name, units))
                _bounds(ax, bounds.get(name), line.get_color(), f"{name} bounds")
            ax.set_ylabel(_axis_label("inputs (ZOH)", inputs, units))
        elif panel == "cost":
            _hold(ax, t, stage_cost, label=cost_label)
            ax.set_ylabel(cost_label)
            twin = ax.twinx()
            twin.plot(tk, np.cumsum(stage_cost), color="C3", marker=marker, label="accumulated")
            twin.set_ylabel("accumulated", color="C3")
        elif panel == "lyapunov":
            ax.semilogy(tk, np.maximum(diag["V"], 1e-12), marker=marker, label="V_k")
            ax.set_ylabel("V_k")
            if "descent_margin" in diag:
                twin = ax.twinx()
                twin.plot(tk, diag["descent_margin"], color="C2", marker="x", ls=":", label="descent margin")
                twin.axhline(0.0, color="C2", lw=0.6)
                twin.set_ylabel("descent margin (<= 0)", color="C2")
        elif panel == "time":
            _solve_times(ax, tk, diag)
        _legend(ax, twin)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel(f"time [{time_unit}]" if time_unit else "time")
    return _save(fig, path, title)


def plot_comparison(results: Mapping[str, Result], path: str | Path, *, variables: Sequence[str],
                    bounds: Bounds | None = None, kpis: Mapping[str, np.ndarray] | None = None,
                    time_unit: str = "", title: str = "") -> Path:
    """Outputs or inputs (`variables`, one panel each) of several cases over time, in one PNG.

    Inputs are drawn as held (ZOH); `kpis` adds a bar panel of each case's summed KPI.
    """
    bounds = dict(bounds or {})
    n = len(variables) + (1 if kpis else 0)
    fig, axes = plt.subplots(n, 1, figsize=(9, 2.4 * n + 0.6), squeeze=False)
    axes = axes[:, 0]
    for ax, name in zip(axes, variables):
        for label, res in results.items():
            marker = "." if res.n_steps <= MARKER_MAX else None
            if name in res.output_names:
                ax.plot(res.time, res.output(name), marker=marker, label=label)
            else:
                _hold(ax, res.time, res.input(name), label=label)
        _bounds(ax, bounds.get(name), "0.4", "bounds")
        ax.set_ylabel(name)
        _legend(ax)
        ax.grid(alpha=0.3)
    axes[len(variables) - 1].set_xlabel(f"time [{time_unit}]" if time_unit else "time")
    if kpis:
        ax = axes[-1]
        labels = list(kpis)
        ax.barh(labels, [float(np.sum(kpis[k])) for k in labels], color="C0")
        ax.set_xlabel("accumulated cost")
        ax.invert_yaxis()
        ax.grid(alpha=0.3, axis="x")
    return _save(fig, path, title)


def _source(result: Result) -> str:
    manifest = result.manifest if isinstance(result.manifest, dict) else {}
    return str(manifest.get("source") or "the result")


def check_plottable(result: Result, source: str) -> None:
    """ResultFileError naming `source` unless time (at least one instant), outputs and inputs are numbers in arrays
    of the shapes a Result has: K + 1 instants, K + 1 output rows, K input rows."""
    time = np.asarray(result.time)
    problem = _not_numbers(time, "time") or (time.ndim != 1 or len(time) == 0) and \
        f"time has shape {time.shape}, not (K + 1,) with K + 1 >= 1 instants"
    for what, array, names, rows in (("outputs", result.outputs, result.output_names, len(time)),
                                     ("inputs", result.inputs, result.input_names, len(time) - 1)):
        array = np.asarray(array)
        problem = problem or _not_numbers(array, what, names) or array.shape != (rows, len(names)) and \
            f"{what} have shape {array.shape}, not ({rows}, {len(names)}) for {len(time)} instants"
    if problem:
        raise ResultFileError(f"{source}: {problem}; nothing to draw")


def _not_numbers(array: np.ndarray, what: str, names: Sequence[str] = ()) -> str:
    """'' if `array` holds numbers (or bools), else what it holds, naming `what` (and its columns)."""
    if np.issubdtype(array.dtype, np.number) or array.dtype == bool:
        return ""
    columns = f" ({', '.join(names[:4])}{', ...' if len(names) > 4 else ''})" if names else ""
    kind = "text" if array.dtype.kind in "US" else f"of type {array.dtype}"
    return f"{what}{columns}: {kind}, not numbers"


def figure_options(manifest: object, source: str) -> tuple[dict[str, str], dict[str, tuple[float, float]], str]:
    """The units ({name: unit}), bounds ({name: (lo, hi)}) and title (its "scenario") a run's manifest gives
    its figure. A manifest that is no JSON object is a ResultFileError naming `source`; a units or bounds entry
    of the wrong shape is left out with a PlotWarning naming it."""
    if not isinstance(manifest, dict):
        raise ResultFileError(f"{source}: its manifest is a JSON {type(manifest).__name__}, not an object")
    units = {n: u for n, u in _entries(manifest, "units", source) if isinstance(u, str) or _skip(source, "units", n, u)}
    bounds = {}
    for name, pair in _entries(manifest, "bounds", source):
        if isinstance(pair, list) and len(pair) == 2 and all(_is_number(b) for b in pair):
            bounds[name] = (float(pair[0]), float(pair[1]))
        else:
            _skip(source, "bounds", name, pair)
    return units, bounds, str(manifest.get("scenario", ""))


def _entries(manifest: dict, key: str, source: str) -> list[tuple[str, object]]:
    value = manifest.get(key) or {}
    if isinstance(value, dict):
        return list(value.items())
    warnings.warn(f"{source}: manifest {key!r} is a JSON {type(value).__name__}, not an object; not used",
                  PlotWarning, stacklevel=3)
    return []


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _skip(source: str, key: str, name: str, value: object) -> bool:
    what = "[lo, hi], two numbers" if key == "bounds" else "a string"
    warnings.warn(f"{source}: manifest {key} of {name!r} is {value!r}, not {what}; not used", PlotWarning,
                  stacklevel=4)
    return False


def drawable_diagnostics(result: Result, source: str) -> dict[str, np.ndarray]:
    """The per-step diagnostics the figure draws, those that can be: numbers, one per step (K); each other one
    is left out with a PlotWarning naming it and `source`."""
    drawable = {}
    for key in [k for k in DRAWN_DIAGNOSTICS if k in result.diagnostics] + [k for k in result.diagnostics
                                                                          if k.startswith("xhat:")]:
        value = np.asarray(result.diagnostics[key])
        problem = _not_numbers(value, "its values") or value.shape != (result.n_steps,) and \
            f"its shape is {value.shape}, not ({result.n_steps},), one value per step"
        if problem:
            warnings.warn(f"{source}: diagnostic {key!r} is not drawn: {problem}", PlotWarning, stacklevel=3)
        else:
            drawable[key] = value
    return drawable


def _labelled(name: str, units: Mapping[str, str]) -> str:
    """'name [unit]', or the name alone when it has no unit."""
    return f"{name} [{units[name]}]" if units.get(name) else name


def _axis_label(what: str, names: Sequence[str], units: Mapping[str, str]) -> str:
    """The panel's label, with the unit its curves share, if they do."""
    shared = {units.get(n, "") for n in names}
    return f"{what} [{shared.pop()}]" if len(shared) == 1 and "" not in shared else what


def _hold(ax: plt.Axes, t: np.ndarray, u: np.ndarray, **style) -> list:
    """Draw u_k held on [t_k, t_k+1) for every k, the last interval included (nothing for a run of no steps)."""
    held = np.append(u, u[-1:])
    return ax.step(t[:len(held)], held, where="post", **style)


def _bounds(ax: plt.Axes, bound: tuple[float, float] | None, color: str, label: str) -> None:
    """Dashed lines at the finite entries of (lo, hi), labelled once."""
    for value in [b for b in (bound or ()) if np.isfinite(b)]:
        ax.axhline(value, color=color, ls="--", lw=0.8, label=label)
        label = "_nolegend_"


def _estimates(ax: plt.Axes, result: Result, diag: Mapping[str, np.ndarray], units: Mapping[str, str],
               marker: str | None) -> None:
    """Each estimate xhat:NAME at t_k against the true NAME (where the plant outputs it) and, for a sensor with
    measurement noise v:NAME, the measurement the controller read (true value + v_k)."""
    t, tk = result.time, result.time[:-1]
    for key in (k for k in diag if k.startswith("xhat:")):
        name = key[5:]
        line, = ax.plot(tk, diag[key], ls="--", marker=marker, label=f"{_labelled(name, units)} estimate")
        if name in result.output_names:
            ax.plot(t, result.output(name), color=line.get_color(), lw=0.8, alpha=0.6, label=f"{name} true")
            if f"v:{name}" in result.disturbance_names:
                v = result.disturbances[:, result.disturbance_names.index(f"v:{name}")]
                ax.plot(tk, result.output(name)[:-1] + v, "x", color=line.get_color(), ms=4, label=f"{name} measured")
    ax.set_ylabel("estimates")


def _solve_times(ax: plt.Axes, tk: np.ndarray, diag: Mapping[str, np.ndarray]) -> None:
    """Bars of the time per step: the solver's (or the online call's), and the background call's beside it when
    the controller has one, with its budget; fallback inputs and missed deadlines marked (cosim.timing)."""
    width = 0.8 * (tk[1] - tk[0] if len(tk) > 1 else 1.0)
    bars = [(key, label) for key, label in (("solve_time", "solve time"), ("online_latency", "online latency"),
                                            ("background_time", "background time")) if key in diag]
    if "background_time" not in diag:
        bars = bars[:1]  # a plain controller: its solve is its latency
    for i, (key, label) in enumerate(bars):
        ax.bar(tk + (i - (len(bars) - 1) / 2) * width / len(bars), np.asarray(diag[key], dtype=float),
               width=width / len(bars), label=label)
    top = np.nanmax([np.asarray(diag[k], dtype=float) for k, _ in bars], axis=0) if bars else np.zeros(len(tk))
    for key, marker, label in (("fallback", "rv", "fallback input"), ("deadline_met", "kx", "deadline missed")):
        flag = np.asarray(diag.get(key, np.zeros(len(tk), dtype=bool)), dtype=bool)
        flag = ~flag if key == "deadline_met" else flag
        if flag.any():
            ax.plot(tk[flag], top[flag], marker, label=label)
    budget = np.asarray(diag.get("background_budget", []), dtype=float)
    if np.isfinite(budget).any():  # the wall seconds each background call had (advanced-step timing)
        ax.plot(tk, budget, "k_", markersize=12, label="background budget")
    if "background_time" in diag:  # milliseconds online beside seconds in the background
        ax.set_yscale("log")
    ax.set_ylabel("time [s]")


def _legend(ax: plt.Axes, twin: plt.Axes | None = None) -> None:
    """One legend for an axis and its twin, if anything is labelled, in a row above the axis."""
    handles, labels = ax.get_legend_handles_labels()
    if twin is not None:
        more = twin.get_legend_handles_labels()
        handles, labels = handles + more[0], labels + more[1]
    if handles:  # above the panel, where it covers no data
        (twin or ax).legend(handles, labels, loc="lower left", bbox_to_anchor=(0.0, 1.0), fontsize=8,
                            ncol=min(6, len(handles)), frameon=False, borderaxespad=0.2)


def _save(fig: plt.Figure, path: str | Path, title: str) -> Path:
    """Title, tight layout, write PNG at 120 dpi, close; return the path."""
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
