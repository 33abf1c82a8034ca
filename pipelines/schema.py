"""The study file's sections, each declared once as a frozen dataclass.

Validation (:func:`doeflow.validation.from_mapping`), the JSON Schema printed by
``doeflow schema`` and the README's study-file table are all read off these declarations.
Cross-references (responses against the simulator's metrics, factors against its
parameters, designs and objectives against each other) are checked in
:mod:`doeflow.pipelines.config`, once the simulator is known.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping

from doeflow.doe.generators import CCD_FRACTIONS, CCD_VARIANTS, GENERATORS, LHS_CRITERIA
from doeflow.doe.space import Factor
from doeflow.validation import FieldError, setting

__all__ = [
    "DOE_RANGE",
    "StudySection",
    "SimulatorConfig",
    "GeneratorConfig",
    "HoldoutConfig",
    "SurrogatesConfig",
    "ConstraintConfig",
    "ObjectiveConfig",
    "RefineConfig",
    "DirectConfig",
    "OptimizerConfig",
    "SweepConfig",
    "CompareDesign",
    "TrackingConfig",
    "ReferenceValue",
    "StudyFile",
    "SIMULATOR_SETTINGS",
]

DOE_RANGE = "doe-range"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
#: ``[simulator]`` keys passed to the model as settings.
SIMULATOR_SETTINGS = ("t_end", "dt", "h2_kappa", "h2_speed", "rtol", "extra_metrics")


def _generators() -> list[str]:
    return sorted(GENERATORS)


def _surrogate_kinds() -> list[str]:
    from doeflow.surrogates import SURROGATES

    return sorted(SURROGATES)


def _methods() -> list[str]:
    from doeflow.optimizers import METHODS

    return sorted(METHODS)


@dataclass(frozen=True)
class StudySection:
    """``[study]``: the study's name, seed and failure policy."""

    name: str = setting(doc="names the MLflow experiment and the output folder",
                        required_hint="it names the MLflow experiment and the output folder")
    seed: int = setting(1, minimum=0, doc="seed of every random choice (LHS, starts, GP restarts)")
    description: str = setting("", doc="free text, shown in the report")
    on_error: Literal["stop", "skip"] = setting(
        "stop", doc="a failed point stops the study, or is skipped (failed optima become results)")
    timeout: float | None = setting(None, exclusive_minimum=0.0, doc="seconds one point may take")

    def __post_init__(self) -> None:
        if not _NAME.match(self.name):
            raise FieldError("name", f"use ASCII letters, digits, '_', '-' and '.', starting with a letter or digit, "
                                     f"got {self.name!r}")


