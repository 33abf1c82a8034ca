"""Stage ``verification``: the baseline, compared and optimal designs simulated with the
ideal inerter and with its mechanism (``quarter-car-mechanism``), side by side; the
mechanism's flywheel calibrated against the ideal model; a tolerance convergence study.

Design parameters map between the models through the inertance: a design of the ideal
model (``b``) gets the flywheel inertia ``J`` whose train gives that ``b`` (``inertance =
"match"``; clamped at 0 where the gear train's own inertia already exceeds it), and a
mechanism design gets ``b`` = its train's inertance.  Every simulation goes through the
point store, so a resumed study does not repeat them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from doeflow.pipelines.stages.base import Stage, StageContext, improvement, variant_of
from doeflow.results import ReferenceRow

__all__ = ["VerificationOutput", "VerificationStage", "fit_flywheel", "mechanism_params"]

#: Metrics shown side by side (the source's Tables 5-4, 5-5, 6-8 to 6-10).
SIDE_BY_SIDE = ("rms_inerter_force", "rms_zs", "rms_tire_deflection")
_CAR = ("ms", "mu", "k", "c", "kt")


@dataclass(frozen=True)
class VerificationOutput:
    designs: Mapping[str, Mapping[str, Any]]
    summary: Mapping[str, Any]
    references: tuple[ReferenceRow, ...]
    warnings: tuple[str, ...] = ()


def _simulator(ctx: StageContext, model: str, layout: str | None = None):
    from doeflow.simulators import make_simulator

    kwargs = ctx.study.simulator.kwargs()
    kwargs.pop("layout", None)
    if model == "quarter-car":
        kwargs.pop("rtol", None)
        kwargs["layout"] = layout or "parallel"
    names = {k: f"simulator.{k}" for k in kwargs}
    return make_simulator(model, names=names, **kwargs), kwargs


def mechanism_params(design: Mapping[str, float], overrides: Mapping[str, float], match: bool,
                     defaults: Mapping[str, float]) -> tuple[dict[str, float], str | None]:
    """The mechanism's parameters for a design of the ideal model, and a note if ``b`` cannot be met."""
    from doeflow.simulators.mechanism import train_inertance

    p = {**defaults, **{n: design[n] for n in _CAR if n in design}, **overrides}
    if match and "b" in design:
        parasitic = p["J_pinion"] + p["J_gear"]
        needed = design["b"] * p["r1"] ** 2
        p["J"] = max(needed - parasitic, 0.0) * (p["r3"] / p["r2"]) ** 2
        if needed < parasitic:
            return p, (f"b = {design['b']:.4g} kg is below the gear train's own {train_inertance({**p, 'J': 0.0}):.4g} kg"
                       "; the mechanism runs with J = 0")
    return p, None


def _call(fn: Callable[..., Any], args: tuple) -> Any:
    """``fn(*args)``: one task of a request that mixes functions (run on a worker)."""
    return fn(*args)


def fit_flywheel(ideal_sim, ideal_params: Mapping[str, float], mech_sim, mech: Mapping[str, float]) -> dict[str, Any]:
    """The flywheel inertia ``J`` that makes the mechanism model ``mech_sim`` at ``mech``
    follow the ideal model at ``ideal_params``: least squares on the sprung-mass displacement
    and tyre deflection histories, each scaled by its RMS (a bounded 1-D search on [0, 4 J]).

    Returns ``J_fitted``, ``rms_misfit`` (the remaining misfit, a fraction of each history's
    RMS), ``n_simulations`` and ``difference_pct`` (the side-by-side metrics at ``J_fitted``
    against the ideal model's, in %).  A module function, so a worker can run it.
    """
    from scipy.optimize import minimize_scalar

    ideal = ideal_sim.simulate(dict(ideal_params))
    channels = ("zs", "tire_deflection")
    scales = {c: float(np.sqrt(np.mean(ideal.outputs[c] ** 2))) for c in channels}
    runs: dict[float, Any] = {}  # J -> simulation, so the fitted J is not simulated again

    def simulate(J: float):
        if J not in runs:
            runs[J] = mech_sim.simulate({**mech, "J": J})
        return runs[J]

    def misfit(J: float) -> float:
        result = simulate(float(J))
        return float(sum(np.mean(((result.outputs[c] - ideal.outputs[c]) / scales[c]) ** 2) for c in channels))

    start = max(mech["J"], 1e-6)
    fitted = minimize_scalar(misfit, bounds=(0.0, 4.0 * start), method="bounded",
                             options={"xatol": 1e-3 * start, "maxiter": 30})
    final = simulate(float(fitted.x))
    return {"J_fitted": float(fitted.x), "rms_misfit": float(np.sqrt(fitted.fun / len(channels))),
            "n_simulations": len(runs),
            "difference_pct": {m: 100.0 * (final.metrics[m] - ideal.metrics[m]) / abs(ideal.metrics[m])
                               for m in SIDE_BY_SIDE}}


