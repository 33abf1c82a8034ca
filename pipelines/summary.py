"""The console summary of a study, from its results record."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from doeflow.results import StudyResults, maximised_responses

__all__ = ["summarize"]


def _f(value, fmt: str) -> str:
    return "n/a" if value is None else format(value, fmt)


def _certificate_text(cert) -> str:
    verdict = cert.get("verdict")
    if verdict == "certified":
        return f", certified global (to {cert['tolerance']:.2g})"
    if verdict == "gap":
        return f", global bound within {100 * cert['gap']:.2g} % of the objective's scale"
    if verdict == "failed":
        return ", certificate FAILED (bound above the local value)"
    return ""


def _outside_text(checks) -> str:
    """The constraints a confirmed optimum satisfies only within the tolerance: the
    simulator puts it outside the bound, by less than the tolerance of the bound's scale."""
    outside = [c for c in checks if c.get("satisfied") and c.get("outside")]
    return "".join(f", {c['constraint']} exceeded by {c['absolute']:.3g} ({100 * c['relative']:.2g} % of its scale, "
                   f"within the {100 * c['tolerance']:g} % tolerance)" for c in outside)


def _undefined_q2(diagnostics: Mapping[str, Any]) -> str:
    """Why a polynomial has no Q^2: it is saturated (R^2 is 1 by construction), or runs of
    leverage 1 leave a term unestimable when they are left out."""
    if diagnostics.get("saturated"):
        return f" (saturated: {diagnostics.get('n_terms')} terms on {diagnostics.get('n_samples')} runs)"
    runs = diagnostics.get("leverage_one_runs") or ()
    if runs:
        return f" (no Q^2: run{'s' if len(runs) > 1 else ''} {', '.join(str(i + 1) for i in runs)} of leverage 1)"
    return ""


def summarize(results: StudyResults, experiment: str, out_dir: Path, report_path: Path | None,
              resumed_without_work: bool = False, restored: tuple[str, ...] = (),
              run_counts: Mapping[str, int] | None = None) -> str:
    """A few lines: the DOE, the simulations, the surrogates, every design, the sweep.

    ``restored`` names the stages a resumed run took from its earlier attempt, and
    ``run_counts`` what the stages that ran this time simulated: the study's counts add
    both attempts together.
    """
    lines = []
    doe = results.doe
    cols = f", columns {', '.join(map(str, doe['columns']))}" if doe.get("columns") else ""
    hold = results.holdout
    lines.append(f"study {results.study['name']}: {doe['n']} {doe['kind']} runs{cols}"
                 + (f" + {hold['n']} hold-out" if hold else ""))
    if results.infeasible:
        lines.append(f"INFEASIBLE: {', '.join(results.infeasible)} found no design that meets the constraints "
                     "(see each optimum's message); results that use them are marked")
    if resumed_without_work:
        lines.append("resumed: every stage had finished and nothing changed; nothing was re-run or re-logged")
    sims = results.simulations
    stored = f", {sims['cached']} from the store" if sims["cached"] else ""
    lines.append(f"simulations: {sims['simulated']} new{stored}, {sims['failed']} failed")
    if restored and run_counts is not None:
        failed = f", {run_counts['failed']} failed" if run_counts.get("failed") else ""
        lines.append(f"resumed: {', '.join(restored)} restored from the earlier attempt; this run simulated "
                     f"{run_counts['simulated']} and took {run_counts['cached']} from the store{failed}")
    lines.append("surrogates (R^2 / Q^2 LOO / hold-out RMSE):")
    for response, kinds in results.surrogates.items():
        parts = [f"{kind} {_f(d.get('r2'), '.4f')} / {_f(d.get('q2_loo'), '.4f')} / {_f(d.get('rmse_holdout'), '.3g')}"
                 + _undefined_q2(d) for kind, d in kinds.items()]
        transform = next((d["transform"] for d in kinds.values() if d.get("transform")), None)
        label = f"{response} ({transform})" if transform else response
        lines.append(f"  {label:<28} " + "   ".join(parts))
        choice = (results.surrogate_choice or {}).get(response) or {}
        if choice.get("scores"):
            lines.append(f"  {'':<28} optimised on {choice['kind']} ({choice['by']})")
    baseline = results.baseline
    maximised = maximised_responses(results.objectives)
    sign = f"; better is negative for the maximised {', '.join(maximised)}" if maximised else ""
    lines.append(f"designs (simulated; % improvement vs {baseline}{sign}):" if baseline else "designs (simulated):")
    for name, entry in results.designs.items():
        metrics = entry.metrics or {}
        imp = entry.improvement_vs_base or {}
        cells = []
        for r in results.responses:
            if metrics.get(r) is not None:
                pct = imp.get(r)
                cells.append(f"{r} {metrics[r]:.5g}" + ("" if pct is None else f" ({pct:+.2f} %)"))
        status = ""
        opt = entry.optimizer
        if opt is not None:
            status = "  ok" if opt.get("success") else f"  FAILED: {opt.get('message')}"
            if name.startswith("optimal-"):
                err = max((opt.get("confirmation_error") or {}).values(), default=None)
                if err is not None:
                    status += f", confirmation error {100 * err:.2g} % of range"
                    if not (opt.get("refinement") or {}).get("enabled", True):
                        status += " (refinement off)"
                status += _outside_text(opt.get("constraint_check") or ())
                status += _certificate_text(opt.get("certificate") or {})
            if name.startswith(("direct-", "adaptive-")) and opt.get("n_simulations") is not None:
                status += f", {opt['n_simulations']} simulations"
        lines.append(f"  {name:<28} " + "; ".join(cells) + status)
    if (results.alpha_sweep_summary or {}).get("skipped"):
        lines.append(f"alpha sweep {results.alpha_sweep_summary['skipped']}")
    if results.alpha_sweep:
        s = results.alpha_sweep_summary
        lines.append(f"alpha sweep: {len(results.alpha_sweep)} points, hypervolume {s['hypervolume']:.4g} "
                     f"(reference {', '.join(f'{v:.4g}' for v in s['reference_point'])})")
        for note in s["notes"]:
            lines.append(f"  note: {note}")
    if results.references:
        lines.append("beside the published numbers:")
        rows = []
        for r in results.references:
            unit = " %" if r.kind in ("improvement", "model-difference") else ""
            ours = "n/a" if r.doeflow is None else f"{r.doeflow:.2f}{unit}"
            flag = "  (uses an infeasible optimum)" if r.infeasible else ""
            rows.append((r.label, r.source, f"{r.published:.2f}{unit}", ours, flag))
        # Columns as wide as their longest entry: labels are the study's own.
        label_width = max(len("result"), *(len(row[0]) for row in rows))
        source_width = max(len("source"), *(len(row[1]) for row in rows))
        lines.append(f"  {'result':<{label_width}} {'source':<{source_width}} {'published':>10} {'doeflow':>10}")
        for label, source, published, ours, flag in rows:
            lines.append(f"  {label:<{label_width}} {source:<{source_width}} {published:>10} {ours:>10}{flag}")
    for w in results.warnings:
        lines.append(f"warning: {w}")
    mlflow = results.mlflow
    lines.append(f"MLflow run {mlflow['run_id']} (experiment {experiment}, {mlflow['tracking_uri']})")
    if report_path is not None:
        lines.append(f"report: {report_path}")
    lines.append(f"results: {out_dir / 'results.json'}")
    return "\n".join(lines)
