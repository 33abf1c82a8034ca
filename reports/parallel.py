"""Drawing the report's figures on several cores.

A report has a dozen figures of a few tenths of a second each: matplotlib's layout and
rasterisation is pure Python and C on one core.  Where ``fork`` exists, the figures are
drawn by a small pool of forked processes, which inherit the results and tables (nothing
is pickled on the way there) and return only PNG bytes.  Anywhere else, with one core, or
when the pool cannot start or breaks, the figures are drawn here one after another; the
PNGs are the same either way.
"""

from __future__ import annotations

import json
import multiprocessing
import os
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Mapping

__all__ = ["TABLE_NAMES", "build_figures", "default_workers", "heaviest_first", "FigureWorkers"]

#: The tables a figure may read (``tables[name]``: ``NAME.csv`` beside results.json, or None).
TABLE_NAMES = ("timeseries", "frequency", "design", "holdout", "frequency_family")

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


def _draw_in_pool(builders, results, tables, workers: int) -> dict[str, tuple[str, Any]]:
    global _JOB
    _JOB = (builders, results, tables)
    try:
        context = multiprocessing.get_context("fork")
        with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
            futures = {name: pool.submit(_draw_inherited, name) for name in heaviest_first(builders)}
            return {name: future.result() for name, future in futures.items()}
    finally:
        _JOB = None


def _warm() -> None:
    """A figure worker's start: matplotlib imported, its fonts loaded, one small figure drawn.

    The worker runs at a lower priority (``DOEFLOW_REPORT_NICE``, default 5 more than the
    study's): it warms up while the study still optimises, and must not slow that down.
    When the report is drawn the study's process only waits for it.
    """
    try:
        os.nice(int(os.environ.get("DOEFLOW_REPORT_NICE", "5")))
    except (OSError, ValueError):
        pass
    try:
        from doeflow.reports.figures import _pyplot, _render

        plt = _pyplot()
        fig, ax = plt.subplots(figsize=(2.0, 1.5))
        ax.plot([1, 10], [1, 10], label="warm")
        ax.set_xscale("log")
        ax.set_xlabel("x [m]")
        ax.legend(fontsize=7)
        _render(fig, "warm", "warm")
    except Exception:  # noqa: BLE001 - a figure that fails later says why
        pass


def _draw_registered(name: str, results, tables) -> tuple[str, Any]:
    from doeflow.reports import FIGURES

    return _draw(FIGURES, name, results, tables)


def _signature(results: Mapping[str, Any], keys) -> str:
    return json.dumps({key: results.get(key) for key in keys}, sort_keys=True, default=str)


def _same_tables(drawn_from: Mapping[str, Any], tables: Mapping[str, Any]) -> bool:
    return all(tables.get(name) is not None and tables[name].equals(table) for name, table in drawn_from.items())


class FigureWorkers:
    """Processes that will draw a report's figures, started and warmed up ahead of it.

    A forked worker spends about 0.3 s importing matplotlib and loading its fonts before its
    first figure.  Started while a core is idle (the study starts them when its MLflow run
    is open), they are ready when the report is drawn; the results and tables then go to
    them pickled, and they draw the figures of :data:`doeflow.reports.FIGURES` by name.
    Use :meth:`start`, and :meth:`close` when done.
    """

    def __init__(self, pool: ProcessPoolExecutor) -> None:
        self._pool = pool
        self._ahead: dict[str, tuple[str, dict[str, Any], Future]] = {}
        #: The figures :meth:`draw` took from :meth:`draw_ahead` (their inputs had not changed).
        self.reused: set[str] = set()

    @classmethod
    def start(cls, workers: int | None = None) -> "FigureWorkers | None":
        """The workers (one per core by default), or None where they cannot help or start."""
        from doeflow.reports import FIGURES

        workers = default_workers(len(FIGURES)) if workers is None else max(1, int(workers))
        if workers < 2 or "fork" not in multiprocessing.get_all_start_methods():
            return None
        try:
            pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork"),
                                       initializer=_warm)
            pool.submit(int)  # with fork, the first task starts every worker (each warms up first)
        except (OSError, AssertionError, RuntimeError):  # AssertionError: a daemonic process may not fork
            return None
        return cls(pool)

    def draw_ahead(self, results: Mapping[str, Any], tables: Mapping[str, Any]) -> list[str]:
        """Start drawing the figures of :data:`doeflow.reports.FIGURE_INPUTS` whose inputs
        ``results`` (plain data, a part of the final results) and ``tables`` already hold.

        Returns the names started now.  The workers run below the study's priority, so this
        takes only a core the study leaves idle.
        """
        from doeflow.reports import FIGURE_INPUTS

        started = []
        for name in heaviest_first(FIGURE_INPUTS):
            keys, table_names = FIGURE_INPUTS[name]
            if name in self._ahead or not all(k in results for k in keys) or not all(t in tables for t in table_names):
                continue
            part = json.loads(_signature(results, keys))  # plain data, as read from results.json
            drawn_from = {t: tables[t] for t in table_names}
            future = self._pool.submit(_draw_registered, name, part, {t: drawn_from.get(t) for t in TABLE_NAMES})
            self._ahead[name] = (_signature(part, keys), drawn_from, future)
            started.append(name)
        return started

    def _early(self, name: str, results, tables) -> Future | None:
        """The figure drawn ahead, if its inputs are those of the final results and tables."""
        from doeflow.reports import FIGURE_INPUTS

        if name not in self._ahead:
            return None
        signature, drawn_from, future = self._ahead[name]
        same = signature == _signature(results, FIGURE_INPUTS[name][0]) and _same_tables(drawn_from, tables)
        return future if same else None

    def draw(self, names, results, tables) -> dict[str, tuple[str, Any]]:
        futures = {}
        for name in heaviest_first(names):
            early = self._early(name, results, tables)
            futures[name] = (early if early is not None else self._pool.submit(_draw_registered, name, results, tables),
                             early is not None)
        drawn = {}
        for name, (future, early) in futures.items():
            drawn[name] = future.result()
            if early and drawn[name][0] == "ok" and drawn[name][1] is not None:
                self.reused.add(name)
            elif early:  # failed or empty from a part of the inputs: drawn from the whole
                drawn[name] = self._pool.submit(_draw_registered, name, results, tables).result()
        return drawn

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def build_figures(builders: Mapping[str, Callable], results: Mapping[str, Any], tables: Mapping[str, Any],
                  problems: list[str], workers: int | None = None, pool: FigureWorkers | None = None) -> list:
    """Every figure of ``builders`` (in their order); what failed is noted in ``problems``.

    ``pool``, started ahead (:class:`FigureWorkers`), draws them when ``builders`` are the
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
