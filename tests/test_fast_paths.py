"""Shortcuts that must not change what is produced: the empty MLflow store template and
the report's figures drawn on several cores."""

from __future__ import annotations

import json
import os
import sqlite3
import sys

import pandas as pd
import pytest

from doeflow.pipelines import store_template
from doeflow.pipelines.tracking import MlflowTracker
from doeflow.reports.figures import _pyplot, _render
from doeflow.reports.parallel import build_figures


def _schema(path) -> list[tuple[str, list[str]]]:
    """Every table and index with the clauses of its statement, in order of name and text.

    (Two migrations in one process may list a table's CHECK constraints in another order.)
    """
    with sqlite3.connect(path) as db:
        rows = db.execute("SELECT name, sql FROM sqlite_master WHERE sql IS NOT NULL ORDER BY name").fetchall()
    db.close()
    return [(name, sorted(line.strip().rstrip(",") for line in sql.splitlines())) for name, sql in rows]


def _open(folder):
    folder.mkdir()
    tracker = MlflowTracker(f"sqlite:///{folder / 'mlflow.db'}", artifact_root=folder / "mlartifacts")
    info = tracker.open("exp", "run", {"k": "v"})
    tracker.log_metrics(info.run_id, {"m": 1.5})
    tracker.close(info.run_id, "FINISHED")
    return tracker, info


def test_a_store_from_the_template_is_the_store_mlflow_migrates(tmp_path, monkeypatch):
    monkeypatch.setenv("DOEFLOW_CACHE_DIR", str(tmp_path / "cache"))
    migrated, _ = _open(tmp_path / "a")  # no template yet: MLflow migrates, doeflow keeps it
    assert list((tmp_path / "cache").glob("mlflow-*-empty-store.sqlite"))
    copied, info = _open(tmp_path / "b")  # from the template
    assert _schema(tmp_path / "b" / "mlflow.db") == _schema(tmp_path / "a" / "mlflow.db")
    run = copied.client.get_run(info.run_id)
    assert run.data.metrics == {"m": 1.5} and run.info.status == "FINISHED"
    # MLflow's Default experiment is made for the new store, not copied from the first one.
    default = copied.client.get_experiment("0")
    assert default.name == "Default" and str(tmp_path / "a") not in default.artifact_location
    assert [e.name for e in copied.client.search_experiments()] == ["exp", "Default"]


def test_a_template_mlflow_refuses_is_replaced_by_a_migrated_store(tmp_path, monkeypatch):
    monkeypatch.setenv("DOEFLOW_CACHE_DIR", str(tmp_path / "cache"))
    _open(tmp_path / "a")
    (template,) = (tmp_path / "cache").glob("mlflow-*-empty-store.sqlite")
    with sqlite3.connect(template) as db:
        db.execute("UPDATE alembic_version SET version_num = '0123456789ab'")  # not a revision MLflow knows
    db.close()
    _, info = _open(tmp_path / "b")
    assert info.run_id
    assert _schema(tmp_path / "b" / "mlflow.db") == _schema(tmp_path / "a" / "mlflow.db")
    with sqlite3.connect(template) as db:  # the template was made again from the migrated store
        assert db.execute("SELECT version_num FROM alembic_version").fetchone()[0] != "0123456789ab"
    db.close()


@pytest.mark.parametrize("uri", ["sqlite://", "http://127.0.0.1:5000", "sqlite:///x.db?mode=ro", "file:///tmp/x"])
def test_only_a_new_sqlite_file_uses_the_template(uri):
    assert store_template.new_store_path(uri) is None


def _line_figure(slope: float):
    def build(results, tables):
        plt = _pyplot()
        fig, ax = plt.subplots(figsize=(3, 2))
        ax.plot([0, 1, 2], [0, slope, 2 * slope])
        return _render(fig, f"line{slope:g}", f"slope {slope:g} drawn by {os.getpid()}")
    return build


def _failing(results, tables):
    raise ValueError("no data for this figure")


