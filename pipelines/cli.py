"""The ``doeflow`` command line.

The CLI is the only place that turns exceptions into exit codes and one-line messages:
bad input (:class:`~doeflow.errors.ConfigError`, :class:`~doeflow.errors.DesignError`)
exits 2, runtime failures exit 1, and no traceback is printed unless ``DOEFLOW_DEBUG=1``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

from doeflow import __version__
from doeflow.errors import ConfigError, DoeflowError
from doeflow.pipelines.cli_common import COMMANDS, Parser, command
from doeflow.pipelines.cli_tools import doe_parser, inertance_parser, simulate_parser

#: The tables a report is drawn from besides results.json (copied with it, downloaded with it).
REPORT_TABLES = ("design.csv", "holdout.csv", "timeseries.csv", "frequency.csv", "frequency_family.csv", "adaptive.csv")

__all__ = ["main", "build_parser"]

# ---------------------------------------------------------------------------- run, validate, ui


def _run_parser(sub) -> None:
    p = sub.add_parser("run", help="run every stage of a study", description="Run a study file end to end.")
    p.add_argument("study", metavar="STUDY.toml")
    p.add_argument("--out", help="output folder (default ./doeflow-out/<study name>)")
    p.add_argument("--tracking-uri", help="MLflow store (default $MLFLOW_TRACKING_URI or sqlite:///./mlflow.db)")
    p.add_argument("--executor", default="serial", help="serial | process | dask")
    p.add_argument("--workers", type=int, help="worker processes (process, dask)")
    p.add_argument("--dask-address", help="address of an existing Dask scheduler")
    p.add_argument("--resume", action="store_true", help="continue the run in --out, reusing finished points")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier run's output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bars and no summary (only run id and paths)")
    p.add_argument("--no-report", action="store_true", help="skip the HTML report")


@command("run")
def cmd_run(args: argparse.Namespace) -> int:
    from doeflow.pipelines.tracking_process import default_tracker

    tracker = default_tracker(args.tracking_uri)
    try:
        if hasattr(tracker, "start"):
            tracker.start()  # first: the tracking process imports MLflow (about 2 s) while the study loads and runs
        return _run(args, tracker)
    finally:
        if hasattr(tracker, "stop"):
            tracker.stop()


def _run(args: argparse.Namespace, tracker) -> int:
    from pathlib import Path

    from doeflow.pipelines.config import load_study
    from doeflow.pipelines.executors import EXECUTORS
    from doeflow.pipelines.study import RunOptions, default_out_dir, run_study
    from doeflow.runtime import raise_if_interrupted

    study = load_study(args.study)
    raise_if_interrupted()  # a Ctrl-C while the study's modules loaded
    if args.overwrite and args.resume:
        raise ConfigError("--overwrite: cannot be combined with --resume (one continues the earlier run, "
                          "the other replaces it)")
    if args.executor not in EXECUTORS:
        from doeflow.registry import unknown_choice

        raise unknown_choice("--executor", args.executor, sorted(EXECUTORS))
    options = RunOptions(
        out_dir=Path(args.out) if args.out else None,
        tracking_uri=args.tracking_uri,
        executor=args.executor,
        workers=args.workers,
        dask_address=args.dask_address,
        resume=args.resume,
        quiet=args.quiet,
        report=not args.no_report,
    )
    if args.overwrite:
        _remove_earlier_run(options.out_dir or default_out_dir(study))
    outcome = run_study(study, options, tracker)
    if args.quiet:
        print(f"MLflow run {outcome.run.run_id}")
        if outcome.report_path is not None:
            print(f"report: {outcome.report_path}")
    else:
        print(outcome.summary)
    return 0


def _remove_earlier_run(folder) -> None:
    """Delete an earlier run's output folder for ``--overwrite`` (only one doeflow made, and
    only while no other doeflow run works in it: that run holds the folder's lock)."""
    import shutil
    from pathlib import Path

    from doeflow.pipelines.store import FolderLock

    folder = Path(folder)
    if not folder.exists():
        return
    if not ((folder / ".doeflow").is_dir() or (folder / "results.json").is_file()):
        raise ConfigError(f"--overwrite: {folder} is not a doeflow output folder; remove it by hand or choose "
                          "another --out")
    lock = FolderLock.take(folder / ".doeflow") if (folder / ".doeflow").is_dir() else None
    if isinstance(lock, str):
        raise ConfigError(FolderLock.held_elsewhere("--overwrite", folder, lock))
    try:
        shutil.rmtree(folder)
    finally:
        if lock is not None:
            lock.release()


def _validate_parser(sub) -> None:
    p = sub.add_parser("validate", help="check a study file (no simulation)")
    p.add_argument("study", metavar="STUDY.toml")


