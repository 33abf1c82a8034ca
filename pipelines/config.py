"""Study files: TOML, validated into frozen dataclasses.

Every key is checked; an unknown one fails with its path and the valid keys
(``factors.k.lo: unknown key (did you mean 'low'?)``).  Cross-references are checked too:
responses against the simulator's metrics, factors against its parameters, designs and
objectives against each other.  See ``studies/`` and the README for the format.
"""

from __future__ import annotations

import hashlib
import json
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from doeflow.doe.models import FORMS, PolynomialModel
from doeflow.doe.generators import GENERATORS, LHS_CRITERIA
from doeflow.doe.space import DesignSpace, Factor
from doeflow.errors import ConfigError
from doeflow.validation import as_bool, as_choice, as_float, as_int, as_str, check_keys

__all__ = ["Study", "load_study", "parse_study", "DOE_RANGE"]

DOE_RANGE = "doe-range"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_SIMULATOR_SETTINGS = ("t_end", "dt", "h2_kappa", "h2_speed")


def _table(data: Any, path: str) -> dict[str, Any]:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{path}: expected a table, got {data!r}")
    return dict(data)


def _str_list(value: Any, path: str) -> tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, (list, tuple)):
        raise ConfigError(f"{path}: expected a list of strings, got {value!r}")
    return tuple(as_str(v, path) for v in value)


# ---------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class StudySection:
    name: str
    seed: int = 1
    description: str = ""
    on_error: str = "stop"
    timeout: float | None = None

    @classmethod
    def parse(cls, data: Any) -> StudySection:
        data = _table(data, "study")
        check_keys(data, ("name", "seed", "description", "on_error", "timeout"), "study")
        if "name" not in data:
            raise ConfigError("study.name: required (it names the MLflow experiment and the output folder)")
        name = as_str(data["name"], "study.name")
        if not _NAME.match(name):
            raise ConfigError(f"study.name: use letters, digits, '_', '-' and '.', got {name!r}")
        timeout = data.get("timeout")
        return cls(
            name=name,
            seed=as_int(data.get("seed", 1), "study.seed", minimum=0),
            description=as_str(data.get("description", ""), "study.description"),
            on_error=as_choice(data.get("on_error", "stop"), "study.on_error", ("stop", "skip")),
            timeout=None if timeout is None else as_float(timeout, "study.timeout", exclusive_minimum=0.0),
        )


