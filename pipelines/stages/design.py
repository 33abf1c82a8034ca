"""Stage ``design``: the DOE and the hold-out design, checked against the surrogate model."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from doeflow.doe import Design, make_design
from doeflow.doe.diagnostics import d_efficiency
from doeflow.doe.generators import GENERATORS
from doeflow.errors import ConfigError, DesignError
from doeflow.pipelines.config import Study
from doeflow.pipelines.stages.base import Stage, StageContext

__all__ = ["DesignOutput", "DesignStage", "plan_designs", "check_beyond_bounds"]


@dataclass(frozen=True)
class DesignOutput:
    design: Design
    holdout: Design | None


def plan_designs(study: Study) -> tuple[Design, Design | None]:
    """The DOE and hold-out designs, checked against the surrogate model (no simulation).

    Raises
    ------
    DesignError
        When the DOE cannot estimate the polynomial surrogate.
    """
    model = study.surrogate_model()
    polynomial = study.polynomial_surrogate_kinds()
    doe = study.doe
    cls = GENERATORS.lookup(doe.kind, "doe.kind")
    options = dict(doe.options)
    if getattr(cls, "model_aware", False) and polynomial:
        options["model"] = model  # orthogonal arrays choose columns that estimate the model
    seed = doe.seed if doe.seed is not None else (study.study.seed if cls.seeded else None)
    try:
        design = make_design(study.space, doe.kind, n=doe.n, seed=seed, field="doe", **options)
    except DesignError as exc:
        raise DesignError(f"doe: {exc}") from None
    if polynomial:
        rank, _ = d_efficiency(design.coded, model)
        if rank < model.n_terms:
            raise DesignError(
                f"doe: the {doe.kind} design ({design.n_runs} runs) cannot estimate the "
                f"{model.description(study.space.names)}: rank {rank} < {model.n_terms} terms"
                + _too_few_levels(design, model)
            )
    holdout = None
    h = study.holdout
    if h is not None and h.enabled:
        hcls = GENERATORS.lookup(h.kind, "holdout.kind")
        hseed = h.seed if h.seed is not None else (study.study.seed + 1 if hcls.seeded else None)
        holdout = make_design(study.space, h.kind, n=h.n, seed=hseed, field="holdout", **h.options)
    return design, holdout


def _too_few_levels(design: Design, model) -> str:
    """Why a square cannot be estimated: its factor takes fewer than three values."""
    squared = np.any(model.powers >= 2, axis=0)
    short = []
    for factor, has_square in zip(design.space.factors, squared):
        values = np.unique(design.points[factor.name])
        if has_square and len(values) < 3:
            short.append(f"{factor.name} takes {len(values)} value(s) ({', '.join(f'{v:g}' for v in values)})")
    if not short:
        return ""
    return (f" ({'; '.join(short)}: a square needs three; give the factor a third level, or fit the linear form, "
            "[surrogates.quadratic] form = \"linear\")")


class DesignStage(Stage):
    name = "design"
    timer = "doe"

    def run(self, ctx: StageContext, inputs: Mapping[str, Any]) -> DesignOutput:
        design, holdout = plan_designs(ctx.study)
        check_beyond_bounds(ctx.simulator, design, "doe")
        if holdout is not None:
            check_beyond_bounds(ctx.simulator, holdout, "holdout")
        return DesignOutput(design, holdout)


def check_beyond_bounds(simulator: Any, design: Design, field: str) -> None:
    """Points beyond the factors' bounds (circumscribed CCD) must be values the model takes."""
    specs = getattr(simulator, "parameters", {}) or {}
    points = design.points
    for factor in design.space.factors:
        spec = specs.get(factor.name)
        if spec is None:
            continue
        for value in points[factor.name]:
            if factor.low <= value <= factor.high:
                continue
            problem = spec.problem(float(value))
            if problem:
                raise ConfigError(
                    f"{field}: the {design.kind} design puts {factor.name} at {value:g}, beyond its bounds "
                    f"[{factor.low:g}, {factor.high:g}], where the model refuses it ({problem}); narrow "
                    f"factors.{factor.name} or use {field}.variant = \"inscribed\"")
