"""Stage ``report``: the HTML report, from the results record and the saved tables only."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from doeflow.pipelines.stages.base import Stage, StageContext

__all__ = ["ReportOutput", "ReportStage"]


@dataclass(frozen=True)
class ReportOutput:
    path: Path


class ReportStage(Stage):
    name = "report"
    timer = "report"
    requires = ("results",)

    def applies(self, ctx: StageContext) -> bool:
        return bool(ctx.options.report)

    def run(self, ctx: StageContext, inputs: Mapping[str, Any]) -> ReportOutput:
        from doeflow.reports import write_report  # matplotlib and Jinja2 only when a report is made

        return ReportOutput(write_report(inputs["results"].results, ctx.out_dir))
