"""Report figures (matplotlib, Agg): drawn from results and saved tables only."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

from doeflow.results import adaptive_steps, initial_runs

__all__ = ["Figure", "time_histories", "frequency_responses", "frequency_family", "contours", "parity", "pareto",
           "refinement", "adaptive_history", "route_costs", "design_styles", "PALETTE"]

#: Okabe & Ito's colour-blind-safe palette (black first, for the baseline).
PALETTE = ("#000000", "#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442")
_DASHES = ("-", "--", "-.", ":")

_LABELS = {
    "zs": "sprung displacement zs [m]",
    "zs_acc": "sprung acceleration [m/s^2]",
    "zs_acc_wk": "Wk-weighted sprung acc. [m/s^2]",
    "z2_acc_wk": "Wk-weighted body acc. [m/s^2]",
    "tire_deflection": "tyre deflection zu - zr [m]",
    "suspension_deflection": "suspension deflection zs - zu [m]",
    "z2": "body displacement z2 [m]",
    "roll": "roll angle [rad]",
}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    # Values below 0.01 (metres, seconds) get a x1e-3 multiplier, not long tick labels that run into each other.
    plt.rcParams.update({"figure.dpi": 110, "font.size": 9, "axes.grid": True, "grid.alpha": 0.3,
                         "axes.formatter.limits": (-2, 5)})
    return plt


class Figure:
    """A rendered figure: PNG bytes, also written to ``figures/<name>.png``."""

    def __init__(self, name: str, title: str, png: bytes) -> None:
        self.name, self.title, self.png = name, title, png

    @property
    def data_uri(self) -> str:
        import base64

        return "data:image/png;base64," + base64.b64encode(self.png).decode()

    def save(self, folder: Path) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{self.name}.png"
        path.write_bytes(self.png)
        return path


def _render(fig, name: str, title: str) -> Figure:
    plt = _pyplot()
    fig.tight_layout()
    # tight_layout leaves a placeholder layout engine, for which savefig lays the figure out
    # once more without drawing it: a sixth of a figure's time, for the same pixels.
    fig.set_layout_engine(None)
    fig.canvas.draw()
    png = _png(np.asarray(fig.canvas.buffer_rgba()), fig.dpi)
    plt.close(fig)
    return Figure(name, title, png)


def _png(rgba: np.ndarray, dpi: float) -> bytes:
    """An opaque figure's pixels as a 256-colour PNG.

    The report embeds every figure, so its size is theirs: lines, text and their
    anti-aliasing on a white ground need far fewer than 256 colours to look the same
    (no pixel moves by more than a fifth of the 0-255 scale, on average by about 1), in
    half the bytes of the full-colour file or less (the flagship's figures: a third), and
    faster to encode.
    """
    from PIL import Image

    image = Image.fromarray(np.ascontiguousarray(rgba[..., :3]))
    buffer = io.BytesIO()
    image.quantize(256, method=Image.Quantize.FASTOCTREE).save(buffer, format="png", dpi=(dpi, dpi))
    return buffer.getvalue()


def design_styles(names) -> dict[str, dict[str, Any]]:
    """A colour and line style per design, in the given order: no two designs share both.

    Colours come from :data:`PALETTE` (colour-blind safe); after eight designs the dash
    pattern changes, so a design stays distinguishable in grey-scale print too.
    """
    styles = {}
    for i, name in enumerate(dict.fromkeys(names)):
        styles[name] = {"color": PALETTE[i % len(PALETTE)], "ls": _DASHES[(i // len(PALETTE)) % len(_DASHES)],
                        "lw": 1.7 if i == 0 else 1.3}
    return styles


def _gain_unit(unit: str | None) -> str:
    """The unit of an output per metre of road input."""
    if not unit:
        return ""
    return "1/s^2" if unit in ("m/s^2", "m/s²") else f"{unit}/m"


def with_unit(name: str, units: Mapping[str, str] | None) -> str:
    """An axis label: ``name [unit]``, or the name alone where ``units`` has none for it."""
    unit = (units or {}).get(name)
    return f"{name} [{unit}]" if unit else name


def _minor_ticks_2_5(ax) -> None:
    """Minor ticks of a log-log plot at 2 and 5 of each decade (not 2..9): as readable, and a
    third of the tick artists, which are most of such a figure's drawing time."""
    from matplotlib.ticker import LogLocator

    ax.xaxis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))
    ax.yaxis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))


