"""Stage ``analysis``: what the report draws that needs the models, computed here so the
report only reads it: response-surface grids of each objective, the poles of the compared
designs and a family of frequency responses over one factor's range."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import pandas as pd

from doeflow.pipelines.stages.base import Stage, StageContext

__all__ = ["AnalysisOutput", "AnalysisStage", "pole_summary", "LIGHTLY_DAMPED"]

#: Below this damping ratio a mode is called lightly damped.
LIGHTLY_DAMPED = 0.1
#: Grid points per axis of the response-surface contours.
GRID = 41


@dataclass(frozen=True)
class AnalysisOutput:
    contours: Mapping[str, Any]
    poles: Mapping[str, Any]
    family: pd.DataFrame | None
    warnings: tuple[str, ...] = ()


def pole_summary(poles) -> dict[str, Any]:
    """One design's poles (one of each conjugate pair), its least damping and a verdict."""
    values = np.array([complex(p.real, p.imag) for p in poles])
    if not len(values):
        return {}
    scale = max(float(np.max(np.abs(values))), 1.0)
    stable = bool(np.all(values.real < -1e-9 * scale))
    rows = []
    for p in values[values.imag >= -1e-12 * scale]:
        magnitude = abs(p)
        rows.append({"real": float(p.real), "imag": float(p.imag), "frequency_hz": magnitude / (2 * np.pi),
                     "damping_ratio": float(-p.real / magnitude) if magnitude > 0 else 1.0})
    rows.sort(key=lambda r: r["frequency_hz"])
    least = min(r["damping_ratio"] for r in rows)
    if not stable:
        verdict = "unstable"
    elif least < LIGHTLY_DAMPED:
        verdict = "stable, lightly damped"  # the ratio itself is least_damping_ratio, the next column
    else:
        verdict = "stable"
    return {"poles": rows, "stable": stable, "least_damping_ratio": least, "verdict": verdict}


def _poles(ctx: StageContext, designs) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, entry in designs.items():
        if not entry.params or name.startswith("source-"):
            continue
        layout = entry.layout
        simulator = ctx.study.simulator.build(**({"layout": layout} if layout and layout != ctx.layout else {}))
        if not hasattr(simulator, "state_space"):
            return {}
        from doeflow.simulators.kernel import poles as eigenvalues

        params = {k: v for k, v in entry.params.items() if k in simulator.parameters}
        A = simulator.state_space(params)[0]
        summary = pole_summary([complex(p) for p in eigenvalues(A[None])[0]])
        if summary:
            out[name] = summary
    return out


def _family(ctx: StageContext, designs) -> pd.DataFrame | None:
    """Frequency responses with one factor stepped over its range (the others held)."""
    factor = ctx.study.family_factor
    if factor is None or not hasattr(ctx.simulator, "frequency_response"):
        return None
    from doeflow.pipelines.stages.compare import _trace_outputs

    outputs = _trace_outputs(ctx, ctx.simulator)
    if not outputs:
        return None
    # Held values: the first compared design of the study's own model that sets the factor
    # (the parallel strut of the flagship), else the defaults with every factor mid-range.
    held = next((d.params for n, d in designs.items() if d.params and d.layout == ctx.layout
                 and not n.startswith(("optimal-", "direct-", "adaptive-")) and factor in d.params), None)
    if held is None:
        held = ctx.full_params({f.name: f.center for f in ctx.space.factors})
    spec = ctx.space.factors[ctx.space.names.index(factor)]
    freqs = np.geomspace(0.3, 30.0, 240)
    roads = [i for i, r in enumerate(ctx.simulator.roads) if r is not None] if hasattr(ctx.simulator, "roads") else []
    column = roads[0] if roads else 0
    frames = []
    for value in np.linspace(spec.low, spec.high, ctx.study.report.family_levels):
        params = {k: v for k, v in {**held, factor: float(value)}.items() if k in ctx.simulator.parameters}
        response = ctx.simulator.frequency_response(params, freqs, outputs)
        frame = pd.DataFrame({"factor": factor, "value": float(value), "frequency_hz": freqs})
        for out in outputs:
            frame[f"{out}_gain"] = np.abs(response[out][:, column])
        frames.append(frame)
    return pd.concat(frames, ignore_index=True)


def _finite_pairs(x: pd.Series, y: pd.Series) -> dict[str, list[float]]:
    """The runs with a simulated value (a failed run has none), as ``{"x": [...], "y": [...]}``."""
    keep = np.isfinite(y.to_numpy(dtype=float))
    return {"x": x[keep].astype(float).tolist(), "y": y[keep].astype(float).tolist()}


