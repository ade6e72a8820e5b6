"""The findings paragraph: sentences written from the study's numbers, never from a template of results.

Each sentence is produced only when its inputs exist (a study without ID metrics gets no sentence about
them). Significance is judged at alpha = 1 - confidence level, and the wording says so.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence

from loopgap.config import ReportConfig
from loopgap.pipeline.correlations import CorrelationStudy, ExcludedEpisode
from loopgap.pipeline.coverage import Coverage
from loopgap.pipeline.metrics.names import has_distance_bin, unweighted
from loopgap.pipeline.stats import CorrelationResult, fisher_z_interval
from loopgap.report.formatting import fmt_ci, fmt_p, fmt_r, outcome_label, outcome_name


def _ranked(study: CorrelationStudy, outcome: str) -> list[CorrelationResult]:
    """Defined correlations with the outcome, strongest first, distance-bin variants left out."""
    return [r for r in study.ranking(outcome) if not has_distance_bin(r.metric)]


def _level(study: CorrelationStudy) -> float:
    return study.correlations[0].confidence_level if study.correlations else 0.95


def _pct(level: float) -> str:
    return f"{level * 100:g} %"


def _best_sentence(study: CorrelationStudy, outcome: str, n: int, lead: bool) -> list[str]:
    ranked = _ranked(study, outcome)
    if not ranked:
        return []
    best = ranked[0]
    level = _pct(best.confidence_level)
    method = study.primary_method.capitalize()
    prefix = f"Over {n} models, " if lead else "For " + outcome_name(outcome) + ", "
    what = f"of {outcome_name(outcome)} " if lead else ""
    out = [
        f"{prefix}{best.metric} is the most predictive {what}with |r| = {fmt_r(best.abs_r)} "
        f"({method}; {level} CI {fmt_ci(best.abs_ci_low, best.abs_ci_high)})."
    ]
    if len(ranked) < 2:
        return out
    metrics = {r.metric for r in ranked}
    ref = "AP" if best.metric != "AP" and "AP" in metrics else ranked[1].metric
    cmp = study.comparison(best.metric, ref, outcome)
    ref_r = study.get(ref, outcome)
    if cmp is None or ref_r is None:
        return out
    alpha = 1.0 - cmp.confidence_level
    if math.isfinite(cmp.pvalue):
        sig = "is" if cmp.pvalue < alpha else "is not"
        test = f"Williams' t({cmp.df}) = {cmp.t:.2f}, p = {fmt_p(cmp.pvalue)}; "
    else:
        lo_hi = (cmp.ci_low, cmp.ci_high)
        sig = "is" if all(math.isfinite(v) for v in lo_hi) and (cmp.ci_low > 0 or cmp.ci_high < 0) else "is not"
        test = ""
    out.append(
        f"Its advantage over {ref} (|r| = {fmt_r(ref_r.abs_r)}) {sig} significant at the "
        f"{alpha:g} level ({test}bootstrap {_pct(cmp.confidence_level)} CI of the difference in |r| "
        f"{fmt_ci(cmp.ci_low, cmp.ci_high)})."
    )
    if lead and ref != ranked[1].metric:
        second = ranked[1]
        out.append(f"The runner-up is {second.metric} (|r| = {fmt_r(second.abs_r)}).")
    return out


def _inverse_distance_sentences(study: CorrelationStudy, outcomes: Sequence[str], headline: Sequence[str]) -> list[str]:
    metrics = study.metrics()
    plain_of = {m: p for m in metrics if not has_distance_bin(m) and (p := unweighted(m)) in metrics}
    # The headline pairs (ID-AP, ID-NDS: those in the summary figure) when there are any, not every TP error.
    pairs = [m for m in plain_of if m in headline] or list(plain_of)
    parts = []
    for m in pairs:
        plain = plain_of[m]
        changes = []
        for o in outcomes:
            a, b = study.get(plain, o), study.get(m, o)
            if a is None or b is None or not (math.isfinite(a.abs_r) and math.isfinite(b.abs_r)):
                continue
            verb = "raises" if b.abs_r > a.abs_r else "lowers" if b.abs_r < a.abs_r else "keeps"
            changes.append(f"{verb} |r| with {outcome_label(o)} from {fmt_r(a.abs_r)} to {fmt_r(b.abs_r)}")
        if changes:
            parts.append(f"for {plain} it " + " and ".join(changes))
    if not parts:
        return []
    return ["Inverse-distance weighting: " + "; ".join(parts) + "."]


def _planner_sentence(study: CorrelationStudy, outcome: str) -> list[str]:
    ranked = _ranked(study, outcome)
    planner = [r for r in ranked if r.family == "planner"]
    detection = [r for r in ranked if r.family != "planner"]
    if not planner or not detection:
        return []
    p, d = planner[0], detection[0]
    rel = "above" if p.abs_r > d.abs_r else "below"
    return [
        f"The best planner-centric metric, {p.metric}, reaches |r| = {fmt_r(p.abs_r)} with "
        f"{outcome_label(outcome)}, {rel} the best detection metric ({d.metric}, {fmt_r(d.abs_r)})."
    ]


def _ablation_sentence(study: CorrelationStudy, outcome: str) -> list[str]:
    no_tp, ap = study.get("NDS-noTP", outcome), study.get("AP", outcome)
    if no_tp is None or ap is None or not (math.isfinite(no_tp.abs_r) and math.isfinite(ap.abs_r)):
        return []
    rel = "more" if no_tp.abs_r > ap.abs_r else "less" if no_tp.abs_r < ap.abs_r else "as much"
    sentence = (
        f"With every TP term switched off, NDS-noTP correlates {rel} with {outcome_label(outcome)} than AP "
        f"(|r| = {fmt_r(no_tp.abs_r)} vs {fmt_r(ap.abs_r)}"
    )
    cmp = study.comparison("NDS-noTP", "AP", outcome)
    if cmp is not None and math.isfinite(cmp.pvalue):
        sentence += f"; Williams' p = {fmt_p(cmp.pvalue)}"
    return [sentence + "); the two differ only in how a detection is matched (centre distance vs IoU)."]


def _precision_sentence(study: CorrelationStudy, outcome: str, n: int) -> list[str]:
    ranked = _ranked(study, outcome)
    if not ranked or n < 4 or not abs(ranked[0].r) < 1.0:
        return []
    r = ranked[0].abs_r
    level = _level(study)
    lo, hi = fisher_z_interval(r, n, level)
    return [
        f"With {n} models even |r| = {fmt_r(r)} is uncertain: its Fisher-z {_pct(level)} interval is "
        f"{fmt_ci(lo, hi)}, {hi - lo:.2f} wide, so differences of a few hundredths between metrics "
        f"cannot be resolved (docs/report.md)."
    ]


def exclusion_sentence(excluded: Sequence[ExcludedEpisode]) -> str:
    """One sentence counting the excluded episodes by reason."""
    if not excluded:
        return "No episode was excluded from the correlations."
    counts = Counter(e.reason for e in excluded)
    parts = ", ".join(f"{k} {reason}" for reason, k in sorted(counts.items()))
    noun = "episode was" if len(excluded) == 1 else "episodes were"
    return f"{len(excluded)} {noun} excluded from the correlations ({parts}); they are listed below."


def offline_only_sentence(models: Sequence[str]) -> str:
    """One sentence naming the models with offline metrics but no outcome ('' when there are none)."""
    if not models:
        return ""
    names = ", ".join(models[:8]) + (f" and {len(models) - 8} more" if len(models) > 8 else "")
    noun = "model has" if len(models) == 1 else "models have"
    return (f"{len(models)} {noun} offline metrics but no outcome ({names}): open-loop episodes, in model_metrics "
            "and under 'Offline metrics of every model', not in the correlations.")


def open_loop_findings(cov: Coverage, min_models: int) -> list[str]:
    """The sentences of a report without correlations: why there are none, and where the metrics are.

    Args:
        cov: What the aggregates rest on.
        min_models: The fewest models with outcomes the correlations need.
    """
    if cov.open_loop:
        why = (f"None of the {cov.evaluated} episodes has an outcome (open-loop evaluation), so there is no "
               "driving to correlate the offline metrics with.")
    else:
        why = (f"The correlations need outcomes for at least {min_models} models, and {cov.models_correlated} of "
               f"the {cov.models} models have any ({cov.correlated} of {cov.evaluated} episodes).")
    out = [why, f"The offline metrics of {cov.evaluated} episode{'s' * (cov.evaluated != 1)} of {cov.models} "
                f"model{'s' * (cov.models != 1)} are below, each the mean over the model's routes, and in "
                "model_metrics (loopgap query --name model_metrics_wide)."]
    if cov.truncated:
        out.append(f"{cov.truncated} truncated episode{'s are' if cov.truncated != 1 else ' is'} left out of "
                   "them (a truncated log's metrics cover only the part before the cut).")
    out.append("To correlate them with driving, ingest outcomes (each log's /episode/outcome, or the leaderboard's "
               "results.json) and run loopgap recompute.")
    return out


def findings(
    study: CorrelationStudy, cfg: ReportConfig | None = None, excluded: Sequence[ExcludedEpisode] = (),
    offline_only: Sequence[str] = (),
) -> list[str]:
    """The findings as a list of sentences, generated from the numbers.

    Args:
        study: The study's results.
        cfg: Which two outcomes lead (``table1_outcomes``).
        excluded: Episodes the caller left out of the correlations.
        offline_only: Models with offline metrics but no outcome (not in the study).

    Returns:
        Sentences, in reading order.
    """
    cfg = cfg or ReportConfig()
    o1, o2 = cfg.table1_outcomes
    n = max((r.n for r in study.correlations), default=0)
    out = _best_sentence(study, o1, n, lead=True)
    out += _best_sentence(study, o2, n, lead=False)[:1]
    out += _ablation_sentence(study, o1)
    out += _inverse_distance_sentences(study, (o1, o2), cfg.summary_metrics)
    out += _planner_sentence(study, o1)
    out += _precision_sentence(study, o1, n)
    out.append(exclusion_sentence(excluded))
    if offline_only:
        out.append(offline_only_sentence(offline_only))
    return out