def _ordered(table: pd.DataFrame, order) -> list[str]:
    present = list(dict.fromkeys(table["design"]))
    return [n for n in order if n in present] + [n for n in present if n not in order]


def time_histories(table: pd.DataFrame, window: tuple[float, float] | None = None, order=(),
                   units: Mapping[str, str] | None = None) -> Figure:
    """Each traced output against time, one panel per output; ``units`` by metric name
    label an output without a built-in label by its RMS metric's unit (an FMU's ``body.zs``)."""
    from doeflow.simulators.fmu_backend import metric_base

    plt = _pyplot()
    units = units or {}
    outputs = [c for c in table.columns if c not in ("design", "time")]
    fig, axes = plt.subplots(len(outputs), 1, figsize=(8, 2.3 * len(outputs)), sharex=True, squeeze=False)
    names = _ordered(table, order)
    styles = design_styles(names)
    for ax, out in zip(axes[:, 0], outputs):
        for design in names:
            part = table[table["design"] == design]
            if window:
                part = part[(part["time"] >= window[0]) & (part["time"] <= window[1])]
            ax.plot(part["time"], part[out], label=design, **styles[design])
        unit = units.get(f"rms_{metric_base(out)}")
        ax.set_ylabel(_LABELS.get(out) or (f"{out} [{unit}]" if unit else out))
    axes[-1, 0].set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=7, ncol=3, loc="upper right")
    return _render(fig, "time_histories", "Time histories of the compared designs")


def frequency_responses(table: pd.DataFrame, order=(), units: Mapping[str, str] | None = None) -> Figure:
    plt = _pyplot()
    units = units or {}
    gains = [c for c in table.columns if c.endswith("_gain")]
    fig, axes = plt.subplots(1, len(gains), figsize=(4.0 * len(gains), 3.2), squeeze=False)
    names = _ordered(table, order)
    styles = design_styles(names)
    for ax, gain in zip(axes[0], gains):
        for design in names:
            part = table[table["design"] == design]
            ax.loglog(part["frequency_hz"], part[gain], label=design, **styles[design])
        _minor_ticks_2_5(ax)
        out = gain[: -len("_gain")]
        unit = _gain_unit(units.get(f"rms_{out}") or units.get(out))
        ax.set_ylabel(f"|{out} / road| [{unit}]" if unit else f"|{out} / road|")
        ax.set_xlabel("frequency [Hz]")
    axes[0, 0].legend(fontsize=7)
    return _render(fig, "frequency_responses", "Frequency responses from the road displacement to each output "
                   "(gain against frequency)")


def frequency_family(table: pd.DataFrame, units: Mapping[str, str] | None = None) -> Figure | None:
    """Gains with one factor stepped over its range (a colour scale from low to high)."""
    if table is None or not len(table):
        return None
    plt = _pyplot()
    units = units or {}
    factor = str(table["factor"].iloc[0])
    gains = [c for c in table.columns if c.endswith("_gain")]
    values = sorted(table["value"].unique())
    cmap = plt.get_cmap("cividis")  # perceptually uniform and colour-blind safe
    fig, axes = plt.subplots(1, len(gains), figsize=(4.0 * len(gains), 3.2), squeeze=False)
    unit = units.get(factor, "")
    for ax, gain in zip(axes[0], gains):
        for i, value in enumerate(values):
            part = table[table["value"] == value]
            ax.loglog(part["frequency_hz"], part[gain], color=cmap(i / max(len(values) - 1, 1)), lw=1.2,
                      label=f"{factor} = {value:.4g}" + (f" {unit}" if unit else ""))
        _minor_ticks_2_5(ax)
        out = gain[: -len("_gain")]
        gunit = _gain_unit(units.get(f"rms_{out}") or units.get(out))
        ax.set_ylabel(f"|{out} / road| [{gunit}]" if gunit else f"|{out} / road|")
        ax.set_xlabel("frequency [Hz]")
    axes[0, 0].legend(fontsize=7)
    return _render(fig, "frequency_family", f"Frequency responses over the range of {factor}"
                   + (f" [{unit}]" if unit else "") + " (other parameters held)")


