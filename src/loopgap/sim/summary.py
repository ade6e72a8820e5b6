"""Rendering a study's per-model summary, and the parameters of the demo study."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Final

from rich.table import Table

from loopgap.config import AgentConfig, SimConfig
from loopgap.sim.episode import EpisodeOutcome
from loopgap.sim.study import StudyResult, simulate_study

__all__ = ["DEMO_STUDY", "simulate_demo", "summary_table"]

#: The demo study (``loopgap demo``): all 16 models on 12 short routes (2 per town), well under a minute.
DEMO_STUDY: Final[dict[str, float | int]] = {"routes": 12, "route_length_m": 150.0, "hz": 10.0, "seed": 0}


def simulate_demo(
    out_dir: str | Path,
    *,
    jobs: int | None = None,
    sim: SimConfig | None = None,
    agent: AgentConfig | None = None,
    progress: Callable[[EpisodeOutcome], None] | None = None,
) -> StudyResult:
    """The demo study: all 16 models x :data:`DEMO_STUDY` (12 routes of 150 m), one worker per core.

    Args:
        out_dir: Output directory.
        jobs: Worker processes (default: ``sim.jobs``, i.e. one per core).
        sim: Simulator settings (traffic, rules); the demo's size overrides routes, length, frame rate and seed.
        agent: Agent settings.
        progress: Called once per finished episode (192 in all).

    Returns:
        The study's result (files and outcomes).
    """
    return simulate_study(out_dir, models=16, jobs=jobs, sim=sim, agent=agent, progress=progress,
                          **DEMO_STUDY)  # type: ignore[arg-type]


def summary_table(result: StudyResult) -> Table:
    """A rich table: per model, episodes, mean DS, mean RC, mean IS, collisions (vehicle/pedestrian/static),
    routes completed."""
    p = result.params
    title = (f"{len(result.episodes)} episodes: {p.get('models')} models x {p.get('routes')} routes x "
             f"{p.get('route_length_m')} m at {p.get('hz')} Hz, seed {p.get('seed')}")
    table = Table(title=title)
    # Names are never cut: sampled profiles (prior-s<seed>-<i>) differ only at their end, and a piped terminal
    # is 80 columns wide. The numeric columns' headers fold instead.
    width = max((len(m) for m in result.models), default=5)
    table.add_column("model", no_wrap=True, min_width=width)
    # Short headers, explained in the caption, so that the table fits 80 columns without cutting them.
    for name in ("eps.", "mean DS", "mean RC", "mean IS", "#col.", "v/p/s", "done"):
        table.add_column(name, justify="right", no_wrap=True)
    for s in result.by_model():
        table.add_row(s.model, str(s.episodes), f"{s.mean_ds:.1f}", f"{s.mean_rc:.1f}", f"{s.mean_is:.3f}",
                      str(s.collisions), f"{s.collisions_vehicle}/{s.collisions_pedestrian}/{s.collisions_static}",
                      f"{s.completed}/{s.episodes}")
    table.caption = ("eps.: episodes; #col.: collisions, v/p/s: with vehicles / "
                     "pedestrians / static; done: routes completed. "
                     f"{result.frames} frames in {result.wall_s:.1f} s "
                     f"({result.frames / max(result.wall_s, 1e-9):.0f} frames/s)")
    return table