def test_figures_drawn_by_forked_workers_equal_those_drawn_here():
    builders = {"one": _line_figure(1.0), "broken": _failing, "none": lambda r, t: None, "two": _line_figure(2.0)}
    here_problems, pool_problems = [], []
    here = build_figures(builders, {}, {}, here_problems, workers=1)
    pooled = build_figures(builders, {}, {}, pool_problems, workers=2)
    assert [f.name for f in pooled] == [f.name for f in here] == ["line1", "line2"]
    assert [f.png for f in pooled] == [f.png for f in here]
    assert all(f.title.endswith(str(os.getpid())) for f in here)
    assert not any(f.title.endswith(str(os.getpid())) for f in pooled)  # drawn in other processes
    assert here_problems == pool_problems == ["report: figure broken left out (ValueError: no data for this figure)"]


def test_the_head_read_from_the_migration_files_is_alembics():
    from pathlib import Path

    import mlflow.store.db_migrations as migrations
    from alembic.script import ScriptDirectory

    heads = ScriptDirectory(str(Path(migrations.__file__).parent)).get_heads()
    assert store_template.mlflow_head() == set(heads) and len(heads) == 1


def test_a_worker_that_dies_costs_no_figure():
    parent = os.getpid()

    def dies_in_a_worker(results, tables):
        if os.getpid() != parent:
            os._exit(3)  # a worker killed mid-figure (out of memory, a signal)
        return _line_figure(3.0)(results, tables)

    builders = {"one": _line_figure(1.0), "dies": dies_in_a_worker}
    problems = []
    figures = build_figures(builders, {}, {}, problems, workers=2)
    assert [f.name for f in figures] == ["line1", "line3"] and problems == []
    assert all(f.title.endswith(str(parent)) for f in figures)  # drawn again here


def test_figure_workers_started_ahead_draw_the_reports_figures_as_drawn_here(workdir):
    from doeflow.pipelines.cli import main
    from doeflow.reports import FIGURES, render_report
    from doeflow.reports.workers import FigureWorkers
    from doeflow.results import StudyResults

    from .conftest import BRANIN_STUDY, living, write_study

    assert main(["run", str(write_study(workdir, BRANIN_STUDY)), "--quiet", "--no-report"]) == 0
    folder = workdir / "doeflow-out" / "branin"
    record = StudyResults.read(folder / "results.json")
    workers = FigureWorkers.start(2)
    assert workers is not None
    try:
        pids = workers.pids()  # the server, then its two workers: started (and warmed up) before any figure
        assert len(set(pids)) == 3 and os.getpid() not in pids
        # At the study's priority: a lower one could not be raised again when the study waits
        # for them, and any other busy program would starve the report.
        assert {os.getpriority(os.PRIO_PROCESS, pid) for pid in pids} == {os.getpriority(os.PRIO_PROCESS, 0)}
        _, pooled = render_report(record, folder, [], pool=workers)
    finally:
        workers.close()
    _, here = render_report(record, folder, [], workers=1)
    assert len(here) >= 5 and {f.name for f in here} <= set(FIGURES)
    assert [(f.name, f.png) for f in pooled] == [(f.name, f.png) for f in here]
    assert not living(pids)


def test_report_nice_lowers_the_figure_workers_priority_on_request(monkeypatch):
    from doeflow.reports.workers import FigureWorkers

    from .conftest import living

    monkeypatch.setenv("DOEFLOW_REPORT_NICE", "3")
    workers = FigureWorkers.start(2)
    assert workers is not None
    try:
        pids = workers.pids()
        own = os.getpriority(os.PRIO_PROCESS, 0)
        assert {os.getpriority(os.PRIO_PROCESS, pid) for pid in pids} == {min(own + 3, 19)}
    finally:
        workers.close()
    assert not living(pids)


def _touch_then_sleep(path: str, seconds: float) -> None:
    """A task for the figure server that says when it has started, then keeps it busy."""
    import pathlib
    import time

    pathlib.Path(path).touch()
    time.sleep(seconds)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="killed at once where PR_SET_PDEATHSIG ends the workers")
