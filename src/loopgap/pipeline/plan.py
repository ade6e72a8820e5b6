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
everything downstream of a change.

Stages of scope ``store`` (aggregate, correlate) run once over the whole store. Their recorded state is the
map of everything they read (:func:`store_inputs`): the code version, the configuration slice, each base
table's parts (the manifest's sources, with the schema version they were written with), the fingerprint of
every episode's part of a per-episode input, the state of a store-wide input. :func:`plan` compares it with
the map the last run recorded (``manifest/derived/<stage>.json``): a store-wide stage runs when they differ
or its output is gone, with the reason (``outcomes (2 sources added)``), and a stage that runs brings the
store-wide stages it reads from along (correlate needs the aggregate stage's in-memory tables).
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
from loopgap.routes import route_order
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
                           cfg=cfg, correlated=(("all", "all"), *((c, "all") for c in cfg.correlated_classes)))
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
          f"{stages.CODE_VERSION}.{stages.AGGREGATE_VERSION}", "metrics", _aggregate, "store",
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
    route_id: str
    stages: tuple[str, ...]
    fingerprints: Mapping[str, str]


@dataclass(frozen=True, kw_only=True)
class StaleStage:
    """A store-wide stage whose output is out of date.

    Attributes:
        name: The stage.
        reasons: Why, one phrase each (``outcomes (2 sources added)``, ``[metrics] configuration changed``).
    """

    name: str
    reasons: tuple[str, ...]


@dataclass(frozen=True)
class Plan:
    """What a recompute will do.

    Attributes:
        tasks: Episodes with at least one per-episode stage to run, by model, route and id.
        up_to_date: Episodes with nothing to run.
        removed: Episodes no longer in the store that still have derived parts or fingerprints.
        config_hash: ``stages.config_hash`` of the metric configuration (the ``config_hash`` column).
        store_stages: The store-wide stages this recompute runs, after the tasks: the stale ones and those
            they read from.
        stale: The store-wide stages that are out of date, with why.
        store_inputs: Per store-wide stage, what it reads (:func:`store_inputs`), recorded once it ran.
    """

    tasks: tuple[Task, ...]
    up_to_date: int
    removed: tuple[str, ...]
    config_hash: str
    store_stages: tuple[str, ...] = ()
    stale: tuple[StaleStage, ...] = ()
    store_inputs: Mapping[str, Mapping[str, str]] = dataclasses.field(default_factory=dict)

    @property
    def up_to_date_all(self) -> bool:
        """Nothing to compute: no episode task and no stale store-wide stage."""
        return not self.tasks and not self.stale and not self.removed