@command("validate")
def cmd_validate(args: argparse.Namespace) -> int:
    from doeflow.pipelines.config import load_study
    from doeflow.pipelines.stages.design import check_beyond_bounds
    from doeflow.pipelines.study import plan_designs

    study = load_study(args.study)
    design, holdout = plan_designs(study)
    simulator = study.simulator.build()  # what the design stage checks, before anything runs
    check_beyond_bounds(simulator, design, "doe")
    if holdout is not None:
        check_beyond_bounds(simulator, holdout, "holdout")
    cols = f" (columns {', '.join(map(str, design.columns))})" if design.columns else ""
    print(f"{args.study}: valid; {design.n_runs} {study.doe.kind} runs{cols}"
          + (f" + {holdout.n_runs} hold-out" if holdout is not None else "")
          + f", {len(study.objectives)} objective(s), responses: {', '.join(study.responses)}")
    if study.polynomial_surrogate_kinds():
        model = study.surrogate_model()
        runs = design.diagnostics(model).leverage_one_runs
        if runs:
            check = ("the hold-out design measures its prediction error" if holdout is not None
                     else "a [holdout] design would measure its prediction error")
            print(f"note: run(s) {', '.join(str(i + 1) for i in runs)} of the DOE have leverage 1 for the "
                  f"{model.description(study.space.names)}: its fit passes through them, so its leave-one-out "
                  f"Q^2 will be undefined; {check}")
    return 0


def _ui_parser(sub) -> None:
    p = sub.add_parser("ui", help="the MLflow UI on the default store (127.0.0.1)")
    p.add_argument("--port", type=int, default=5000, help="port to serve on (default 5000)")
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default loopback only)")
    p.add_argument("--tracking-uri", help="store to browse (default as for run)")
    p.add_argument("--workers", type=int, default=1, help="the server's request workers (default 1)")


@command("ui")
def cmd_ui(args: argparse.Namespace) -> int:
    from doeflow.pipelines.tracking import default_tracking_uri
    from doeflow.pipelines.ui import LOOPBACK, port_taken, serve

    if not 0 < args.port < 65536:
        raise ConfigError(f"--port: must be between 1 and 65535, got {args.port}")
    if args.workers < 1:
        raise ConfigError(f"--workers: must be >= 1, got {args.workers}")
    if port_taken(args.host, args.port):
        raise ConfigError(f"--port: {args.port} on {args.host} is in use by another program (an MLflow UI "
                          "started earlier?); choose another --port")
    if args.host not in LOOPBACK:
        print(f"doeflow: warning: --host {args.host} exposes the MLflow UI (and the study store) beyond this "
              "machine, without authentication", file=sys.stderr)
    return serve(args.tracking_uri or default_tracking_uri(), args.host, args.port, workers=args.workers)


# ---------------------------------------------------------------------------- report


def _report_parser(sub) -> None:
    p = sub.add_parser("report", help="rebuild a study's HTML report from its MLflow artifacts",
                       description="Rebuild report.html from the artifacts of an MLflow run (no simulation).")
    p.add_argument("run_id", metavar="RUN_ID|FOLDER",
                   help="an MLflow run id, or a study's output folder (its persisted results.json and tables)")
    p.add_argument("--tracking-uri", help="MLflow store (default as for run)")
    p.add_argument("--out", help="folder to write report.html and figures/ into (default ./report-RUN_ID)")


@command("report")
def cmd_report(args: argparse.Namespace) -> int:
    import tempfile
    from pathlib import Path

    from doeflow.errors import TrackingError
    from doeflow.pipelines.tracking import MlflowTracker
    from doeflow.reports import write_report
    from doeflow.results import StudyResults

    local = Path(args.run_id)
    if (local / "results.json").is_file():
        # An output folder: the report from its persisted results and tables, in place
        # unless --out says otherwise.
        out = Path(args.out) if args.out else local
        if out.resolve() != local.resolve():
            _copy_tables(local, out)
        path = write_report(StudyResults.read(local / "results.json"), out)
        print(f"report: {path}")
        return 0
    if local.is_dir() or "/" in args.run_id or os.sep in args.run_id:  # a folder, not a run id (32 hex digits)
        raise ConfigError(f"FOLDER: {local} holds no results.json; give a study's output folder or an MLflow run id")
    tracker = MlflowTracker(args.tracking_uri)
    tracker.check()
    if tracker.status(args.run_id) is None:
        raise ConfigError(f"RUN_ID: no run {args.run_id!r} in {tracker.tracking_uri}")
    out = Path(args.out) if args.out else Path(f"report-{args.run_id}")
    with tempfile.TemporaryDirectory() as folder:
        names = {a.path for a in tracker.client.list_artifacts(args.run_id)}
        if "results.json" not in names:
            raise TrackingError(f"run {args.run_id} has no results.json artifact (not a doeflow run?)")
        for name in ("results.json",) + REPORT_TABLES:
            if name in names:
                tracker.client.download_artifacts(args.run_id, name, folder)
        results = StudyResults.read(Path(folder) / "results.json")
        _copy_tables(Path(folder), out)
        path = write_report(results, out)
    print(f"report: {path}")
    return 0


def _copy_tables(source: Path, out: Path) -> None:
    """The tables a report is drawn from, from ``source`` into ``out`` (those that exist)."""
    out.mkdir(parents=True, exist_ok=True)
    for name in REPORT_TABLES:
        if (source / name).exists():
            (out / name).write_bytes((source / name).read_bytes())