def test_an_interrupted_studys_figure_workers_are_killed_not_waited_for(tmp_path):
    import time
    from concurrent.futures.process import BrokenProcessPool

    from doeflow.reports.workers import FigureWorkers
    from doeflow.runtime import clear_interrupt, note_interrupt

    from .conftest import living

    workers = FigureWorkers.start(2)
    assert workers is not None
    pids = workers.pids()
    # The server busy, as while it warms up or draws ahead on a loaded machine: a polite stop
    # queues behind it and waits its 30 s before it kills.
    started = tmp_path / "started"
    busy = workers._server.submit(_touch_then_sleep, str(started), 120)  # noqa: SLF001
    deadline = time.time() + 30
    while not started.exists() and time.time() < deadline:
        time.sleep(0.01)
    assert started.exists()
    note_interrupt()
    try:
        start = time.monotonic()
        workers.close()
        waited = time.monotonic() - start
    finally:
        clear_interrupt()
    assert waited < 30, waited
    deadline = time.time() + 10
    while living(pids) and time.time() < deadline:
        time.sleep(0.1)
    assert not living(pids)  # the server and its workers
    assert isinstance(busy.exception(timeout=0), BrokenProcessPool)  # failed with the server, not left pending


def test_workers_take_the_heaviest_figures_first():
    from doeflow.reports import FIGURE_COST, FIGURES
    from doeflow.reports.parallel import heaviest_first

    order = heaviest_first([*FIGURES, "a-plugin-figure"])
    costs = [FIGURE_COST[name] for name in order[:-1]]
    assert costs == sorted(costs, reverse=True) and set(order) == {*FIGURES, "a-plugin-figure"}
    assert order[0] != next(iter(FIGURES)) and order[-1] == "a-plugin-figure"  # unlisted: lightest
    assert set(FIGURE_COST) == set(FIGURES)  # every figure of the report has a cost


def test_figures_drawn_ahead_by_a_study_are_the_ones_its_report_would_draw(workdir, monkeypatch):
    from doeflow.pipelines.config import load_study
    from doeflow.pipelines.study import RunOptions, StudyRunner
    from doeflow.reports import FIGURE_INPUTS, render_report
    from doeflow.results import StudyResults

    from .conftest import BRANIN_STUDY, write_study

    monkeypatch.setenv("DOEFLOW_REPORT_WORKERS", "2")  # figure workers even on one core
    # Responses out of alphabetical order: the figures drawn ahead follow the results' order too.
    text = BRANIN_STUDY.replace('responses = ["branin", "distance"]', 'responses = ["distance", "branin"]')
    assert text != BRANIN_STUDY
    runner = StudyRunner(load_study(write_study(workdir, text)), RunOptions(quiet=True))
    runner.run()
    report = next(stage for stage in runner.stages if stage.name == "report")
    # Every figure that can be drawn from the DOE and the fit alone was, and was used.
    assert report.drawn_ahead == set(FIGURE_INPUTS)
    folder = workdir / "doeflow-out" / "branin"
    _, here = render_report(StudyResults.read(folder / "results.json"), folder, [], workers=1)
    assert {f.name: f.png for f in here if f.name in FIGURE_INPUTS} == {
        name: (folder / "figures" / f"{name}.png").read_bytes() for name in FIGURE_INPUTS}


