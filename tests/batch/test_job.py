"""The batch job (issue 15): new logs picked up, only what is stale run, the report published whole, one run
record per run, stops between stages, failures recorded."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path

import pytest

from loopgap.batch import job as job_mod
from loopgap.batch.job import publish_dir, report_line, run_job
from loopgap.config import AppConfig
from loopgap.errors import ConfigError, StoreError
from loopgap.store.runs import read_runs


def _report_target(store: Path) -> Path:
    return (store / "report").resolve()


def test_new_logs_are_ingested_and_only_their_episodes_computed(
        log_dir: Path, sim_logs: tuple[Path, Path], job_cfg: Callable[..., AppConfig], tmp_path: Path) -> None:
    store, cfg = tmp_path / "store", job_cfg(log_dir)
    first = run_job(store, cfg)
    # 4 models x 2 routes: every episode ingested and computed, every stage run, the report published.
    assert first.status == "ok"
    assert first.record.ingested == 8 and first.record.computed == 8
    assert first.ran == ("ingest", "match", "episode_metrics", "aggregate", "correlate", "report")
    assert (store / "report").is_symlink() and (store / "report" / "report.html").is_file()
    v1 = _report_target(store)

    # Nothing new: ingest skips every file unread, no stage runs, the report is not written again.
    idle = run_job(store, cfg)
    assert idle.ran == () and idle.record.computed == 0 and idle.report_dir is None
    assert idle.ingest is not None and idle.ingest.count("skipped") == 8
    assert _report_target(store) == v1

    # A fifth model's two logs arrive: they alone are ingested and computed; the store-wide stages and the
    # report follow.
    shutil.copytree(sim_logs[1], log_dir, dirs_exist_ok=True)
    more = run_job(store, cfg)
    assert more.record.ingested == 2 and more.record.computed == 2
    assert more.ran == ("ingest", "match", "episode_metrics", "aggregate", "correlate", "report")
    assert _report_target(store) != v1 and not v1.exists()  # the old version is gone once the new one is up

    runs = read_runs(store)
    assert [r.status for r in runs] == ["ok", "ok", "ok"]
    assert [r.ingested for r in runs] == [2, 0, 8]  # newest first
    assert runs[0].rows["ingested"] == 2 and runs[0].rows["correlations"] > 0


def test_a_correlate_setting_recomputes_no_episode(
        done_store: Path, sim_logs: tuple[Path, Path], job_cfg: Callable[..., AppConfig]) -> None:
    store, logs = done_store, sim_logs[0]
    assert report_line(store, job_cfg(logs)).endswith("report.html (up to date)")
    # status says the report is older than the results the new setting gives, before the run renews it.
    assert "is older than the store's results" in report_line(store, job_cfg(logs, n_resamples=120))
    changed = run_job(store, job_cfg(logs, n_resamples=120))
    # No episode is computed again. The aggregate stage is executed again only as correlate's in-memory
    # input (pipeline/plan.py: a stage that runs brings the store-wide stages it reads along).
    assert changed.ran == ("aggregate", "correlate", "report")
    assert changed.record.computed == 0


def test_force_names_one_stage(done_store: Path, sim_logs: tuple[Path, Path],
                               job_cfg: Callable[..., AppConfig]) -> None:
    store, cfg = done_store, job_cfg(sim_logs[0])
    assert run_job(store, cfg, force="report").ran == ("report",)
    # Forcing the episode-level metrics reruns them for every episode, and what reads them follows (the
    # matches they read are not recomputed).
    forced = run_job(store, cfg, force="episode_metrics")
    assert forced.ran[:1] == ("episode_metrics",) and forced.record.computed == 8
    with pytest.raises(ConfigError, match="no stage 'ingest'"):
        run_job(store, cfg, force="ingest")
    with pytest.raises(ConfigError, match="no stage 'nds'"):
        run_job(store, cfg, force="nds")


def test_dry_run_writes_nothing(done_store: Path, sim_logs: tuple[Path, Path], job_cfg: Callable[..., AppConfig],
                                tmp_path: Path) -> None:
    fresh, cfg = tmp_path / "fresh", job_cfg(sim_logs[0])
    assert report_line(fresh, cfg).startswith("report: not published yet")
    plan = run_job(fresh, cfg, dry_run=True)
    assert plan.pending == 8 and plan.recompute is None and not fresh.exists()
    again = run_job(done_store, cfg, dry_run=True)
    assert again.pending == 0 and again.recompute is not None and not again.recompute.plan.tasks
    assert len(read_runs(done_store)) == 1  # the run that made it; a dry run is not a run
    # Its (unsaved) record names what asked for it, as a real run's does.
    assert run_job(done_store, cfg, dry_run=True, trigger="schedule").record.trigger == "schedule"


def test_should_stop_ends_the_run_between_stages_and_the_next_run_goes_on(
        log_dir: Path, job_cfg: Callable[..., AppConfig], tmp_path: Path) -> None:
    store, cfg = tmp_path / "store", job_cfg(log_dir)
    asked = []

    def after_ingest() -> bool:
        asked.append(1)
        return True

    stopped = run_job(store, cfg, should_stop=after_ingest)
    assert stopped.status == "stopped" and stopped.ran == ("ingest",) and stopped.recompute is None
    assert not (store / "report").exists()
    rest = run_job(store, cfg)
    assert rest.ran == ("match", "episode_metrics", "aggregate", "correlate", "report")
    assert [r.status for r in read_runs(store)] == ["ok", "stopped"]


def test_a_failing_stage_is_recorded_and_raised(log_dir: Path, job_cfg: Callable[..., AppConfig], tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    store = tmp_path / "store"

    def broken(*args: object, **kwargs: object) -> None:
        raise StoreError(store, "catalog.duckdb is locked")

    monkeypatch.setattr(job_mod, "recompute", broken)
    with pytest.raises(StoreError, match="catalog.duckdb is locked"):
        run_job(store, job_cfg(log_dir))
    (rec,) = read_runs(store)
    assert rec.status == "failed" and rec.ran == ("ingest",) and "catalog.duckdb is locked" in (rec.error or "")


def test_a_missing_log_directory_is_one_line(job_cfg: Callable[..., AppConfig], tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"ingest.log_dirs.*nowhere is not a directory"):
        run_job(tmp_path / "store", job_cfg(tmp_path / "nowhere"))
    with pytest.raises(StoreError, match="no such store"):
        run_job(tmp_path / "store", job_cfg(None))


# ------------------------------------------------------------------------------------------- publishing


def test_publish_swaps_whole_versions_and_replaces_a_plain_directory(tmp_path: Path) -> None:
    target = tmp_path / "report"
    target.mkdir()
    (target / "report.html").write_text("by loopgap report")

    def build(text: str) -> Callable[[Path], None]:
        def write(d: Path) -> None:
            d.mkdir()
            (d / "report.html").write_text(text)
        return write

    publish_dir(target, build("v1"))
    assert target.is_symlink() and (target / "report.html").read_text() == "v1"
    first = target.resolve()
    publish_dir(target, build("v2"))
    assert (target / "report.html").read_text() == "v2" and not first.exists()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".report")) == [target.resolve().name]


def test_publishing_under_a_relative_path_keeps_the_published_version(tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    # `loopgap recompute --store loopgap-demo/store` (a relative root, as make demo's store is) published the
    # report and then swept the version the link named: the sweep compared a resolved path with relative ones.
    monkeypatch.chdir(tmp_path)
    target = Path("store") / "report"
    for text in ("v1", "v2"):
        publish_dir(target, lambda d, text=text: (d.mkdir(parents=True), (d / "report.html").write_text(text)))
        assert (target / "report.html").read_text() == text
    assert [p.name for p in Path("store").iterdir() if p.name.startswith(".report.")] == [target.readlink().name]


def test_a_build_that_fails_leaves_the_published_report(tmp_path: Path) -> None:
    target = tmp_path / "report"
    publish_dir(target, lambda d: (d.mkdir(), (d / "report.html").write_text("good")))

    def half(d: Path) -> None:
        d.mkdir()
        (d / "fig.png").write_bytes(b"\x89PNG")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        publish_dir(target, half)
    assert (target / "report.html").read_text() == "good"


def test_a_run_killed_while_writing_the_report_heals_on_the_next(
        done_store: Path, sim_logs: tuple[Path, Path], job_cfg: Callable[..., AppConfig]) -> None:
    # A real SIGKILL in the middle of the report stage (after the figures' directory exists, before the
    # symlink swap): the published report stays the old one, the next run publishes and sweeps the leftover.
    store, log_dir = done_store, sim_logs[0]
    cfg = job_cfg(log_dir)
    old = _report_target(store)
    script = textwrap.dedent(f"""
        import os, signal
        from pathlib import Path
        from loopgap.batch import job
        from loopgap.config import AppConfig, IngestConfig, CorrelateConfig, MetricsConfig, ReportConfig
        real = job.write_store_report
        def dying(root, cfg, out_dir, **kw):
            real(root, cfg, out_dir, **kw)
            os.kill(os.getpid(), signal.SIGKILL)
        job.write_store_report = dying
        cfg = AppConfig(ingest=IngestConfig(log_dirs=({str(log_dir)!r},)),
                        correlate=CorrelateConfig(n_resamples=100, methods=("pearson",), outcomes=("DS", "collisions")),
                        report=ReportConfig(figure_dpi=50, figure_formats=("png",), summary_metrics=("NDS", "AP")),
                        metrics=MetricsConfig(correlated_classes=()))
        job.run_job({str(store)!r}, cfg, force="report")
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONHASHSEED": "0"})
    assert proc.returncode == -9, proc.stderr
    assert _report_target(store) == old and (store / "report" / "report.html").is_file()
    leftovers = [p for p in store.iterdir() if p.name.startswith(".report.") and p != old]
    assert len(leftovers) == 1  # the killed run's unpublished build
    healed = run_job(store, cfg)
    # Nothing changed since the old report, which stays; only the killed run's leftover goes.
    assert healed.ran == () and _report_target(store) == old
    assert [p for p in store.iterdir() if p.name.startswith(".report.")] == [old]
