"""DOE analytics figures: main effects, the Pareto chart of standardised effects, residuals.

Drawn from the DOE table (``design.csv``) and the surrogate records of ``results.json``
only, like every report figure.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd
from scipy import stats

from doeflow.reports.figures import Figure, _pyplot, _render, with_unit

__all__ = ["main_effects", "interactions", "effects_pareto", "residuals"]


def _levels(values: pd.Series, n_bins: int = 3) -> pd.Series:
    """The factor's own levels when it has a few (an orthogonal array), else tertiles."""
    distinct = np.unique(values.round(12))
    if len(distinct) <= 7:
        return values.round(12)
    edges = np.quantile(values, np.linspace(0, 1, n_bins + 1))
    centres = 0.5 * (edges[:-1] + edges[1:])
    return pd.Series(centres[np.clip(np.searchsorted(edges, values, side="right") - 1, 0, n_bins - 1)], index=values.index)


def _succeeded(doe: pd.DataFrame) -> pd.DataFrame:
    """The runs without an error (an empty ``error`` column reads back as NaN)."""
    if "error" not in doe:
        return doe
    error = doe["error"]
    return doe[error.isna() | (error.astype(str) == "")]


def _unit_label(name: str, factors: Mapping[str, Any], units: Mapping[str, str] | None) -> str:
    """``name [unit]``: the study's unit for the factor, else the simulator's."""
    return with_unit(name, {name: (factors.get(name) or {}).get("unit") or (units or {}).get(name)})


def _compact_x(ax) -> None:
    """Five-digit factor values (a stiffness in N/m) as 2.4 with a x10^4 at the axis end:
    the narrow panels have no room for 24000 beside 26000."""
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4), useMathText=True)


def main_effects(doe: pd.DataFrame | None, factors: Mapping[str, Any], responses: Sequence[str],
                 units: Mapping[str, str] | None = None) -> Figure | None:
    """Mean response per factor level (Taguchi style), natural units, one row per response."""
    if doe is None or not factors or not responses:
        return None
    ok = _succeeded(doe)
    names = [f for f in factors if f in ok]
    responses = [r for r in responses if r in ok]
    if not names or not responses or len(ok) < 3:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(len(responses), len(names), figsize=(2.3 * len(names), 1.9 * len(responses)),
                             squeeze=False, sharex="col", sharey="row")
    for i, response in enumerate(responses):
        grand = ok[response].mean()
        for j, name in enumerate(names):
            ax = axes[i, j]
            means = ok.groupby(_levels(ok[name]))[response].mean()
            ax.plot(means.index, means.to_numpy(), "o-", color="#0072B2")
            ax.axhline(grand, color="0.5", lw=0.8, ls="--")
            if i == len(responses) - 1:
                ax.set_xlabel(_unit_label(name, factors, units))
                _compact_x(ax)
            if j == 0:
                ax.set_ylabel(_unit_label(response, {}, units), fontsize=7)
    return _render(fig, "main_effects", "Main effects: the mean of each response per factor level over the DOE runs "
                   "(dashed: the grand mean)")


def _plain(value: float) -> str:
    """A level as written in a study: 50000, not 5e+04."""
    return f"{value:.0f}" if abs(value) >= 1000 else f"{value:.4g}"


def interactions(doe: pd.DataFrame | None, factors: Mapping[str, Any], responses: Sequence[str],
                 units: Mapping[str, str] | None = None) -> Figure | None:
    """Interaction plots: the mean response per level of one factor, a line per level of another
    (parallel lines: no interaction), for every pair of factors, one row per response."""
    if doe is None or not factors or not responses:
        return None
    ok = _succeeded(doe)
    names = [f for f in factors if f in ok]
    responses = [r for r in responses if r in ok][:3]
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]][:6]
    if not pairs or not responses or len(ok) < 4:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(len(responses), len(pairs), figsize=(2.4 * len(pairs), 2.0 * len(responses)),
                             squeeze=False, sharex="col", sharey="row")
    colours = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00")
    for i, response in enumerate(responses):
        for j, (a, b) in enumerate(pairs):
            ax = axes[i, j]
            levels_a, levels_b = _levels(ok[a]), _levels(ok[b])
            means = ok.groupby([levels_b, levels_a])[response].mean()
            for k, level in enumerate(sorted(levels_b.unique())):
                line = means.loc[level]
                ax.plot(line.index, line.to_numpy(), "o-", ms=3, lw=1.1, color=colours[k % len(colours)],
                        label=f"{b} = {_plain(level)}")
            if i == len(responses) - 1:
                ax.set_xlabel(_unit_label(a, factors, units), fontsize=7)
                _compact_x(ax)
            if j == 0:
                ax.set_ylabel(_unit_label(response, {}, units), fontsize=7)
            if i == 0:
                ax.legend(fontsize=5, loc="best")
    return _render(fig, "interactions", "Interaction plots: the mean of each response per level of one factor, "
                   "one line per level of another (parallel lines mean no interaction)")


