"""Stage ``report``: the HTML report, from the results record and the saved tables only."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from doeflow.pipelines.stages.base import Stage, StageContext

__all__ = ["ReportOutput", "ReportStage"]


@dataclass(frozen=True)
class ReportOutput:
    """The report's path (None if it could not be written) and what it had to leave out."""

    path: Path | None
    warnings: tuple[str, ...] = ()


class ReportStage(Stage):
    name = "report"
    timer = "report"
    requires = ("results",)

    def __init__(self) -> None:
        self._workers = None  # figure workers started ahead (prepare), or None

    def applies(self, ctx: StageContext) -> bool:
        return bool(ctx.options.report)

    def prepare(self, ctx: StageContext) -> None:
        from doeflow.reports.parallel import FigureWorkers

        if self._workers is None:
            self._workers = FigureWorkers.start()

    def release(self) -> None:
        workers, self._workers = self._workers, None
        if workers is not None:
            workers.close()

    def run(self, ctx: StageContext, inputs: Mapping[str, Any]) -> ReportOutput:
        from doeflow.reports import write_report  # matplotlib and Jinja2 only when a report is made

        problems: list[str] = []
        try:
            path = write_report(inputs["results"].results, ctx.out_dir, problems, pool=self._workers)
        except Exception as exc:  # noqa: BLE001 - a report that fails never aborts the study
            problems.append(f"report: not written ({type(exc).__name__}: {exc}); the results are in results.json")
            path = None
        finally:
            self.release()
        return ReportOutput(path, tuple(problems))