def contours(grids: Mapping[str, Mapping[str, Any]], units: Mapping[str, str] | None = None) -> Figure | None:
    """Each objective's surrogate over its two most influential factors, with the DOE
    points, the optimum and the constraint boundaries (infeasible side hatched)."""
    if not grids:
        return None
    plt = _pyplot()
    from matplotlib.ticker import MaxNLocator

    fig, axes = plt.subplots(1, len(grids), figsize=(5.0 * len(grids), 4.2), squeeze=False)
    hatched = False  # the caption explains the hatching only where there is some
    for ax, (objective, g) in zip(axes[0], grids.items()):
        if g.get("y") is None:  # one factor: a curve
            hatched |= _curve(ax, objective, g, units)
            continue
        xs, ys, z = np.asarray(g["x_values"]), np.asarray(g["y_values"]), np.asarray(g["z"])
        filled = ax.contourf(xs, ys, z, levels=14, cmap="cividis")
        fig.colorbar(filled, ax=ax, label=with_unit(g["response"], units) + " (surrogate)")
        for k, c in enumerate(g.get("constraints") or []):
            cz = np.asarray(c["z"])
            for side, bound in (("lower", c.get("lower")), ("upper", c.get("upper"))):
                if bound is None or not (np.nanmin(cz) < bound < np.nanmax(cz)):
                    continue
                ax.contour(xs, ys, cz, levels=[bound], colors=[PALETTE[(2 + k) % len(PALETTE)]], linewidths=1.6)
                bad = cz < bound if side == "lower" else cz > bound
                ax.contourf(xs, ys, bad.astype(float), levels=[0.5, 1.5], colors="none", hatches=["///"])
                hatched = True
                ax.plot([], [], color=PALETTE[(2 + k) % len(PALETTE)],
                        label=f"{c['response']} {'>=' if side == 'lower' else '<='} {bound:.4g}")
        # Not clipped: DOE runs and optima often lie on the box's bounds, the plot's edges.
        ax.scatter(g["doe"]["x"], g["doe"]["y"], s=14, c="white", edgecolors="black", lw=0.7, label="DOE runs",
                   zorder=3, clip_on=False)
        if g.get("holdout"):
            ax.scatter(g["holdout"]["x"], g["holdout"]["y"], s=14, marker="^", c="#56B4E9", edgecolors="black",
                       lw=0.5, label="hold-out runs", zorder=3, clip_on=False)
        ax.plot(g["optimum"]["x"], g["optimum"]["y"], "*", ms=15, color="#D55E00", mec="black", label="optimum",
                zorder=4, clip_on=False)
        ax.set_xlabel(with_unit(g["x"], units))
        ax.set_ylabel(with_unit(g["y"], units))
        # At most seven ticks: the colour bar leaves the panel narrow, and five-digit factors
        # (a tyre stiffness in N/m) at matplotlib's default spacing run into each other.
        ax.xaxis.set_major_locator(MaxNLocator(nbins=6, steps=[1, 2, 2.5, 5, 10]))
        ax.set_title(f"{objective} ({g['sense']}, {g['surrogate']})", fontsize=9)
        # The legend in the corner opposite the optimum, which it would otherwise hide.
        across = [(value - values[0]) / ((values[-1] - values[0]) or 1.0)
                  for value, values in ((g["optimum"]["x"], xs), (g["optimum"]["y"], ys))]
        corner = ("lower " if across[1] > 0.5 else "upper ") + ("left" if across[0] > 0.5 else "right")
        ax.legend(fontsize=6, loc=corner, framealpha=0.85)
    what = ("Surrogates of the objectives along the factor, beside the runs' simulated values"
            if all(g.get("y") is None for g in grids.values()) else
            "Response surfaces of the objectives over their two most influential factors, other factors at the optimum")
    return _render(fig, "contours", what + (" (hatched: a constraint is violated on the surrogate)" if hatched else ""))


