"""The ``doeflow`` command line.

The CLI is the only place that turns exceptions into exit codes and one-line messages:
bad input (:class:`~doeflow.errors.ConfigError`, :class:`~doeflow.errors.DesignError`)
exits 2, runtime failures exit 1, and no traceback is printed unless ``DOEFLOW_DEBUG=1``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from typing import Any, Callable, Sequence

from doeflow import __version__
from doeflow.errors import ConfigError, DoeflowError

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
    from simulators import make_simulator

    road_sets = _assignments(args.road_sets, "--road-set")
    if args.study:
        from pipelines.config import load_study

        if args.model:
            raise ConfigError("simulate: give MODEL or --study, not both")
        study = load_study(args.study)
        overrides = {}
        if args.layout is not None:
            overrides["layout"] = args.layout
        if args.t_end is not None:
            overrides["t_end"] = args.t_end
        if args.dt is not None:
            overrides["dt"] = args.dt
        if args.road or road_sets:
            overrides["road"] = {**({"kind": args.road} if args.road else {}), **road_sets}
        simulator = study.simulator.build(**overrides)
        fixed = dict(study.simulator.params)
        return simulator, fixed
    if not args.model:
        raise ConfigError("simulate: give MODEL (quarter-car, half-car, python:pkg.module:function) or --study FILE")
    settings: dict[str, Any] = {}
    if args.model.startswith("python:"):
        for flag, value in (("--layout", args.layout), ("--road", args.road), ("--t-end", args.t_end), ("--dt", args.dt)):
            if value is not None:
                raise ConfigError(f"{flag}: does not apply to a python: model")
        if road_sets:
            raise ConfigError("--road-set: does not apply to a python: model")
        return make_simulator(args.model, field="MODEL"), {}
    if args.layout is not None:
        settings["layout"] = args.layout
    if args.t_end is not None:
        settings["t_end"] = args.t_end
    if args.dt is not None:
        settings["dt"] = args.dt
    if args.road or road_sets:
        settings["road"] = {**({"kind": args.road} if args.road else {}), **road_sets}
    names = {"layout": "--layout", "road": "--road-set", "t_end": "--t-end", "dt": "--dt"}
    return make_simulator(args.model, field="MODEL", names=names, **settings), {}


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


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
        print(json.dumps(_jsonable(payload), indent=2, allow_nan=False))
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


# ---------------------------------------------------------------------------- main

_PARSER_BUILDERS: list[Callable[[Any], None]] = [_simulate_parser]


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
