"""Stage ``compare``: the compared designs simulated, improvements against the baseline
(``[report] baseline``, else ``base``), the published numbers, and the time histories and
frequency responses the report plots."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import pandas as pd

from doeflow.pipelines.executors import SerialExecutor, trace_point
from doeflow.pipelines.stages.base import Stage, StageContext, improvement, variant_of
from doeflow.results import DesignResult, ReferenceRow
from doeflow.simulators.fmu_backend import metric_base

__all__ = ["CompareOutput", "CompareStage"]


@dataclass(frozen=True)
class CompareOutput:
    """Every design of the study in results order, the reference rows and the traces."""

    designs: Mapping[str, DesignResult]
    references: tuple[ReferenceRow, ...]
    traces: Mapping[str, pd.DataFrame] | None
    warnings: tuple[str, ...] = ()


def _compare(ctx: StageContext, compared, models: Mapping[str, Any]) -> dict[str, DesignResult]:
    """The compared designs simulated: those of one model (layout) in one request, so an
    expensive model's designs run side by side on the executor's workers."""
    groups: dict[str | None, list] = {}
    for design in compared:
        groups.setdefault(design.layout or None, []).append(design)
    out: dict[str, DesignResult] = {}
    for layout, group in groups.items():
        override = {"layout": layout} if layout else {}
        simulator = ctx.study.simulator.build(**override)
        variant = variant_of(simulator, ctx.study.simulator.kwargs(**override), ctx.study.responses)
        rows = [ctx.full_params(design.params, simulator) for design in group]
        records = ctx.service.run(variant, rows, "design " + ", ".join(design.name for design in group))
        same_model = getattr(simulator, "layout", None) == ctx.layout
        for design, params, record in zip(group, rows, records):
            predicted = None
            point = pd.DataFrame([{n: params[n] for n in ctx.space.names}])
            if same_model and ctx.space.contains(point).all():
                predicted = {r: float(models[r].predict(point)[0]) for r in ctx.study.responses}
            out[design.name] = DesignResult(getattr(simulator, "layout", None), params,
                                            record.metrics if record.ok else None, predicted,
                                            error=record.error or None, unused=_unused(simulator, params))
    return {design.name: out[design.name] for design in compared}


def _unused(simulator, params: Mapping[str, float] | None) -> tuple[str, ...] | None:
    """The names in ``params`` the simulator's model does not read (None: it does not say, or none)."""
    used = getattr(simulator, "used_parameters", None)
    if used is None or not params:
        return None
    return tuple(n for n in params if n not in used) or None


def _trace_outputs(ctx: StageContext, simulator) -> list[str]:
    """Time outputs behind the modelled responses (rms_zs -> zs; an FMU's rms_body_zs ->
    body.zs), for the report."""
    by_stem = {metric_base(name): name for name in getattr(simulator, "output_names", ())}
    weighted = getattr(simulator, "weighted_metrics", {})  # rms_zs_acc_wk -> zs_acc_wk, else zs_acc
    wanted = []
    for response in ctx.study.responses:
        stem = response.split("_", 1)[1] if response.startswith(("rms_", "peak_", "final_")) else response
        if response in weighted:
            _, signal, weighting = weighted[response]
            stem = f"{signal}_{weighting}" if f"{signal}_{weighting}" in by_stem else signal
        output = by_stem.get(stem)
        if output is not None and output not in wanted:
            wanted.append(output)
    return wanted


