"""The stages of ``loopgap recompute`` as data, and the plan: which of them must run (pure, no IO).

Every stage is a :class:`Stage`: its name, the tables it reads, the table it writes, a code version, the
section of the configuration it depends on, and the function that computes it. :data:`STAGES` lists them in
an order that respects their inputs; the runner (:mod:`loopgap.pipeline.runner`) does the IO around them.
docs/architecture.md shows this list (tests/pipeline/test_plan.py keeps the two in step).

Incremental runs. A stage of scope ``episode`` runs once per episode. Its *fingerprint* for an episode
hashes the stage's name, code version and configuration slice with the fingerprints of its inputs: a base
table's is the episode id (the SHA-256 of the log, so it changes with the log's content), a derived
table's is the fingerprint its own stage recorded. The runner records each fingerprint in the manifest
(:class:`loopgap.store.manifest.DerivedState`) after the stage's part was written; :func:`plan` reruns the
stage for every episode whose fingerprint differs from the recorded one, or whose part is missing, and so
everything downstream of a change. Stages of scope ``store`` read the whole store and rerun on every
recompute (they take a fraction of a second).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable, Mapping, Set
from dataclasses import dataclass
from typing import Any, Literal

import polars as pl
import pyarrow as pa

from loopgap.config import AppConfig, CorrelateConfig, MetricsConfig
from loopgap.pipeline import stages
from loopgap.pipeline.correlations import CorrelationStudy, run_study
from loopgap.store.schemas import BASE_TABLES, TABLES, spec

Scope = Literal["episode", "store"]


@dataclass(frozen=True)
class Stage:
    """One stage of the pipeline.

    Attributes:
        name: Stage name (also the key of its fingerprints in the manifest).
        inputs: Tables it reads (base tables, or outputs of earlier stages).
        output: The table it writes.
        code_version: Bump it when the stage's output changes for the same inputs; its episodes rerun.
        config_slice: The :class:`~loopgap.config.AppConfig` section it depends on (``metrics``, ...); the
            function receives that section as ``cfg``.
        fn: The computation, pure. Scope ``episode``: ``fn(*, episode_id, model, route_id, cfg, **inputs)``
            with each input an Arrow table of that episode's rows, returning the output's rows. Scope
            ``store``: ``fn(*, cfg, **inputs)`` (see :data:`STAGES` for what each input is).
        scope: ``episode`` (one task per episode, incremental) or ``store`` (once over the whole store).
        doc: One line for docs/architecture.md.
    """

    name: str
    inputs: tuple[str, ...]
    output: str
    code_version: str
    config_slice: str
    fn: Callable[..., Any]
    scope: Scope
    doc: str


@dataclass(frozen=True)
class StageResult:
    """What a store-wide stage returns.

    Attributes:
        table: The rows of its output table.
        value: What later stages of the same run receive for that table instead of reading it back (the
            aggregate stage hands on its per-model and per-route tables, which the rows are written from).
    """

    table: pa.Table
    value: Any


def _aggregate(*, episodes: pl.DataFrame, episode_metrics: pl.DataFrame, outcomes: pl.DataFrame,
               matches: Mapping[str, pa.Table], cfg: MetricsConfig) -> StageResult:
    """``aggregate`` over the stored rows: matches arrive as ``{episode_id: rows}`` and are rebuilt."""
    rebuilt = {eid: stages.stored_matches(rows, cfg) for eid, rows in matches.items()}
    agg = stages.aggregate(episodes=episodes, episode_rows=episode_metrics, outcomes=outcomes, matches=rebuilt,
                           cfg=cfg)
    return StageResult(agg.model_metrics, agg)


#: Fewer models than this give no correlation (Pearson's r of 2 points is always +-1).
MIN_MODELS = 3


def _correlate(*, model_metrics: stages.Aggregates, cfg: CorrelateConfig) -> StageResult | None:
    """``run_study`` over the aggregates (value: the :class:`CorrelationStudy`); None with fewer than
    :data:`MIN_MODELS` models, when there is nothing to write.

    The rows carry the ``config_hash`` of the model_metrics they were computed from.
    """
    if model_metrics.models.n_models < MIN_MODELS:
        return None
    study: CorrelationStudy = run_study(model_metrics.models, cfg, model_metrics.routes)
    hashes = model_metrics.model_metrics.column("config_hash").unique().to_pylist()
    return StageResult(stages.correlations_table(study, cfg, hashes[0] if hashes else ""), study)


#: The stages, in an order that respects their inputs.
STAGES: tuple[Stage, ...] = (
    Stage("match", ("ground_truth", "detections"), "matches", stages.CODE_VERSION, "metrics",
          stages.match_stage, "episode",
          "match detections to ground truth, KITTI (3D IoU) and nuScenes (centre distance), per distance bin"),
    Stage("episode_metrics", ("matches", "waypoints"), "episode_metrics", stages.CODE_VERSION, "metrics",
          stages.metrics_stage, "episode",
          "every offline metric of the episode, summarised from its matches; ADE/FDE from its plans"),
    # Inputs: the tables as polars frames (episode_metrics and matches of the current configuration only;
    # matches as {episode_id: rows} of the episodes with metrics).
    Stage("aggregate", ("episodes", "episode_metrics", "outcomes", "matches"), "model_metrics",
          stages.CODE_VERSION, "metrics", _aggregate, "store",
          "per model: mean over routes of the per-route means, outcomes, pooled metrics from the matches"),
    # Input: the aggregate stage's result of the same run (model_metrics and the per-model and per-route
    # tables it was written from), so nothing is read twice.
    Stage("correlate", ("model_metrics",), "correlations", stages.CODE_VERSION, "correlate",
          _correlate, "store",
          "correlation of every offline metric with every outcome over models and routes, with CIs"),
)


def stage(name: str) -> Stage:
    """The stage called ``name``.

    Raises:
        KeyError: No such stage.
    """
    for s in STAGES:
        if s.name == name:
            return s
    raise KeyError(f"no stage {name!r} (stages: {', '.join(s.name for s in STAGES)})")


def episode_stages() -> tuple[Stage, ...]:
    """The stages run once per episode, in order."""
    return tuple(s for s in STAGES if s.scope == "episode")


def check_stages(all_stages: tuple[Stage, ...] | None = None) -> None:
    """Refuse a stage list whose inputs are neither base tables nor outputs of earlier stages.

    Raises:
        ValueError: A duplicate name or output, an unknown table, an input not produced before its stage, a
            per-episode stage reading a store-wide output, or an unknown configuration section.
    """
    made: dict[str, Stage] = {}
    names: set[str] = set()
    all_stages = STAGES if all_stages is None else all_stages
    sections = {f.name for f in dataclasses.fields(AppConfig)}
    for s in all_stages:
        if s.name in names or s.output in made:
            raise ValueError(f"stage {s.name}: duplicate stage name or output {s.output!r}")
        names.add(s.name)
        spec(s.output)
        if s.config_slice not in sections:
            raise ValueError(f"stage {s.name}: no configuration section {s.config_slice!r}")
        for t in s.inputs:
            spec(t)
            if t in BASE_TABLES:
                continue
            if t not in made:
                raise ValueError(f"stage {s.name}: input {t} is not written by an earlier stage")
            if s.scope == "episode" and made[t].scope != "episode":
                raise ValueError(f"stage {s.name}: a per-episode stage cannot read the store-wide {t}")
        made[s.output] = s


def config_slice_hash(s: Stage, cfg: AppConfig) -> str:
    """A stable hash of the configuration section a stage depends on."""
    doc = json.dumps(dataclasses.asdict(getattr(cfg, s.config_slice)), sort_keys=True, default=list)
    return hashlib.sha256(doc.encode()).hexdigest()[:16]


def fingerprint(s: Stage, episode_id: str, inputs: Mapping[str, str], slice_hash: str) -> str:
    """The fingerprint of a stage's output for one episode.

    Args:
        s: The stage.
        episode_id: The episode (the SHA-256 of its log: the fingerprint of every base table's part).
        inputs: Fingerprint of each derived input (its stage's, for this episode).
        slice_hash: :func:`config_slice_hash` of the stage.
    """
    doc = json.dumps({"stage": s.name, "code_version": s.code_version, "config": slice_hash,
                      "inputs": {t: inputs.get(t, episode_id) for t in s.inputs}}, sort_keys=True)
    return hashlib.sha256(doc.encode()).hexdigest()[:32]


@dataclass(frozen=True)
class Task:
    """One episode whose per-episode stages (some or all) must run.

    Attributes:
        episode_id: The episode.
        model: Its model.
        route_id: Its route.
        stages: Names of the stages to run for it, in :data:`STAGES` order.
        fingerprints: The fingerprint each of those stages records once its part is written.
    """

    episode_id: str
    model: str
    route_id: int
    stages: tuple[str, ...]
    fingerprints: Mapping[str, str]


@dataclass(frozen=True)
class Plan:
    """What a recompute will do.

    Attributes:
        tasks: Episodes with at least one per-episode stage to run, by model, route and id.
        up_to_date: Episodes with nothing to run.
        removed: Episodes no longer in the store that still have derived parts or fingerprints.
        config_hash: ``stages.config_hash`` of the metric configuration (the ``config_hash`` column).
        store_stages: The store-wide stages, which run after the tasks.
    """

    tasks: tuple[Task, ...]
    up_to_date: int
    removed: tuple[str, ...]
    config_hash: str
    store_stages: tuple[str, ...] = ()


def plan(
    episodes: pl.DataFrame,
    recorded: Mapping[str, Mapping[str, str]],
    present: Mapping[str, Set[str]],
    cfg: AppConfig,
    *,
    force: bool = False,
    all_stages: tuple[Stage, ...] | None = None,
) -> Plan:
    """Which stages must run for which episodes (pure).

    Args:
        episodes: The ``episodes`` table (episode_id, model, route_id).
        recorded: Per stage, the fingerprints recorded by earlier runs, by episode id.
        present: Per per-episode output table, the episode ids whose part exists.
        cfg: The configuration.
        force: Rerun every stage for every episode.
        all_stages: The stage list (default :data:`STAGES`).

    Returns:
        The plan.
    """
    all_stages = STAGES if all_stages is None else all_stages
    per_episode = tuple(s for s in all_stages if s.scope == "episode")
    hashes = {s.name: config_slice_hash(s, cfg) for s in per_episode}
    tasks = []
    ids = set()
    for eid, model, route in (episodes.select("episode_id", "model", "route_id")
                              .sort("model", "route_id", "episode_id").iter_rows()):
        ids.add(eid)
        produced: dict[str, str] = {}
        run: list[str] = []
        fps: dict[str, str] = {}
        for s in per_episode:
            fp = fingerprint(s, eid, produced, hashes[s.name])
            produced[s.output] = fp
            upstream_runs = any(stage_of(t, all_stages) in run for t in s.inputs)
            if (force or upstream_runs or recorded.get(s.name, {}).get(eid) != fp
                    or eid not in present.get(s.output, set())):
                run.append(s.name)
                fps[s.name] = fp
        if run:
            tasks.append(Task(eid, model, int(route), tuple(run), fps))
    known = set().union(*recorded.values(), *present.values()) if (recorded or present) else set()
    return Plan(tasks=tuple(tasks), up_to_date=len(ids) - len(tasks), removed=tuple(sorted(known - ids)),
                config_hash=stages.config_hash(cfg.metrics),
                store_stages=tuple(s.name for s in all_stages if s.scope == "store"))


def stage_of(table: str, all_stages: tuple[Stage, ...] | None = None) -> str | None:
    """The name of the stage that writes ``table`` (None for a base table)."""
    return next((s.name for s in (STAGES if all_stages is None else all_stages) if s.output == table), None)


def architecture_markdown(all_stages: tuple[Stage, ...] | None = None) -> str:
    """The stage list and the table list of docs/architecture.md, generated from :data:`STAGES` and
    :data:`~loopgap.store.schemas.TABLES` (tests/pipeline/test_plan.py compares the two)."""
    all_stages = STAGES if all_stages is None else all_stages

    def names(ts: tuple[str, ...]) -> str:
        return ", ".join(f"`{t}`" for t in ts)

    lines = ["| stage | runs | inputs | output | config | what |", "|---|---|---|---|---|---|"]
    for s in all_stages:
        runs = "per episode, incremental" if s.scope == "episode" else "over the store, every run"
        lines.append(f"| `{s.name}` | {runs} | {names(s.inputs)} | `{s.output}` | `[{s.config_slice}]` | {s.doc} |")
    lines += ["", "| table | kind | written by | partitioned by | key | what |", "|---|---|---|---|---|---|"]
    for name, t in TABLES.items():
        writer = "`loopgap ingest`" if t.kind == "base" else f"stage `{stage_of(name, all_stages)}`"
        doc = t.doc.split(": ")[0] if len(t.doc) > 110 else t.doc
        lines.append(f"| `{name}` | {t.kind} | {writer} | {names(t.partition_by) or '-'} | "
                     f"{names(t.primary_key)} | {doc} |")
    return "\n".join(lines) + "\n"
