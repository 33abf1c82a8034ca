"""Drawing the report's figures on several cores.

A report has a dozen figures of a few tenths of a second each: matplotlib's layout and
rasterisation is pure Python and C on one core.  Where ``fork`` exists, the figures are
drawn by a small pool of forked processes, which inherit the results and tables (nothing
is pickled on the way there) and return only PNG bytes.  Anywhere else, with one core, or
when the pool cannot start or breaks, the figures are drawn here one after another; the
PNGs are the same either way.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import TYPE_CHECKING, Any, Callable, Mapping

from doeflow.runtime import leave_interrupts_to_the_study

if TYPE_CHECKING:
    from doeflow.reports.workers import FigureWorkers

__all__ = ["TABLE_NAMES", "build_figures", "default_workers", "heaviest_first"]

#: The tables a figure may read (``tables[name]``: ``NAME.csv`` beside results.json, or None).
TABLE_NAMES = ("timeseries", "frequency", "design", "holdout", "frequency_family", "adaptive")

#: What forked workers draw from: set just before the pool forks, cleared after.
_JOB: tuple[Mapping[str, Callable], Mapping[str, Any], Mapping[str, Any]] | None = None


def default_workers(n_figures: int) -> int:
    """The cores this process may use, at most one per figure (``DOEFLOW_REPORT_WORKERS`` overrides)."""
    if os.environ.get("DOEFLOW_REPORT_WORKERS"):
        return max(1, int(os.environ["DOEFLOW_REPORT_WORKERS"]))
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, n_figures))


def _draw(builders, name: str, results, tables) -> tuple[str, Any]:
    """``("ok", Figure | None)`` or ``("error", message)``: a figure never aborts a report."""
    try:
        return "ok", builders[name](results, tables)
    except Exception as exc:  # noqa: BLE001
        return "error", f"{type(exc).__name__}: {exc}"


def _draw_inherited(name: str) -> tuple[str, Any]:
    builders, results, tables = _JOB  # type: ignore[misc]  # set by the parent before forking
    return _draw(builders, name, results, tables)


def heaviest_first(names) -> list[str]:
    """``names`` in the order workers should take them (:data:`doeflow.reports.FIGURE_COST`,
    largest first; ties and unlisted figures keep their order, unlisted last)."""
    from doeflow.reports import FIGURE_COST

    return sorted(names, key=lambda name: -FIGURE_COST.get(name, 0.0))


def _draw_registered(name: str, results, tables) -> tuple[str, Any]:
    from doeflow.reports import FIGURES

    return _draw(FIGURES, name, results, tables)


def _draw_in_pool(builders, results, tables, workers: int) -> dict[str, tuple[str, Any]]:
    global _JOB
    _JOB = (builders, results, tables)
    try:
        context = multiprocessing.get_context("fork")
        with ProcessPoolExecutor(max_workers=workers, mp_context=context,
                                 initializer=leave_interrupts_to_the_study) as pool:
            futures = {name: pool.submit(_draw_inherited, name) for name in heaviest_first(builders)}
            return {name: future.result() for name, future in futures.items()}
    finally:
        _JOB = None


def build_figures(builders: Mapping[str, Callable], results: Mapping[str, Any], tables: Mapping[str, Any],
                  problems: list[str], workers: int | None = None, pool: "FigureWorkers | None" = None) -> list:
    """Every figure of ``builders`` (in their order); what failed is noted in ``problems``.

    ``pool``, started ahead (:class:`~doeflow.reports.workers.FigureWorkers`), draws them when ``builders`` are the
    report's own; else ``workers`` processes forked now (default :func:`default_workers`);
    1 draws them here.
    """
    from doeflow.reports import FIGURES

    workers = default_workers(len(builders)) if workers is None else max(1, int(workers))
    drawn: dict[str, tuple[str, Any]] = {}
    if pool is not None and all(FIGURES.get(name) is builder for name, builder in builders.items()):
        try:
            drawn = pool.draw(list(builders), results, tables)
        except Exception:  # noqa: BLE001 - the pool is only a speed-up (broken, or a table that will not pickle)
            drawn = {}
    elif workers > 1 and "fork" in multiprocessing.get_all_start_methods():
        try:
            drawn = _draw_in_pool(builders, results, tables, workers)
        except (BrokenProcessPool, OSError, AssertionError):
            # The pool is only a speed-up (AssertionError: a daemonic process may not fork).
            drawn = {}  # drawn here instead, below
    figures = []
    for name in builders:
        status, value = drawn.get(name) or _draw(builders, name, results, tables)
        if status == "error":
            problems.append(f"report: figure {name} left out ({value})")
        elif value is not None:
            figures.append(value)
    return figures