def plan(
    episodes: pl.DataFrame,
    recorded: Mapping[str, Mapping[str, str]],
    present: Mapping[str, Set[str]],
    cfg: AppConfig,
    *,
    force: bool | str = False,
    all_stages: tuple[Stage, ...] | None = None,
    sources: Mapping[str, Mapping[str, str]] | None = None,
    store_state: Mapping[str, Mapping[str, str]] | None = None,
) -> Plan:
    """Which stages must run for which episodes, and which store-wide stages are stale (pure).

    Args:
        episodes: The ``episodes`` table (episode_id, model, route_id).
        recorded: Per per-episode stage, the fingerprints recorded by earlier runs, by episode id.
        present: Per output table, the names of its parts that exist (episode ids; a store-wide table's
            part is named after the table).
        cfg: The configuration.
        force: Rerun every stage (True) or the stage of that name (for every episode, if it is per episode);
            what reads its output follows as usual.
        all_stages: The stage list (default :data:`STAGES`).
        sources: Per base table, its parts' state by source id (the manifest's); None: not known, every
            store-wide stage runs.
        store_state: Per store-wide stage, the map its last run recorded (:func:`store_inputs`, plus
            ``output``: ``written`` or ``none``).

    Returns:
        The plan.
    """
    all_stages = STAGES if all_stages is None else all_stages
    forced = forced_stages(force, all_stages)
    per_episode = tuple(s for s in all_stages if s.scope == "episode")
    hashes = {s.name: config_slice_hash(s, cfg) for s in per_episode}
    every: dict[str, dict[str, str]] = {s.name: {} for s in per_episode}
    tasks = []
    ids = set()
    for eid, model, route in (episodes.select("episode_id", "model", "route_id")
                              .sort(["model", *route_order(), "episode_id"]).iter_rows()):
        ids.add(eid)
        produced: dict[str, str] = {}
        run: list[str] = []
        fps: dict[str, str] = {}
        for s in per_episode:
            fp = fingerprint(s, eid, produced, hashes[s.name])
            produced[s.output] = fp
            every[s.name][eid] = fp
            upstream_runs = any(stage_of(t, all_stages) in run for t in s.inputs)
            if (s.name in forced or upstream_runs or recorded.get(s.name, {}).get(eid) != fp
                    or eid not in present.get(s.output, set())):
                run.append(s.name)
                fps[s.name] = fp
        if run:
            tasks.append(Task(eid, model, str(route), tuple(run), fps))
    known: set[str] = set().union(*(recorded.get(s.name, {}) for s in per_episode),
                                  *(present.get(s.output, set()) for s in per_episode))
    removed = tuple(sorted(known - ids))
    inputs, stale = _store_plan(all_stages, cfg, every, sources, store_state or {}, present, forced=forced)
    order = [s.name for s in all_stages if s.scope == "store"]
    to_run = set(stale)
    for st in reversed([st for st in all_stages if st.scope == "store"]):
        if st.name in to_run:
            to_run |= {n for t in st.inputs if (n := stage_of(t, all_stages)) in order and n is not None}
    return Plan(tasks=tuple(tasks), up_to_date=len(ids) - len(tasks), removed=removed,
                config_hash=stages.config_hash(cfg.metrics), store_stages=tuple(n for n in order if n in to_run),
                stale=tuple(StaleStage(name=n, reasons=stale[n]) for n in order if n in stale),
                store_inputs=inputs)


def forced_stages(force: bool | str, all_stages: tuple[Stage, ...] | None = None) -> frozenset[str]:
    """The stage names ``force`` names: all of them (True), none (False) or the one called ``force``.

    Raises:
        KeyError: ``force`` names no stage (the message lists them).
    """
    names = [s.name for s in (STAGES if all_stages is None else all_stages)]
    if force is True:
        return frozenset(names)
    if force is False or force == "":
        return frozenset()
    if force not in names:
        raise KeyError(f"no stage {force!r}; stages: {', '.join(names)}")
    return frozenset({force})


def _digest(state: Mapping[str, str]) -> str:
    doc = json.dumps(dict(sorted(state.items())), sort_keys=True)
    return hashlib.sha256(doc.encode()).hexdigest()[:32]


def store_inputs(s: Stage, cfg: AppConfig, episode_fps: Mapping[str, Mapping[str, str]],
                 sources: Mapping[str, Mapping[str, str]], upstream: Mapping[str, Mapping[str, str]],
                 all_stages: tuple[Stage, ...] | None = None) -> dict[str, str]:
    """What a store-wide stage reads, as ``{key: state}``: equal maps mean an equal output.

    Keys: ``code_version``, ``config`` (:func:`config_slice_hash`), and per input table ``<table>/<part>``
    (a base table's parts by source id, a per-episode table's by episode id, with its fingerprint), or
    ``<table>`` for a store-wide input (a digest of its own map).

    Args:
        s: The stage.
        cfg: The configuration.
        episode_fps: Per per-episode stage, the fingerprint of every episode.
        sources: Per base table, its parts' state by source id.
        upstream: The maps of the store-wide stages before this one.
        all_stages: The stage list.
    """
    out = {"code_version": s.code_version, "config": config_slice_hash(s, cfg)}
    for t in s.inputs:
        writer = stage_of(t, all_stages)
        if writer is None:
            out |= {f"{t}/{k}": v for k, v in sources.get(t, {}).items()}
        elif writer in episode_fps:
            out |= {f"{t}/{k}": v for k, v in episode_fps[writer].items()}
        else:
            out[t] = _digest(upstream[writer])
    return out


