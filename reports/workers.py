"""Figure workers started ahead of the report, and figures drawn ahead of it.

A study starts :class:`FigureWorkers` while it still optimises.  They are one forked
*figure server*, which imports matplotlib and warms it up once, then forks its own
workers (one per core): those inherit a warm matplotlib instead of each loading it again
(about 0.4 s of a core apiece).  The study talks to the server only; the server hands the
figures to its workers, heaviest first, and sends back their PNGs.

These processes run at the study's priority.  ``DOEFLOW_REPORT_NICE=N`` lowers theirs by
``N``, which an unprivileged process can never undo: while the study computes they would take
only what it leaves idle, but once it waits for them any other busy program on the machine
takes their share.  At 19, a flagship's report waited 11-210 s instead of about 2 s behind
one benchmark; on a quiet host the flagship gained 0.3 s of 4.7.  On Linux each process is
killed when the process that started it ends, however it ends (``PR_SET_PDEATHSIG``).
"""

from __future__ import annotations

import json
import multiprocessing
import multiprocessing.util
import os
import signal
import sys
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any, Mapping

from doeflow.reports.parallel import TABLE_NAMES, _draw_registered, default_workers, heaviest_first
from doeflow.runtime import (interrupted, leave_interrupts_to_the_study, quiet_cancelled_futures, signals_held,
                             tune_collector)

__all__ = ["FigureWorkers"]

# In the figure server: its workers, and the figures drawn ahead by key.
_INNER: ProcessPoolExecutor | None = None
_EARLY: dict[int, Future] = {}


def _die_with(parent: int) -> None:
    """End this process when ``parent`` ends (Linux; elsewhere the pool's shutdown does), and
    leave Ctrl-C and SIGTERM to the study, which closes its figure workers itself."""
    leave_interrupts_to_the_study()
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - not Linux
        return
    if os.getppid() != parent:  # the parent ended before prctl took effect
        os._exit(1)


def _warm() -> None:
    """Import matplotlib, load its fonts and draw one small figure (what a first figure pays)."""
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


def _serve(workers: int, parent: int) -> None:
    """The figure server's start: its priority (``DOEFLOW_REPORT_NICE``), warm up, then fork the workers."""
    global _INNER
    _die_with(parent)
    try:
        nice = int(os.environ.get("DOEFLOW_REPORT_NICE", "0"))
        if nice > 0:
            os.nice(nice)
    except (OSError, ValueError):
        pass
    _warm()
    tune_collector(freeze=True)  # matplotlib's objects, out of the collector's view in every worker
    _INNER = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("fork"),
                                 initializer=_die_with, initargs=(os.getpid(),))
    # A server that leaves its loop without _stop_server (the study's exit stopping a pool it
    # lost the handle of) stops its workers before multiprocessing joins them, which would
    # otherwise wait for ever on workers waiting for work.
    multiprocessing.util.Finalize(None, _stop_server, exitpriority=10)
    _INNER.submit(int).result()  # with fork, the first task starts every worker


def _ahead_in_server(key: int, name: str, results, tables) -> None:
    _EARLY[key] = _INNER.submit(_draw_registered, name, results, tables)  # type: ignore[union-attr]


def _draw_in_server(jobs, results, tables) -> dict[str, tuple[str, Any]]:
    """``jobs``: ``(name, key)`` in the order to start them; ``key`` picks a figure drawn ahead."""
    futures = {name: (_EARLY.pop(key, None) if key is not None else None)
               or _INNER.submit(_draw_registered, name, results, tables)  # type: ignore[union-attr]
               for name, key in jobs}
    for future in _EARLY.values():  # drawn ahead from inputs that changed
        future.cancel()
    _EARLY.clear()
    return {name: future.result() for name, future in futures.items()}


def _pids_in_server() -> list[int]:
    return [os.getpid(), *sorted(_INNER._processes)] if _INNER is not None else [os.getpid()]  # noqa: SLF001


def _stop_server() -> None:
    if _INNER is not None:
        _INNER.shutdown(wait=True, cancel_futures=True)


def _signature(results: Mapping[str, Any], keys) -> str:
    return json.dumps({key: results.get(key) for key in keys}, sort_keys=True, default=str)


def _same_tables(drawn_from: Mapping[str, Any], tables: Mapping[str, Any]) -> bool:
    return all(tables.get(name) is not None and tables[name].equals(table) for name, table in drawn_from.items())


def _end(server: ProcessPoolExecutor | None) -> None:
    """Kill the figure server, if any (its workers die with it: ``PR_SET_PDEATHSIG``), and close its pool.

    Joined, not left to the interpreter's exit, and inside :func:`quiet_cancelled_futures`:
    the pool's manager thread marks the cancelled futures broken as it notices the death.
    """
    if server is None:
        return
    with quiet_cancelled_futures():
        for process in list((getattr(server, "_processes", None) or {}).values()):  # noqa: SLF001
            process.kill()
        server.shutdown(wait=True, cancel_futures=True)


