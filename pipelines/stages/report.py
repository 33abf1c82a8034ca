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
    # The figure workers start once the first figures can be drawn ahead (the DOE's and the
    # fit's): they warm up and draw those while the study optimises.
    prepare_after = "fit"

    def __init__(self) -> None:
        self._workers = None  # figure workers started ahead (prepare), or None
        self._part: dict[str, Any] = {}  # the parts of the results known so far (ahead)
        self._tables: dict[str, Any] = {}
        #: The figures of the last report that were drawn ahead and used as they were.
        self.drawn_ahead: frozenset[str] = frozenset()

    def applies(self, ctx: StageContext) -> bool:
        return bool(ctx.options.report)

    def prepare(self, ctx: StageContext) -> None:
        from doeflow.reports.workers import FigureWorkers

        if self._workers is None:
            self._workers = FigureWorkers.start()

    def ahead(self, ctx: StageContext, outputs: Mapping[str, Any]) -> None:
        """The DOE's figures once it is simulated, the surrogates' once they are fitted: drawn
        from the same plain data the results stage will write (the report checks it is)."""
        if self._workers is None:
            return
        import io

        import pandas as pd

        from doeflow.pipelines.stages.results import design_csv, simulator_record

        simulated, fitted = outputs.get("simulate"), outputs.get("fit")
        try:
            if simulated is not None and "design" not in self._tables:
                self._part.update(factors=ctx.space.to_dict(), responses=list(ctx.study.responses),
                                  simulator=simulator_record(ctx))  # its units label the axes
                self._tables["design"] = pd.read_csv(io.StringIO(design_csv(simulated)))  # as the report reads it
            if fitted is not None and "surrogates" not in self._part:
                self._part.update(surrogates=fitted.diagnostics)
            self._workers.draw_ahead(self._part, self._tables)
        except Exception:  # noqa: BLE001 - only a head start: the report draws what is missing
            pass

    def release(self) -> None:
        workers, self._workers = self._workers, None
        self._part, self._tables = {}, {}
        if workers is not None:
            self.drawn_ahead = frozenset(workers.reused)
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
