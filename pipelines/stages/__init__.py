"""The stages of a study, in order.

Each stage is one class in its own module: a function of the study and the typed outputs
of the stages it requires (see :class:`~doeflow.pipelines.stages.base.Stage`).

=========== ================================================================ ==========
stage       output                                                           timing key
=========== ================================================================ ==========
design      the DOE and hold-out designs                                     doe
simulate    every DOE and hold-out point                                     simulate
fit         surrogates per response and kind, diagnostics, sparse fits       fit
optimise    surrogate optima: refinement, confirmation, certificates         optimise
adaptive    infill on Gaussian processes, every point simulated              optimise
direct      optima on the simulator itself                                   optimise
sweep       the alpha sweep, every point simulated                           sweep
compare     compared designs, improvements, published numbers, traces        confirm
verification the designs with the ideal and the mechanism inerter                 confirm
analysis    contour grids, poles, the frequency-response family              report
results     the results record; results.json and the tables                  confirm
track       MLflow: parameters, metrics, results and tables, child runs      track
report      the HTML report                                                  report
publish     MLflow: the report and its figures, the run's status tag         track
=========== ================================================================ ==========
"""

from doeflow.pipelines.stages.adaptive import AdaptiveStage
from doeflow.pipelines.stages.analysis import AnalysisStage
from doeflow.pipelines.stages.base import Stage, StageContext
from doeflow.pipelines.stages.compare import CompareStage
from doeflow.pipelines.stages.design import DesignStage, plan_designs
from doeflow.pipelines.stages.direct import DirectStage
from doeflow.pipelines.stages.fit import FitStage
from doeflow.pipelines.stages.optimise import OptimiseStage
from doeflow.pipelines.stages.report import ReportStage
from doeflow.pipelines.stages.results import ResultsStage
from doeflow.pipelines.stages.simulate import SimulateStage
from doeflow.pipelines.stages.sweep import SweepStage
from doeflow.pipelines.stages.verification import VerificationStage
from doeflow.pipelines.stages.track import PublishStage, TrackStage

#: The stages of every study, in the order they run.
STAGES: tuple[type[Stage], ...] = (
    DesignStage, SimulateStage, FitStage, OptimiseStage, AdaptiveStage, DirectStage, SweepStage, CompareStage,
    VerificationStage, AnalysisStage, ResultsStage, TrackStage, ReportStage, PublishStage,
)

__all__ = ["STAGES", "Stage", "StageContext", "plan_designs"]
