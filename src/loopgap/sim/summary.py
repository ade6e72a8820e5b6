"""Rendering a study's per-model summary, and the parameters of the demo study."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Final

from loopgap.config import AgentConfig, SimConfig
from loopgap.sim.episode import EpisodeOutcome
from loopgap.sim.study import SimulationResult, simulate_study
from loopgap.tabular import Column, RichTable, TableSpec, to_rich

__all__ = ["DEMO_STUDY", "plural", "simulate_demo", "summary_spec", "summary_table"]

#: The demo study (``loopgap demo``): all 16 models on 12 short routes (2 per town), well under a minute.
DEMO_STUDY: Final[dict[str, float | int]] = {"routes": 12, "route_length_m": 150.0, "hz": 10.0, "seed": 0}


def simulate_demo(
    out_dir: str | Path,
    *,
    jobs: int | None = None,
    sim: SimConfig | None = None,
    agent: AgentConfig | None = None,
    progress: Callable[[EpisodeOutcome], None] | None = None,
) -> SimulationResult:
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


def plural(n: object, noun: str) -> str:
    """``"1 route"``, ``"2 routes"``: the count and its noun, singular for exactly one."""
    return f"{n} {noun}" + ("" if n == 1 else "s")


def summary_spec(result: SimulationResult) -> TableSpec:
    """Per model: episodes, mean DS, mean RC, mean IS, collisions (vehicle/pedestrian/static), routes completed.

    Rows hold the numbers under the :class:`ModelSummary` field names; the cells show DS and RC with one
    decimal and IS with three, as the leaderboard does.
    """
    p = result.params
    title = (f"{plural(len(result.episodes), 'episode')}: {plural(p.get('models'), 'model')} x "
             f"{plural(p.get('routes'), 'route')} x {p.get('route_length_m')} m at {p.get('hz')} Hz, "
             f"seed {p.get('seed')}")
    rows = tuple(dataclasses.asdict(s) for s in result.by_model())
    # Names are never cut (no_wrap): sampled profiles (prior-s<seed>-<i>) differ only at their end, and a
    # piped terminal is 80 columns wide. Short headers, explained in the caption, keep the table within 80
    # columns; no cell of this table may fold.
    cols = (
        Column("model", ("model",), align="left", no_wrap=True),
        Column("eps.", ("episodes",), no_wrap=True),
        Column("mean DS", ("mean_ds",), lambda v: f"{v:.1f}", no_wrap=True),
        Column("mean RC", ("mean_rc",), lambda v: f"{v:.1f}", no_wrap=True),
        Column("mean IS", ("mean_is",), lambda v: f"{v:.3f}", no_wrap=True),
        Column("#col.", ("collisions",), no_wrap=True),
        Column("v/p/s", ("collisions_vehicle", "collisions_pedestrian", "collisions_static"),
               lambda v, p, s: f"{v}/{p}/{s}", no_wrap=True),
        Column("done", ("completed", "episodes"), lambda c, n: f"{c}/{n}", no_wrap=True),
    )
    caption = ("eps.: episodes; #col.: collisions, v/p/s: with vehicles / pedestrians / static; done: routes "
               f"completed. {result.frames} frames in {result.wall_s:.1f} s "
               f"({result.frames / max(result.wall_s, 1e-9):.0f} frames/s)")
    return TableSpec(name="simulation_summary", title=title, caption=caption, columns=cols, rows=rows)


def summary_table(result: SimulationResult) -> RichTable:
    """:func:`summary_spec` as a rich Table, ready for ``Console().print``."""
    return to_rich(summary_spec(result))