def _curve(ax, objective: str, g: Mapping[str, Any], units) -> bool:
    """One objective's surrogate along a study's only factor; whether a constraint was hatched."""
    xs, z = np.asarray(g["x_values"]), np.asarray(g["z"])
    ax.plot(xs, z, color=PALETTE[1], lw=1.6, label=f"{g['surrogate']} surrogate")
    ax.scatter(g["doe"]["x"], g["doe"]["y"], s=16, c="white", edgecolors="black", lw=0.7, label="DOE runs", zorder=3)
    if g.get("holdout"):
        ax.scatter(g["holdout"]["x"], g["holdout"]["y"], s=16, marker="^", c="#56B4E9", edgecolors="black", lw=0.5,
                   label="hold-out runs", zorder=3)
    bad = np.zeros(len(xs), dtype=bool)
    for c in g.get("constraints") or []:
        cz = np.asarray(c["z"])
        bad |= (cz < c["lower"]) if c.get("lower") is not None else False
        bad |= (cz > c["upper"]) if c.get("upper") is not None else False
    if bad.any():
        ax.fill_between(xs, 0, 1, where=bad, transform=ax.get_xaxis_transform(), facecolor="none", hatch="///",
                        edgecolor="0.55", linewidth=0.0, label="a constraint violated")
    ax.plot(g["optimum"]["x"], g["optimum"]["y"], "*", ms=15, color="#D55E00", mec="black", label="optimum", zorder=4)
    ax.set_xlabel(with_unit(g["x"], units))
    ax.set_ylabel(with_unit(g["response"], units))
    ax.set_title(f"{objective} ({g['sense']}, {g['surrogate']})", fontsize=9)
    ax.legend(fontsize=6, framealpha=0.85)
    return bool(bad.any())


def parity(surrogates: Mapping[str, Mapping[str, Any]], units: Mapping[str, str] | None = None) -> Figure | None:
    plt = _pyplot()
    units = units or {}
    responses = list(surrogates)
    kinds = sorted({k for r in responses for k in surrogates[r]})
    if not responses:
        return None
    fig, axes = plt.subplots(len(responses), len(kinds), figsize=(3.4 * len(kinds), 3.0 * len(responses)), squeeze=False)
    for i, r in enumerate(responses):
        for j, kind in enumerate(kinds):
            ax = axes[i, j]
            d = surrogates[r].get(kind) or {}
            values = []
            # Fitted values show R^2 (an interpolating GP's lie on the line by construction);
            # leave-one-out predictions show Q^2, the error at a run the fit did not see.
            for key, marker, label, colour in (("fitted", "o", "DOE (fitted)", "#0072B2"),
                                               ("leave_one_out", "x", "DOE (leave-one-out)", "#009E73"),
                                               ("holdout", "^", "hold-out", "#D55E00")):
                data = d.get(key)
                if data:
                    ax.scatter(data["simulated"], data["predicted"], s=14, marker=marker, label=label, alpha=0.8,
                               color=colour)
                    values += list(data["simulated"]) + list(data["predicted"])
            if values:
                lo, hi = min(values), max(values)
                ax.plot([lo, hi], [lo, hi], color="0.4", lw=0.8)
            ax.set_title(f"{r} - {kind}", fontsize=8)
            unit = f" [{units[r]}]" if units.get(r) else ""
            ax.set_xlabel(f"simulated{unit}")
            ax.set_ylabel(f"predicted{unit}")
    axes[0, 0].legend(fontsize=7)
    return _render(fig, "parity", "Surrogates: predicted against simulated")


def _spread_labels(ax, points: list[tuple[float, float, str]], min_pixels: float = 14.0) -> None:
    """Annotate points, leaving out a label that would land on one already drawn."""
    ax.get_xlim(), ax.get_ylim()  # the transforms below need the final axis limits (autoscaled now)
    placed: list[np.ndarray] = []
    for x, y, text in points:
        where = ax.transData.transform((x, y))
        if any(np.hypot(*(where - p)) < min_pixels for p in placed):
            continue
        placed.append(where)
        ax.annotate(text, (x, y), fontsize=6, xytext=(4, 4), textcoords="offset points")


#: The front is enlarged in a panel of its own when it spans less than this share of the
#: plotted range along either objective (a base design far from every optimum).
PARETO_ZOOM_BELOW = 0.3


