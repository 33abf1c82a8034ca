"""The ``simulate`` and ``doe`` commands: one design, or one design of experiments, at a time."""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

from doeflow.errors import ConfigError
from doeflow.pipelines.cli_common import assignments, command
from doeflow.serialization import to_jsonable

__all__ = ["simulate_parser", "doe_parser", "inertance_parser"]

# ---------------------------------------------------------------------------- simulate


def simulate_parser(sub) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate one design of a model and print its metrics and poles",
        description="Simulate one design. MODEL is quarter-car, half-car, quarter-car-mechanism, python:pkg.module:function or fmu:FILE; "
        "with --study the model, layout, road and times come from a study file.",
    )
    p.add_argument("model", nargs="?", help="quarter-car | half-car | quarter-car-mechanism | python:pkg.module:function | fmu:FILE")
    p.add_argument("--study", help="take model, layout, road and times from this study file")
    p.add_argument("--layout", help="base | parallel | series | a network expression")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE", help="parameter value")
    p.add_argument("--road", help="road kind: half-sine, cosine, step, sine-sweep, iso8608, csv, flat")
    p.add_argument("--road-set", dest="road_sets", action="append", default=[], metavar="NAME=VALUE", help="road setting")
    p.add_argument("--t-end", type=float, help="simulated time, s")
    p.add_argument("--dt", type=float, help="time step, s")
    p.add_argument("--metric", dest="metrics", action="append", default=[], metavar="NAME",
                   help="also a metric computed only on request (rms_zs_acc_wk, vdv_zs_acc_wk, h2_zs_acc_wk: "
                        "ISO 2631-1 weighted body acceleration)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


#: The flag that sets each simulator setting, for the simulator's messages.
_FLAG_NAMES = {"layout": "--layout", "road": "--road-set", "t_end": "--t-end", "dt": "--dt", "extra_metrics": "--metric"}


def _cli_simulator(args: argparse.Namespace):
    """The simulator, fixed parameters and notes described by ``simulate``'s flags."""
    simulator, fixed, notes = _flag_simulator(args)
    if not args.metrics:
        return simulator, fixed, notes
    on_request = getattr(simulator, "weighted_metrics", {})
    for name in args.metrics:
        if name not in on_request:
            raise ConfigError(f"--metric: {name!r} is not a metric {simulator.model} computes on request; "
                              f"valid: {', '.join(on_request) or 'none (its metrics are always computed)'}")
    extra = tuple(getattr(simulator, "extra_metrics", ())) + tuple(args.metrics)
    if args.study:
        from doeflow.pipelines.config import load_study

        road_sets = assignments(args.road_sets, "--road-set")
        return load_study(args.study).simulator.build(**_flag_settings(args, road_sets), extra_metrics=extra), fixed, notes
    from doeflow.simulators import make_simulator

    return make_simulator(args.model, field="MODEL", names=_FLAG_NAMES, extra_metrics=extra,
                          **_flag_settings(args, assignments(args.road_sets, "--road-set"))), fixed, notes


def _flag_simulator(args: argparse.Namespace):
    from doeflow.simulators import make_simulator, model_forms

    road_sets = assignments(args.road_sets, "--road-set")
    if args.study:
        from doeflow.pipelines.config import load_study

        if args.model:
            raise ConfigError("simulate: give MODEL or --study, not both")
        study = load_study(args.study)
        simulator = study.simulator.build(**_flag_settings(args, road_sets))
        fixed = dict(study.simulator.params)
        # Factors not given with --set take the middle of their range (said in the notes).
        values = assignments(args.sets, "--set")
        midrange = [f for f in study.space.factors if f.name not in values]
        fixed.update({f.name: f.center for f in midrange})
        notes = ["factors not given with --set took the middle of their study range: "
                 + ", ".join(f"{f.name} = {f.center:g}" for f in midrange)] if midrange else []
        for f in study.space.factors:  # simulated as asked, but not a point the study could choose
            value = values.get(f.name)
            if not isinstance(value, (int, float)):
                continue
            if not f.low <= value <= f.high:
                notes.append(f"{f.name} = {value:g} is outside the study's range [{f.low:g}, {f.high:g}]")
            elif f.levels and value not in f.levels:
                notes.append(f"{f.name} = {value:g} is not one of its levels in the study ("
                             + ", ".join(f"{level:g}" for level in f.levels) + ")")
        return simulator, fixed, notes
    if not args.model:
        raise ConfigError(f"simulate: give MODEL ({', '.join(model_forms())}) or --study FILE")
    if args.model.endswith(".toml"):
        raise ConfigError(f"MODEL: {args.model!r} is a study file; give it as --study {args.model}")
    if args.model.startswith("python:"):
        for flag, value in (("--layout", args.layout), ("--road", args.road), ("--t-end", args.t_end), ("--dt", args.dt)):
            if value is not None:
                raise ConfigError(f"{flag}: does not apply to a python: model")
        if road_sets:
            raise ConfigError("--road-set: does not apply to a python: model")
        # As run finds a module beside its study file, simulate finds one in the current folder
        # (appended: it never shadows an installed package).
        if os.getcwd() not in sys.path:
            sys.path.append(os.getcwd())
        return make_simulator(args.model, field="MODEL"), {}, []
    return make_simulator(args.model, field="MODEL", names=_FLAG_NAMES, **_flag_settings(args, road_sets)), {}, []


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
    simulator, fixed, notes = _cli_simulator(args)
    params = {**fixed, **assignments(args.sets, "--set")}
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
        # As a design's "unused" in results.json: values the layout's model does not read.
        "unused": [n for n in result.params if n not in getattr(simulator, "used_parameters", result.params)],
        "road": road,
        "metrics": result.metrics,
        "poles": [p.to_dict() for p in result.poles] if result.poles is not None else [],
        "stable": result.stable,
        "notes": list(result.notes) + notes,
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
    # One name column for every table, as wide as the longest name (the half-car's are long).
    width = max([28, *(len(name) for name in (*payload["params"], *payload["metrics"]))])
    lines.append("parameters")
    unused = set(payload.get("unused", ()))
    for name, value in payload["params"].items():
        lines.append(f"  {name:<{width}} {value:>14.6g}" + (f"  (the {payload['layout']} layout does not read it)"
                                                            if name in unused else ""))
    lines.append("")
    lines.append("metrics")
    for name, value in payload["metrics"].items():
        lines.append(f"  {name:<{width}} {value:>14.6g}")
    if payload["poles"]:
        lines.append("")
        lines.append(f"  {'pole':<{width}} {'f [Hz]':>9} {'zeta':>8}")
        for p in payload["poles"]:
            text = f"{p['real']:.4g} {'+' if p['imag'] >= 0 else '-'} {abs(p['imag']):.4g}j"
            lines.append(f"  {text:<{width}} {p['frequency_hz']:>9.3f} {p['damping_ratio']:>8.3f}")
        lines.append(f"  stable: {'yes' if payload['stable'] else 'no'}")
    for note in payload.get("notes", []):
        lines.append(f"  note: {note}")
    return "\n".join(lines)


def _format_settings(settings: dict[str, Any]) -> str:
    kind = settings.get("kind", "")
    rest = ", ".join(f"{k} = {v}" for k, v in settings.items() if k != "kind")
    return f"{kind} ({rest})" if rest else kind


# ---------------------------------------------------------------------------- doe


def doe_parser(sub) -> None:
    p = sub.add_parser(
        "doe",
        help="generate a design of experiments as CSV",
        description="Generate a design. KIND: L27 (or another orthogonal array), lhs, full-factorial, ccd, box-behnken; "
                    "or --study STUDY.toml: the design that study runs.",
    )
    p.add_argument("kind", metavar="KIND", nargs="?")
    p.add_argument("--study", metavar="STUDY.toml", help="the design a study file runs: its [doe] (the factors, "
                   "kind and options come from the file)")
    p.add_argument("--holdout", action="store_true", help="with --study: its [holdout] design instead")
    p.add_argument("--factor", action="append", default=[], metavar="NAME=LOW:HIGH",
                   help="a design variable (repeat); NAME=LEVEL,LEVEL,... for a discrete one")
    p.add_argument("--n", type=int, help="number of points (sampling kinds: lhs)")
    p.add_argument("--seed", type=int, help="random seed (lhs)")
    p.add_argument("--criterion", help="lhs criterion: maximin, centermaximin, correlation, lhsmu, center, random")
    p.add_argument("--iterations", type=int, help="lhs criterion iterations")
    p.add_argument("--levels", help="full-factorial levels: one count or one per factor (3 or 3,2,4)")
    p.add_argument("--variant", help="ccd variant: face (default), inscribed or circumscribed")
    p.add_argument("--fraction", help="ccd factorial part: full (default) or resolution-v (5 to 10 factors)")
    p.add_argument("--center", type=int, help="centre runs (ccd, box-behnken: default 1; other kinds: added)")
    p.add_argument("--replicates", type=int, help="repeat the whole design (separate runs)")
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
    name = name.strip()
    low, sep2, high = bounds.partition(":")
    if sep and name and not sep2 and "," in bounds:
        # A discrete factor, as levels = [...] in a study file: it takes only these values.
        try:
            settings = {"levels": tuple(float(v) for v in bounds.split(","))}
        except ValueError:
            raise ConfigError(f"--factor {name}: LEVEL,LEVEL,... must be numbers, got {bounds!r}") from None
    elif not sep or not sep2 or not name:
        raise ConfigError(f"--factor: expected NAME=LOW:HIGH (or NAME=LEVEL,LEVEL,... for a discrete factor), got {text!r}")
    else:
        try:
            settings = {"low": float(low), "high": float(high)}
        except ValueError:
            raise ConfigError(f"--factor {name}: LOW and HIGH must be numbers, got {bounds!r}") from None
    try:
        return Factor(name, **settings)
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

    if args.study is not None:
        return _study_design(args)
    if args.holdout:
        raise ConfigError("--holdout: applies only with --study")
    if args.kind is None:
        raise ConfigError("KIND: give a design kind (L27 or another orthogonal array, lhs, full-factorial, ccd, "
                          "box-behnken) or --study STUDY.toml")
    if args.kind.endswith(".toml"):
        raise ConfigError(f"KIND: {args.kind} is a study file; give it as --study {args.kind}")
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
                      ("--fraction", "fraction"), ("--center", "center"), ("--replicates", "replicates")):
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
    return _write_design(design, options.get("model"), args.coded, args.out)