class VerificationStage(Stage):
    name = "verification"
    timer = "confirm"
    requires = ("compare",)

    def applies(self, ctx: StageContext) -> bool:
        return ctx.study.verification is not None

    def run(self, ctx: StageContext, inputs: Mapping[str, Any]) -> VerificationOutput:
        from doeflow.simulators.mechanism import train_inertance

        v = ctx.study.verification
        notes: list[str] = []
        designs = inputs["compare"].designs
        mech_sim, mech_kwargs = _simulator(ctx, "quarter-car-mechanism")
        mech_variant = variant_of(mech_sim, mech_kwargs)
        defaults = mech_sim.defaults()
        out: dict[str, dict[str, Any]] = {}
        mech_inputs: dict[str, dict[str, float]] = {}
        ideal_inputs: dict[str | None, dict[str, dict[str, float]]] = {}  # layout -> design -> parameters
        ideal_models: dict[str | None, tuple[Any, dict[str, Any]]] = {}  # layout -> (simulator, its settings)
        for name, entry in designs.items():
            if not entry.params or name.startswith(("direct-", "adaptive-")):
                continue
            params = dict(entry.params)
            out[name] = {}
            is_mechanism = "J" in params and "b" not in params
            layout = entry.layout if not is_mechanism else "parallel"
            if "ideal" in v.models:
                if layout not in ideal_models:
                    ideal_models[layout] = _simulator(ctx, "quarter-car", layout)
                ideal_sim = ideal_models[layout][0]
                ideal = {n: params[n] for n in ideal_sim.parameters if n in params}
                if is_mechanism:
                    ideal = {**{n: params[n] for n in _CAR}, "b": train_inertance(params)}
                ideal_inputs.setdefault(layout, {})[name] = ideal
            if "mechanism" in v.models and layout == "parallel":
                if is_mechanism:
                    mech = {**params, **v.params}
                else:
                    mech, note = mechanism_params(params, v.params, v.inertance == "match", defaults)
                    if note:
                        notes.append(f"verification {name}: {note}")
                mech_inputs[name] = mech
        # Each model's designs in one request: an expensive model's run side by side on the workers.
        for layout, rows in ideal_inputs.items():
            records = ctx.service.run(variant_of(*ideal_models[layout]), list(rows.values()),
                                      f"verification ideal ({', '.join(rows)})")
            for name, result in zip(rows, records):
                out[name]["ideal"] = dict(result.metrics) if result.ok else None
        if mech_inputs:
            records = ctx.service.run(mech_variant, list(mech_inputs.values()),
                                      f"verification mechanism ({', '.join(mech_inputs)})")
            for (name, mech), result in zip(mech_inputs.items(), records):
                out[name].update(mechanism=dict(result.metrics) if result.ok else None, mechanism_J=mech["J"],
                                 mechanism_inertance=train_inertance(mech))
        for record in out.values():
            if record.get("ideal") and record.get("mechanism"):
                record["difference_pct"] = {
                    m: 100.0 * (record["mechanism"][m] - record["ideal"][m]) / abs(record["ideal"][m])
                    for m in SIDE_BY_SIDE if record["ideal"].get(m)}
        summary: dict[str, Any] = {"models": list(v.models), "inertance": v.inertance,
                                   "mechanism_params": dict(v.params), "metrics": list(SIDE_BY_SIDE),
                                   "mechanism_settings": mech_sim.settings()}
        target = next((n for n in out if n.startswith("optimal-") and n in mech_inputs), None) \
            or next(iter(mech_inputs), None)
        fit = None  # the calibration's (fit_flywheel, args), run beside the convergence levels
        if v.calibrate and target is not None and "ideal" in v.models:
            entry = designs[target]
            ideal_sim = ideal_models["parallel"][0]  # built above: the mechanism's designs are parallel ones
            fit = (fit_flywheel, (ideal_sim, {n: entry.params[n] for n in ideal_sim.parameters if n in entry.params},
                                  mech_sim, mech_inputs[target]))
        # The calibration (a 1-D search, each step after the last) and the convergence levels
        # (independent) are one request to the executor: its workers run them side by side.
        executor, fitted = ctx.service.executor, {}

        def beside_the_fit(fn, tasks):
            jobs = ([fit] if fit else []) + [(fn, task) for task in tasks]
            for index, value in executor.map(_call, jobs):
                if fit and index == 0:
                    fitted["record"] = value
                else:
                    yield index - bool(fit), value

        if v.convergence and target is not None:
            study = mech_sim.convergence(mech_inputs[target], tuple(v.tolerances), v.reference_rtol,
                                         map_levels=beside_the_fit)
            study["design"] = target
            summary["convergence"] = study
        elif fit:
            fitted["record"] = dict(executor.map(_call, [fit]))[0]
        if fit:
            mech = mech_inputs[target]
            summary["calibration"] = {
                "design": target, "J_start": float(mech["J"]), "J_fitted": fitted["record"]["J_fitted"],
                "inertance_fitted": train_inertance({**mech, "J": fitted["record"]["J_fitted"]}),
                **fitted["record"], "difference_pct_before": dict(out[target].get("difference_pct") or {})}
        return VerificationOutput(out, summary, self._references(ctx, out, designs), tuple(notes))

    @staticmethod
    def _references(ctx: StageContext, out, designs) -> tuple[ReferenceRow, ...]:
        rows = []
        for ref in ctx.study.references:
            if not ref.verified:
                continue
            model = ref.model or "ideal"
            record = out.get(ref.design) or {}
            value = (record.get(model) or {}).get(ref.metric)
            if ref.kind == "model-difference":
                ours = (record.get("difference_pct") or {}).get(ref.metric)
            elif ref.kind == "improvement":
                base_record = out.get(ref.baseline) or {}
                base = (base_record.get("ideal") or (designs[ref.baseline].metrics if ref.baseline in designs else None)
                        or {}).get(ref.metric)
                ours = improvement(base, value)
            else:
                ours = value
            rows.append(ReferenceRow(
                label=ref.label, source=ref.source, kind=ref.kind, metric=ref.metric, design=ref.design,
                baseline=ref.baseline, published=ref.published, doeflow=ours,
                difference=None if ours is None else ours - ref.published,
            ))
        return tuple(rows)
