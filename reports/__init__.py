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
from typing import Any, Callable, Mapping

import pandas as pd

from doeflow.reports import analytics as _analytics
from doeflow.reports import figures as _figures
from doeflow.reports.parallel import TABLE_NAMES, build_figures
from doeflow.reports.workers import FigureWorkers
from doeflow.results import StudyResults, maximised_responses

__all__ = ["write_report", "render_report", "design_columns"]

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
        if v == 0:
            return "0"
        if abs(v) >= 1e7 or abs(v) < 1e-3:
            return f"{v:.{digits - 1}e}"
        # Fixed point with ``digits`` significant digits (whole numbers stay whole: 18000, not 1.8e+04).
        decimals = max(0, digits - 1 - math.floor(math.log10(abs(v))))
        text = f"{v:.{decimals}f}"
        return text.rstrip("0").rstrip(".") if "." in text else text
    return str(value)


def _pct(value: Any) -> str:
    if value is None or not isinstance(value, (int, float)) or not math.isfinite(value):
        return "–"
    return f"{value:+.2f} %"


def _units(results: Mapping[str, Any]) -> dict[str, str]:
    """Unit by column name: factors (``[factors] unit``, else the simulator's), then metrics."""
    simulator = results.get("simulator", {}) or {}
    units = dict(simulator.get("parameter_units") or {})
    units.update(simulator.get("metric_units") or {})
    for name, factor in (results.get("factors") or {}).items():
        if (factor or {}).get("unit"):
            units[name] = factor["unit"]
    return units


def _read(folder: Path, name: str) -> pd.DataFrame | None:
    path = folder / name
    return pd.read_csv(path) if path.exists() else None


#: The report's figures: name -> builder of ``(results, tables) -> Figure | None``.
FIGURES: dict[str, Callable[[Mapping[str, Any], Mapping[str, pd.DataFrame | None]], Any]] = {
    "time_histories": lambda r, t: None if t["timeseries"] is None else _figures.time_histories(
        t["timeseries"], _window(r), list(r.get("designs", {})), _units(r)),
    "frequency_responses": lambda r, t: None if t["frequency"] is None else _figures.frequency_responses(
        t["frequency"], list(r.get("designs", {})), _units(r)),
    "frequency_family": lambda r, t: _figures.frequency_family(t["frequency_family"], _units(r)),
    "contours": lambda r, t: _figures.contours(r.get("contours") or {}, _units(r)),
    "parity": lambda r, t: _figures.parity(r.get("surrogates", {}), _units(r)),
    "pareto": lambda r, t: _figures.pareto(r.get("alpha_sweep") or [], r.get("alpha_sweep_summary") or {},
                                           r.get("designs", {}), _units(r)),
    "refinement": lambda r, t: _figures.refinement(r.get("designs", {})),
    "adaptive_history": lambda r, t: _figures.adaptive_history(r, _units(r)),
    "main_effects": lambda r, t: _analytics.main_effects(t["design"], r.get("factors", {}), r.get("responses", []),
                                                         _units(r)),
    "interactions": lambda r, t: _analytics.interactions(t["design"], r.get("factors", {}), r.get("responses", []),
                                                         _units(r)),
    "effects_pareto": lambda r, t: _analytics.effects_pareto(r.get("surrogates", {})),
    "residuals": lambda r, t: _analytics.residuals(r.get("surrogates", {})),
}

#: Each figure's drawing time on the flagship study, in seconds (one core): the figure
#: workers take the heaviest first, so the last figure to start is a short one and no core
#: waits long for another at the end.  A figure not listed counts as the lightest.
FIGURE_COST: dict[str, float] = {
    "interactions": 0.50, "main_effects": 0.42, "residuals": 0.41, "frequency_responses": 0.36,
    "frequency_family": 0.36, "parity": 0.32, "effects_pareto": 0.28, "contours": 0.21,
    "time_histories": 0.21, "adaptive_history": 0.15, "pareto": 0.12, "refinement": 0.08,
}

#: What the figures that can be drawn ahead of the report read: ``(results keys, tables)``.
#: A study that has these parts before its results are complete (the DOE table after its
#: simulation, the surrogates' diagnostics after the fit) lets :class:`FigureWorkers` draw
#: those figures while it optimises; the report uses such a figure only when the final
#: results hold the same parts, and draws it again otherwise.
FIGURE_INPUTS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "main_effects": (("factors", "responses", "simulator"), ("design",)),
    "interactions": (("factors", "responses", "simulator"), ("design",)),
    "effects_pareto": (("surrogates",), ()),
    "residuals": (("surrogates",), ()),
    "parity": (("surrogates", "simulator", "factors"), ()),
}