class FigureWorkers:
    """Processes that will draw a report's figures, started and warmed up ahead of it.

    Use :meth:`start`; :meth:`draw_ahead` while the study runs, :meth:`draw` for the
    report, and :meth:`close` when done.  They draw the figures of
    :data:`doeflow.reports.FIGURES` by name, from pickled results and tables.
    """

    def __init__(self, server: ProcessPoolExecutor) -> None:
        self._server = server
        self._ahead: dict[str, tuple[int, str, dict[str, Any]]] = {}
        #: The figures :meth:`draw` took from :meth:`draw_ahead` (their inputs had not changed).
        self.reused: set[str] = set()

    @classmethod
    def start(cls, workers: int | None = None) -> "FigureWorkers | None":
        """The workers (one per core by default), or None where they cannot help or start."""
        from doeflow.reports import FIGURES

        workers = default_workers(len(FIGURES)) if workers is None else max(1, int(workers))
        if workers < 2 or "fork" not in multiprocessing.get_all_start_methods():
            return None
        server = None
        try:
            # Forked with Ctrl-C and SIGTERM held, which it leaves to the study (_die_with); a
            # signal that came meanwhile is raised when the block ends, and the server is stopped.
            with signals_held():
                server = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("fork"),
                                             initializer=_serve, initargs=(workers, os.getpid()))
                server.submit(int)  # starts the server (which warms up, then forks its workers)
        except (OSError, AssertionError, RuntimeError):  # AssertionError: a daemonic process may not fork
            _end(server)
            return None
        except BaseException:
            _end(server)
            raise
        return cls(server)

    def pids(self) -> list[int]:
        """The server's process id, then its workers' (waits until they are started)."""
        return self._server.submit(_pids_in_server).result()

    def draw_ahead(self, results: Mapping[str, Any], tables: Mapping[str, Any]) -> list[str]:
        """Start drawing the figures of :data:`doeflow.reports.FIGURE_INPUTS` whose inputs
        ``results`` (plain data, a part of the final results) and ``tables`` already hold.

        Returns the names started now; :meth:`draw` uses them if the final inputs are the same.
        """
        from doeflow.reports import FIGURE_INPUTS

        started = []
        for name in heaviest_first(FIGURE_INPUTS):
            keys, table_names = FIGURE_INPUTS[name]
            if name in self._ahead or not all(k in results for k in keys) or not all(t in tables for t in table_names):
                continue
            # Plain data, as read from results.json, in its order (the figures follow it: a
            # sorted copy would draw the responses alphabetically, unlike the report's).
            part = json.loads(json.dumps({key: results.get(key) for key in keys}, default=str))
            drawn_from = {t: tables[t] for t in table_names}
            key = len(self._ahead)
            self._server.submit(_ahead_in_server, key, name, part, {t: drawn_from.get(t) for t in TABLE_NAMES})
            self._ahead[name] = (key, _signature(part, keys), drawn_from)
            started.append(name)
        return started

    def _early(self, name: str, results, tables) -> int | None:
        """The key of the figure drawn ahead, if its inputs are those of the final results and tables."""
        from doeflow.reports import FIGURE_INPUTS

        if name not in self._ahead:
            return None
        key, signature, drawn_from = self._ahead[name]
        same = signature == _signature(results, FIGURE_INPUTS[name][0]) and _same_tables(drawn_from, tables)
        return key if same else None

    def draw(self, names, results, tables) -> dict[str, tuple[str, Any]]:
        """``name -> ("ok", Figure | None) | ("error", message)`` for every figure of ``names``."""
        jobs = [(name, self._early(name, results, tables)) for name in heaviest_first(names)]
        self._ahead = {}
        drawn = self._server.submit(_draw_in_server, jobs, results, tables).result()
        again = [name for name, key in jobs if key is not None and not (drawn[name][0] == "ok" and drawn[name][1])]
        self.reused |= {name for name, key in jobs if key is not None and name not in again}
        if again:  # failed or empty from a part of the inputs: drawn from the whole
            drawn.update(self._server.submit(_draw_in_server, [(name, None) for name in again], results, tables).result())
        return drawn

    def close(self) -> None:
        """Stop the server and its workers: each finishes the figure it draws, then exits.

        An interrupted study's are killed at once instead (on Linux, where the workers die
        with the server): nothing they draw would be used, and the server may still be
        warming up or drawing ahead, which on a loaded machine takes longer than a scheduler
        waits after its SIGTERM.
        """
        if interrupted() and sys.platform.startswith("linux"):
            return _end(self._server)
        try:
            self._server.submit(_stop_server).result(timeout=30)
        except Exception:  # noqa: BLE001 - broken or stuck: ended here; its workers die with it (PR_SET_PDEATHSIG)
            return _end(self._server)
        self._server.shutdown(wait=True, cancel_futures=True)