@dataclass(frozen=True)
class SimulatorConfig:
    """``[simulator]``: the model and everything besides the design variables."""

    model: str = setting(doc="quarter-car, half-car, quarter-car-mechanism, python:pkg.module:function or fmu:FILE",
                         required_hint="quarter-car, half-car, quarter-car-mechanism, python:pkg.module:function "
                                       "or fmu:FILE")
    layout: str | None = setting(None, doc="strut layout: base, parallel, series or a network expression")
    t_end: float | None = setting(None, doc="simulated time [s]")
    dt: float | None = setting(None, doc="time step [s]")
    h2_kappa: float | None = setting(None, doc="road roughness coefficient of the H2 (random road) indices")
    h2_speed: float | None = setting(None, doc="vehicle speed of the H2 indices [m/s]")
    rtol: float | None = setting(None, doc="relative tolerance of the implicit integrator (quarter-car-mechanism)")
    extra_metrics: tuple[str, ...] | None = setting(
        None, doc="metrics computed only on request (quarter-car, half-car): the ISO 2631-1 Wk-weighted body "
                  "acceleration's rms_zs_acc_wk, vdv_zs_acc_wk (dose), h2_zs_acc_wk (random road; half-car z2); "
                  "a study adds those its responses, objectives, constraints and references name")
    params: dict[str, float] = setting(default_factory=dict, doc="fixed values of parameters that are not factors")
    road: dict[str, Any] | None = setting(None, doc="the road: kind and its settings")
    road_left: dict[str, Any] | None = setting(None, doc="left-wheel road (half-car)")
    road_right: dict[str, Any] | None = setting(None, doc="right-wheel road (half-car)")
    fmu: dict[str, Any] | None = setting(
        None, doc='fmu: models: parameters = { study name = "FMU variable" }, outputs = ["FMU variable", ...]')

    @property
    def settings(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in SIMULATOR_SETTINGS if getattr(self, k) is not None}

    def kwargs(self, **overrides: Any) -> dict[str, Any]:
        """Keyword arguments of the simulator: settings, layout, roads, then ``overrides``."""
        out: dict[str, Any] = dict(self.settings)
        if self.layout is not None:
            out["layout"] = self.layout
        for key in ("road", "road_left", "road_right", "fmu"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        out.update(overrides)
        return out

    def build(self, **overrides: Any):
        """The simulator; settings errors name their study-file field."""
        from doeflow.simulators import make_simulator

        kwargs = self.kwargs(**overrides)
        names = {k: f"simulator.{k}" for k in ("layout", "road", "road_left", "road_right", "fmu") + SIMULATOR_SETTINGS}
        return make_simulator(self.model, field="simulator.model", names=names, **kwargs)


#: Generator options, documented here and checked by the generator itself (which names the field).
_OPTIONS = ("criterion", "iterations", "levels", "variant", "fraction", "center", "replicates", "columns")


@dataclass(frozen=True)
class GeneratorConfig:
    """``[doe]``: a generator kind and its options."""

    kind: str = setting(choices=_generators, doc="the generator", required_hint="the generator")
    n: int | None = setting(None, minimum=2, doc="number of points (LHS)")
    seed: int | None = setting(None, minimum=0, doc="seed (default: study.seed; hold-out study.seed + 1)")
    criterion: str | None = setting(None, choices=LHS_CRITERIA, check=False, doc="LHS criterion")
    iterations: int | None = setting(None, minimum=1, check=False, doc="LHS candidates the criterion chooses from (maximin, centermaximin, correlation; default 5)")
    levels: int | tuple[int, ...] | None = setting(None, minimum=2, check=False,
                                                   doc="full-factorial levels: one count, or one per factor "
                                                       "(default 3, a discrete factor its number of levels)")
    variant: str | None = setting(None, choices=CCD_VARIANTS, check=False, doc="CCD variant")
    fraction: str | None = setting(None, choices=CCD_FRACTIONS, check=False,
                                   doc="CCD factorial part: full (default) or resolution-v, the smallest fraction "
                                       "that still estimates the quadratic (5 to 10 factors)")
    center: int | None = setting(None, minimum=0, check=False,
                                 doc="centre runs (CCD, Box-Behnken: default 1; other kinds: added, default 0)")
    replicates: int | None = setting(None, minimum=1, check=False,
                                     doc="the whole design repeated (separate runs; default 1)")
    columns: tuple[int, ...] | None = setting(None, minimum=1, check=False,
                                              doc="orthogonal-array columns (1-based) in factor order")

    @property
    def enabled(self) -> bool:
        return True

    @property
    def options(self) -> dict[str, Any]:
        """The generator options that were given (the generator rejects those that do not apply)."""
        return {k: getattr(self, k) for k in _OPTIONS if getattr(self, k) is not None}


@dataclass(frozen=True)
class HoldoutConfig(GeneratorConfig):
    """``[holdout]``: an independent design to test the surrogates on."""

    enabled: bool = setting(True, doc="simulate the hold-out design")  # type: ignore[assignment]


@dataclass(frozen=True)
class SurrogatesConfig:
    """``[surrogates]``: which responses are modelled, by which kinds, which one optimises."""

    responses: tuple[str, ...] = setting((), doc="responses to model (default: those the objectives use)")
    kinds: tuple[str, ...] = setting(("quadratic", "gp"), choices=_surrogate_kinds, doc="surrogate kinds to fit")
    use: str | None = setting(None, doc='the kind the optimisers use (default: the first of kinds, with a warning '
                                        "where another predicts at least twice as well); \"auto\": per response the "
                                        "kind with the lower hold-out RMSE (else the higher Q^2)")
    sparse: bool = setting(False, doc="also fit lasso-selected sparse polynomials")
    transform: dict[str, Literal["log"]] = setting(
        default_factory=dict, doc='responses fitted on a transformed scale: { RESPONSE = "log" } (every surrogate '
                                  "kind fits log(y) and predicts y; for responses that span orders of magnitude)")
    options_by_kind: Mapping[str, Any] = field(default_factory=dict, metadata={"internal": True})
    #: Whether the study file named ``use`` (False: it defaulted to the first of ``kinds``).
    use_given: bool = field(default=True, metadata={"internal": True})

    #: ``[surrogates.KIND]`` tables, one per registered kind, go to ``options_by_kind``.
    dynamic_field = "options_by_kind"

    @staticmethod
    def table_types() -> dict[str, type]:
        from doeflow.surrogates import SURROGATES

        return {name: cls.Options for name, cls in SURROGATES.items()}

    def __post_init__(self) -> None:
        if not self.kinds:
            raise FieldError("kinds", f"give at least one of {', '.join(_surrogate_kinds())}")
        if len(set(self.kinds)) != len(self.kinds):
            raise FieldError("kinds", "a kind is listed twice")
        if self.use is None:
            object.__setattr__(self, "use", self.kinds[0])
            object.__setattr__(self, "use_given", False)
        elif self.use != "auto" and self.use not in self.kinds:
            raise FieldError("use", f"unknown value {self.use!r}; valid: {', '.join(self.kinds)}, auto")
        if not self.options_by_kind:
            object.__setattr__(self, "options_by_kind", {n: t() for n, t in self.table_types().items()})

    def options(self, kind: str) -> Any:
        """The options of one surrogate kind (``[surrogates.KIND]``)."""
        return self.options_by_kind[kind]

    @property
    def quadratic(self):
        return self.options("quadratic")

    @property
    def gp(self):
        return self.options("gp")


@dataclass(frozen=True)
class ConstraintConfig:
    """``lower <= response <= upper``; a bound is a number or ``"doe-range"``."""

    response: str = setting(doc="the constrained response")
    lower: float | Literal["doe-range"] | None = setting(None, doc='lower bound: a number or "doe-range"')
    upper: float | Literal["doe-range"] | None = setting(None, doc='upper bound: a number or "doe-range"')

    def __post_init__(self) -> None:
        if self.lower is None and self.upper is None:
            raise FieldError("", f'give lower and/or upper (a number or "{DOE_RANGE}")')
        if isinstance(self.lower, float) and isinstance(self.upper, float) and self.lower > self.upper:
            raise FieldError("", f"empty range, lower {self.lower:g} > upper {self.upper:g}")


@dataclass(frozen=True)
class ObjectiveConfig:
    """``[objectives.NAME]``: a response to minimise or maximise under constraints."""

    name: str
    response: str | None = setting(None, doc="the response (default: the objective's name)")
    sense: Literal["min", "max"] = setting("min", doc="minimise or maximise")
    constraints: tuple[ConstraintConfig, ...] = setting((), doc="constraints, a list of tables")

    key_field = "name"

    def __post_init__(self) -> None:
        if self.response is None:
            object.__setattr__(self, "response", self.name)


@dataclass(frozen=True)
class RefineConfig:
    """``[optimizer.refine]``: sequential refinement of the optimum by local simulations."""

    enabled: bool = setting(True, doc="refine each optimum")
    tolerance: float = setting(0.01, exclusive_minimum=0.0, doc="stop when predicted and simulated agree this well")
    max_iter: int = setting(3, minimum=0, doc="refinement iterations at most")
    n_local: int = setting(3, minimum=1, doc="local points added per iteration")
    radius: float = setting(0.5, exclusive_minimum=0.0, maximum=2.0, doc="first trust radius (coded units)")


@dataclass(frozen=True)
class DirectConfig:
    """``[optimizer.direct]``: optimisation on the simulator itself (finite differences)."""

    enabled: bool = setting(True, doc="run the direct optimisation")
    maxiter: int = setting(40, minimum=1, doc="SQP iterations at most")
    n_starts: int = setting(2, minimum=1, doc="starts: the surrogate optimum, then the best feasible DOE points")


@dataclass(frozen=True)
class AdaptiveConfig:
    """``[optimizer.adaptive]``: sequential infill on Gaussian processes after the DOE."""

    enabled: bool = setting(False, doc="run the adaptive infill loop for each objective")
    budget: int = setting(20, minimum=1, doc="simulations the loop may spend per objective")
    batch: int = setting(1, minimum=1, doc="points per round (chosen by local penalisation, simulated together)")
    acquisition: Literal["ei", "lcb", "trust-region", "sego", "hybrid"] = setting(
        "ei", doc="ei: expected improvement x probability of feasibility; lcb: lower confidence bound; "
                  "trust-region: ei within a box around the best point; sego: ei subject to the constraints' "
                  "GP means (a round whose ei collapses is chosen again by ei x feasibility); hybrid: ei rounds "
                  "alternating with trust-region rounds")
    tolerance: float = setting(1e-3, exclusive_minimum=0.0,
                               doc="stop when the best expected improvement, over the objective's range, is below")
    kappa: float = setting(2.0, exclusive_minimum=0.0, doc="lcb: mu - kappa sigma")
    exploit: bool = setting(False, doc="ei: every second round starts with the GP mean's feasible minimum")
    kernel: Literal["matern", "rbf", "auto"] = setting(
        "matern", doc="the loop's GP kernel (its other options are [surrogates.gp]'s): matern (5/2, or "
                      "[surrogates.gp] nu), rbf, or auto (chosen again each round by leave-one-out error; on "
                      "few points a worse guide)")
    length_scale_cap: float = setting(
        2.0, exclusive_minimum=0.0,
        doc="when the best expected improvement falls below max(tolerance, 0.01) of the objective's range, refit "
            "the objective's GP with every length scale at most this (in units of each factor's range) and take the "
            "round's points from it if it expects more; 100 (the GP's bound) turns the check off")
    prior: float = setting(
        1.0, minimum=0.0,
        doc="weight of the loop's GP prior on length scales (near the box's size) and signal variance, Optuna's GP "
            "sampler's ([surrogates.gp] prior): on the few points of a loop's first rounds it needed fewer "
            "simulations than maximum likelihood; 0: maximum likelihood")
    sego_sd_floor: float = setting(
        1e-2, minimum=0.0,
        doc="sego: the least standard deviation of each constraint's GP, in units of that constraint's range, "
            "wherever a probability of feasibility is asked (its fallback to ei, the search for a first feasible "
            "point): a GP that interpolates a deterministic simulator is over-confident near its points; 0 trusts it")

    def __post_init__(self) -> None:
        if self.batch > self.budget:
            raise FieldError("batch", f"must be at most budget ({self.budget}), got {self.batch}: a round "
                                      "cannot simulate more points than the loop may spend")


@dataclass(frozen=True)
class OptimizerConfig:
    """``[optimizer]``: the constrained optimiser on the surrogates."""

    method: str = setting("slsqp", choices=_methods, doc="optimiser method")
    n_starts: int = setting(8, minimum=0, doc="random starts besides the best DOE points")
    certify: bool = setting(True, doc="global certificates where the surrogates are polynomials")
    refine: RefineConfig = setting(default_factory=RefineConfig, doc="refinement")
    direct: DirectConfig = setting(default_factory=DirectConfig, doc="direct optimisation")
    adaptive: AdaptiveConfig = setting(default_factory=AdaptiveConfig, doc="adaptive infill")


@dataclass(frozen=True)
class SweepConfig:
    """``[alpha_sweep]``: the weighted sweep between two objectives."""

    objectives: tuple[str, str] = setting(doc="two objective names", required_hint="two objective names")
    alphas: int | tuple[float, ...] = setting(11, doc="number of weights from 0 to 1, or the weights")
    n_starts: int = setting(3, minimum=0, doc="random starts per weight")
    method: Literal["weighted", "epsilon"] = setting(
        "weighted", doc='"weighted": (1 - alpha) f1~ + alpha f2~; "epsilon": min f1 with f2 bounded, the bounds '
                        "spread over f2's payoff range (reaches non-convex parts of the front)")

    def __post_init__(self) -> None:
        if self.objectives[0] == self.objectives[1]:
            raise FieldError("objectives", "give two different objective names")
        if isinstance(self.alphas, int):
            if self.alphas < 2:
                raise FieldError("alphas", f"must be >= 2, got {self.alphas}")
            values = tuple(round(i / (self.alphas - 1), 12) for i in range(self.alphas))
        else:
            values = tuple(float(a) for a in self.alphas)
            if len(values) < 2:
                raise FieldError("alphas", "give at least two values")
            if any(not 0.0 <= a <= 1.0 for a in values):
                raise FieldError("alphas", "weights must lie in [0, 1]")
            twice = sorted({a for a in values if values.count(a) > 1})
            if twice:  # the same weight gives the same point of the front twice
                raise FieldError("alphas", f"{', '.join(f'{a:g}' for a in twice)} given twice; give each weight once")
        object.__setattr__(self, "alphas", values)


@dataclass(frozen=True)
class CompareDesign:
    """``[designs.NAME]``: a design to simulate and compare (``base`` is the baseline)."""

    name: str
    layout: str | None = setting(None, doc="strut layout (default: the simulator's)")
    params: dict[str, float] = setting(default_factory=dict, doc="parameter values")

    key_field = "name"


@dataclass(frozen=True)
class TrackingConfig:
    """``[tracking]``: MLflow."""

    experiment: str | None = setting(None, doc="MLflow experiment (default: study.name)")
    point_runs: bool = setting(False, doc="one child run per DOE point")


@dataclass(frozen=True)
class ReportConfig:
    """``[report]``: what the report compares against and what it plots."""

    baseline: str | None = setting(
        None, doc='the design the others are compared with (default: "base" when it is one of [designs]; '
                  'without a baseline no "vs baseline" columns are shown)')
    family: str | None = setting(
        None, doc='a factor whose range the frequency-response family spans (default: "b" when it is a factor)')
    family_levels: int = setting(5, minimum=2, maximum=12, doc="curves in the frequency-response family")
    contours: bool = setting(True, doc="response-surface contours of each objective's surrogate (a curve along "
                                       "the factor in a one-factor study)")


@dataclass(frozen=True)
class ReferenceValue:
    """``[[reference]]``: a published number to print beside doeflow's.

    ``kind = "improvement"``: ``100 (baseline - design) / baseline`` of ``metric`` in %;
    ``kind = "value"``: the metric itself; ``kind = "model-difference"``: ``100 (mechanism -
    ideal) / ideal`` of ``metric`` at ``design`` (from the verification stage).  With
    ``model = "mechanism"`` the design's value is the verification's mechanism model's.
    """

    label: str = setting(doc="the row's label")
    metric: str = setting(doc="the metric")
    design: str = setting(doc="the design it is measured on")
    published: float = setting(doc="the published value")
    baseline: str | None = setting(None, doc='the baseline design (kind = "improvement")')
    kind: Literal["improvement", "value", "model-difference"] = setting(
        "improvement", doc="improvement in %, the value itself, or mechanism vs ideal in %")
    source: str = setting("", doc="where the number was published")
    model: Literal["ideal", "mechanism"] | None = setting(
        None, doc='the verification model the design is measured with (default: the study\'s simulator)')

    def __post_init__(self) -> None:
        if self.kind == "improvement" and self.baseline is None:
            raise FieldError("baseline", 'required for kind = "improvement"')

    @property
    def verified(self) -> bool:
        """Measured by the verification stage (on its models) rather than on the study's simulator."""
        return self.model is not None or self.kind == "model-difference"


#: Models the verification stage compares.
VERIFICATION_MODELS = ("ideal", "mechanism")


@dataclass(frozen=True)
class VerificationConfig:
    """``[verification]``: the compared and optimal designs simulated again with the ideal
    inerter and with its mechanism (``quarter-car-mechanism``), side by side."""

    models: tuple[str, ...] = setting(VERIFICATION_MODELS, choices=lambda: list(VERIFICATION_MODELS),
                                      doc="the models each design is simulated with")
    inertance: Literal["match", "params"] = setting(
        "match", doc='"match": the flywheel inertia J gives each design\'s b; "params": J as given in params')
    calibrate: bool = setting(False, doc="fit J by least squares so the mechanism matches the ideal model "
                                         "at the first optimum")
    convergence: bool = setting(True, doc="calculation verification: the mechanism's metrics against a "
                                          "reference solution over integrator tolerances")
    tolerances: tuple[float, ...] = setting((1e-3, 1e-4, 1e-5, 1e-6, 1e-7), exclusive_minimum=0.0,
                                            doc="tolerances of the convergence study")
    reference_rtol: float = setting(1e-9, exclusive_minimum=0.0, doc="tolerance of the reference solution")
    params: dict[str, float] = setting(default_factory=dict, doc="mechanism parameters (backlash, mu_static, ...)")

    def __post_init__(self) -> None:
        if len(set(self.models)) != len(self.models) or not self.models:
            raise FieldError("models", f"give each of {', '.join(VERIFICATION_MODELS)} at most once")
        if self.reference_rtol >= min(self.tolerances):
            raise FieldError("reference_rtol", f"must be below every tolerance (smallest {min(self.tolerances):g})")


@dataclass(frozen=True)
class StudyFile:
    """A study file: every section, validated (cross-references aside)."""

    study: StudySection = setting(doc="the study", required_hint="the [study] section is missing")
    simulator: SimulatorConfig = setting(doc="the model", required_hint="the [simulator] section is missing")
    factors: dict[str, Factor] = setting(doc="design variables: NAME = { low, high, unit, levels }",
                                         required_hint="the [factors] section is missing")
    doe: GeneratorConfig = setting(doc="the design of experiments", required_hint="the [doe] section is missing")
    holdout: HoldoutConfig | None = setting(None, doc="the hold-out design")
    surrogates: SurrogatesConfig = setting(default_factory=SurrogatesConfig, doc="surrogates")
    objectives: dict[str, ObjectiveConfig] = setting(default_factory=dict, doc="objectives by name")
    optimizer: OptimizerConfig = setting(default_factory=OptimizerConfig, doc="the optimiser")
    alpha_sweep: SweepConfig | None = setting(None, doc="the sweep between two objectives")
    designs: dict[str, CompareDesign] = setting(default_factory=dict, doc="designs to compare by name")
    tracking: TrackingConfig = setting(default_factory=TrackingConfig, doc="MLflow")
    reference: tuple[ReferenceValue, ...] = setting((), doc="published numbers")
    report: ReportConfig = setting(default_factory=ReportConfig, doc="the HTML report")
    verification: VerificationConfig | None = setting(None, doc="ideal against mechanism inerter")

    def __post_init__(self) -> None:
        if not self.factors:
            raise FieldError("factors", "give at least one design variable, e.g. k = { low = 18000, high = 30000 }")
