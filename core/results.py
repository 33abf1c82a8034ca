"""The results model: what a study found, as typed, frozen records.

One :class:`StudyResults` is the only thing ``results.json``, the HTML report, the MLflow
mapping and the console summary are produced from.  It lives in the base package so that
``doeflow.reports`` (which never imports the pipeline) and ``doeflow.pipelines`` share it.

:meth:`StudyResults.to_dict` gives the ``results.json`` layout (every key pinned by earlier
releases is kept; keys are only ever added) and :meth:`StudyResults.from_dict` reads it
back, so a report can be rebuilt from the saved file alone.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from doeflow.serialization import to_jsonable

__all__ = ["DesignResult", "SweepPoint", "ReferenceRow", "StudyResults", "OPTIONAL_DESIGN_KEYS", "adaptive_steps",
           "initial_runs", "maximised_responses"]

#: Keys of a design entry that ``results.json`` leaves out when they do not apply.
OPTIONAL_DESIGN_KEYS = ("predicted", "optimizer", "improvement_vs_base", "error", "unused")


def maximised_responses(objectives: Mapping[str, Any] | None) -> list[str]:
    """The responses only maximised by ``objectives`` (``results.json`` ``objectives``): their
    ``improvement_vs_base`` is negative where they are better."""
    senses: dict[str, set[str]] = {}
    for objective in (objectives or {}).values():
        senses.setdefault(objective["response"], set()).add(objective["sense"])
    return sorted(r for r, found in senses.items() if found == {"max"})


def initial_runs(results: "StudyResults | Mapping[str, Any]") -> int:
    """The simulations every route starts from: the DOE's runs and its hold-out's."""
    if isinstance(results, Mapping):
        doe, holdout = results.get("doe"), results.get("holdout")
    else:
        doe, holdout = results.doe, results.holdout
    return (doe or {}).get("n", 0) + (holdout or {}).get("n", 0)


def adaptive_steps(results: "StudyResults | Mapping[str, Any]") -> dict[str, list[tuple[int, float | None]]]:
    """Per objective of the adaptive loop: ``(simulations, best feasible value)`` after each step.

    Simulations count from the study's first run: the first step is the loop's start
    (``n_initial``, the DOE and its hold-out) with the best feasible value among those
    points, then one step per infill simulation.  A value is None while nothing is feasible.
    The report's history figure and the MLflow metric history both use these steps.
    """
    adaptive = (results.get("adaptive") if isinstance(results, Mapping) else results.adaptive) or {}
    n_runs = initial_runs(results)
    out: dict[str, list[tuple[int, float | None]]] = {}
    for objective, values in (adaptive.get("history") or {}).items():
        info = (adaptive.get("objectives") or {}).get(objective, {})
        start = info.get("n_initial", n_runs)
        out[objective] = [(start, info.get("initial_best"))] + [(start + i + 1, v) for i, v in enumerate(values)]
    return out


@dataclass(frozen=True)
class DesignResult:
    """One simulated design: a compared design, an optimum or a direct optimum.

    Attributes
    ----------
    layout : str or None
        The strut layout (vehicle models) or None.
    params : mapping or None
        Every parameter the simulator was given (None when no design was found).
    metrics : mapping or None
        Simulated metrics (None when the simulation failed or no design was found).
    predicted : mapping or None
        The surrogates' predictions at ``params`` (where the design lies in the space).
    optimizer : mapping or None
        The optimiser's record (:class:`~doeflow.optimizers.OptResult` fields and more).
    improvement_vs_base : mapping or None
        ``100 (base - value) / |base|`` per metric, when a ``base`` design exists.
    error : str or None
        Why the simulation failed.
    unused : sequence of str or None
        The names in ``params`` its model does not read (a ``base`` strut's inertance), when
        the simulator says which it reads and there are any.
    """

    layout: str | None
    params: Mapping[str, float] | None
    metrics: Mapping[str, float] | None
    predicted: Mapping[str, float] | None = None
    optimizer: Mapping[str, Any] | None = None
    improvement_vs_base: Mapping[str, float | None] | None = None
    error: str | None = None
    unused: tuple[str, ...] | None = None

    def to_dict(self) -> dict[str, Any]:
        out = {"layout": self.layout, "params": self.params, "metrics": self.metrics}
        for key in OPTIONAL_DESIGN_KEYS:
            value = getattr(self, key)
            if value is not None:
                out[key] = value
        return to_jsonable(out)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DesignResult:
        return cls(**{f.name: data.get(f.name) for f in dataclasses.fields(cls)})


class _Record:
    """Plain-data round trip of a flat frozen dataclass."""

    def to_dict(self) -> dict[str, Any]:
        return to_jsonable(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]):
        return cls(**{f.name: data.get(f.name) for f in dataclasses.fields(cls) if f.name in data or
                      f.default is dataclasses.MISSING})


@dataclass(frozen=True)
class SweepPoint(_Record):
    """One point of the alpha sweep, predicted on the surrogates and simulated."""

    alpha: float
    params: Mapping[str, float]
    metrics: Mapping[str, float] | None
    predicted: Mapping[str, float]
    success: bool
    dominated: bool
    duplicate_of: int | None
    error: str | None = None
    #: Each bound of the sweep's constraints against the simulation (as an optimum's
    #: ``constraint_check``); ``feasible`` is whether every one holds within the tolerance
    #: (None: not simulated).
    constraint_check: tuple[Mapping[str, Any], ...] = ()
    feasible: bool | None = None


@dataclass(frozen=True)
class ReferenceRow(_Record):
    """A published number beside doeflow's (``[[reference]]`` in the study file)."""

    label: str
    source: str
    kind: str
    metric: str
    design: str
    baseline: str | None
    published: float
    doeflow: float | None
    difference: float | None
    infeasible: bool = False  # the design (or its baseline) is an optimum that found no feasible design


@dataclass(frozen=True)
class StudyResults:
    """Everything a study found; the single source of every output.

    The field names are the top-level keys of ``results.json``.  Nested records that are
    plain data by nature (surrogate diagnostics, the DOE's settings) stay mappings.
    """

    study: Mapping[str, Any]
    mlflow: Mapping[str, Any]
    simulator: Mapping[str, Any]
    factors: Mapping[str, Any]
    doe: Mapping[str, Any]
    holdout: Mapping[str, Any] | None
    responses: tuple[str, ...]
    doe_range: Mapping[str, tuple[float, float]]
    surrogates: Mapping[str, Mapping[str, Any]]
    sparse: Mapping[str, Any]
    designs: Mapping[str, DesignResult]
    alpha_sweep: tuple[SweepPoint, ...]
    alpha_sweep_summary: Mapping[str, Any] | None
    references: tuple[ReferenceRow, ...]
    simulations: Mapping[str, Any]
    warnings: tuple[str, ...] = ()
    timings: Mapping[str, float] = field(default_factory=dict)
    infeasible: tuple[str, ...] = ()  # optima that found no feasible design
    #: The design the others are compared with (``improvement_vs_base``), or None.
    baseline: str | None = None
    #: Per response: the surrogate kind the optimisers used and how it was chosen.
    surrogate_choice: Mapping[str, Any] = field(default_factory=dict)
    #: Poles of each compared design (LTI models): frequency, damping ratio, verdict.
    poles: Mapping[str, Any] = field(default_factory=dict)
    #: Response-surface grids per objective, in natural units, for the report's contours.
    contours: Mapping[str, Any] = field(default_factory=dict)
    #: ``{DESIGN: {MODEL: {METRIC: value}, "difference_pct": {METRIC: %}}}`` (``[verification]``).
    verification: Mapping[str, Any] = field(default_factory=dict)
    #: The verification's settings, calibration and convergence study.
    verification_summary: Mapping[str, Any] = field(default_factory=dict)
    #: ``[optimizer.adaptive]``: ``history`` (per objective, the best feasible value after
    #: each infill simulation) and ``objectives`` (per objective, how the loop ran).
    adaptive: Mapping[str, Any] = field(default_factory=dict)
    #: Per objective: its ``response``, ``sense`` and ``constraints`` (each ``response``,
    #: ``lower``, ``upper``, with ``"doe-range"`` replaced by the numbers it stood for).
    objectives: Mapping[str, Any] = field(default_factory=dict)

    # -- results.json

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "designs":
                value = {name: d.to_dict() for name, d in value.items()}
            elif f.name in ("alpha_sweep", "references"):
                value = [item.to_dict() for item in value]
            elif f.name == "infeasible":
                value = list(value)
            elif f.name == "doe_range":
                value = {name: list(v) for name, v in value.items()}
            out[f.name] = value
        return to_jsonable(out)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, allow_nan=False)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> StudyResults:
        kwargs: dict[str, Any] = {f.name: data.get(f.name) for f in dataclasses.fields(cls)}
        kwargs["designs"] = {n: DesignResult.from_dict(d) for n, d in (data.get("designs") or {}).items()}
        kwargs["alpha_sweep"] = tuple(SweepPoint.from_dict(p) for p in data.get("alpha_sweep") or [])
        kwargs["references"] = tuple(ReferenceRow.from_dict(r) for r in data.get("references") or [])
        kwargs["responses"] = tuple(data.get("responses") or ())
        kwargs["doe_range"] = {n: tuple(v) for n, v in (data.get("doe_range") or {}).items()}
        kwargs["warnings"] = tuple(data.get("warnings") or ())
        kwargs["timings"] = dict(data.get("timings") or {})
        kwargs["sparse"] = data.get("sparse") or {}
        kwargs["infeasible"] = tuple(data.get("infeasible") or ())
        for name in ("surrogate_choice", "poles", "contours", "verification", "verification_summary", "adaptive",
                     "objectives"):
            kwargs[name] = dict(data.get(name) or {})
        return cls(**kwargs)

    @classmethod
    def read(cls, path: str | Path) -> StudyResults:
        """Read a ``results.json`` file."""
        return cls.from_dict(json.loads(Path(path).read_text(encoding="utf-8")))

    def replace(self, **changes: Any) -> StudyResults:
        return dataclasses.replace(self, **changes)