#: The generator flags of ``doeflow doe``, which a study file's design takes from the file.
_GENERATOR_FLAGS = ("factor", "n", "seed", "criterion", "iterations", "levels", "variant", "fraction", "center",
                    "replicates", "model", "interaction_features", "columns")


def _study_design(args: argparse.Namespace) -> int:
    """``doeflow doe --study STUDY.toml``: the DOE (or hold-out) the study runs, as the run builds it."""
    from doeflow.pipelines.config import load_study
    from doeflow.pipelines.stages.design import plan_designs

    if args.kind is not None:
        raise ConfigError(f"KIND: give a design kind or --study, not both (got {args.kind!r} and --study)")
    for name in _GENERATOR_FLAGS:
        if getattr(args, name) not in (None, []):
            flag = "--" + name.replace("_", "-")
            raise ConfigError(f"{flag}: does not apply with --study (the study file gives its design)")
    study = load_study(args.study)
    design, holdout = plan_designs(study)
    if args.holdout:
        if holdout is None:
            raise ConfigError(f"--holdout: {args.study} has no hold-out design ([holdout] missing or enabled = false)")
        design = holdout
    model = study.surrogate_model() if study.polynomial_surrogate_kinds() and not args.holdout else None
    return _write_design(design, model, args.coded, args.out)