def test_a_figure_drawn_ahead_from_other_inputs_is_drawn_again(workdir):
    from doeflow.pipelines.cli import main
    from doeflow.reports import render_report
    from doeflow.reports.workers import FigureWorkers
    from doeflow.results import StudyResults

    from .conftest import BRANIN_STUDY, write_study

    assert main(["run", str(write_study(workdir, BRANIN_STUDY)), "--quiet", "--no-report"]) == 0
    folder = workdir / "doeflow-out" / "branin"
    record = StudyResults.read(folder / "results.json")
    final = record.to_dict()
    design = pd.read_csv(folder / "design.csv")
    workers = FigureWorkers.start(2)
    assert workers is not None
    try:
        changed = design.assign(branin=design["branin"] * 2.0)  # another DOE table
        part = {key: final[key] for key in ("factors", "responses", "surrogates")}
        assert set(workers.draw_ahead(part, {"design": changed})) == {
            "effects_pareto", "residuals"}  # the others also need "simulator" (its units)
        assert set(workers.draw_ahead({**part, "simulator": final["simulator"]}, {"design": changed})) == {
            "main_effects", "interactions", "parity"}
        _, pooled = render_report(record, folder, [], pool=workers)
    finally:
        workers.close()
    assert workers.reused == {"effects_pareto", "residuals", "parity"}  # same inputs; the DOE's were redrawn
    _, here = render_report(record, folder, [], workers=1)
    assert [(f.name, f.png) for f in pooled] == [(f.name, f.png) for f in here]


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="PR_SET_PDEATHSIG is Linux's")
def test_figure_workers_end_with_a_study_that_is_killed(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    from .conftest import living

    script = tmp_path / "starts_workers.py"
    script.write_text(
        "import sys, time\n"
        "from doeflow.reports.workers import FigureWorkers\n"
        "workers = FigureWorkers.start(2)\n"
        "print(*workers.pids(), flush=True)\n"
        "time.sleep(120)\n")
    study = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        pids = [int(pid) for pid in study.stdout.readline().split()]
        assert len(pids) == 3 and living(pids) == pids
        study.send_signal(signal.SIGKILL)  # no cleanup of its own
        study.wait(timeout=10)
        deadline = time.time() + 10
        while living(pids) and time.time() < deadline:
            time.sleep(0.1)
        assert not living(pids)  # the server and its workers ended with it
    finally:
        study.kill()
        study.stdout.close()


def _python(code: str) -> str:
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()


def test_doeflows_own_processes_collect_less_often_and_importing_doeflow_changes_nothing():
    fresh = json.loads(_python("import gc, json; print(json.dumps(gc.get_threshold()))"))
    imported = _python("import gc, json, doeflow.pipelines.cli, doeflow.reports.workers; "
                       "print(json.dumps(gc.get_threshold()))")
    assert json.loads(imported) == fresh
    tuned = json.loads(_python(
        "import gc, json\nfrom doeflow.runtime import tune_collector\n"
        "tune_collector(); a = gc.get_threshold()\n"
        "gc.set_threshold(0); tune_collector(); b = gc.get_threshold()\n"  # switched off on purpose: left off
        "gc.set_threshold(700, 10, 10); before = gc.get_freeze_count(); tune_collector(freeze=True)\n"
        "print(json.dumps([a, b, gc.get_freeze_count() > before]))"))
    young, middle, old = fresh
    assert tuned[0] == [max(10_000, young), middle, old]
    assert tuned[1][0] == 0
    assert tuned[2] is True


def _many_lines(plt):
    """Anti-aliased curves in every palette colour, a legend and a filled contour: thousands of colours."""
    import numpy as np

    from doeflow.reports.figures import PALETTE

    fig, (left, right) = plt.subplots(1, 2, figsize=(7.0, 3.0))
    t = np.linspace(0.0, 3.0, 2000)
    for k, colour in enumerate(PALETTE):
        left.plot(t, np.sin(2 * np.pi * (k + 1) * t / 3) * np.exp(-t), color=colour, label=f"design {k}")
    left.legend(fontsize=6, ncol=2)
    x, y = np.meshgrid(np.linspace(-1, 1, 80), np.linspace(-1, 1, 80))
    right.contourf(x, y, x**2 + 0.5 * y, levels=20, cmap="cividis")
    right.set_xlabel("k [N/m]")
    return fig


def test_report_figures_are_palette_pngs_that_look_like_the_full_colour_ones():
    """The 256-colour PNG a figure becomes is at most half Agg's own PNG and differs from it by at
    most a fifth of the 0-255 scale in any pixel, about 1 on average."""
    import io

    import numpy as np
    from PIL import Image

    plt = _pyplot()
    fig = _many_lines(plt)
    fig.tight_layout()
    fig.set_layout_engine(None)
    full = io.BytesIO()
    fig.savefig(full, format="png")  # matplotlib's own full-colour PNG: the reference
    plt.close(fig)
    figure = _render(_many_lines(plt), "lines", "lines")

    reference, palette = Image.open(io.BytesIO(full.getvalue())), Image.open(io.BytesIO(figure.png))
    assert palette.mode == "P" and palette.size == reference.size
    assert len(reference.convert("RGB").getcolors(1 << 24)) > 1000  # the reference needs more than 256
    assert round(palette.info["dpi"][0]) == round(reference.info["dpi"][0])
    difference = np.abs(np.asarray(palette.convert("RGB"), dtype=int) - np.asarray(reference.convert("RGB"), dtype=int))
    assert difference.max() <= 255 / 5
    assert difference.mean() <= 2.0
    assert len(figure.png) * 2 <= len(full.getvalue())
