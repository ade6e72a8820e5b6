"""Stages as data: the registry is consistent, the plan is pure and incremental, the docs show the registry,
and recompute keeps no state outside the store's tables and manifest."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import polars as pl
import pytest

from loopgap.config import AppConfig, CorrelateConfig
from loopgap.pipeline import plan as planning
from loopgap.pipeline.plan import STAGES, Stage, architecture_markdown, check_stages, plan
from loopgap.pipeline.runner import RecomputeReport, recompute
from loopgap.store import open_store
from loopgap.store.layout import table_files
from loopgap.store.schemas import TABLES

# One method on two outcomes: the plan is under test, and the full configuration's correlations were most of
# each recompute's time.
CFG = AppConfig(correlate=CorrelateConfig(n_resamples=100, methods=("pearson",), outcomes=("DS", "collisions")))
DOC = Path(__file__).resolve().parents[2] / "docs" / "architecture.md"
EPISODES = pl.DataFrame({"episode_id": ["b", "a", "c"], "model": ["m1", "m0", "m0"],
                         "route_id": ["RouteScenario_0", "RouteScenario_0", "RouteScenario_1"]})


def test_docs_architecture_shows_the_stage_and_table_registries() -> None:
    text = DOC.read_text(encoding="utf-8")
    start = text.index("<!-- generated: loopgap.pipeline.plan.architecture_markdown() -->\n")
    start = text.index("\n", start) + 1
    end = text.index("<!-- end generated -->")
    assert text[start:end] == architecture_markdown(), \
        "docs/architecture.md is stale: paste architecture_markdown() between its generated markers"
    for name in TABLES:
        assert f"| `{name}` |" in text
    for s in STAGES:
        assert f"| `{s.name}` |" in text


def test_the_registry_is_consistent() -> None:
    check_stages()
    assert [s.name for s in STAGES] == ["match", "episode_metrics", "aggregate", "correlate"]
    assert {s.output for s in STAGES} == {n for n, t in TABLES.items() if t.kind == "derived"}, \
        "every derived table is written by exactly one stage"
    with pytest.raises(dataclasses.FrozenInstanceError):
        STAGES[0].name = "x"  # type: ignore[misc]


@pytest.mark.parametrize(("broken", "why"), [
    (lambda s: (s[1], s[0], *s[2:]), "not written by an earlier stage"),
    (lambda s: (*s, s[0]), "duplicate"),
    (lambda s: (dataclasses.replace(s[0], config_slice="nope"), *s[1:]), "no configuration section"),
    (lambda s: (s[0], dataclasses.replace(s[1], inputs=("model_metrics",)), *s[2:]), "not written by an earlier"),
    (lambda s: (*s[:3], dataclasses.replace(s[3], scope="episode")), "store-wide"),
])
def test_a_broken_stage_list_is_refused(broken, why: str) -> None:  # noqa: ANN001
    with pytest.raises(ValueError, match=why):
        check_stages(broken(STAGES))


def _done(p: planning.Plan) -> tuple[dict[str, dict[str, str]], dict[str, set[str]]]:
    """The recorded fingerprints and present parts after every task of ``p`` ran."""
    recorded: dict[str, dict[str, str]] = {}
    present: dict[str, set[str]] = {}
    for t in p.tasks:
        for name, fp in t.fingerprints.items():
            recorded.setdefault(name, {})[t.episode_id] = fp
            present.setdefault(planning.stage(name).output, set()).add(t.episode_id)
    return recorded, present


def test_plan_is_pure_and_incremental() -> None:
    first = plan(EPISODES, {}, {}, CFG)
    assert [t.episode_id for t in first.tasks] == ["a", "c", "b"], "by model, route, id"
    assert all(t.stages == ("match", "episode_metrics") for t in first.tasks)
    assert first.store_stages == ("aggregate", "correlate") and first.up_to_date == 0
    assert plan(EPISODES, {}, {}, CFG) == first, "the same inputs give the same plan"

    recorded, present = _done(first)
    again = plan(EPISODES, recorded, present, CFG)
    assert again.tasks == () and again.up_to_date == 3 and again.removed == ()

    # A missing part reruns that stage only (and what reads it); a lost match part reruns both.
    present_em = {**present, "episode_metrics": present["episode_metrics"] - {"c"}}
    assert [(t.episode_id, t.stages) for t in plan(EPISODES, recorded, present_em, CFG).tasks] == \
        [("c", ("episode_metrics",))]
    present_m = {**present, "matches": present["matches"] - {"b"}}
    assert [(t.episode_id, t.stages) for t in plan(EPISODES, recorded, present_m, CFG).tasks] == \
        [("b", ("match", "episode_metrics"))]

    # A configuration change in the stages' section reruns every episode; another section reruns none.
    metrics = dataclasses.replace(CFG, metrics=dataclasses.replace(CFG.metrics, nusc_dist_th_m=2.0))
    assert len(plan(EPISODES, recorded, present, metrics).tasks) == 3
    other = dataclasses.replace(CFG, correlate=dataclasses.replace(CFG.correlate, n_resamples=50))
    assert plan(EPISODES, recorded, present, other).tasks == ()

    # A code version bump of the second stage reruns it, not the matching.
    bumped = (STAGES[0], dataclasses.replace(STAGES[1], code_version="99"), *STAGES[2:])
    assert {t.stages for t in plan(EPISODES, recorded, present, CFG, all_stages=bumped).tasks} == \
        {("episode_metrics",)}

    # An episode gone from the store is reported for removal; --force reruns everything.
    fewer = EPISODES.filter(pl.col("episode_id") != "b")
    assert plan(fewer, recorded, present, CFG).removed == ("b",)
    assert len(plan(EPISODES, recorded, present, CFG, force=True).tasks) == 3


def test_fingerprints_chain_through_the_inputs() -> None:
    s_match, s_em = STAGES[0], STAGES[1]
    h = planning.config_slice_hash(s_match, CFG)
    fp = planning.fingerprint(s_match, "a", {}, h)
    assert fp != planning.fingerprint(s_match, "b", {}, h), "a base input's fingerprint is the episode id"
    assert planning.fingerprint(s_em, "a", {"matches": fp}, h) != planning.fingerprint(s_em, "a", {"matches": "x"}, h)


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def test_recompute_keeps_no_private_files(recomputed: tuple[Path, RecomputeReport]) -> None:
    """Acceptance (issue 12): everything under derived/ is a part of a table; the state is in the manifest."""
    root = recomputed[0]
    parts = {str(p.relative_to(root)) for name in TABLES for p in table_files(root, name)}
    derived = [f for f in _files(root) if f.startswith("derived/")]
    assert derived and set(derived) <= parts, set(derived) - parts
    state = sorted(p.name for p in (root / "manifest" / "derived").iterdir())
    # One file per stage: per-episode fingerprints, and for a store-wide stage the inputs it last read.
    assert state == ["aggregate.json", "correlate.json", "episode_metrics.json", "match.json"]
    eids = set(open_store(root).table("episodes").collect()["episode_id"])
    assert set(json.loads((root / "manifest" / "derived" / "match.json").read_text())) == eids


def test_a_store_from_before_the_matches_table_is_recomputed(study_store: Path) -> None:
    """An older recompute kept derived/_state/episode_metrics.json and derived/_matches/*.npz: the next run
    neither crashes nor trusts them; it recomputes every episode and removes them."""
    recompute(study_store, CFG)
    shutil.rmtree(study_store / "manifest" / "derived")
    shutil.rmtree(study_store / "derived" / "matches")
    legacy = study_store / "derived" / "_state"
    legacy.mkdir()
    (legacy / "episode_metrics.json").write_text(json.dumps({"x": "x:1"}))
    npz = study_store / "derived" / "_matches" / "model=m0@72h"
    npz.mkdir(parents=True)
    (npz / "x.npz").write_bytes(b"old")
    before = open_store(study_store).table("model_metrics").collect()
    report = recompute(study_store, CFG)
    assert report.computed == 15
    assert not legacy.exists() and not (study_store / "derived" / "_matches").exists()
    assert open_store(study_store).table("model_metrics").collect().equals(before)
    assert recompute(study_store, CFG).computed == 0


def test_killed_recompute_temporaries_are_swept(study_store: Path) -> None:
    recompute(study_store, CFG)
    leftovers = [study_store / "derived" / "matches" / "model=m0@72h" / ".x.parquet.1.tmp",
                 study_store / "manifest" / "derived" / ".match.json.1.tmp"]
    for p in leftovers:
        p.write_bytes(b"partial")
    recompute(study_store, CFG)
    assert not any(p.exists() for p in leftovers)


def test_a_per_episode_stage_runs_from_the_registry(study_store: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The runner executes what the registry says: a stage swapped in the list is the one that runs."""
    calls: list[str] = []
    original = planning.stage("episode_metrics")

    def spy(**kwargs: object) -> object:
        calls.append(str(kwargs["episode_id"]))
        return original.fn(**kwargs)

    swapped: tuple[Stage, ...] = tuple(dataclasses.replace(s, fn=spy) if s is original else s for s in STAGES)
    monkeypatch.setattr(planning, "STAGES", swapped)
    recompute(study_store, CFG)
    assert len(calls) == 15