@dataclass(frozen=True)
class SimulatorConfig:
    """``[simulator]``: the model and everything besides the design variables."""

    model: str
    layout: str | None = None
    settings: dict[str, float] = field(default_factory=dict)
    params: dict[str, float] = field(default_factory=dict)
    road: dict[str, Any] | None = None
    road_left: dict[str, Any] | None = None
    road_right: dict[str, Any] | None = None

    @classmethod
    def parse(cls, data: Any) -> SimulatorConfig:
        data = _table(data, "simulator")
        check_keys(data, ("model", "layout", "params", "road", "road_left", "road_right") + _SIMULATOR_SETTINGS,
                   "simulator")
        if "model" not in data:
            raise ConfigError("simulator.model: required (quarter-car, half-car or python:pkg.module:function)")
        model = as_str(data["model"], "simulator.model")
        settings = {k: as_float(data[k], f"simulator.{k}") for k in _SIMULATOR_SETTINGS if k in data}
        params = {}
        for name, value in _table(data.get("params", {}), "simulator.params").items():
            params[name] = as_float(value, f"simulator.params.{name}")
        roads = {}
        for key in ("road", "road_left", "road_right"):
            if key in data:
                roads[key] = _table(data[key], f"simulator.{key}")
        layout = data.get("layout")
        return cls(model, None if layout is None else as_str(layout, "simulator.layout"), settings, params, **roads)

    def kwargs(self, **overrides: Any) -> dict[str, Any]:
        out: dict[str, Any] = dict(self.settings)
        if self.layout is not None:
            out["layout"] = self.layout
        for key in ("road", "road_left", "road_right"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        out.update(overrides)
        return out

    def build(self, **overrides: Any):
        """The simulator; settings errors name their study-file field."""
        from doeflow.simulators import make_simulator

        kwargs = self.kwargs(**overrides)
        if self.model.startswith("python:"):
            for key in kwargs:
                raise ConfigError(f"simulator.{key}: does not apply to a python: model")
            return make_simulator(self.model)
        names = {k: f"simulator.{k}" for k in ("layout", "road", "road_left", "road_right") + _SIMULATOR_SETTINGS}
        return make_simulator(self.model, field="simulator.model", names=names, **kwargs)


@dataclass(frozen=True)
class GeneratorConfig:
    """``[doe]`` or ``[holdout]``: a generator kind and its options."""

    kind: str
    n: int | None = None
    seed: int | None = None
    options: dict[str, Any] = field(default_factory=dict)
    enabled: bool = True

    @classmethod
    def parse(cls, data: Any, path: str, allow_disable: bool = False) -> GeneratorConfig:
        data = _table(data, path)
        allowed = ["kind", "n", "seed", "criterion", "iterations", "levels", "variant", "center", "columns"]
        if allow_disable:
            allowed.append("enabled")
        check_keys(data, allowed, path)
        enabled = as_bool(data.get("enabled", True), f"{path}.enabled") if allow_disable else True
        if "kind" not in data:
            raise ConfigError(f"{path}.kind: required; valid: {', '.join(sorted(GENERATORS))}")
        kind = as_str(data["kind"], f"{path}.kind")
        GENERATORS.lookup(kind, f"{path}.kind")
        options: dict[str, Any] = {}
        if "criterion" in data:
            options["criterion"] = as_choice(data["criterion"], f"{path}.criterion", LHS_CRITERIA)
        if "iterations" in data:
            options["iterations"] = as_int(data["iterations"], f"{path}.iterations", minimum=1)
        if "variant" in data:
            options["variant"] = as_choice(data["variant"], f"{path}.variant", ("face", "inscribed"))
        if "center" in data:
            options["center"] = as_int(data["center"], f"{path}.center", minimum=0)
        if "levels" in data:
            levels = data["levels"]
            options["levels"] = (
                [as_int(v, f"{path}.levels", minimum=2) for v in levels]
                if isinstance(levels, list)
                else as_int(levels, f"{path}.levels", minimum=2)
            )
        if "columns" in data:
            if not isinstance(data["columns"], list):
                raise ConfigError(f"{path}.columns: expected a list of 1-based column numbers")
            options["columns"] = tuple(as_int(v, f"{path}.columns", minimum=1) for v in data["columns"])
        n = None if "n" not in data else as_int(data["n"], f"{path}.n", minimum=2)
        seed = None if "seed" not in data else as_int(data["seed"], f"{path}.seed", minimum=0)
        return cls(kind, n, seed, options, enabled)


@dataclass(frozen=True)
class QuadraticConfig:
    form: str = "quadratic"
    interaction_features: tuple[str, ...] | None = None

    @classmethod
    def parse(cls, data: Any, path: str) -> QuadraticConfig:
        data = _table(data, path)
        check_keys(data, ("form", "interaction_features"), path)
        feats = data.get("interaction_features")
        return cls(
            as_choice(data.get("form", "quadratic"), f"{path}.form", FORMS),
            None if feats is None else _str_list(feats, f"{path}.interaction_features"),
        )


_GP_KEYS = {
    "kernel": ("choice", ("matern", "rbf")),
    "nu": ("float", None),
    "noise": ("bool", None),
    "n_restarts_optimizer": ("int", None),
    "alpha": ("float", None),
    "max_points": ("int", None),
}


@dataclass(frozen=True)
class GPConfig:
    kernel: str = "matern"
    nu: float = 2.5
    noise: bool = False
    n_restarts_optimizer: int = 3
    alpha: float = 1e-10
    max_points: int = 1000

    @classmethod
    def parse(cls, data: Any, path: str) -> GPConfig:
        data = _table(data, path)
        check_keys(data, _GP_KEYS, path)
        kwargs: dict[str, Any] = {}
        for key, (kind, choices) in _GP_KEYS.items():
            if key not in data:
                continue
            p = f"{path}.{key}"
            if kind == "choice":
                kwargs[key] = as_choice(data[key], p, choices)
            elif kind == "float":
                kwargs[key] = as_float(data[key], p, exclusive_minimum=0.0)
            elif kind == "bool":
                kwargs[key] = as_bool(data[key], p)
            else:
                kwargs[key] = as_int(data[key], p, minimum=0 if key == "n_restarts_optimizer" else 2)
        config = cls(**kwargs)
        if config.kernel == "matern" and config.nu not in (0.5, 1.5, 2.5):
            raise ConfigError(f"{path}.nu: must be 0.5, 1.5 or 2.5 for the Matern kernel (or use kernel = \"rbf\")")
        return config


@dataclass(frozen=True)
class SurrogatesConfig:
    responses: tuple[str, ...] = ()
    kinds: tuple[str, ...] = ("quadratic", "gp")
    use: str = "quadratic"
    quadratic: QuadraticConfig = QuadraticConfig()
    gp: GPConfig = GPConfig()
    sparse: bool = False

    def options(self, kind: str) -> Any:
        """The options of one surrogate kind (``[surrogates.KIND]``)."""
        return getattr(self, kind, None)

    @classmethod
    def parse(cls, data: Any) -> SurrogatesConfig:
        path = "surrogates"
        data = _table(data, path)
        check_keys(data, ("responses", "kinds", "use", "quadratic", "gp", "sparse"), path)
        kinds = _str_list(data.get("kinds", ["quadratic", "gp"]), "surrogates.kinds")
        if not kinds:
            raise ConfigError("surrogates.kinds: give at least one of quadratic, gp")
        for kind in kinds:
            as_choice(kind, "surrogates.kinds", ("quadratic", "gp"))
        if len(set(kinds)) != len(kinds):
            raise ConfigError("surrogates.kinds: a kind is listed twice")
        use = as_choice(data.get("use", kinds[0]), "surrogates.use", kinds)
        return cls(
            responses=_str_list(data.get("responses", []), "surrogates.responses"),
            kinds=kinds,
            use=use,
            quadratic=QuadraticConfig.parse(data.get("quadratic", {}), "surrogates.quadratic"),
            gp=GPConfig.parse(data.get("gp", {}), "surrogates.gp"),
            sparse=as_bool(data.get("sparse", False), "surrogates.sparse"),
        )


@dataclass(frozen=True)
class ConstraintConfig:
    """``lower <= response <= upper``; a bound is a number or ``"doe-range"``."""

    response: str
    lower: float | str | None = None
    upper: float | str | None = None

    @classmethod
    def parse(cls, data: Any, path: str) -> ConstraintConfig:
        data = _table(data, path)
        check_keys(data, ("response", "lower", "upper"), path)
        if "response" not in data:
            raise ConfigError(f"{path}.response: required")
        bounds = {}
        for side in ("lower", "upper"):
            value = data.get(side)
            if value is None:
                bounds[side] = None
            elif isinstance(value, str):
                bounds[side] = as_choice(value, f"{path}.{side}", (DOE_RANGE,))
            else:
                bounds[side] = as_float(value, f"{path}.{side}")
        if bounds["lower"] is None and bounds["upper"] is None:
            raise ConfigError(f"{path}: give lower and/or upper (a number or \"{DOE_RANGE}\")")
        if isinstance(bounds["lower"], float) and isinstance(bounds["upper"], float) and bounds["lower"] > bounds["upper"]:
            raise ConfigError(f"{path}: empty range, lower {bounds['lower']:g} > upper {bounds['upper']:g}")
        return cls(as_str(data["response"], f"{path}.response"), bounds["lower"], bounds["upper"])


@dataclass(frozen=True)
class ObjectiveConfig:
    name: str
    response: str
    sense: str = "min"
    constraints: tuple[ConstraintConfig, ...] = ()

    @classmethod
    def parse(cls, name: str, data: Any) -> ObjectiveConfig:
        path = f"objectives.{name}"
        data = _table(data, path)
        check_keys(data, ("response", "sense", "constraints"), path)
        constraints = data.get("constraints", [])
        if not isinstance(constraints, list):
            raise ConfigError(f"{path}.constraints: expected a list of tables")
        return cls(
            name=name,
            response=as_str(data.get("response", name), f"{path}.response"),
            sense=as_choice(data.get("sense", "min"), f"{path}.sense", ("min", "max")),
            constraints=tuple(ConstraintConfig.parse(c, f"{path}.constraints[{i}]") for i, c in enumerate(constraints)),
        )


@dataclass(frozen=True)
class RefineConfig:
    enabled: bool = True
    tolerance: float = 0.01
    max_iter: int = 3
    n_local: int = 3
    radius: float = 0.5

    @classmethod
    def parse(cls, data: Any, path: str) -> RefineConfig:
        data = _table(data, path)
        check_keys(data, ("enabled", "tolerance", "max_iter", "n_local", "radius"), path)
        return cls(
            enabled=as_bool(data.get("enabled", True), f"{path}.enabled"),
            tolerance=as_float(data.get("tolerance", 0.01), f"{path}.tolerance", exclusive_minimum=0.0),
            max_iter=as_int(data.get("max_iter", 3), f"{path}.max_iter", minimum=0),
            n_local=as_int(data.get("n_local", 3), f"{path}.n_local", minimum=1),
            radius=as_float(data.get("radius", 0.5), f"{path}.radius", exclusive_minimum=0.0, maximum=2.0),
        )


@dataclass(frozen=True)
class DirectConfig:
    enabled: bool = True
    maxiter: int = 40
    n_starts: int = 2

    @classmethod
    def parse(cls, data: Any, path: str) -> DirectConfig:
        data = _table(data, path)
        check_keys(data, ("enabled", "maxiter", "n_starts"), path)
        return cls(
            enabled=as_bool(data.get("enabled", True), f"{path}.enabled"),
            maxiter=as_int(data.get("maxiter", 40), f"{path}.maxiter", minimum=1),
            n_starts=as_int(data.get("n_starts", 2), f"{path}.n_starts", minimum=1),
        )


@dataclass(frozen=True)
class OptimizerConfig:
    method: str = "slsqp"
    n_starts: int = 8
    certify: bool = True
    refine: RefineConfig = RefineConfig()
    direct: DirectConfig = DirectConfig()

    @classmethod
    def parse(cls, data: Any) -> OptimizerConfig:
        from doeflow.optimizers import METHODS

        path = "optimizer"
        data = _table(data, path)
        check_keys(data, ("method", "n_starts", "certify", "refine", "direct"), path)
        method = as_str(data.get("method", "slsqp"), "optimizer.method")
        METHODS.lookup(method, "optimizer.method")
        return cls(
            method=method,
            n_starts=as_int(data.get("n_starts", 8), "optimizer.n_starts", minimum=0),
            certify=as_bool(data.get("certify", True), "optimizer.certify"),
            refine=RefineConfig.parse(data.get("refine", {}), "optimizer.refine"),
            direct=DirectConfig.parse(data.get("direct", {}), "optimizer.direct"),
        )


@dataclass(frozen=True)
class SweepConfig:
    objectives: tuple[str, str]
    alphas: tuple[float, ...]
    n_starts: int = 3

    @classmethod
    def parse(cls, data: Any) -> SweepConfig:
        path = "alpha_sweep"
        data = _table(data, path)
        check_keys(data, ("objectives", "alphas", "n_starts"), path)
        objectives = _str_list(data.get("objectives", []), f"{path}.objectives")
        if len(objectives) != 2 or objectives[0] == objectives[1]:
            raise ConfigError(f"{path}.objectives: give two different objective names")
        alphas = data.get("alphas", 11)
        if isinstance(alphas, list):
            values = tuple(as_float(a, f"{path}.alphas", minimum=0.0, maximum=1.0) for a in alphas)
            if len(values) < 2:
                raise ConfigError(f"{path}.alphas: give at least two values")
        else:
            count = as_int(alphas, f"{path}.alphas", minimum=2)
            values = tuple(round(i / (count - 1), 12) for i in range(count))
        return cls((objectives[0], objectives[1]), values, as_int(data.get("n_starts", 3), f"{path}.n_starts", minimum=0))


@dataclass(frozen=True)
class CompareDesign:
    name: str
    layout: str | None
    params: dict[str, float]

    @classmethod
    def parse(cls, name: str, data: Any) -> CompareDesign:
        path = f"designs.{name}"
        data = _table(data, path)
        check_keys(data, ("layout", "params"), path)
        params = {k: as_float(v, f"{path}.params.{k}") for k, v in _table(data.get("params", {}), f"{path}.params").items()}
        layout = data.get("layout")
        return cls(name, None if layout is None else as_str(layout, f"{path}.layout"), params)


@dataclass(frozen=True)
class TrackingConfig:
    experiment: str | None = None
    point_runs: bool = False

    @classmethod
    def parse(cls, data: Any) -> TrackingConfig:
        data = _table(data, "tracking")
        check_keys(data, ("experiment", "point_runs"), "tracking")
        experiment = data.get("experiment")
        return cls(
            None if experiment is None else as_str(experiment, "tracking.experiment"),
            as_bool(data.get("point_runs", False), "tracking.point_runs"),
        )


@dataclass(frozen=True)
class ReferenceValue:
    """A published number to print beside doeflow's (``[[reference]]``).

    ``kind = "improvement"``: ``100 (baseline - design) / baseline`` of ``metric`` in %;
    ``kind = "value"``: the metric itself.
    """

    label: str
    metric: str
    design: str
    published: float
    baseline: str | None = None
    kind: str = "improvement"
    source: str = ""

    @classmethod
    def parse(cls, data: Any, path: str) -> ReferenceValue:
        data = _table(data, path)
        check_keys(data, ("label", "metric", "design", "baseline", "published", "kind", "source"), path)
        for key in ("label", "metric", "design", "published"):
            if key not in data:
                raise ConfigError(f"{path}.{key}: required")
        kind = as_choice(data.get("kind", "improvement"), f"{path}.kind", ("improvement", "value"))
        baseline = data.get("baseline")
        if kind == "improvement" and baseline is None:
            raise ConfigError(f"{path}.baseline: required for kind = \"improvement\"")
        return cls(
            label=as_str(data["label"], f"{path}.label"),
            metric=as_str(data["metric"], f"{path}.metric"),
            design=as_str(data["design"], f"{path}.design"),
            published=as_float(data["published"], f"{path}.published"),
            baseline=None if baseline is None else as_str(baseline, f"{path}.baseline"),
            kind=kind,
            source=as_str(data.get("source", ""), f"{path}.source"),
        )


# ---------------------------------------------------------------------------- the study


_TOP_LEVEL = (
    "study", "simulator", "factors", "doe", "holdout", "surrogates", "objectives", "optimizer",
    "alpha_sweep", "designs", "tracking", "reference",
)


@dataclass(frozen=True)
class Study:
    """A validated study file."""

    study: StudySection
    simulator: SimulatorConfig
    space: DesignSpace
    doe: GeneratorConfig
    holdout: GeneratorConfig | None
    surrogates: SurrogatesConfig
    objectives: tuple[ObjectiveConfig, ...]
    optimizer: OptimizerConfig
    alpha_sweep: SweepConfig | None
    designs: tuple[CompareDesign, ...]
    tracking: TrackingConfig
    references: tuple[ReferenceValue, ...]
    source: str = ""
    path: str | None = None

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
    check_keys(data, _TOP_LEVEL, "")
    for section in ("study", "simulator", "factors", "doe"):
        if section not in data:
            raise ConfigError(f"{section}: required section [{section}] is missing")
    study = StudySection.parse(data["study"])
    simulator_config = SimulatorConfig.parse(data["simulator"])
    simulator = simulator_config.build()
    specs = simulator.parameters

    factors_data = _table(data["factors"], "factors")
    if not factors_data:
        raise ConfigError("factors: give at least one design variable, e.g. k = { low = 18000, high = 30000 }")
    factors = []
    for name, table in factors_data.items():
        factor = Factor.from_mapping(name, table, f"factors.{name}")
        if specs and name not in specs:
            raise ConfigError(f"factors.{name}: not a parameter of {simulator_config.model}; valid: {', '.join(specs)}")
        if specs:
            for side in ("low", "high"):
                problem = specs[name].problem(getattr(factor, side))
                if problem:
                    raise ConfigError(f"factors.{name}.{side}: {problem}")
        if name in simulator_config.params:
            raise ConfigError(f"factors.{name}: also fixed in simulator.params; a design variable cannot be both")
        factors.append(factor)
    space = DesignSpace(tuple(factors))
    simulator.validate_params(dict(simulator_config.params), "simulator.params")

    doe = GeneratorConfig.parse(data["doe"], "doe")
    holdout = GeneratorConfig.parse(data["holdout"], "holdout", allow_disable=True) if "holdout" in data else None
    surrogates = SurrogatesConfig.parse(data.get("surrogates", {}))
    objectives_data = _table(data.get("objectives", {}), "objectives")
    objectives = tuple(ObjectiveConfig.parse(n, t) for n, t in objectives_data.items())
    optimizer = OptimizerConfig.parse(data.get("optimizer", {}))
    sweep = SweepConfig.parse(data["alpha_sweep"]) if "alpha_sweep" in data else None
    designs = tuple(CompareDesign.parse(n, t) for n, t in _table(data.get("designs", {}), "designs").items())
    tracking = TrackingConfig.parse(data.get("tracking", {}))
    refs = data.get("reference", [])
    if not isinstance(refs, list):
        raise ConfigError("reference: expected [[reference]] tables")
    references = tuple(ReferenceValue.parse(r, f"reference[{i}]") for i, r in enumerate(refs))

    result = Study(study, simulator_config, space, doe, holdout, surrogates, objectives, optimizer, sweep,
                   designs, tracking, references, text, path)
    _cross_check(result, simulator)
    return result


def _cross_check(study: Study, simulator) -> None:
    metrics = set(simulator.metric_names)

    def check_metric(name: str, path: str) -> None:
        if metrics and name not in metrics:
            raise ConfigError(f"{path}: unknown response {name!r}; valid: {', '.join(simulator.metric_names)}")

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
    reserved = {f"optimal-{o.name}" for o in study.objectives} | {f"direct-{o.name}" for o in study.objectives}
    for d in study.designs:
        if d.name in reserved:
            raise ConfigError(f"designs.{d.name}: the name is reserved for an optimum")
        try:
            built = study.simulator.build(**({"layout": d.layout} if d.layout is not None else {}))
        except ConfigError as exc:
            raise ConfigError(f"designs.{d.name}.layout: {exc}") from None
        built.validate_params({**study.simulator.params, **d.params}, f"designs.{d.name}.params")
    design_names = {d.name for d in study.designs} | reserved
    for i, r in enumerate(study.references):
        path = f"reference[{i}]"
        check_metric(r.metric, f"{path}.metric")
        for key in ("design", "baseline"):
            value = getattr(r, key)
            if value is not None and value not in design_names:
                raise ConfigError(f"{path}.{key}: unknown design {value!r}; designs: {', '.join(sorted(design_names))}")


def load_study(path: str | Path) -> Study:
    """Read and validate a study file."""
    file = Path(path)
    if not file.is_file():
        raise ConfigError(f"{path}: no such study file")
    try:
        text = file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read ({exc})") from None
    return parse_study(text, str(file))
