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
from typing import Any, Callable, Sequence

from doeflow import __version__
from doeflow.errors import ConfigError, DoeflowError
from doeflow.serialization import to_jsonable

__all__ = ["main", "build_parser"]

COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {}


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit code 2 (argparse's own code for bad usage)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise ConfigError(f"{self.prog}: {message}")


def command(name: str):
    def decorate(fn):
        COMMANDS[name] = fn
        return fn

    return decorate


# ---------------------------------------------------------------------------- simulate


def _simulate_parser(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate one design of a model and print its metrics and poles",
        description="Simulate one design. MODEL is quarter-car, half-car or python:pkg.module:function; "
        "with --study the model, layout, road and times come from a study file.",
    )
    p.add_argument("model", nargs="?", help="quarter-car | half-car | python:pkg.module:function")
    p.add_argument("--study", help="take model, layout, road and times from this study file")
    p.add_argument("--layout", help="base | parallel | series | a network expression")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE", help="parameter value")
    p.add_argument("--road", help="road kind: half-sine, cosine, step, sine-sweep, iso8608, csv, flat")
    p.add_argument("--road-set", dest="road_sets", action="append", default=[], metavar="NAME=VALUE", help="road setting")
    p.add_argument("--t-end", type=float, help="simulated time, s")
    p.add_argument("--dt", type=float, help="time step, s")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _assignments(items: Sequence[str], flag: str) -> dict[str, Any]:
    from doeflow.validation import parse_assignment

    out: dict[str, Any] = {}
    for item in items:
        name, value = parse_assignment(item, flag)
        if name in out:
            raise ConfigError(f"{flag} {name}: given twice")
        out[name] = value
    return out


def _cli_simulator(args: argparse.Namespace):
    """The simulator and fixed parameters described by ``simulate``'s flags."""
    from doeflow.simulators import make_simulator

    road_sets = _assignments(args.road_sets, "--road-set")
    if args.study:
        from doeflow.pipelines.config import load_study

        if args.model:
            raise ConfigError("simulate: give MODEL or --study, not both")
        study = load_study(args.study)
        simulator = study.simulator.build(**_flag_settings(args, road_sets))
        fixed = dict(study.simulator.params)
        return simulator, fixed
    if not args.model:
        raise ConfigError("simulate: give MODEL (quarter-car, half-car, python:pkg.module:function) or --study FILE")
    if args.model.startswith("python:"):
        for flag, value in (("--layout", args.layout), ("--road", args.road), ("--t-end", args.t_end), ("--dt", args.dt)):
            if value is not None:
                raise ConfigError(f"{flag}: does not apply to a python: model")
        if road_sets:
            raise ConfigError("--road-set: does not apply to a python: model")
        return make_simulator(args.model, field="MODEL"), {}
    names = {"layout": "--layout", "road": "--road-set", "t_end": "--t-end", "dt": "--dt"}
    return make_simulator(args.model, field="MODEL", names=names, **_flag_settings(args, road_sets)), {}


def _flag_settings(args: argparse.Namespace, road_sets: dict[str, Any]) -> dict[str, Any]:
    """Simulator settings given by ``--layout``, ``--t-end``, ``--dt``, ``--road`` and ``--road-set``."""
    settings: dict[str, Any] = {}
    for key in ("layout", "t_end", "dt"):
        if getattr(args, key) is not None:
            settings[key] = getattr(args, key)
    if args.road or road_sets:
        settings["road"] = {**({"kind": args.road} if args.road else {}), **road_sets}
    return settings


@command("simulate")
def cmd_simulate(args: argparse.Namespace) -> int:
    simulator, fixed = _cli_simulator(args)
    params = {**fixed, **_assignments(args.sets, "--set")}
    result = simulator.simulate(params, path="--set")
    settings = simulator.settings()
    if "road" in settings:
        road = settings["road"]
    elif "road_left" in settings:
        road = {"left": settings["road_left"], "right": settings["road_right"]}
    else:
        road = None
    payload = {
        "model": simulator.model,
        "layout": getattr(simulator, "layout", None),
        "params": result.params,
        "road": road,
        "metrics": result.metrics,
        "poles": [p.to_dict() for p in result.poles] if result.poles is not None else [],
        "stable": result.stable,
        "notes": list(result.notes),
    }
    if args.json:
        print(json.dumps(to_jsonable(payload, infinity="text"), indent=2, allow_nan=False))
        return 0
    print(_format_simulation(payload))
    return 0


def _format_simulation(payload: dict[str, Any]) -> str:
    lines = [f"model   {payload['model']}"]
    if payload["layout"]:
        lines.append(f"layout  {payload['layout']}")
    road = payload["road"]
    if road:
        if "kind" in road:
            lines.append("road    " + _format_settings(road))
        else:
            for side, settings in road.items():
                lines.append(f"road    {side}: " + _format_settings(settings))
    lines.append("")
    lines.append("parameters")
    for name, value in payload["params"].items():
        lines.append(f"  {name:<28} {value:>14.6g}")
    lines.append("")
    lines.append("metrics")
    for name, value in payload["metrics"].items():
        lines.append(f"  {name:<28} {value:>14.6g}")
    if payload["poles"]:
        lines.append("")
        lines.append(f"  {'pole':<28} {'f [Hz]':>9} {'zeta':>8}")
        for p in payload["poles"]:
            text = f"{p['real']:.4g} {'+' if p['imag'] >= 0 else '-'} {abs(p['imag']):.4g}j"
            lines.append(f"  {text:<28} {p['frequency_hz']:>9.3f} {p['damping_ratio']:>8.3f}")
        lines.append(f"  stable: {'yes' if payload['stable'] else 'no'}")
    for note in payload.get("notes", []):
        lines.append(f"  note: {note}")
    return "\n".join(lines)


def _format_settings(settings: dict[str, Any]) -> str:
    kind = settings.get("kind", "")
    rest = ", ".join(f"{k} = {v}" for k, v in settings.items() if k != "kind")
    return f"{kind} ({rest})" if rest else kind


# ---------------------------------------------------------------------------- doe


def _doe_parser(sub) -> None:
    p = sub.add_parser(
        "doe",
        help="generate a design of experiments as CSV",
        description="Generate a design. KIND: L27 (or another orthogonal array), lhs, full-factorial, ccd, box-behnken.",
    )
    p.add_argument("kind", metavar="KIND")
    p.add_argument("--factor", action="append", default=[], metavar="NAME=LOW:HIGH", help="a design variable (repeat)")
    p.add_argument("--n", type=int, help="number of points (sampling kinds: lhs)")
    p.add_argument("--seed", type=int, help="random seed (lhs)")
    p.add_argument("--criterion", help="lhs criterion: maximin, centermaximin, correlation, lhsmu, center, random")
    p.add_argument("--iterations", type=int, help="lhs criterion iterations")
    p.add_argument("--levels", help="full-factorial levels: one count or one per factor (3 or 3,2,4)")
    p.add_argument("--variant", help="ccd variant: face (default) or inscribed")
    p.add_argument("--center", type=int, help="centre points (ccd, box-behnken)")
    p.add_argument("--model", choices=None, help="orthogonal arrays: the model the columns must estimate "
                   "(quadratic, interaction, linear; default quadratic)")
    p.add_argument("--interaction-features", help="with --model interaction: the interacting factors, a,b,c")
    p.add_argument("--columns", help="orthogonal arrays: explicit 1-based columns, 1,2,5,9")
    p.add_argument("--coded", action="store_true", help="write coded units in [-1, 1]")
    p.add_argument("--out", help="write the CSV here instead of printing it")


def _parse_factor(text: str):
    from doeflow.doe import Factor
    from doeflow.validation import FieldError

    name, sep, bounds = text.partition("=")
    low, sep2, high = bounds.partition(":")
    if not sep or not sep2 or not name.strip():
        raise ConfigError(f"--factor: expected NAME=LOW:HIGH, got {text!r}")
    name = name.strip()
    try:
        lo, hi = float(low), float(high)
    except ValueError:
        raise ConfigError(f"--factor {name}: LOW and HIGH must be numbers, got {bounds!r}") from None
    try:
        return Factor(name, lo, hi)
    except FieldError as exc:
        raise ConfigError(f"--factor {name}: {exc.detail}") from None


def _int_list(text: str, flag: str) -> list[int] | int:
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        raise ConfigError(f"{flag}: expected integers separated by commas, got {text!r}") from None
    return values[0] if len(values) == 1 else values


@command("doe")
def cmd_doe(args: argparse.Namespace) -> int:
    from doeflow.doe import GENERATORS, DesignSpace, PolynomialModel, make_design
    from doeflow.doe.generators import OrthogonalArrayGenerator
    from doeflow.doe.models import FORMS
    from doeflow.validation import FieldError

    if not args.factor:
        raise ConfigError("--factor: give at least one NAME=LOW:HIGH")
    try:
        space = DesignSpace(tuple(_parse_factor(f) for f in args.factor))
    except FieldError as exc:
        raise ConfigError(f"--factor: {exc.detail}") from None
    cls = GENERATORS.lookup(args.kind, "KIND")
    is_array = issubclass(cls, OrthogonalArrayGenerator)
    options: dict[str, Any] = {}
    for flag, key in (("--criterion", "criterion"), ("--variant", "variant"), ("--iterations", "iterations"),
                      ("--center", "center")):
        value = getattr(args, key)
        if value is not None:
            options[key] = value
    if args.levels is not None:
        options["levels"] = _int_list(args.levels, "--levels")
    if args.columns is not None:
        if not is_array:
            raise ConfigError(f"--columns: does not apply to {args.kind} (orthogonal arrays only)")
        options["columns"] = tuple(_int_list(args.columns, "--columns") if "," in args.columns else [int(args.columns)])
    if args.model is not None or args.interaction_features is not None:
        if not is_array:
            flag = "--model" if args.model is not None else "--interaction-features"
            raise ConfigError(f"{flag}: does not apply to {args.kind} (it picks orthogonal-array columns)")
        form = args.model or "quadratic"
        if form not in FORMS:
            raise ConfigError(f"--model: unknown value {form!r}; valid: {', '.join(FORMS)}")
        features = None
        if args.interaction_features is not None:
            if form != "interaction":
                raise ConfigError("--interaction-features: applies only with --model interaction")
            names = [n.strip() for n in args.interaction_features.split(",") if n.strip()]
            for n in names:
                if n not in space.names:
                    raise ConfigError(f"--interaction-features: {n!r} is not a factor; factors: {', '.join(space.names)}")
            features = tuple(space.names.index(n) for n in names)
        options["model"] = PolynomialModel(form, space.dim, features)
    design = make_design(space, args.kind, n=args.n, seed=args.seed, field="--", **options)
    table = (
        __import__("pandas").DataFrame(design.coded, columns=list(space.names)) if args.coded else design.points
    )
    summary = design.diagnostics(options.get("model"))
    info = f"# {args.kind}: {design.n_runs} runs"
    if design.columns:
        info += f", columns {', '.join(map(str, design.columns))}"
    if summary.d_efficiency is not None:
        info += f", D-efficiency {summary.d_efficiency:.4f} for the {summary.model} model ({summary.n_terms} terms)"
    info += f", max |correlation| {summary.max_abs_correlation:.3g}, min distance {summary.min_distance:.3g} (coded)"
    if args.out:
        from pathlib import Path

        out = Path(args.out)
        tmp = out.with_name(out.name + ".tmp")
        table.to_csv(tmp, index=False)
        tmp.replace(out)  # never a half-written file
        print(info + f"; wrote {out}", file=sys.stderr)
    else:
        print(info, file=sys.stderr)
        sys.stdout.write(table.to_csv(index=False))
    return 0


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
    p.add_argument("--quiet", action="store_true", help="no progress bars and no summary (only run id and paths)")
    p.add_argument("--no-report", action="store_true", help="skip the HTML report")


@command("run")
def cmd_run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from doeflow.pipelines.config import load_study
    from doeflow.pipelines.executors import EXECUTORS
    from doeflow.pipelines.study import RunOptions, run_study

    study = load_study(args.study)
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
    outcome = run_study(study, options)
    if args.quiet:
        print(f"MLflow run {outcome.run.run_id}")
        if outcome.report_path is not None:
            print(f"report: {outcome.report_path}")
    else:
        print(outcome.summary)
    return 0


def _validate_parser(sub) -> None:
    p = sub.add_parser("validate", help="check a study file (no simulation)")
    p.add_argument("study", metavar="STUDY.toml")


@command("validate")
def cmd_validate(args: argparse.Namespace) -> int:
    from doeflow.pipelines.config import load_study
    from doeflow.pipelines.study import plan_designs

    study = load_study(args.study)
    design, holdout = plan_designs(study)
    cols = f" (columns {', '.join(map(str, design.columns))})" if design.columns else ""
    print(f"{args.study}: valid; {design.n_runs} {study.doe.kind} runs{cols}"
          + (f" + {holdout.n_runs} hold-out" if holdout is not None else "")
          + f", {len(study.objectives)} objective(s), responses: {', '.join(study.responses)}")
    return 0


def _ui_parser(sub) -> None:
    p = sub.add_parser("ui", help="the MLflow UI on the default store (127.0.0.1)")
    p.add_argument("--port", type=int, default=5000)
    p.add_argument("--tracking-uri", help="store to browse (default as for run)")


@command("ui")
def cmd_ui(args: argparse.Namespace) -> int:
    import subprocess
    from pathlib import Path

    from doeflow.pipelines.tracking import default_tracking_uri

    if not 0 < args.port < 65536:
        raise ConfigError(f"--port: must be between 1 and 65535, got {args.port}")
    uri = args.tracking_uri or default_tracking_uri()
    command_line = [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(args.port),
                    "--backend-store-uri", uri]
    if not uri.startswith(("http://", "https://")):
        command_line += ["--default-artifact-root", (Path.cwd() / "mlartifacts").as_uri()]
    print(f"MLflow UI on http://127.0.0.1:{args.port} ({uri}); Ctrl-C stops it", file=sys.stderr)
    try:
        return subprocess.call(command_line)
    except KeyboardInterrupt:
        return 0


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
    import json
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
            out.mkdir(parents=True, exist_ok=True)
            for name in ("design.csv", "holdout.csv", "timeseries.csv", "frequency.csv"):
                if (local / name).exists():
                    (out / name).write_bytes((local / name).read_bytes())
        path = write_report(StudyResults.read(local / "results.json"), out)
        print(f"report: {path}")
        return 0
    tracker = MlflowTracker(args.tracking_uri)
    tracker.check()
    if tracker.status(args.run_id) is None:
        raise ConfigError(f"RUN_ID: no run {args.run_id!r} in {tracker.tracking_uri}")
    out = Path(args.out) if args.out else Path(f"report-{args.run_id}")
    with tempfile.TemporaryDirectory() as folder:
        names = {a.path for a in tracker.client.list_artifacts(args.run_id)}
        if "results.json" not in names:
            raise TrackingError(f"run {args.run_id} has no results.json artifact (not a doeflow run?)")
        for name in ("results.json", "design.csv", "timeseries.csv", "frequency.csv"):
            if name in names:
                tracker.client.download_artifacts(args.run_id, name, folder)
        results = StudyResults.read(Path(folder) / "results.json")
        for name in ("design.csv", "timeseries.csv", "frequency.csv"):
            if (Path(folder) / name).exists():
                out.mkdir(parents=True, exist_ok=True)
                (out / name).write_bytes((Path(folder) / name).read_bytes())
        path = write_report(results, out)
    print(f"report: {path}")
    return 0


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
    _run_parser, _validate_parser, _simulate_parser, _doe_parser, _report_parser, _ui_parser, _schema_parser,
]


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="doeflow", description="Simulation-based design studies from one TOML file.")
    parser.add_argument("--version", action="version", version=f"doeflow {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for build in _PARSER_BUILDERS:
        build(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``doeflow`` console script; returns the exit code."""
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not args.command:
            parser.print_help()
            return 2
        return COMMANDS[args.command](args)
    except DoeflowError as exc:
        print(f"doeflow: error: {exc}", file=sys.stderr)
        if os.environ.get("DOEFLOW_DEBUG"):
            raise
        return exc.exit_code
    except KeyboardInterrupt:
        print("doeflow: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
