"""Stage ``fit``: every surrogate kind for every response, with diagnostics; sparse fits."""

from __future__ import annotations

import re
import warnings
from contextlib import nullcontext
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import pandas as pd
from threadpoolctl import threadpool_limits

from doeflow.errors import DesignError, StudyError
from doeflow.optimizers import lasso_select
from doeflow.pipelines.stages.base import Stage, StageContext
from doeflow.surrogates import SURROGATES
from doeflow.surrogates.transform import OutsideDomainError, TransformedSurrogate

__all__ = ["FitOutput", "FitStage", "default_kind_hint", "fit_surrogate", "merge_surrogate_warnings"]

#: Fits on at most this many rows run with one BLAS thread.
_ONE_THREAD_ROWS = 1000


def blas_threads_for(n_rows: int):
    """One BLAS thread for a surrogate on ``n_rows`` <= 1000 rows (a context manager).

    Its matrices have at most a few hundred rows: a team of BLAS threads spends longer
    waiting for each other than computing, and more so while the tracking process has the
    other core (0.7 s against 0.35 s for the flagship's fits).  Larger fits keep the
    library's threads.
    """
    return threadpool_limits(limits=1, user_api="blas") if n_rows <= _ONE_THREAD_ROWS else nullcontext()


@dataclass(frozen=True)
class FitOutput:
    """Fitted surrogates ``models[response][kind]``, their diagnostics and the DOE ranges.

    ``extents`` is each response's least and largest value over the DOE and hold-out runs,
    and ``scales`` its range: the scale every confirmation error is measured on (never the
    value itself, which may well be zero).  A constraint's violation is measured on the span
    of the runs on its bound's feasible side (:func:`~doeflow.optimizers.refine.bound_scale`).
    """

    models: Mapping[str, Mapping[str, Any]]
    diagnostics: Mapping[str, Mapping[str, Any]]
    sparse: Mapping[str, Any]
    ranges: Mapping[str, tuple[float, float]]
    warnings: tuple[str, ...] = ()
    scales: Mapping[str, float] = field(default_factory=dict)
    extents: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    #: Per response: the kind the optimisers use, how it was chosen and the scores compared.
    choice: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def kind_of(self, response: str) -> str:
        """The surrogate kind the optimisers use for ``response``."""
        return self.choice[response]["kind"]

    def use(self, kind: str | None = None) -> dict[str, Any]:
        """The surrogates by response: of one kind, or (None, ``"auto"``) each response's chosen kind."""
        if kind is None or kind == "auto":
            return {response: kinds[self.kind_of(response)] for response, kinds in self.models.items()}
        return {response: kinds[kind] for response, kinds in self.models.items()}


def choose_kind(use: str, diagnostics: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The kind one response is optimised on: ``use`` itself, or for ``"auto"`` the kind with
    the lowest hold-out RMSE (when every kind has one), else the highest leave-one-out Q^2
    (the same data for every kind, so the lowest PRESS)."""
    if use != "auto":
        return {"kind": use, "by": "surrogates.use"}
    holdout = {k: d.get("rmse_holdout") for k, d in diagnostics.items()}
    if all(v is not None and np.isfinite(v) for v in holdout.values()):
        return {"kind": min(holdout, key=holdout.get), "by": "lowest hold-out RMSE", "scores": holdout}
    q2 = {k: d.get("q2_loo") for k, d in diagnostics.items()}
    usable = {k: v for k, v in q2.items() if v is not None and np.isfinite(v)}
    if not usable:
        first = next(iter(diagnostics))
        return {"kind": first, "by": "first of surrogates.kinds (no hold-out and no Q^2 to compare)", "scores": {}}
    return {"kind": max(usable, key=usable.get), "by": "highest leave-one-out Q^2", "scores": q2}


#: Another fitted kind predicts clearly better than the one the optimisers use when its
#: prediction error is at most this fraction of the used kind's.
_CLEARLY_BETTER = 0.5


def _prediction_errors(by_kind: Mapping[str, Mapping[str, Any]]) -> tuple[dict[str, float], str]:
    """Each kind's prediction error for one response: the hold-out RMSE where every kind has
    one, else the leave-one-out RMSE (from PRESS, on the same points for every kind)."""
    holdout = {k: d.get("rmse_holdout") for k, d in by_kind.items()}
    if all(v is not None and np.isfinite(v) for v in holdout.values()):
        return holdout, "hold-out RMSE"
    loo = {k: float(np.sqrt(d["press"] / d["n_samples"])) for k, d in by_kind.items()
           if d.get("press") is not None and np.isfinite(d["press"]) and d.get("n_samples")}
    return loo, "leave-one-out RMSE"


def default_kind_hint(surrogates, diagnostics: Mapping[str, Mapping[str, Mapping[str, Any]]],
                      scales: Mapping[str, float]) -> str | None:
    """A warning when the kind the optimisers use by default (the first of ``kinds``, the
    study file naming none) predicts a response clearly worse than another fitted kind.

    A kind the study names is its choice and gets no warning; nor do errors below 0.1 % of
    the response's range, where both kinds are as good as the optimisers can use.
    """
    if surrogates.use_given or len(surrogates.kinds) < 2:
        return None
    used, worse = surrogates.use, []
    for response, by_kind in diagnostics.items():
        errors, label = _prediction_errors(by_kind)
        others = {k: v for k, v in errors.items() if k != used}
        if used not in errors or not others:
            continue
        best = min(others, key=others.get)
        if errors[best] <= _CLEARLY_BETTER * errors[used] and errors[used] > 1e-3 * scales.get(response, 0.0):
            worse.append(f"{response}: {best}'s {label} {errors[best]:.3g} against {errors[used]:.3g}")
    if not worse:
        return None
    return (f"the optimisers use {used}, the first of [surrogates] kinds, where another kind predicts clearly "
            f"better ({'; '.join(worse)}); [surrogates] use = \"auto\" takes the better kind for each response")


def _training_subset(model, n: int) -> np.ndarray | None:
    """The rows ``model`` was fitted on when it fitted on fewer than all ``n`` (a GP's ``max_points``), else None."""
    rows = getattr(model, "training_rows_", None)
    return None if rows is None or len(rows) == n else np.asarray(rows)


def fit_surrogate(ctx: StageContext, kind: str, X: pd.DataFrame, y: pd.Series, weights=None,
                  notes: list[str] | None = None, previous=None, options=None,
                  skipped: str = "after failed points were skipped"):
    """A fitted surrogate of ``kind`` (the registry's class, built from its study options).

    What the fit warns about (a GP hyperparameter at its bound, ...) is appended to ``notes``.
    ``previous``, a model of the same kind fitted on fewer points, is refitted with a warm
    start where the model has one (``warm_start``: the GP's hyperparameters).  ``options``,
    when given, replace the study's ``[surrogates.KIND]`` options.  ``skipped`` says which
    failed points left the design unable to estimate the model (the design stage checked
    the full design), should that happen.
    """
    cls = SURROGATES.lookup(kind, "surrogates.kinds")
    transform = ctx.study.surrogates.transform.get(str(y.name))
    # A transformed response's model is the kind's, wrapped: its warm start is the inner one's.
    warm = "estimator__warm_start" if transform else "warm_start"
    if previous is not None and warm in previous.get_params():
        model = previous.set_params(**{warm: True})
    else:
        model = cls.from_options(options or ctx.study.surrogates.options(kind), input_bounds=ctx.bounds(),
                                 random_state=ctx.study.study.seed)
        if transform:
            model = TransformedSurrogate(model, transform)
    kwargs = {"sample_weight": weights} if cls.supports_sample_weight else {}
    with warnings.catch_warnings(record=True) as caught, blas_threads_for(len(X)):
        warnings.simplefilter("always")
        try:
            model.fit(X, y, **kwargs)
        except DesignError as exc:
            raise StudyError(f"surrogate {kind} for {y.name}: {exc} ({skipped})") from None
        except OutsideDomainError as exc:
            raise StudyError(f"surrogate {kind} for {y.name}: {exc} ([surrogates] transform.{y.name} = "
                             f"{transform!r})") from None
    if notes is not None:
        # Recorded, not silenced: one line per distinct warning (restarts repeat them).
        for message in dict.fromkeys(_plain(str(w.message), model) for w in caught):
            notes.append(f"surrogate {kind} for {y.name}: {message}")
    return model


_LENGTH_AT_BOUND = re.compile(r"surrogate (?P<kind>\S+) for (?P<response>\S+): the length scale of (?P<factor>.+?) "
                              r"\(in units of its range\) is at its (?P<side>upper|lower) bound, (?P<bound>\S+)")
_BOUND_MEANING = {"upper": "the response hardly changes along that factor over these runs",
                  "lower": "the response changes faster along that factor than these runs resolve"}
_SURROGATE_NOTE = re.compile(r"surrogate (?P<kind>\S+) for (?P<response>\S+): (?P<rest>.+)")


def _grouped(messages, pattern: re.Pattern, group_of, item_of) -> list[Any]:
    """``messages`` in order, those matching ``pattern`` replaced (at the first of each
    group's place) by ``(group, {response: [items]}, first message)``."""
    groups: dict[Any, tuple[dict[str, list[str]], str]] = {}
    slots: list[Any] = []
    for message in messages:
        found = pattern.fullmatch(message)
        if found is None:
            slots.append(message)
            continue
        group = group_of(found)
        if group not in groups:
            groups[group] = ({}, message)
            slots.append(group)
        items = groups[group][0].setdefault(found["response"], [])
        if item_of(found) not in items:
            items.append(item_of(found))
    return [slot if isinstance(slot, str) else (slot, *groups[slot]) for slot in slots]


def merge_surrogate_warnings(messages) -> list[str]:
    """The study's warnings with the surrogates' repeats merged (at the first one's place):
    on few runs each response's GP warns about its own factors, and a line each buries the
    other warnings.  Length scales at one bound become one line per surrogate kind and bound,
    naming each response's factors; any other warning that several responses share becomes
    one line naming them.  A warning of one response stays as it was written."""
    merged = []
    for slot in _grouped(messages, _LENGTH_AT_BOUND, lambda m: (m["kind"], m["side"], m["bound"]), lambda m: m["factor"]):
        if isinstance(slot, str):
            merged.append(slot)
            continue
        (kind, side, bound), by_response, first = slot
        if sum(map(len, by_response.values())) == 1:
            merged.append(first)
            continue
        listed = "; ".join(f"{response}: {', '.join(factors)}" for response, factors in by_response.items())
        merged.append(f"surrogate {kind}: length scales at their {side} bound ({bound}, in units of each factor's "
                      f"range), where {_BOUND_MEANING[side]}: {listed}")
    shared = []
    for slot in _grouped(merged, _SURROGATE_NOTE, lambda m: (m["kind"], m["rest"]), lambda m: m["response"]):
        if isinstance(slot, str) or len(slot[1]) == 1:
            shared.append(slot if isinstance(slot, str) else slot[2])
            continue
        (kind, rest), by_response, _ = slot
        names = list(by_response)
        shared.append(f"surrogate {kind} for {', '.join(names[:-1])} and {names[-1]}: {rest}")
    return shared


def _plain(message: str, model=None) -> str:
    """A warning on one line, without the counts and advice that make repeats look distinct,
    and a GP's hyperparameter at its bound in the model's words (``hyperparameter_label``)."""
    message = " ".join(message.split()).split(" You might also want", 1)[0]
    at_bound = re.fullmatch(r"The optimal value found for dimension (\d+) of parameter (\S+) is close to the "
                            r"specified (upper|lower) bound (\S+?)\.? (Increasing|Decreasing) the bound .*", message)
    label = getattr(model, "hyperparameter_label", None)
    if at_bound and callable(label):
        return f"{label(at_bound[2], int(at_bound[1]))} is at its {at_bound[3]} bound, {at_bound[4]}"
    return re.sub(r"after \d+ iteration\(s\)", "after some iterations", message)


class FitStage(Stage):
    name = "fit"
    timer = "fit"
    requires = ("simulate",)

    def run(self, ctx: StageContext, inputs: Mapping[str, Any]) -> FitOutput:
        sim = inputs["simulate"]
        X, Y = sim.doe.X, sim.doe.Y
        Xh = sim.holdout.X if sim.holdout is not None else None
        Yh = sim.holdout.Y if sim.holdout is not None else None
        failed = np.flatnonzero(~np.asarray(sim.doe.ok))
        first = next((sim.doe.errors[i] for i in failed if sim.doe.errors[i]), "")
        skipped = (f"after {len(failed)} of the {len(failed) + len(X)} DOE runs failed and were skipped: "
                   f"run(s) {', '.join(str(i + 1) for i in failed[:10])}{', ...' if len(failed) > 10 else ''}"
                   + (f"; the first: {first}" if first else ""))
        with blas_threads_for(len(X)):  # the diagnostics (leave-one-out refits) too
            return self._fit(ctx, X, Y, Xh, Yh, skipped)

    def _fit(self, ctx: StageContext, X, Y, Xh, Yh, skipped: str) -> FitOutput:
        study = ctx.study
        models: dict[str, dict[str, Any]] = {}
        diagnostics: dict[str, dict[str, Any]] = {}
        sparse: dict[str, Any] = {}
        notes: list[str] = []
        for response in study.responses:
            models[response], diagnostics[response] = {}, {}
            yh = None if Yh is None else Yh[response]
            values = Y[response].to_numpy(dtype=float)
            constant = len(values) > 0 and bool(np.all(values == values[0]))
            if constant:  # say so once: a GP's hyperparameters at their bounds follow from it
                notes.append(f"{response} is constant over the runs ({values[0]:g}): every surrogate of it is "
                             "that constant")
            for kind in study.surrogates.kinds:
                model = fit_surrogate(ctx, kind, X, Y[response], notes=None if constant else notes, skipped=skipped)
                models[response][kind] = model
                keep = _training_subset(model, len(X))
                if keep is None:
                    found = model.diagnose(X, Y[response], Xh, yh)
                    entry = found.to_dict()
                else:
                    # Q^2 on the points the model was fitted on; the rest are an extra hold-out.
                    left = np.setdiff1d(np.arange(len(X)), keep)
                    found = model.diagnose(X.iloc[keep], Y[response].iloc[keep], Xh, yh)
                    entry = found.to_dict()
                    error = Y[response].iloc[left].to_numpy() - model.predict(X.iloc[left])
                    entry["left_out"] = {"n": int(len(left)), "rmse": float(np.sqrt(np.mean(error**2))),
                                         "max_error": float(np.max(np.abs(error)))}
                entry["fitted"] = {"simulated": Y[response].tolist(), "predicted": model.predict(X).tolist()}
                if found.loo_residuals:  # each training run predicted by the fit without it
                    trained = Y[response] if keep is None else Y[response].iloc[keep]
                    entry["leave_one_out"] = {"simulated": trained.tolist(),
                                              "predicted": (trained.to_numpy() - np.asarray(found.loo_residuals)).tolist()}
                if Xh is not None and len(Xh):
                    entry["holdout"] = {"simulated": yh.tolist(), "predicted": model.predict(Xh).tolist()}
                entry.update(model.describe(response))
                if keep is not None:
                    entry["notes"] = entry["notes"] + [
                        f"fitted on a random subset of {len(keep)} of {len(X)} points; R^2 and Q^2 are on that "
                        f"subset, the other {len(X) - len(keep)} points are an extra hold-out (left_out)"]
                diagnostics[response][kind] = entry
            if study.surrogates.sparse:
                q = study.surrogates.quadratic
                fit = lasso_select(X, Y[response], q.form,
                                   list(q.interaction_features) if q.interaction_features else None,
                                   ctx.bounds(), Xh, yh)
                sparse[response] = fit.to_dict()
        choice = {r: choose_kind(study.surrogates.use, diagnostics[r]) for r in study.responses}
        ranges = {r: (float(Y[r].min()), float(Y[r].max())) for r in study.responses}
        every = Y if Yh is None else pd.concat([Y, Yh], ignore_index=True)
        extents = {r: (float(np.nanmin(every[r])), float(np.nanmax(every[r]))) for r in study.responses}
        scales = {r: high - low for r, (low, high) in extents.items()}
        hint = default_kind_hint(study.surrogates, diagnostics, scales)
        if hint:
            notes.append(hint)
        return FitOutput(models, diagnostics, sparse, ranges, tuple(notes), scales=scales, extents=extents,
                         choice=choice)