#: Omitted terms, and model terms per omitted term, that ``doeflow doe`` lists.
_ALIAS_LINES, _ALIAS_TERMS = 15, 4


def alias_lines(aliases: dict[str, dict[str, float]] | None) -> list[str]:
    """``# alias: k*kt -> c*b^2 -0.75, ...``: the omitted terms that bias the model most first
    (the order of :attr:`~doeflow.doe.DesignDiagnostics.aliases`)."""
    if not aliases:
        return []
    ranked = list(aliases.items())
    lines = [f"# alias: {term} -> " + ", ".join(f"{name} {value:+.3g}" for name, value in list(moved.items())[:_ALIAS_TERMS])
             + (f", {len(moved) - _ALIAS_TERMS} more" if len(moved) > _ALIAS_TERMS else "")
             for term, moved in ranked[:_ALIAS_LINES]]
    if len(ranked) > _ALIAS_LINES:
        more = len(ranked) - _ALIAS_LINES
        lines.append(f"# alias: {more} more omitted term{'s' if more > 1 else ''} (results.json doe.diagnostics.aliases)")
    return lines


def _write_design(design, model, coded: bool, out: str | None) -> int:
    """The design as CSV on stdout or in ``out`` (never half-written), its diagnostics on stderr."""
    space = design.space
    table = __import__("pandas").DataFrame(design.coded, columns=list(space.names)) if coded else design.points
    summary = design.diagnostics(model)
    info = f"# {design.kind}: {design.n_runs} runs"
    if design.columns:
        info += f", columns {', '.join(map(str, design.columns))}"
    if summary.d_efficiency is not None:
        info += f", D-efficiency {summary.d_efficiency:.4f} for the {summary.model} model ({summary.n_terms} terms)"
        if summary.leverage_one_runs:
            info += (f", run(s) {', '.join(str(i + 1) for i in summary.leverage_one_runs)} of leverage 1 "
                     "(no leave-one-out Q^2)")
    info += f", max |correlation| {summary.max_abs_correlation:.3g}, min distance {summary.min_distance:.3g} (coded)"
    info += "".join("\n" + line for line in alias_lines(summary.aliases))
    if out:
        from pathlib import Path

        out = Path(out)
        tmp = out.with_name(out.name + ".tmp")
        try:
            table.to_csv(tmp, index=False)
            tmp.replace(out)  # never a half-written file
        except OSError as exc:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:  # its folder does not exist either
                pass
            raise ConfigError(f"--out: cannot write {out} ({exc.strerror or exc})") from None
        print(info + f"; wrote {out}", file=sys.stderr)
    else:
        print(info, file=sys.stderr)
        sys.stdout.write(table.to_csv(index=False))
    return 0



# ---------------------------------------------------------------------------- inertance


def inertance_parser(sub) -> None:
    p = sub.add_parser("inertance", help="the inertance a gear train, ball screw or hydraulic motor makes",
                       description="Inertance b [kg] of a mechanism, SI units: gear (J, r1, r2, r3), "
                       "screw (J, P), hydraulic (J, A, D).")
    p.add_argument("kind", metavar="KIND", help="gear | screw | hydraulic")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="NAME=VALUE", help="a parameter")
    p.add_argument("--json", action="store_true", help="print {kind, params, b}")


@command("inertance")
def cmd_inertance(args: argparse.Namespace) -> int:
    from doeflow.simulators.inertance import INERTANCE_KINDS, inertance

    params = assignments(args.sets, "--set")
    b = inertance(args.kind, params)
    if args.json:
        print(json.dumps({"kind": args.kind, "params": params, "b": b}))
    else:
        spec = INERTANCE_KINDS[args.kind]
        for name, meaning in spec.parameters.items():
            print(f"  {name:<3} = {params[name]:<12g} {meaning}")
        print(f"b = {b:.6g} kg")
    return 0