def _traces(ctx: StageContext, designs: Mapping[str, DesignResult]) -> tuple[dict[str, pd.DataFrame] | None, list[str]]:
    """Time histories of every simulated design (any model that gives time series: the
    built-in ones, an FMU) and their frequency responses (LTI models), with the notes on
    designs left out.

    Simulated here, in the pipeline, so the report only reads them; by the study's executor,
    as every simulation of the study is (an expensive model's traces run side by side on its
    workers, not one after another in the driver). A design whose simulation fails here is
    left out of the figures, never the study (``[study] timeout`` holds as for any point).
    """
    if not getattr(ctx.simulator, "output_names", ()):
        return None, []
    models: dict[str | None, tuple[Any, tuple[str, ...], str]] = {}  # layout -> (simulator, outputs, spec)
    wanted = []  # (name, simulator, params, outputs, spec) in the designs' order
    for name, entry in designs.items():
        if not entry.params or not entry.metrics:  # a design whose confirmation failed has no trace
            continue
        layout = entry.layout if entry.layout and entry.layout != ctx.layout else None
        if layout not in models:  # built once per model, not once per design
            override = {"layout": layout} if layout else {}
            simulator = ctx.study.simulator.build(**override)
            models[layout] = (simulator, tuple(_trace_outputs(ctx, simulator)),
                              variant_of(simulator, ctx.study.simulator.kwargs(**override)).spec)
        simulator, outputs, spec = models[layout]
        if outputs:
            params = {k: v for k, v in entry.params.items() if k in simulator.parameters}
            wanted.append((name, simulator, params, outputs, spec))
    timeout = ctx.service.timeout if ctx.service is not None else None
    executor = ctx.service.executor if ctx.service is not None else SerialExecutor()
    histories: dict[int, Any] = {}
    notes = []
    try:
        for index, history in executor.map(trace_point, [(spec, params, outputs, timeout)
                                                         for _, _, params, outputs, spec in wanted]):
            histories[index] = history
    except Exception as exc:  # noqa: BLE001 - a figure's input, never the study's (a lost worker, ...)
        notes.append(f"time histories: the executor failed ({type(exc).__name__}: {exc}); "
                     f"the figures leave out {len(wanted) - len(histories)} design(s)")
    time_frames, freq_frames = [], []
    freqs = np.linspace(0.1, 30.0, 300)
    for index, (name, simulator, params, outputs, _) in enumerate(wanted):
        history = histories.get(index)
        if history is None:
            continue
        if isinstance(history, str):
            notes.append(f"time histories: design {name} could not be simulated again for its traces "
                         f"({history}); the figures leave it out")
            continue
        times, values = history
        time_frames.append(pd.DataFrame({"design": name, "time": times, **values}))
        if not hasattr(simulator, "frequency_response"):
            continue
        roads = [i for i, r in enumerate(simulator.roads) if r is not None]
        response = simulator.frequency_response(params, freqs, outputs)
        column = roads[0] if roads else 0
        f = pd.DataFrame({"design": name, "frequency_hz": freqs})
        for out in outputs:
            f[f"{out}_gain"] = np.abs(response[out][:, column])
            f[f"{out}_phase_deg"] = np.degrees(np.unwrap(np.angle(response[out][:, column])))
        freq_frames.append(f)
    if not time_frames:
        return None, notes
    tables = {"timeseries": pd.concat(time_frames, ignore_index=True)}
    if freq_frames:
        tables["frequency"] = pd.concat(freq_frames, ignore_index=True)
    return tables, notes


def _references(ctx: StageContext, designs: Mapping[str, DesignResult]) -> tuple[ReferenceRow, ...]:
    rows = []
    for ref in ctx.study.references:
        if ref.verified:
            continue  # measured by the verification stage
        design = designs.get(ref.design)
        value = ((design.metrics if design else None) or {}).get(ref.metric)
        if ref.kind == "improvement":
            baseline = designs.get(ref.baseline)
            base = (baseline.metrics if baseline else None) or {}
            ours = improvement(base.get(ref.metric), value) if value is not None else None
        else:
            ours = value
        used = [designs.get(ref.design), designs.get(ref.baseline) if ref.baseline else None]
        infeasible = any(d is not None and (d.optimizer or {}).get("infeasible") for d in used)
        rows.append(ReferenceRow(
            label=ref.label, source=ref.source, kind=ref.kind, metric=ref.metric, design=ref.design,
            baseline=ref.baseline, published=ref.published, doeflow=ours,
            difference=None if ours is None else ours - ref.published, infeasible=infeasible,
        ))
    return tuple(rows)


class CompareStage(Stage):
    name = "compare"
    timer = "confirm"
    requires = ("fit", "optimise", "adaptive", "direct")

    def run(self, ctx: StageContext, inputs: Mapping[str, Any]) -> CompareOutput:
        models = inputs["fit"].use(ctx.study.surrogates.use)
        # A fixed order everywhere designs are listed: the baseline, the compared designs,
        # the surrogate optima, the adaptive optima, the direct optima.
        baseline = ctx.study.baseline
        compared = sorted(ctx.study.designs, key=lambda d: d.name != baseline)
        designs: dict[str, DesignResult] = _compare(ctx, compared, models)
        found = {f"optimal-{name}": optimum.design for name, optimum in inputs["optimise"].optima.items()}
        if inputs.get("adaptive") is not None:
            found.update(inputs["adaptive"].designs)
        if inputs.get("direct") is not None:
            found.update(inputs["direct"].designs)
        # The optimisers' designs are of the study's own model.
        designs.update({name: dataclasses.replace(d, unused=_unused(ctx.simulator, d.params))
                        for name, d in found.items()})
        traces, notes = _traces(ctx, designs)
        base = designs.get(baseline) if baseline else None
        if base is not None:
            for name, entry in designs.items():
                if entry.metrics:
                    change = {m: improvement(base.metrics.get(m) if base.metrics else None, v)
                              for m, v in entry.metrics.items()}
                    designs[name] = dataclasses.replace(entry, improvement_vs_base=change)
        return CompareOutput(designs, _references(ctx, designs), traces, tuple(notes))