def _store_plan(all_stages: tuple[Stage, ...], cfg: AppConfig, episode_fps: Mapping[str, Mapping[str, str]],
                sources: Mapping[str, Mapping[str, str]] | None, state: Mapping[str, Mapping[str, str]],
                present: Mapping[str, Set[str]], *, forced: Set[str],
                ) -> tuple[dict[str, dict[str, str]], dict[str, tuple[str, ...]]]:
    """Each store-wide stage's input map, and the stale ones with their reasons."""
    inputs: dict[str, dict[str, str]] = {}
    stale: dict[str, tuple[str, ...]] = {}
    for s in (s for s in all_stages if s.scope == "store"):
        now = inputs[s.name] = store_inputs(s, cfg, episode_fps, sources or {}, inputs, all_stages)
        old = {k: v for k, v in state.get(s.name, {}).items() if k != "output"}
        if sources is None:
            stale[s.name] = ("inputs not known",)
        elif s.name in forced:
            stale[s.name] = ("forced",)
        elif not old:
            stale[s.name] = ("no inputs recorded by an earlier recompute",)
        elif state[s.name].get("output") != "none" and s.output not in present.get(s.output, set()):
            stale[s.name] = (f"{s.output} is missing",)
        elif old != now:
            stale[s.name] = _why(old, now, s)
    return inputs, stale


def _why(old: Mapping[str, str], now: Mapping[str, str], s: Stage) -> tuple[str, ...]:
    """What differs between two input maps of a stage, one phrase per cause."""
    reasons = []
    if old.get("code_version") != now.get("code_version"):
        reasons.append("code version changed")
    if old.get("config") != now.get("config"):
        reasons.append(f"[{s.config_slice}] configuration changed")
    for t in s.inputs:
        if t in now or t in old:
            if old.get(t) != now.get(t):
                reasons.append(f"{t} recomputed")
            continue
        prefix = f"{t}/"
        was = {k: v for k, v in old.items() if k.startswith(prefix)}
        cur = {k: v for k, v in now.items() if k.startswith(prefix)}
        unit = "source" if t in BASE_TABLES else "episode"
        counts = [(len(cur.keys() - was.keys()), "added"), (len(was.keys() - cur.keys()), "removed"),
                  (sum(was[k] != v for k, v in cur.items() if k in was), "changed")]
        parts = [f"{n} {unit}{'s' if n != 1 else ''} {what}" for n, what in counts if n]
        if parts:
            reasons.append(f"{t} ({', '.join(parts)})")
    return tuple(reasons) or ("inputs changed",)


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



def _phrase(reasons: tuple[str, ...]) -> str:
    changed = [r for r in reasons if r.endswith(")")]
    rest = [r for r in reasons if not r.endswith(")")]
    if len(changed) == 1:
        table, _, details = changed[0].partition(" (")
        rest.append(f"{table} changed since the last recompute ({details}")
    elif changed:
        rest.append("inputs changed since the last recompute: " + ", ".join(changed))
    return "; ".join(rest)


def stale_lines(p: Plan) -> list[str]:
    """What is stale in a plan, for people: one line per cause, the stages it concerns first.

    A store-wide stage stale only because a stale stage before it is recomputed joins that stage's line
    (``aggregate, correlate: outcomes changed since the last recompute (2 sources added)``).
    """
    lines: list[str] = []
    if p.tasks:
        per_stage: dict[str, int] = {}
        for t in p.tasks:
            for name in t.stages:
                per_stage[name] = per_stage.get(name, 0) + 1
        lines.append(f"{len(p.tasks)} episode(s) to compute (by stage: "
                     + ", ".join(f"{name} {n}" for name, n in per_stage.items()) + ")")
    if p.removed:
        lines.append(f"{len(p.removed)} episode(s) gone from the store still have derived parts")
    groups: list[tuple[list[str], tuple[str, ...]]] = []
    for s in p.stale:
        led = [g for g in groups if {f"{stage(n).output} recomputed" for n in g[0]} >= set(s.reasons)]
        if led:
            led[0][0].append(s.name)
        else:
            groups.append(([s.name], s.reasons))
    lines += [f"{', '.join(names)}: {_phrase(reasons)}" for names, reasons in groups]
    return lines
