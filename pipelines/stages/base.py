"""What every stage shares: the context it runs in and the :class:`Stage` base class.

A stage is a function of the study (through :class:`StageContext`) and of the typed
outputs of the stages it ``requires``; it returns one frozen output record and never
sets state anywhere else.  The runner times it, persists its output in the run's state
folder and, on ``--resume``, skips it when its key (the study, doeflow's version, the
keys of the stages it depends on) is unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Mapping

import numpy as np
import pandas as pd

from doeflow.doe import DesignSpace, prediction_leverage
from doeflow.errors import SimulationError
from doeflow.optimizers import Constraint, Problem, SurrogateResponse, WeightedResponse
from doeflow.pipelines.config import DOE_RANGE, Study
from doeflow.pipelines.simulation import SimulationService, SimulatorVariant
from doeflow.pipelines.tracking import RunInfo

__all__ = ["Stage", "StageContext", "variant_of", "improvement", "as_target", "hidden_extrapolation", "objective_scale",
           "bound_text"]


def variant_of(simulator: Any, settings: Mapping[str, Any], finite: tuple[str, ...] | None = None) -> SimulatorVariant:
    """How workers rebuild ``simulator`` (LTI vehicle models batch 2048 designs per task, the kernel's own batch);
    ``finite``: the metrics a point needs finite (the study's responses; None: every metric)."""
    batch = 2048 if hasattr(simulator, "mechanical_model") else 1
    return SimulatorVariant(simulator.model, dict(settings), batch, tuple(simulator.metric_names), simulator.settings(),
                            finite)


def improvement(base: float | None, value: float | None) -> float | None:
    """``100 (base - value) / |base|``, or None where it is undefined."""
    if base is None or value is None or not np.isfinite(base) or not np.isfinite(value) or base == 0:
        return None
    return 100.0 * (base - value) / abs(base)


def hidden_extrapolation(ctx: "StageContext", X: pd.DataFrame, points: pd.DataFrame, kinds) -> list[dict[str, Any]]:
    """Each of ``points``' leverage for the study's polynomial form against the largest of the
    runs ``X`` a surrogate was fitted on (:func:`~doeflow.doe.prediction_leverage`): ``outside``
    where it exceeds it (hidden extrapolation).  Empty where no surrogate of ``kinds`` is a polynomial."""
    from doeflow.surrogates import SURROGATES

    if not len(points) or not any(SURROGATES.lookup(kind).polynomial for kind in kinds):
        return []
    model = ctx.study.surrogate_model()
    names = list(ctx.space.names)
    leverage, largest = prediction_leverage(ctx.space.to_coded(X[names]), ctx.space.to_coded(points[names]), model)
    return [{"leverage": float(h), "max_design_leverage": largest, "outside": bool(h > largest * (1 + 1e-6)),
             "model": model.description(ctx.space.names)} for h in leverage]


def objective_scale(objective, ranges: Mapping[str, tuple[float, float]]) -> float | None:
    """The objective's range over the runs: its size, where its values at the optimisers'
    starts may all be zero (see :class:`~doeflow.optimizers.problem.Problem`)."""
    low, high = ranges.get(objective.response, (math.nan, math.nan))
    span = high - low
    return float(span) if math.isfinite(span) and span > 0 else None


def bound_text(response: str, lower: float | None, upper: float | None) -> str:
    """``h = 0.1``, ``p <= 40``, ``h >= 0``, ``0.0037 <= s <= 0.007``: a bound in numbers."""
    if lower is not None and lower == upper:
        return f"{response} = {lower:.10g}"
    if lower is not None and upper is not None:
        return f"{lower:.10g} <= {response} <= {upper:.10g}"
    return f"{response} >= {lower:.10g}" if lower is not None else f"{response} <= {upper:.10g}"


def as_target(response, sense: str):
    """An objective to minimise: ``response`` itself, or its negative for ``sense = "max"``."""
    return response if sense == "min" else WeightedResponse(response.name, ((-1.0, response, 0.0, 1.0),))


@dataclass(frozen=True)
class StageContext:
    """The study and the services a stage may use (read-only for the stages).

    Attributes
    ----------
    study : Study
    out_dir, state_dir : Path
    simulator : Simulator
        The study's simulator, built once.
    fixed : mapping
        ``[simulator.params]``: fixed values of non-design parameters.
    variant : SimulatorVariant
    service : SimulationService or None
        Every simulation goes through it (cache, store, executor); None in stages that
        run before the store is opened.
    run : RunInfo or None
        The tracked run; None in the stages before the first one that :attr:`Stage.uses_run`
        when the run was still being opened.
    notes : tuple of str
        Warnings raised by the runner itself (a resumed run closed as FAILED, ...).
    options : object
        The run's options (``RunOptions``).
    tracker : Tracker
    """

    study: Study
    out_dir: Path
    state_dir: Path
    simulator: Any
    fixed: Mapping[str, float]
    variant: SimulatorVariant
    options: Any
    tracker: Any = None
    service: SimulationService | None = None
    run: RunInfo | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)

    @property
    def space(self) -> DesignSpace:
        return self.study.space

    @property
    def skipping(self) -> bool:
        """``study.on_error = "skip"``: failures become results instead of errors."""
        return self.study.study.on_error == "skip"

    @property
    def layout(self) -> str | None:
        return getattr(self.simulator, "layout", None)

    def bounds(self) -> np.ndarray:
        return np.column_stack([self.space.lows, self.space.highs])

    def full_params(self, x: Mapping[str, float], simulator: Any = None) -> dict[str, float]:
        """Every parameter of ``simulator`` (default the study's): defaults, fixed values, then ``x``."""
        specs = (simulator or self.simulator).parameters
        defaults = {n: s.default for n, s in specs.items() if s.default is not None}
        return {**defaults, **self.fixed, **{k: float(v) for k, v in x.items()}}

    def simulate_points(self, points: pd.DataFrame, stage: str, variant: SimulatorVariant | None = None,
                        replicates: bool = False):
        """Simulate design points (natural units) through the service; records in order.

        ``replicates=True`` for a design's runs: repeated points are separate runs.
        """
        rows = [{**self.fixed, **row} for row in points.to_dict("records")]
        return self.service.run(variant or self.variant, rows, stage, replicates=replicates)

    def simulate_fn(self, stage: str, strict: bool = True):
        """``points -> metrics`` for the optimisers; with ``strict=False`` failed points are NaN rows."""

        names = list(self.space.names)

        def simulate(points: pd.DataFrame) -> pd.DataFrame:
            # Rows of a float matrix all the way (run_table): an optimiser's small batches
            # would spend more on pandas' dict <-> frame conversions than on a cheap model.
            points = points[names] if list(points.columns) != names else points
            metrics, errors = self.service.run_table(self.variant, points, self.fixed, stage)
            if strict:
                bad = next((i for i, error in enumerate(errors) if error is not None), None)
                if bad is not None:
                    params = {**self.fixed, **{k: float(v) for k, v in points.iloc[bad].items()}}
                    raise SimulationError(f"{stage}: simulation failed at {params}: {errors[bad]}")
            return metrics

        return simulate

    @staticmethod
    def bounds_of(constraint, ranges: Mapping[str, tuple[float, float]]) -> tuple[float | None, float | None]:
        """A constraint's bounds with ``"doe-range"`` replaced by the response's DOE range."""
        lo, hi = constraint.lower, constraint.upper
        lo = ranges[constraint.response][0] if lo == DOE_RANGE else lo
        hi = ranges[constraint.response][1] if hi == DOE_RANGE else hi
        return lo, hi

    def problem(self, objective, models: Mapping[str, Any], ranges, space: DesignSpace | None = None) -> Problem:
        """The optimisation problem of ``objective`` on the surrogates ``models``."""
        space = space or self.space
        target = as_target(SurrogateResponse(objective.response, models[objective.response], space), objective.sense)
        constraints = [
            Constraint(SurrogateResponse(c.response, models[c.response], space), *self.bounds_of(c, ranges))
            for c in objective.constraints
        ]
        return Problem(space, target, tuple(constraints), objective.name, objective_scale(objective, ranges))


class Stage:
    """One step of a study.

    Subclasses set :attr:`name` (the persisted output's name), :attr:`timer` (the key of
    ``results.json`` ``timings`` the stage's seconds count towards) and :attr:`requires`
    (the stages whose outputs :meth:`run` receives), and implement :meth:`run`.  A stage
    that reads ``ctx.run`` sets :attr:`uses_run`: the run may still be opening in the
    background while the stages before it run, and the runner waits for it only there.
    """

    name: ClassVar[str]
    timer: ClassVar[str]
    requires: ClassVar[tuple[str, ...]] = ()
    uses_run: ClassVar[bool] = False
    #: :meth:`prepare` this stage once the stage of this name is done, if the run is not open by then.
    prepare_after: ClassVar[str | None] = None

    def applies(self, ctx: StageContext) -> bool:
        """Whether the stage runs at all for this study (its output is None otherwise)."""
        return True

    def key_data(self, ctx: StageContext) -> Mapping[str, Any]:
        """Inputs besides the study and the upstream stages that decide the output."""
        return {}

    def prepare(self, ctx: StageContext) -> None:
        """Start what :meth:`run` will use and takes long to start (the report's figure workers).

        The runner calls it once, for every later stage that applies, when the run is open
        (the tracking process has then left the other core idle), or earlier, once the stage
        named by :attr:`prepare_after` is done; :meth:`release` ends it.
        """

    def ahead(self, ctx: StageContext, outputs: Mapping[str, Any]) -> None:
        """Start work on the outputs of the stages done so far (the report draws the figures
        whose inputs are complete): called after :meth:`prepare`, then after every stage."""

    def release(self) -> None:
        """End what :meth:`prepare` started (the runner calls it when the study ends, however it ends)."""

    def run(self, ctx: StageContext, inputs: Mapping[str, Any]) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError
