"""HTML reports: rendered from results (plain data and saved tables), never from live objects.

:func:`write_report` reads ``results.json`` content and the tables written beside it
(``design.csv``, ``timeseries.csv``, ``frequency.csv``) and writes one self-contained
``report.html`` (figures embedded) plus ``figures/*.png``.  Because it needs only those
files, ``doeflow report RUN_ID`` rebuilds a report from MLflow artifacts alone.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Mapping

import pandas as pd

from doeflow.reports import figures as _figures
from doeflow.results import StudyResults

__all__ = ["write_report", "render_report"]

_TEMPLATES = Path(__file__).parent / "templates"


def _fmt(value: Any, digits: int = 4) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (int, float)):
        v = float(value)
        if not math.isfinite(v):
            return "–"
        if v != 0 and (abs(v) >= 1e5 or abs(v) < 1e-3):
            return f"{v:.{digits - 1}e}"
        return f"{v:.{digits}g}"
    return str(value)


def _pct(value: Any) -> str:
    if value is None or not isinstance(value, (int, float)) or not math.isfinite(value):
        return "–"
    return f"{value:+.2f} %"


def _read(folder: Path, name: str) -> pd.DataFrame | None:
    path = folder / name
    return pd.read_csv(path) if path.exists() else None


def render_report(record: StudyResults | Mapping[str, Any], folder: Path) -> tuple[str, list[_figures.Figure]]:
    """The HTML text and the figures, from the results record and the tables in ``folder``.

    ``record`` is a :class:`~doeflow.results.StudyResults` (or the content of a
    ``results.json``, read into one); the template and figures read its plain-data view.
    """
    from jinja2 import Environment, FileSystemLoader, select_autoescape

    if not isinstance(record, StudyResults):
        record = StudyResults.from_dict(record)
    results = record.to_dict()

    figs: list[_figures.Figure] = []
    timeseries = _read(folder, "timeseries.csv")
    frequency = _read(folder, "frequency.csv")
    doe_table = _read(folder, "design.csv")
    if timeseries is not None:
        start = float((results.get("simulator", {}).get("road") or {}).get("start", 0.0) or 0.0)
        window = (max(0.0, start - 0.2), start + 2.0) if start else None
        figs.append(_figures.time_histories(timeseries, window))
    if frequency is not None:
        figs.append(_figures.frequency_responses(frequency))
    for fig in (
        _figures.parity(results.get("surrogates", {})),
        _figures.pareto(results.get("alpha_sweep") or [], results.get("alpha_sweep_summary") or {}, results.get("designs", {})),
        _figures.refinement(results.get("designs", {})),
    ):
        if fig is not None:
            figs.append(fig)
    env = Environment(loader=FileSystemLoader(_TEMPLATES), autoescape=select_autoescape(["html"]))
    env.filters["fmt"] = _fmt
    env.filters["pct"] = _pct
    factor_names = list(results.get("factors", {}))
    responses = list(results.get("responses", []))
    html = env.get_template("report.html").render(
        r=results,
        figures={f.name: f for f in figs},
        factor_names=factor_names,
        responses=responses,
        doe_rows=[] if doe_table is None else doe_table.to_dict("records"),
        doe_columns=[] if doe_table is None else list(doe_table.columns),
        css=(_TEMPLATES / "report.css").read_text(encoding="utf-8"),
    )
    return html, figs


def write_report(results: StudyResults | Mapping[str, Any], folder: str | Path) -> Path:
    """Write ``report.html`` and ``figures/`` into ``folder``; returns the report path."""
    folder = Path(folder)
    html, figs = render_report(results, folder)
    for fig in figs:
        fig.save(folder / "figures")
    path = folder / "report.html"
    tmp = folder / f".report.html.tmp{os.getpid()}"
    tmp.write_text(html, encoding="utf-8")
    os.replace(tmp, path)  # never a partial report
    return path
