"""Study files: TOML, validated into frozen dataclasses.

Every section is declared once in :mod:`doeflow.pipelines.schema` and validated through
:func:`doeflow.validation.from_mapping`: an unknown key fails with its path and the valid
keys (``factors.k.lo: unknown key (did you mean 'low'?)``).  Cross-references are checked
here: responses against the simulator's metrics, factors against its parameters, designs
and objectives against each other.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from doeflow.doe.models import PolynomialModel
from doeflow.doe.space import DesignSpace
from doeflow.errors import ConfigError
from doeflow.pipelines.schema import (
    DOE_RANGE,
    CompareDesign,
    GeneratorConfig,
    HoldoutConfig,
    ObjectiveConfig,
    OptimizerConfig,
    ReferenceValue,
    ReportConfig,
    VerificationConfig,
    SimulatorConfig,
    StudyFile,
    StudySection,
    SurrogatesConfig,
    SweepConfig,
    TrackingConfig,
)
from doeflow.validation import from_mapping

__all__ = ["Study", "load_study", "parse_study", "DOE_RANGE"]


@dataclass(frozen=True)
class Study:
    """A validated study file."""

    study: StudySection
    simulator: SimulatorConfig
    space: DesignSpace
    doe: GeneratorConfig
    holdout: HoldoutConfig | None
    surrogates: SurrogatesConfig
    objectives: tuple[ObjectiveConfig, ...]
    optimizer: OptimizerConfig
    alpha_sweep: SweepConfig | None
    designs: tuple[CompareDesign, ...]
    tracking: TrackingConfig
    references: tuple[ReferenceValue, ...]
    source: str = ""
    path: str | None = None
    report: ReportConfig = field(default_factory=ReportConfig)
    verification: VerificationConfig | None = None

    @property
    def baseline(self) -> str | None:
        """The design every other is compared with: ``[report] baseline``, else ``base`` if given."""
        if self.report.baseline is not None:
            return self.report.baseline
        return "base" if any(d.name == "base" for d in self.designs) else None

    @property
    def family_factor(self) -> str | None:
        """The factor the frequency-response family spans: ``[report] family``, else ``b``."""
        if self.report.family is not None:
            return self.report.family
        return "b" if "b" in self.space.names else None

    @property
    def name(self) -> str:
        return self.study.name

    @property
    def experiment(self) -> str:
        return self.tracking.experiment or self.study.name

    @property
    def digest(self) -> str:
        """Hash of the parsed content (what resume compares)."""
        return hashlib.sha256(json.dumps(self.canonical(), sort_keys=True, default=str).encode()).hexdigest()

    def canonical(self) -> dict[str, Any]:
        """The study as plain data, independent of formatting and comments."""
        return tomllib.loads(self.source) if self.source else {}

    @property
    def responses(self) -> tuple[str, ...]:
        """Responses to model: the configured list, else those objectives and constraints use."""
        if self.surrogates.responses:
            return self.surrogates.responses
        names: list[str] = []
        for obj in self.objectives:
            names.append(obj.response)
            names += [c.response for c in obj.constraints]
        return tuple(dict.fromkeys(names))

    def polynomial_surrogate_kinds(self) -> tuple[str, ...]:
        """The fitted kinds that state themselves as polynomials (the DOE must estimate them)."""
        from doeflow.surrogates import SURROGATES

        return tuple(k for k in self.surrogates.kinds if SURROGATES.lookup(k).polynomial)

    def surrogate_model(self) -> PolynomialModel:
        q = self.surrogates.quadratic
        feats = None
        if q.interaction_features is not None:
            feats = tuple(self.space.names.index(f) for f in q.interaction_features)
        return PolynomialModel(q.form, self.space.dim, feats)

    def objective(self, name: str) -> ObjectiveConfig:
        for obj in self.objectives:
            if obj.name == name:
                return obj
        raise KeyError(name)


def _files_beside(file: StudyFile, folder: Path) -> StudyFile:
    """``file`` with the files it names (an FMU, a measured road profile) found beside the
    study file when they are there: a relative path is the study's, not the current
    folder's (workers get the absolute path)."""
    import dataclasses

    def beside(name: str) -> str | None:
        candidate = folder / name
        return str(candidate) if not Path(name).is_absolute() and candidate.is_file() else None

    simulator = file.simulator
    if simulator.model.startswith("fmu:") and (fmu := beside(simulator.model[4:])):
        simulator = dataclasses.replace(simulator, model=f"fmu:{fmu}")
    for key in ("road", "road_left", "road_right"):
        road = getattr(simulator, key)
        if isinstance(road, dict) and road.get("kind") == "csv" and isinstance(road.get("path"), str) \
                and (profile := beside(road["path"])):
            simulator = dataclasses.replace(simulator, **{key: {**road, "path": profile}})
    return dataclasses.replace(file, simulator=simulator) if simulator is not file.simulator else file