# ---------------------------------------------------------------------------- schema


def _schema_parser(sub) -> None:
    p = sub.add_parser("schema", help="print the study file's JSON Schema",
                       description="Print the JSON Schema of study files (editors validate TOML with it), "
                       "or with --markdown the study-file table of the README.")
    p.add_argument("--markdown", action="store_true", help="the README's table instead of the JSON Schema")


@command("schema")
def cmd_schema(args: argparse.Namespace) -> int:
    from doeflow.pipelines.schema import StudyFile
    from doeflow.schema import json_schema, markdown_table

    if args.markdown:
        print(markdown_table(StudyFile))
    else:
        print(json.dumps(json_schema(StudyFile, "doeflow study file"), indent=2))
    return 0


# ---------------------------------------------------------------------------- main

_PARSER_BUILDERS: list[Callable[[Any], None]] = [
    _run_parser, _validate_parser, simulate_parser, doe_parser, _report_parser, _ui_parser, _schema_parser,
    inertance_parser,
]


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="doeflow", description="Simulation-based design studies from one TOML file.")
    parser.add_argument("--version", action="version", version=f"doeflow {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    for build in _PARSER_BUILDERS:
        build(sub)
    return parser


def _interrupt(signum, frame):  # noqa: ARG001 - signal handler signature
    """SIGTERM ends a run like Ctrl-C (workers stop, the run is marked KILLED); either way the
    libraries' logging is muted at once.  The same signal reaches the whole process group, so
    Dask's scheduler and event loop see the workers it ended go away and would log each of
    them; once the study is interrupted, ``doeflow: interrupted`` is all there is to say."""
    import logging

    from doeflow.runtime import note_interrupt

    note_interrupt()  # raised again between stages if a library swallows the KeyboardInterrupt
    logging.disable(logging.CRITICAL)
    raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``doeflow`` console script; returns the exit code.

    In the main thread SIGTERM and (unless it is ignored or handled by the caller) SIGINT
    raise :class:`KeyboardInterrupt` through :func:`_interrupt`; the caller's handlers and
    logging are restored on return.
    """
    import logging
    import signal
    import threading

    from doeflow.runtime import clear_interrupt

    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    handlers: dict[int, Any] = {}
    muted = logging.root.manager.disable
    clear_interrupt()
    unraisable = sys.unraisablehook

    def quiet_interrupts(info) -> None:
        # A KeyboardInterrupt Python could not raise (the signal came while a finaliser or an
        # import lock's weakref callback ran) is not printed: it is remembered, and raised
        # again at the next stage (doeflow.runtime.note_interrupt).
        if info.exc_type is not None and issubclass(info.exc_type, KeyboardInterrupt):
            return
        unraisable(info)

    sys.unraisablehook = quiet_interrupts
    try:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                previous = signal.getsignal(sig)
                if sig == signal.SIGTERM or previous is signal.default_int_handler:
                    handlers[sig] = signal.signal(sig, _interrupt)
        return _main(argv)
    except KeyboardInterrupt:  # one that came before the command started (or after it returned)
        print("doeflow: interrupted", file=sys.stderr)
        return 130
    finally:
        for sig, previous in handlers.items():
            signal.signal(sig, previous)
        sys.unraisablehook = unraisable
        logging.disable(muted)
        clear_interrupt()


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not args.command:
            parser.print_help()
            return 2
        return COMMANDS[args.command](args)
    except KeyboardInterrupt:
        print("doeflow: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - one line; the caller's error, exit 2, or a failure, exit 1
        from doeflow.runtime import interrupted

        if interrupted():  # the interrupt, come out of compiled code as another error
            print("doeflow: interrupted", file=sys.stderr)
            return 130
        if isinstance(exc, BrokenPipeError):
            return 1
        if isinstance(exc, DoeflowError):
            print(f"doeflow: error: {exc}", file=sys.stderr)
            if os.environ.get("DOEFLOW_DEBUG"):
                raise
            return exc.exit_code
        if os.environ.get("DOEFLOW_DEBUG"):
            raise
        message = " ".join(str(exc).split()) or "(no message)"
        print(f"doeflow: internal error: {type(exc).__name__}: {message}; DOEFLOW_DEBUG=1 shows the traceback",
              file=sys.stderr)
        return 1


def console() -> int:
    """The ``doeflow`` console script (and ``python -m doeflow.pipelines.cli``): :func:`main`,
    then a quick exit.

    A study leaves a few hundred thousand objects of the scientific stack behind, and the
    interpreter's last garbage collection over them takes about a second.  Every command has
    closed (or atomically replaced) what it wrote before it returns, so the collector's
    objects are frozen out of that collection; atexit handlers still run and standard
    streams are flushed as usual.
    """
    import gc

    from doeflow.runtime import tune_collector

    tune_collector()  # a short, import-heavy process (doeflow.runtime)
    code = main()
    if code == 130:  # interrupted: the exit's own clean-up (atexit handlers) is not news either
        import logging

        logging.disable(logging.CRITICAL)
    sys.stdout.flush()
    sys.stderr.flush()
    gc.freeze()
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(console())
