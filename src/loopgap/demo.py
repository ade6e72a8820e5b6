"""``loopgap demo``: the whole pipeline on a small simulated study, end to end.

simulate (16 detector profiles x :data:`~loopgap.sim.DEMO_STUDY`, 12 short routes) -> validate every log ->
ingest into a store -> recompute the offline metrics, aggregates and correlations -> write the report. Each
step is the same library call its own subcommand makes, so the demo is also a smoke test of the installation.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from loopgap.config import AppConfig
from loopgap.errors import LogValidationError
from loopgap.ingest import IngestReport, ingest_paths
from loopgap.logs import FileReport, validate_files
from loopgap.pipeline.runner import Analysis, RecomputeReport, build_study, recompute
from loopgap.report import ReportFiles, render_report
from loopgap.sim import SimulationResult, simulate_demo, simulate_study

StepFn = Callable[[str], None]


@dataclass(kw_only=True)
class DemoResult:
    """Everything the demo produced, step by step.

    Attributes:
        out_dir: The demo's directory (``logs/``, ``store/``, ``report/``).
        simulation: The simulated episodes.
        validation: One report per validated log.
        ingest: What ingest did.
        recompute: What recompute did.
        analysis: The aggregates and correlations the report was rendered from.
        report: The report's files.
        seconds: Wall-clock time per step.
    """

    out_dir: Path
    simulation: SimulationResult
    validation: list[FileReport]
    ingest: IngestReport
    recompute: RecomputeReport
    analysis: Analysis
    report: ReportFiles
    seconds: dict[str, float] = field(default_factory=dict)


def run_demo(
    out_dir: str | Path,
    cfg: AppConfig,
    *,
    jobs: int = 0,
    sizes: Mapping[str, Any] | None = None,
    step: StepFn | None = None,
    on_episode: Callable[[object], None] | None = None,
) -> DemoResult:
    """Run the demo study into ``out_dir`` (``logs/``, ``store/``, ``report/``).

    Args:
        out_dir: Where everything goes (reused: a second run re-simulates the same files, which ingest
            then skips, since their content is unchanged).
        cfg: The configuration (traffic and agent settings; the study's size is :data:`DEMO_STUDY`).
        jobs: Worker processes (0: one per core).
        sizes: Overrides of the study's size, as :func:`~loopgap.sim.simulate_study` keywords (``models``,
            ``routes``, ``route_length_m``, ...); ``None`` is :data:`~loopgap.sim.DEMO_STUDY` with all 16 models.
        step: Called with the name of each step as it starts.
        on_episode: Called after each simulated episode.

    Returns:
        The results of every step.

    Raises:
        LogValidationError: A simulated log failed validation (a bug: the simulator must write valid logs).
    """
    out = Path(out_dir)
    logs, store, report_dir = out / "logs", out / "store", out / "report"
    seconds: dict[str, float] = {}

    def begin(name: str) -> float:
        if step:
            step(name)
        return time.perf_counter()

    t = begin("simulate")
    if sizes is None:
        sim = simulate_demo(logs, jobs=jobs, sim=cfg.sim, agent=cfg.agent, progress=on_episode)
    else:
        sim = simulate_study(logs, jobs=jobs, sim=cfg.sim, agent=cfg.agent, progress=on_episode, **sizes)
    seconds["simulate"] = time.perf_counter() - t

    t = begin("validate")
    validation = validate_files([logs])
    bad = [r for r in validation if not r.ok]
    if bad:
        raise LogValidationError(f"{bad[0].path}: {bad[0].errors[0]} ({len(bad)} invalid logs)")
    seconds["validate"] = time.perf_counter() - t

    t = begin("ingest")
    ingested = ingest_paths([logs], store, jobs=jobs, adapter_topics=cfg.ingest.adapter_topics)
    seconds["ingest"] = time.perf_counter() - t

    t = begin("recompute")
    run_cfg = replace(cfg, store=replace(cfg.store, root=str(store)))
    recomputed = recompute(store, run_cfg, jobs=jobs)
    seconds["recompute"] = time.perf_counter() - t

    t = begin("report")
    analysis = recomputed.analysis if recomputed.analysis is not None else build_study(store, run_cfg)
    files = render_report(analysis.aggregates.models, analysis.result, report_dir, cfg.report,
                          excluded=analysis.aggregates.excluded, correlate_cfg=cfg.correlate)
    seconds["report"] = time.perf_counter() - t
    return DemoResult(out_dir=out, simulation=sim, validation=validation, ingest=ingested, recompute=recomputed,
                      analysis=analysis, report=files, seconds=seconds)