def parse_study(text: str, path: str | None = None) -> Study:
    """Validate the text of a study file.

    Raises
    ------
    ConfigError
        Naming the field and the allowed values.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        where = f"{path}: " if path else ""
        raise ConfigError(f"{where}malformed TOML: {exc}") from None
    if path is not None:
        # python: models next to the study file import without PYTHONPATH (appended, so a
        # file there never shadows an installed package); forked workers inherit it.
        folder = str(Path(path).resolve().parent)
        if folder not in sys.path:
            sys.path.append(folder)
    file = from_mapping(StudyFile, data, "")
    if path is not None:
        file = _files_beside(file, Path(path).resolve().parent)
    from doeflow.simulators import RESERVED_NAMES, reserved_reason

    simulator = file.simulator.build()
    requested = _metrics_on_request(file, simulator)
    if requested:  # computed only on request (each costs the model more states): the study asks for them
        extra = tuple(file.simulator.extra_metrics or ()) + requested
        file = dataclasses.replace(file, simulator=dataclasses.replace(file.simulator, extra_metrics=extra))
        simulator = file.simulator.build()
    specs = simulator.parameters
    for name in file.factors:
        if name in RESERVED_NAMES:
            raise ConfigError(f"factors.{name}: the name is reserved {reserved_reason()}; rename the parameter")
    for name in simulator.metric_names:
        if name in file.factors:
            raise ConfigError(f"factors.{name}: {file.simulator.model} also has a metric named {name!r}; "
                              "rename the metric (the point tables hold factors and metrics side by side)")
        if name in RESERVED_NAMES:
            raise ConfigError(f"simulator.model: {file.simulator.model} has a metric named {name!r}, which is reserved "
                              f"{reserved_reason()}; rename it")
    used = getattr(simulator, "used_parameters", None)
    for name, factor in file.factors.items():
        if specs and name not in specs:
            raise ConfigError(f"factors.{name}: not a parameter of {file.simulator.model}; valid: {', '.join(specs)}")
        if used is not None and name not in used:  # every run would spend a dimension on nothing
            raise ConfigError(f"factors.{name}: the layout {simulator.layout} does not read {name}; "
                              f"it reads {', '.join(used)}")
        if specs:
            for side in ("low", "high"):
                problem = specs[name].problem(getattr(factor, side))
                if problem:
                    raise ConfigError(f"factors.{name}.{side}: {problem}")
        if name in file.simulator.params:
            raise ConfigError(f"factors.{name}: also fixed in simulator.params; a design variable cannot be both")
    space = DesignSpace(tuple(file.factors.values()))
    simulator.validate_params(dict(file.simulator.params), "simulator.params")
    if specs and file.factors:  # the box's corner of every factor at its low (a vehicle's least stiff strut)
        lows = {name: factor.low for name, factor in file.factors.items()}
        simulator.validate_params({**file.simulator.params, **lows}, "factors (each at its low)")
    result = Study(
        file.study, file.simulator, space, file.doe, file.holdout, file.surrogates,
        tuple(file.objectives.values()), file.optimizer, file.alpha_sweep, tuple(file.designs.values()),
        file.tracking, file.reference, text, path, report=file.report,
        verification=file.verification,
    )
    _cross_check(result, simulator)
    return result


def _metrics_on_request(file: StudyFile, simulator) -> tuple[str, ...]:
    """The metrics the study names that its model computes only on request, not yet requested."""
    on_request = getattr(simulator, "weighted_metrics", {})
    named = list(file.surrogates.responses) + [r.metric for r in file.reference if not r.verified]
    for name, objective in file.objectives.items():
        named += [objective.response or name] + [c.response for c in objective.constraints]
    return tuple(m for m in dict.fromkeys(named) if m in on_request and m not in simulator.metric_names)


def _cross_check(study: Study, simulator) -> None:
    metrics = set(simulator.metric_names)

    def check_metric(name: str, path: str) -> None:
        # A python: or FMU model names its metrics only when it runs; a factor is known now
        # (and the point tables cannot hold a metric of a factor's name beside it).
        if name in study.space.names:
            raise ConfigError(f"{path}: {name!r} is a factor, not a response of the model; an objective, "
                              f"constraint or surrogate is on a metric the model returns")
        if metrics and name not in metrics:
            on_request = ", ".join(getattr(simulator, "weighted_metrics", {}))
            raise ConfigError(f"{path}: unknown response {name!r}; valid: {', '.join(simulator.metric_names)}"
                              + (f" (on request: {on_request})" if on_request else ""))

    for i, r in enumerate(study.surrogates.responses):
        check_metric(r, f"surrogates.responses[{i}]")
    q = study.surrogates.quadratic
    if q.interaction_features is not None:
        if q.form != "interaction":
            raise ConfigError("surrogates.quadratic.interaction_features: applies only with form = \"interaction\"")
        for f in q.interaction_features:
            if f not in study.space.names:
                raise ConfigError(
                    f"surrogates.quadratic.interaction_features: {f!r} is not a factor; factors: {', '.join(study.space.names)}"
                )
    modelled = set(study.responses)
    for r in study.surrogates.transform:
        if r not in modelled:
            raise ConfigError(f"surrogates.transform.{r}: {r!r} is not a modelled response; "
                              f"modelled: {', '.join(study.responses)}")
    for obj in study.objectives:
        path = f"objectives.{obj.name}"
        check_metric(obj.response, f"{path}.response")
        if obj.response not in modelled:
            raise ConfigError(f"{path}.response: {obj.response!r} has no surrogate; add it to surrogates.responses")
        for i, c in enumerate(obj.constraints):
            check_metric(c.response, f"{path}.constraints[{i}].response")
            if c.response not in modelled:
                raise ConfigError(
                    f"{path}.constraints[{i}].response: {c.response!r} has no surrogate; add it to surrogates.responses"
                )
    if study.alpha_sweep is not None:
        names = [o.name for o in study.objectives]
        for i, name in enumerate(study.alpha_sweep.objectives):
            if name not in names:
                raise ConfigError(f"alpha_sweep.objectives[{i}]: unknown objective {name!r}; defined: {', '.join(names) or 'none'}")
    reserved = {f"{prefix}-{o.name}" for o in study.objectives for prefix in ("optimal", "direct", "adaptive")}
    for d in study.designs:
        if d.name in reserved:
            raise ConfigError(f"designs.{d.name}: the name is reserved for an optimum")
        try:
            built = study.simulator.build(**({"layout": d.layout} if d.layout is not None else {}))
        except ConfigError as exc:
            raise ConfigError(f"designs.{d.name}.layout: {exc}") from None
        built.validate_params({**study.simulator.params, **d.params}, f"designs.{d.name}.params")
    # The optima a study makes: a report or reference may name only those (and the compared designs).
    made = {"optimal": True, "direct": study.optimizer.direct.enabled, "adaptive": study.optimizer.adaptive.enabled}
    design_names = {d.name for d in study.designs} | {f"{prefix}-{o.name}" for o in study.objectives
                                                      for prefix, on in made.items() if on}
    _check_verification(study)
    if study.report.baseline is not None and study.report.baseline not in design_names:
        raise _unknown_design("report.baseline", study.report.baseline, design_names, reserved)
    if study.report.family is not None and study.report.family not in study.space.names:
        raise ConfigError(f"report.family: {study.report.family!r} is not a factor; "
                          f"factors: {', '.join(study.space.names)}")
    for i, r in enumerate(study.references):
        path = f"reference[{i}]"
        check_metric(r.metric, f"{path}.metric")
        for key in ("design", "baseline"):
            value = getattr(r, key)
            if value is not None and value not in design_names:
                raise _unknown_design(f"{path}.{key}", value, design_names, reserved)


def _unknown_design(path: str, value: str, design_names: set[str], reserved: set[str]) -> ConfigError:
    """The error for a design name the study does not make (saying why, for an optimum that is switched off)."""
    why = ""
    if value in reserved:
        table = "optimizer." + value.split("-", 1)[0]
        why = f" (made only with [{table}] enabled = true)"
    return ConfigError(f"{path}: unknown design {value!r}{why}; designs: {', '.join(sorted(design_names))}")


def _check_verification(study: Study) -> None:
    v = study.verification
    needs = [r for r in study.references if r.verified]
    if v is None:
        if needs:
            raise ConfigError(f"reference[{study.references.index(needs[0])}]: measured on a verification model; "
                              "add a [verification] section")
        return
    if study.simulator.model not in ("quarter-car", "quarter-car-mechanism"):
        raise ConfigError(f"verification: compares inerter models of the quarter car; simulator.model is "
                          f"{study.simulator.model!r}")
    from doeflow.simulators import QuarterCarMechanism

    specs = QuarterCarMechanism().parameters
    for name in v.params:
        if name not in specs:
            raise ConfigError(f"verification.params.{name}: not a mechanism parameter; valid: {', '.join(specs)}")
    QuarterCarMechanism().validate_params(dict(v.params), "verification.params")
    for r in needs:
        model = r.model or "ideal"
        if model not in v.models or (r.kind == "model-difference" and set(v.models) != {"ideal", "mechanism"}):
            raise ConfigError(f"reference[{study.references.index(r)}].model: {model!r} is not among "
                              f"verification.models ({', '.join(v.models)})")


def load_study(path: str | Path) -> Study:
    """Read and validate a study file."""
    file = Path(path)
    if file.is_dir():
        studies = sorted(p.name for p in file.glob("*.toml"))[:5]
        raise ConfigError(f"{path}: is a folder, not a study file"
                          + (f"; it holds {', '.join(studies)}" if studies else ""))
    if not file.is_file():
        raise ConfigError(f"{path}: no such study file")
    try:
        text = file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read ({exc})") from None
    return parse_study(text, str(file))