def design_columns(results: Mapping[str, Any]) -> dict[str, Any]:
    """The compared-designs table's parameters: ``columns``, each design's ``cells``, whether
    to show a ``layout`` column (the designs differ in layout), whether a shown cell is a
    parameter its design's model does not read (``unused_shown``) and the responses only
    maximised (``maximised``).

    The columns are the factors, then every other parameter whose cell is not the same in
    every design (the ``k`` of a ``base`` strut in a study of ``series`` struts).  A cell is
    None for a parameter its design's model does not read, or a design without parameters.
    """
    designs = results.get("designs") or {}
    factors = list(results.get("factors") or {})

    def cell(d, name):
        return None if name in (d.get("unused") or ()) else (d.get("params") or {}).get(name)

    others = dict.fromkeys(n for d in designs.values() for n in (d.get("params") or {}) if n not in factors)
    simulated = [d for d in designs.values() if d.get("params")]
    columns = factors + [n for n in others if len({repr(cell(d, n)) for d in simulated}) > 1]
    return {
        "maximised": maximised_responses(results.get("objectives")),
        "columns": columns,
        "cells": {name: [cell(d, c) for c in columns] for name, d in designs.items()},
        "layout": len({d.get("layout") for d in designs.values()}) > 1,
        "unused_shown": any(c in (d.get("unused") or ()) for d in designs.values() for c in columns),
    }


def _window(results: Mapping[str, Any]) -> tuple[float, float] | None:
    start = float((results.get("simulator", {}).get("road") or {}).get("start", 0.0) or 0.0)
    return (max(0.0, start - 0.2), start + 2.0) if start else None


def render_report(record: StudyResults | Mapping[str, Any], folder: Path,
                  problems: list[str] | None = None, workers: int | None = None,
                  pool: FigureWorkers | None = None) -> tuple[str, list[_figures.Figure]]:
    """The HTML text and the figures, from the results record and the tables in ``folder``.

    ``record`` is a :class:`~doeflow.results.StudyResults` (or the content of a
    ``results.json``, read into one); the template and figures read its plain-data view.
    A figure that fails is left out with a visible note (and appended to ``problems``);
    a template that fails gives a plain page with the notes and the figures.  The figures
    are drawn by ``pool``, or ``workers`` processes (see :func:`doeflow.reports.parallel.build_figures`).
    """
    from jinja2 import Environment, FileSystemLoader, select_autoescape

    if not isinstance(record, StudyResults):
        record = StudyResults.from_dict(record)
    results = record.to_dict()
    problems = problems if problems is not None else []

    tables = {name: _read(folder, f"{name}.csv")
              for name in TABLE_NAMES}
    doe_table, infill = tables["design"], tables["adaptive"]
    figs = build_figures(FIGURES, results, tables, problems, workers, pool)
    env = Environment(loader=FileSystemLoader(_TEMPLATES), autoescape=select_autoescape(["html"]))
    env.filters["fmt"] = _fmt
    env.filters["pct"] = _pct
    units = _units(results)
    env.filters["unit"] = lambda name: f"{name} [{units[name]}]" if units.get(name) else name
    factor_names = list(results.get("factors", {}))
    responses = list(results.get("responses", []))
    css = (_TEMPLATES / "report.css").read_text(encoding="utf-8")
    try:
        html = env.get_template("report.html").render(
            r=results,
            figures={f.name: f for f in figs},
            factor_names=factor_names,
            design_table=design_columns(results),
            responses=responses,
            doe_rows=[] if doe_table is None else doe_table.to_dict("records"),
            doe_columns=[] if doe_table is None else list(doe_table.columns),
            infill_rows=[] if infill is None else infill.to_dict("records"),
            infill_columns=[] if infill is None else list(infill.columns),
            css=css,
            report_notes=list(problems),
        )
    except Exception as exc:  # noqa: BLE001 - the study's numbers are in results.json either way
        problems.append(f"report: the full report could not be rendered ({type(exc).__name__}: {exc}); "
                        "a plain page with the figures was written instead")
        html = _plain_page(results, figs, problems, css)
    return html, figs


def _plain_page(results: Mapping[str, Any], figs, problems: list[str], css: str) -> str:
    from html import escape

    name = escape(str(results.get("study", {}).get("name", "study")))
    notes = "".join(f'<div class="note">{escape(p)}</div>' for p in problems)
    figures = "".join(f'<figure><img src="{f.data_uri}" alt="{escape(f.title)}"><figcaption>{escape(f.title)}'
                      "</figcaption></figure>" for f in figs)
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{name} – doeflow report</title>'
            f"<style>{css}</style></head><body><main><h1>{name}</h1>{notes}{figures}"
            "<p>Every number is in results.json beside this report.</p></main></body></html>")


def write_report(results: StudyResults | Mapping[str, Any], folder: str | Path,
                 problems: list[str] | None = None, workers: int | None = None,
                 pool: FigureWorkers | None = None) -> Path:
    """Write ``report.html`` and ``figures/`` into ``folder``; returns the report path.

    What had to be left out is appended to ``problems`` (and shown in the report).
    """
    folder = Path(folder)
    problems = problems if problems is not None else []
    html, figs = render_report(results, folder, problems, workers, pool)
    for fig in figs:
        try:
            fig.save(folder / "figures")
        except Exception as exc:  # noqa: BLE001
            problems.append(f"report: figure {fig.name} could not be saved ({type(exc).__name__}: {exc})")
    path = folder / "report.html"
    tmp = folder / f".report.html.tmp{os.getpid()}"
    tmp.write_text(html, encoding="utf-8")
    os.replace(tmp, path)  # never a partial report
    return path
