"""Report figures (matplotlib, Agg): drawn from results and saved tables only."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pandas as pd

__all__ = ["Figure", "time_histories", "frequency_responses", "parity", "pareto", "refinement"]

_LABELS = {
    "zs": "sprung displacement zs [m]",
    "zs_acc": "sprung acceleration [m/s^2]",
    "tire_deflection": "tyre deflection zu - zr [m]",
    "suspension_deflection": "suspension deflection zs - zu [m]",
    "z2": "body displacement z2 [m]",
    "roll": "roll angle [rad]",
}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    plt.rcParams.update({"figure.dpi": 110, "font.size": 9, "axes.grid": True, "grid.alpha": 0.3})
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
    buffer = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buffer, format="png")
    plt.close(fig)
    return Figure(name, title, buffer.getvalue())


def _style(design: str) -> dict[str, Any]:
    if design == "base":
        return {"color": "0.2", "lw": 1.6, "ls": "-"}
    if design == "parallel":
        return {"color": "tab:blue", "lw": 1.4, "ls": "-"}
    if design.startswith("optimal-"):
        return {"lw": 1.8, "ls": "-"}
    if design.startswith("direct-"):
        return {"lw": 1.2, "ls": "--"}
    return {"lw": 0.9, "ls": ":"}


def _design_order(names) -> list[str]:
    def key(n: str):
        rank = 0 if n == "base" else 1 if n == "parallel" else 2 if n.startswith("optimal-") else 3 if n.startswith("direct-") else 4
        return (rank, n)

    return sorted(set(names), key=key)


def time_histories(table: pd.DataFrame, window: tuple[float, float] | None = None) -> Figure:
    plt = _pyplot()
    outputs = [c for c in table.columns if c not in ("design", "time")]
    fig, axes = plt.subplots(len(outputs), 1, figsize=(8, 2.3 * len(outputs)), sharex=True, squeeze=False)
    for ax, out in zip(axes[:, 0], outputs):
        for design in _design_order(table["design"]):
            part = table[table["design"] == design]
            if window:
                part = part[(part["time"] >= window[0]) & (part["time"] <= window[1])]
            ax.plot(part["time"], part[out], label=design, **_style(design))
        ax.set_ylabel(_LABELS.get(out, out))
    axes[-1, 0].set_xlabel("time [s]")
    axes[0, 0].legend(fontsize=7, ncol=3, loc="upper right")
    return _render(fig, "time_histories", "Time histories of the compared designs")


def frequency_responses(table: pd.DataFrame) -> Figure:
    plt = _pyplot()
    gains = [c for c in table.columns if c.endswith("_gain")]
    fig, axes = plt.subplots(1, len(gains), figsize=(4.0 * len(gains), 3.2), squeeze=False)
    for ax, gain in zip(axes[0], gains):
        for design in _design_order(table["design"]):
            part = table[table["design"] == design]
            ax.semilogy(part["frequency_hz"], part[gain], label=design, **_style(design))
        out = gain[: -len("_gain")]
        ax.set_title(f"|{out} / road|", fontsize=9)
        ax.set_xlabel("frequency [Hz]")
    axes[0, 0].legend(fontsize=7)
    return _render(fig, "frequency_responses", "Frequency responses from the road")


def parity(surrogates: Mapping[str, Mapping[str, Any]]) -> Figure | None:
    plt = _pyplot()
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
            for key, marker, label in (("fitted", "o", "DOE (fitted)"), ("holdout", "^", "hold-out")):
                data = d.get(key)
                if data:
                    ax.scatter(data["simulated"], data["predicted"], s=14, marker=marker, label=label, alpha=0.8)
                    values += list(data["simulated"]) + list(data["predicted"])
            if values:
                lo, hi = min(values), max(values)
                ax.plot([lo, hi], [lo, hi], color="0.4", lw=0.8)
            ax.set_title(f"{r} - {kind}", fontsize=8)
            ax.set_xlabel("simulated")
            ax.set_ylabel("predicted")
    axes[0, 0].legend(fontsize=7)
    return _render(fig, "parity", "Surrogates: predicted against simulated")


def pareto(sweep: list[Mapping[str, Any]], summary: Mapping[str, Any], designs: Mapping[str, Any]) -> Figure | None:
    if not sweep or not summary:
        return None
    plt = _pyplot()
    a, b = summary["objectives"]
    fig, ax = plt.subplots(figsize=(6, 4.4))
    pred = np.array([[p["predicted"][a], p["predicted"][b]] for p in sweep])
    sim = np.array([[p["metrics"][a], p["metrics"][b]] for p in sweep if p.get("metrics")])
    ax.plot(pred[:, 0], pred[:, 1], "o--", color="tab:orange", ms=4, lw=0.8, label="alpha sweep (predicted)")
    if len(sim):
        ax.plot(sim[:, 0], sim[:, 1], "s-", color="tab:green", ms=4, lw=0.8, label="alpha sweep (simulated)")
    for p in sweep:
        if p.get("metrics"):
            ax.annotate(f"{p['alpha']:.1f}", (p["metrics"][a], p["metrics"][b]), fontsize=6, xytext=(3, 3),
                        textcoords="offset points")
    for name, entry in designs.items():
        metrics = entry.get("metrics") or {}
        if a in metrics and b in metrics and not name.startswith("source-"):
            ax.plot(metrics[a], metrics[b], "*" if name.startswith(("optimal-", "direct-")) else "D", ms=8, label=name)
    ax.set_xlabel(a)
    ax.set_ylabel(b)
    ax.legend(fontsize=7)
    return _render(fig, "pareto", "Trade-off between the two objectives")


def refinement(designs: Mapping[str, Any]) -> Figure | None:
    series = {}
    for name, entry in designs.items():
        steps = ((entry.get("optimizer") or {}).get("refinement") or {}).get("iterations")
        if steps:
            series[name] = [max(s["error"], 1e-12) for s in steps]
    if not series or all(len(v) < 2 for v in series.values()):
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3))
    for name, errors in series.items():
        ax.semilogy(range(len(errors)), np.array(errors) * 100, "o-", label=name)
    ax.set_xlabel("refinement iteration")
    ax.set_ylabel("confirmation error [% of range]")
    ax.legend(fontsize=7)
    return _render(fig, "refinement", "Confirmation error through the refinement")