def _contour(ctx: StageContext, objective, optimum, fit, doe, holdout) -> dict[str, Any] | None:
    if optimum.result is None:
        return None
    models = optimum.models or fit.use(ctx.study.surrogates.use)
    names = list(ctx.space.names)
    x_opt = {n: float(optimum.result.x[n]) for n in names}
    doe_X, holdout_X = doe.X, (holdout.X if holdout is not None else None)

    def predict(response: str, frame: pd.DataFrame) -> np.ndarray:
        return np.asarray(models[response].predict(frame[names]), dtype=float)

    if ctx.space.dim == 1:
        # One factor: the surrogate's curve beside the runs' simulated values ("y": None).
        (name,) = names
        factor = ctx.space.factors[0]
        line = pd.DataFrame({name: np.linspace(factor.low, factor.high, 4 * GRID)})
        return {
            "response": objective.response, "sense": objective.sense, "surrogate": fit.kind_of(objective.response),
            "x": name, "y": None, "x_values": line[name].tolist(), "z": predict(objective.response, line).tolist(),
            "constraints": [{"response": c.response, **dict(zip(("lower", "upper"), ctx.bounds_of(c, fit.ranges))),
                             "z": predict(c.response, line).tolist()} for c in objective.constraints],
            "doe": _finite_pairs(doe_X[name], doe.Y[objective.response]),
            "holdout": None if holdout is None else _finite_pairs(holdout_X[name], holdout.Y[objective.response]),
            "optimum": {"x": x_opt[name], "y": float(predict(objective.response, pd.DataFrame([x_opt]))[0])},
        }

    # The two factors the objective changes most along, through the optimum.
    spans = {}
    for factor in ctx.space.factors:
        line = pd.DataFrame([x_opt] * 21)
        line[factor.name] = np.linspace(factor.low, factor.high, 21)
        values = predict(objective.response, line)
        spans[factor.name] = float(np.ptp(values))
    x_name, y_name = sorted(names, key=lambda n: -spans[n])[:2]
    fx, fy = (ctx.space.factors[names.index(n)] for n in (x_name, y_name))
    xs, ys = np.linspace(fx.low, fx.high, GRID), np.linspace(fy.low, fy.high, GRID)
    gx, gy = np.meshgrid(xs, ys)
    grid = pd.DataFrame([x_opt] * gx.size)
    grid[x_name], grid[y_name] = gx.ravel(), gy.ravel()
    constraints = []
    for c in objective.constraints:
        lo, hi = ctx.bounds_of(c, fit.ranges)
        constraints.append({"response": c.response, "lower": lo, "upper": hi,
                            "z": predict(c.response, grid).reshape(gx.shape).tolist()})
    return {
        "response": objective.response, "sense": objective.sense, "surrogate": fit.kind_of(objective.response),
        "x": x_name, "y": y_name, "x_values": xs.tolist(), "y_values": ys.tolist(),
        "z": predict(objective.response, grid).reshape(gx.shape).tolist(),
        "constraints": constraints,
        "held": {n: v for n, v in x_opt.items() if n not in (x_name, y_name)},
        "spans": spans,
        "doe": {"x": doe_X[x_name].tolist(), "y": doe_X[y_name].tolist()},
        "holdout": None if holdout_X is None else {"x": holdout_X[x_name].tolist(), "y": holdout_X[y_name].tolist()},
        "optimum": {"x": x_opt[x_name], "y": x_opt[y_name]},
    }


class AnalysisStage(Stage):
    name = "analysis"
    timer = "report"
    requires = ("simulate", "fit", "optimise", "compare")

    def run(self, ctx: StageContext, inputs: Mapping[str, Any]) -> AnalysisOutput:
        notes: list[str] = []
        designs = inputs["compare"].designs
        contours: dict[str, Any] = {}
        sim = inputs["simulate"]
        parts = {
            "poles": lambda: _poles(ctx, designs),
            "frequency-response family": lambda: _family(ctx, designs),
        }
        if ctx.study.report.contours:
            def all_contours():
                for objective in ctx.study.objectives:
                    entry = _contour(ctx, objective, inputs["optimise"].optima[objective.name], inputs["fit"],
                                     sim.doe, sim.holdout)
                    if entry is not None:
                        contours[objective.name] = entry
                return contours

            parts["contours"] = all_contours
        done: dict[str, Any] = {}
        for what, build in parts.items():
            try:
                done[what] = build()
            except Exception as exc:  # noqa: BLE001 - report material never aborts a study
                notes.append(f"analysis: {what} left out ({type(exc).__name__}: {exc})")
                done[what] = None
        return AnalysisOutput(done.get("contours") or {}, done.get("poles") or {},
                              done.get("frequency-response family"), tuple(notes))
