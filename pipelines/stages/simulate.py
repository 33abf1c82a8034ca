"""Stage ``simulate``: every DOE and hold-out point, through the point store."""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import pandas as pd

from doeflow.errors import StudyError
from doeflow.pipelines.stages.base import Stage, StageContext

__all__ = ["SimulatedDesign", "SimulateOutput", "SimulateStage"]


@dataclass(frozen=True)
class SimulatedDesign:
    """Points (natural units), their metrics (NaN rows where a point failed) and errors."""

    points: pd.DataFrame
    metrics: pd.DataFrame
    errors: tuple[str | None, ...]

    @property
    def ok(self) -> np.ndarray:
        return np.array([e is None for e in self.errors], dtype=bool)

    @property
    def X(self) -> pd.DataFrame:
        return self.points[self.ok].reset_index(drop=True)

    @property
    def Y(self) -> pd.DataFrame:
        return self.metrics[self.ok].reset_index(drop=True)

    @property
    def n_failed(self) -> int:
        return int((~self.ok).sum())

    def table(self, run_column: bool = False) -> pd.DataFrame:
        """Points, metrics and errors side by side (``design.csv``, ``holdout.csv``)."""
        table = pd.concat([self.points, self.metrics], axis=1)
        if run_column:
            table.insert(0, "run", np.arange(1, len(table) + 1))
        table["error"] = [e or "" for e in self.errors]
        return table


@dataclass(frozen=True)
class SimulateOutput:
    doe: SimulatedDesign
    holdout: SimulatedDesign | None
    metric_names: tuple[str, ...]
    warnings: tuple[str, ...] = ()


class SimulateStage(Stage):
    name = "simulate"
    timer = "simulate"
    requires = ("design",)

    def key_data(self, ctx: StageContext) -> Mapping[str, Any]:
        return {"simulator": ctx.variant.cache_settings}

    def run(self, ctx: StageContext, inputs: Mapping[str, Any]) -> SimulateOutput:
        design, holdout = inputs["design"].design, inputs["design"].holdout
        service, variant = ctx.service, ctx.variant

        def simulated(points, stage) -> SimulatedDesign:
            # Streamed in chunks: a million-point design never holds a million records.
            metrics, errors = service.run_table(variant, points, ctx.fixed, stage, replicates=True)
            return SimulatedDesign(points, metrics, errors)

        doe = simulated(design.points, "doe")
        if len(doe.errors) and doe.n_failed == len(doe.errors):  # nothing to fit: say why, not what is missing
            first = next(e for e in doe.errors if e is not None)
            raise StudyError(f"every DOE point failed ({doe.n_failed} of {doe.n_failed}); the first: {first}")
        names = tuple(doe.metrics.columns)
        both = [name for name in names if name in design.points.columns]
        if both:  # undeclared metrics (a python: model without METRICS) are known only now
            raise StudyError(f"the simulator returned a metric with the name of a factor ({', '.join(both)}); "
                             "rename the metric: the point tables hold both side by side")
        for name in ctx.study.responses:
            if name not in doe.metrics.columns:
                raise StudyError(f"the simulator returned no metric {name!r}; it returned {', '.join(names)}")
        warnings = [_skipped("DOE", doe, "design.csv")]
        hold = None
        if holdout is not None:
            hold = simulated(holdout.points, "holdout")
            hold = SimulatedDesign(hold.points, hold.metrics.reindex(columns=list(names)), hold.errors)
            warnings.append(_skipped("hold-out", hold, "holdout.csv"))
        return SimulateOutput(doe, hold, names, tuple(w for w in warnings if w))


#: Where an error names its point ("MODEL failed at {params}: ...", "... is nan at {params}"):
#: left out to tell the errors apart, since the point differs from error to error.
_FAILED_AT_POINT = re.compile(r"^.*? failed at \{[^{}]*\}: ")
_AT_POINT = re.compile(r" at \{[^{}]*\}")


def _reason(error: str) -> str:
    return _AT_POINT.sub("", _FAILED_AT_POINT.sub("", error))


def _skipped(label: str, design: SimulatedDesign, table: str) -> str | None:
    """The warning for a design's failed points (``on_error = "skip"``), with the reason: the
    error most of them gave (without the point it names), and how many other errors there were."""
    if not design.n_failed:
        return None
    counts = Counter(_reason(e) for e in design.errors if e is not None)
    error, n = counts.most_common(1)[0]
    reason = error if len(counts) == 1 else f"{n} of them: {error}; {len(counts) - 1} other error(s)"
    return (f"{design.n_failed} {label} point(s) failed and were skipped ({reason}; each point's error: "
            f"{table}, column error)")