def _front_box(points: np.ndarray, everything: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The padded box of ``points`` when it is small beside that of ``everything``, else None."""
    low, high = points.min(axis=0), points.max(axis=0)
    span, full = high - low, everything.max(axis=0) - everything.min(axis=0)
    if not np.all(full > 0) or np.all(span >= PARETO_ZOOM_BELOW * full):
        return None
    pad = 0.08 * np.maximum(span, 0.02 * full)  # a front flat along one objective still gets a height
    return low - pad, high + pad


def pareto(sweep: list[Mapping[str, Any]], summary: Mapping[str, Any], designs: Mapping[str, Any],
           units: Mapping[str, str] | None = None) -> Figure | None:
    """The alpha sweep (predicted and simulated) and the compared designs on the two
    objectives; where the designs lie far from the front, a second panel enlarges it."""
    if not sweep or not summary:
        return None
    plt = _pyplot()
    a, b = summary["objectives"]
    pred = np.array([[p["predicted"][a], p["predicted"][b]] for p in sweep])
    sim = np.array([[p["metrics"][a], p["metrics"][b]] for p in sweep if p.get("metrics")])
    broken = np.array([[p["metrics"][a], p["metrics"][b]] for p in sweep if p.get("metrics") and p.get("feasible") is False])
    shown = [name for name, entry in designs.items()
             if a in (entry.get("metrics") or {}) and b in (entry.get("metrics") or {}) and not name.startswith("source-")]
    styles = design_styles(shown)
    markers = {"optimal-": "*", "direct-": "P"}
    placed = {name: np.array([designs[name]["metrics"][a], designs[name]["metrics"][b]]) for name in shown}
    front = [pred, sim.reshape(-1, 2)] + [placed[n][None] for n in shown if n.startswith(tuple(markers))]
    box = _front_box(np.vstack(front), np.vstack(front + [placed[n][None] for n in shown]))
    fig, axes = plt.subplots(1, 1 if box is None else 2, figsize=(6.4 if box is None else 11.5, 4.6), squeeze=False)
    for ax in axes[0]:
        ax.plot(pred[:, 0], pred[:, 1], "o--", color="#E69F00", ms=4, lw=0.8, label="alpha sweep (predicted)")
        if len(sim):
            ax.plot(sim[:, 0], sim[:, 1], "s-", color="#009E73", ms=4, lw=0.8, label="alpha sweep (simulated)")
        if len(broken):
            ax.plot(broken[:, 0], broken[:, 1], "x", color="#D55E00", ms=9, mew=1.6, ls="none",
                    label="breaks a bound on the simulator")
        for name in shown:
            marker = next((m for prefix, m in markers.items() if name.startswith(prefix)), "D")
            ax.plot(*placed[name], marker, ms=9 if marker == "*" else 7, color=styles[name]["color"],
                    mec="black", mew=0.5, ls="none", label=name)
        ax.set_xlabel(with_unit(a, units))
        ax.set_ylabel(with_unit(b, units))
    if box is not None:
        zoom = axes[0, 1]
        zoom.set_xlim(box[0][0], box[1][0])
        zoom.set_ylim(box[0][1], box[1][1])
        zoom.set_title("the front, enlarged (the box on the left)", fontsize=8)
        from matplotlib.patches import Rectangle

        axes[0, 0].add_patch(Rectangle(box[0], *(box[1] - box[0]), fill=False, ec="0.3", lw=0.8, ls=":"))
    _spread_labels(axes[0, -1], [(p["metrics"][a], p["metrics"][b], f"α={p['alpha']:.2g}") for p in sweep
                                 if p.get("metrics")])
    axes[0, 0].legend(fontsize=7, loc="best")
    return _render(fig, "pareto", "Trade-off between the two objectives: the alpha sweep and the compared designs")


def refinement(designs: Mapping[str, Any]) -> Figure | None:
    series, tolerances = {}, set()
    for name, entry in designs.items():
        refine = (entry.get("optimizer") or {}).get("refinement") or {}
        if refine.get("iterations"):
            series[name] = [max(s["error"], 1e-12) for s in refine["iterations"]]
            if isinstance(refine.get("tolerance"), (int, float)) and refine["tolerance"] > 0:
                tolerances.add(float(refine["tolerance"]))
    if not series or all(len(v) < 2 for v in series.values()):
        return None
    from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3))
    for name, errors in series.items():
        ax.semilogy(range(len(errors)), np.array(errors) * 100, "o-", label=name)
    for tolerance in sorted(tolerances):  # the study's one tolerance: where refinement stops
        ax.axhline(tolerance * 100, color="0.4", ls="--", lw=1.0, label=f"tolerance {tolerance * 100:g} %")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # iterations are whole numbers
    # Errors span a decade or two: plain numbers read better than powers of ten.
    plain = FuncFormatter(lambda value, _: f"{value:g}")
    ax.yaxis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))
    ax.yaxis.set_major_formatter(plain)
    ax.yaxis.set_minor_formatter(plain)
    ax.set_xlabel("refinement iteration")
    ax.set_ylabel("confirmation error [% of range]")
    ax.legend(fontsize=7)
    return _render(fig, "refinement", "Confirmation error through the refinement")


def route_costs(results: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Per objective with an adaptive history: each route's simulations and best feasible value.

    Every route is charged the simulations it depended on, counted from the study's first
    run: the DOE and its hold-out (simulated before any route starts; the surrogates are
    fitted and checked on them), then

    * ``"adaptive"``: the loop's start (``n_initial``) and one more per infill simulation,
      as ``(simulations, best feasible value)`` steps (``None`` while nothing is feasible);
    * ``"surrogate"``: the refinement's added points and the optimum's confirmation run;
    * ``"direct"``: the surrogate route's count (its first start is the surrogate optimum)
      plus the direct optimisation's own simulations.

    Returns ``{objective: {"response", "adaptive": [(n, value), ...], "surrogate": (n, value)
    | None, "direct": (n, value) | None, "acquisition"}}``.
    """
    adaptive = results.get("adaptive") or {}
    designs = results.get("designs", {})
    n_runs = initial_runs(results)
    out: dict[str, dict[str, Any]] = {}
    for objective, steps in adaptive_steps(results).items():
        info = (adaptive.get("objectives") or {}).get(objective, {})
        metric = info.get("response", objective)
        route: dict[str, Any] = {"response": metric, "acquisition": info.get("acquisition"),
                                 "adaptive": steps, "surrogate": None, "direct": None}
        optimum = designs.get(f"optimal-{objective}") or {}
        surrogate_cost = n_runs
        if optimum.get("metrics") and metric in optimum["metrics"]:
            added = ((optimum.get("optimizer") or {}).get("refinement") or {}).get("points_added", 0)
            surrogate_cost = n_runs + added + 1
            route["surrogate"] = (surrogate_cost, optimum["metrics"][metric])
        direct = designs.get(f"direct-{objective}") or {}
        if direct.get("metrics") and metric in direct["metrics"]:
            n = (direct.get("optimizer") or {}).get("n_simulations") or 0
            route["direct"] = (surrogate_cost + n, direct["metrics"][metric])
        out[objective] = route
    return out


def adaptive_history(results: Mapping[str, Any], units: Mapping[str, str] | None = None) -> Figure | None:
    """Best feasible value against simulations: the adaptive loop beside the other routes
    (the DOE + surrogate optimum + refinement, and the direct optimisation), each at the
    simulations it cost (:func:`route_costs`)."""
    from matplotlib.ticker import FuncFormatter

    routes = route_costs(results)
    if not routes:
        return None
    plt = _pyplot()
    units = units or {}
    fig, axes = plt.subplots(1, len(routes), figsize=(5.0 * len(routes), 3.4), squeeze=False)
    for ax, (objective, route) in zip(axes[0], routes.items()):
        metric = route["response"]
        pairs = [(x, y) for x, y in route["adaptive"] if y is not None]
        if pairs:
            ax.step(*zip(*pairs), where="post", color="#0072B2", lw=1.6, label=f"adaptive ({route['acquisition']})")
        if route["surrogate"]:
            ax.plot(*route["surrogate"], "*", ms=12, color="#D55E00", mec="black",
                    label="DOE + surrogate + refinement")
        if route["direct"]:
            ax.plot(*route["direct"], "P", ms=9, color="#009E73", mec="black", label="direct on the simulator")
        costs = [x for x, _ in pairs] + [point[0] for point in (route["surrogate"], route["direct"]) if point]
        if costs and max(costs) > 20 * max(min(costs), 1):  # a loop of tens beside a direct route of hundreds
            ax.set_xscale("log")
            ax.xaxis.set_major_formatter(FuncFormatter(lambda value, _: f"{value:g}"))
        ax.set_xlabel("simulations (from the study's first run)")
        ax.set_ylabel(f"best feasible {metric}" + (f" [{units[metric]}]" if units.get(metric) else ""))
        ax.set_title(objective if metric == objective else f"{objective} ({metric})", fontsize=9)
        ax.legend(fontsize=7)
    return _render(fig, "adaptive_history", "Best feasible value against the number of simulations: adaptive "
                   "infill beside the surrogate optimum and the direct optimisation, each counting the DOE, "
                   "the hold-out and every simulation it built on (on a log scale where their costs differ "
                   "by more than 20 times)")
