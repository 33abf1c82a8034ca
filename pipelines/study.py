"""Running a study: the public entry points.

A study is the list of stages in :mod:`doeflow.pipelines.stages`, run by
:class:`~doeflow.pipelines.runner.StudyRunner` into one output folder and one tracked run.
"""

from __future__ import annotations

from doeflow.pipelines.config import Study
from doeflow.pipelines.runner import STATE_DIR, RunOptions, StudyOutcome, StudyRunner, default_out_dir
from doeflow.pipelines.stages import plan_designs

__all__ = ["RunOptions", "StudyOutcome", "StudyRunner", "plan_designs", "run_study", "default_out_dir", "STATE_DIR"]


def run_study(study: Study, options: RunOptions, tracker=None) -> StudyOutcome:
    """Run every stage of ``study`` (see :mod:`doeflow.pipelines.stages`)."""
    return StudyRunner(study, options, tracker).run()
