"""Which episodes take part in what: the offline means, the correlations, and how many of each (pure).

The study's rule (Schreier et al., Sec. 4) is that an episode takes part only when it is complete. Here:

* an episode counts in the offline means of ``model_metrics`` when its log is **complete**, that is not
  truncated (a truncated log's metrics are those of the part before the cut, which would bias its route's
  mean), whether or not it has an outcome: logs without outcomes are **open-loop evaluation**;
* it counts in the correlations, and in the outcome rows of ``model_metrics``, when it is also ``ok`` (not
  truncated, its summary intact, its own ``/episode/outcome`` read: ``episodes.status``) and the
  ``outcome`` view has an outcome for it.

A damaged summary leaves a log whole (its data section is read in full), so its offline metrics count;
it stays out of the correlations, as ingest marks it incomplete (docs/ingest.md). :func:`episode_roles`
applies the rule, :class:`Coverage` counts it, for ``recompute``, ``status`` and the report.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass

import polars as pl

_KEY = ("model", "route_id", "repetition")


@dataclass(frozen=True, kw_only=True)
class Coverage:
    """How many episodes and models the offline means and the correlations rest on.

    Attributes:
        episodes: Episodes in the store.
        with_metrics: Episodes with ``episode_metrics`` of the current configuration.
        evaluated: Of those, the complete ones: the episodes behind the offline means of ``model_metrics``.
        truncated: Episodes with metrics left out of ``model_metrics`` because their log is truncated.
        correlated: Episodes the correlations use (complete, ``ok``, with an outcome).
        models: Models with offline means in ``model_metrics``.
        models_correlated: Models with at least one correlated episode: the correlations' points.
    """

    episodes: int
    with_metrics: int
    evaluated: int
    truncated: int
    correlated: int
    models: int
    models_correlated: int

    @property
    def open_loop(self) -> bool:
        """Offline metrics without a single outcome to correlate them with."""
        return self.evaluated > 0 and self.correlated == 0

    def lines(self, min_models: int) -> list[str]:
        """For people: what the aggregates rest on, then whether there are correlations and, if not, why.

        Args:
            min_models: The fewest models with outcomes the correlations need.

        Returns:
            Two lines, or none when no episode has metrics yet.
        """
        if not self.with_metrics:
            return []
        first = f"offline metrics: {self.evaluated} episode(s) of {self.models} model(s), in model_metrics"
        if self.truncated:
            first += f" ({self.truncated} truncated episode(s) left out)"
        first += f"; with outcomes: {self.correlated} episode(s) of {self.models_correlated} model(s)"
        if self.models_correlated >= min_models:
            rest = self.models - self.models_correlated
            second = f"correlations: over the {self.models_correlated} model(s) with outcomes"
            if rest:
                second += f"; {rest} model(s) without outcomes are in model_metrics only"
        elif self.open_loop:
            second = ("no correlations: no episode has an outcome (open-loop evaluation); the offline metrics "
                      "per model are in model_metrics")
        else:
            second = (f"no correlations: they need outcomes for at least {min_models} models, only "
                      f"{self.models_correlated} have any; the offline metrics per model are in model_metrics")
        return [first, second]


def exclusion_reason(status: str, truncated: bool, has_outcome: bool, driving_score: float | None) -> str:
    """Why an episode takes no part in the correlations ('' when it does).

    Args:
        status: ``episodes.status`` (``ok`` or ``incomplete``).
        truncated: ``episodes.truncated``.
        has_outcome: ``episodes.has_outcome`` (its log's own ``/episode/outcome`` was read).
        driving_score: The driving score the ``outcome`` view gives it (None: no outcome from any source).
    """
    if truncated:
        return "truncated log"
    if status != "ok" and has_outcome:
        # Ingest marks a whole log with its outcome incomplete for one cause only.
        return "damaged summary"
    if status != "ok":
        # The study's rule, kept: a log without its own outcome stays out, even with a leaderboard record.
        return "no outcome" if driving_score is None else "no /episode/outcome in its log"
    return "no outcome" if driving_score is None else ""


def episode_roles(episodes: pl.DataFrame, outcomes: pl.DataFrame) -> pl.DataFrame:
    """What each episode takes part in, with the outcome it gets.

    Args:
        episodes: The ``episodes`` table.
        outcomes: One outcome per (model, route_id, repetition), the one that counts, with the columns to
            carry over (``driving_score`` among them).

    Returns:
        One row per episode, in the order of ``episodes``: ``episode_id``, ``model``, ``route_id``,
        ``repetition``, the outcome columns, ``complete``, ``correlated`` and ``reason`` (why it is not
        correlated, '' when it is).
    """
    eps = episodes.select("episode_id", *_KEY, "status", "truncated", "has_outcome")
    joined = eps.join(outcomes, on=list(_KEY), how="left")
    reasons = [exclusion_reason(s, bool(t), bool(h), d) for s, t, h, d in
               joined.select("status", "truncated", "has_outcome", "driving_score").iter_rows()]
    return joined.with_columns(
        (~pl.col("truncated")).alias("complete"),
        pl.Series("reason", reasons, pl.String),
        pl.Series("correlated", [r == "" for r in reasons], pl.Boolean),
    ).drop("status", "truncated", "has_outcome")


def coverage(roles: pl.DataFrame, with_metrics: Collection[str]) -> Coverage:
    """:class:`Coverage` of :func:`episode_roles`' rows.

    Args:
        roles: :func:`episode_roles`.
        with_metrics: Ids of the episodes with ``episode_metrics`` of the current configuration.
    """
    have = roles.filter(pl.col("episode_id").is_in(list(with_metrics)))
    evaluated = have.filter(pl.col("complete"))
    correlated = evaluated.filter(pl.col("correlated"))
    return Coverage(episodes=roles.height, with_metrics=have.height, evaluated=evaluated.height,
                    truncated=have.height - evaluated.height, correlated=correlated.height,
                    models=evaluated["model"].n_unique(), models_correlated=correlated["model"].n_unique())