def effects_pareto(surrogates: Mapping[str, Mapping[str, Any]]) -> Figure | None:
    """|t| of every polynomial term per response, largest first, with the 5 % critical value."""
    panels = []
    for response, kinds in surrogates.items():
        entry = kinds.get("quadratic") or {}
        # A term of a response that is constant over the runs has no t (0 / 0: null in the results).
        rows = [r for r in entry.get("coefficients") or []
                if r["term"] != "1" and r["t_value"] is not None and np.isfinite(r["t_value"])]
        dof = entry.get("residual_dof") or 0
        if rows and dof > 0:
            panels.append((response, sorted(rows, key=lambda r: abs(r["t_value"]), reverse=True), dof))
    if not panels:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 0.22 * max(len(p[1]) for p in panels) + 1.2),
                             squeeze=False)
    for ax, (response, rows, dof) in zip(axes[0], panels):
        t = np.array([abs(r["t_value"]) for r in rows])
        critical = stats.t.ppf(0.975, dof)
        colours = ["#D55E00" if v > critical else "#999999" for v in t]
        ax.barh(range(len(t))[::-1], t, color=colours)
        ax.set_yticks(range(len(t))[::-1], [r["term"] for r in rows], fontsize=7)
        ax.axvline(critical, color="k", lw=0.8, ls="--")
        ax.set_xlabel("|t| (standardised effect)")
        ax.set_title(response, fontsize=9)
    return _render(fig, "effects_pareto", "Pareto chart of standardised effects of the polynomial surrogates "
                   "(dashed: t at the 5 % level; orange terms are significant)")


def residuals(surrogates: Mapping[str, Mapping[str, Any]]) -> Figure | None:
    """Residual against prediction and a normal quantile plot, per response (DOE and hold-out)."""
    panels = []
    for response, kinds in surrogates.items():
        entry = kinds.get("quadratic") or next(iter(kinds.values()), {})
        fitted = entry.get("fitted")
        if fitted and len(fitted["simulated"]) >= 3:
            panels.append((response, entry))
    if not panels:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(2, len(panels), figsize=(3.4 * len(panels), 5.2), squeeze=False)
    for j, (response, entry) in enumerate(panels):
        sim, pred = np.array(entry["fitted"]["simulated"]), np.array(entry["fitted"]["predicted"])
        res = sim - pred
        ax = axes[0, j]
        ax.scatter(pred, res, s=12, color="#0072B2", label="DOE")
        hold = entry.get("holdout")
        if hold:
            hp = np.array(hold["predicted"])
            ax.scatter(hp, np.array(hold["simulated"]) - hp, s=14, marker="^", color="#E69F00", label="hold-out")
        ax.axhline(0, color="0.4", lw=0.8)
        ax.set_xlabel(f"predicted {response}")
        ax.set_ylabel("residual")
        ax.legend(fontsize=7)
        ax.set_title(f"{response} ({entry.get('kind', '')})", fontsize=9)
        (osm, osr), (slope, intercept, _) = stats.probplot(res, dist="norm")
        axes[1, j].scatter(osm, osr, s=12, color="#0072B2")
        axes[1, j].plot(osm, slope * np.asarray(osm) + intercept, color="0.4", lw=0.8)
        axes[1, j].set_xlabel("normal quantile")
        axes[1, j].set_ylabel("ordered residual")
    return _render(fig, "residuals", "Residuals of the surrogates: against the prediction (DOE and hold-out) "
                   "and on a normal quantile plot")
