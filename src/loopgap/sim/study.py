"""A study: every model on every route, in parallel processes, one MCAP file per episode.

Files are ``<out>/<model>/route<NN>_rep<R>.mcap``. A work unit is one route with all its episodes, stepped in
lockstep (the planner runs once per frame for all of them); units are spread over ``jobs`` processes. Each
episode's random streams derive only from (seed, route, model, repetition), so the same seed gives
byte-identical files whatever ``jobs`` is and whichever other models run alongside.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import functools
import os
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from loopgap._procs import process_pool
from loopgap.agent.planner import Planner, PlannerConfig, RulePlanner, load_torchscript_planner
from loopgap.config import AgentConfig, SimConfig
from loopgap.errors import SimError
from loopgap.sim.detector import DEFAULT_MODELS, PROFILES, get_profile, model_names
from loopgap.sim.episode import EpisodeOutcome, EpisodeSpec, run_route_batch
from loopgap.sim.routes import make_route
from loopgap.sim.traffic import make_traffic

__all__ = ["ModelSummary", "SimulationResult", "episode_path", "resolve_models", "simulate_study"]


@dataclass(frozen=True)
class ModelSummary:
    """Per-model means over its episodes (the paper's protocol: mean over routes)."""

    model: str
    episodes: int
    mean_ds: float
    mean_rc: float
    mean_is: float
    collisions: int
    collisions_vehicle: int
    collisions_pedestrian: int
    collisions_static: int
    completed: int


@dataclass(frozen=True, kw_only=True)
class SimulationResult:
    """What :func:`simulate_study` produced: the logs it wrote and every episode's outcome.

    Attributes:
        out_dir: The output directory.
        episodes: Every episode's outcome, sorted by (model order, route, repetition).
        models: The models, in the order asked for.
        wall_s: Wall-clock time.
        frames: Frames simulated in total.
        params: The study's size and seed (models, routes, route_length_m, hz, seed, repetitions, jobs).
    """

    out_dir: str
    episodes: tuple[EpisodeOutcome, ...]
    models: tuple[str, ...]
    wall_s: float
    frames: int
    params: dict[str, object] = field(default_factory=dict)

    @property
    def files(self) -> tuple[str, ...]:
        """Every written log."""
        return tuple(e.path for e in self.episodes)

    def by_model(self) -> list[ModelSummary]:
        """One summary per model, in model order."""
        out = []
        for name in self.models:
            eps = [e for e in self.episodes if e.model == name]
            if not eps:
                continue
            out.append(ModelSummary(
                model=name,
                episodes=len(eps),
                mean_ds=float(np.mean([e.driving_score for e in eps])),
                mean_rc=float(np.mean([e.route_completion for e in eps])),
                mean_is=float(np.mean([e.infraction_penalty for e in eps])),
                collisions=sum(e.collisions for e in eps),
                collisions_vehicle=sum(e.collisions_vehicle for e in eps),
                collisions_pedestrian=sum(e.collisions_pedestrian for e in eps),
                collisions_static=sum(e.collisions_static for e in eps),
                completed=sum(e.status == "Completed" for e in eps),
            ))
        return out


def episode_path(out_dir: str | Path, model: str, route_id: int, repetition: int) -> Path:
    """``<out>/<model>/route<NN>_rep<R>.mcap``."""
    return Path(out_dir) / model / f"route{route_id:02d}_rep{repetition}.mcap"


def resolve_models(models: int | str | Sequence[str] | None, seed: int = 0) -> tuple[str, ...]:
    """Model names from a count, a comma-separated string or a list.

    A count ``N <= 16`` is the first ``N`` study models; ``N > 16`` samples ``N`` profiles from the documented
    prior (``docs/detector-profiles.md``) with ``seed``, named ``prior-s{seed}-{i:03d}``.

    Raises:
        SimError: An unknown name or an impossible count.
    """
    if models is None:
        return DEFAULT_MODELS
    if isinstance(models, int) or (isinstance(models, str) and models.strip().isdigit()):
        n = int(models)
        if not 1 <= n <= 100_000:
            raise SimError("--models", f"a count must be in 1..100000, got {n}")
        return model_names(n, int(seed))
    names = [m.strip() for m in (models.split(",") if isinstance(models, str) else models) if m.strip()]
    if not names:
        raise SimError("--models", "no model named")
    for m in names:
        try:
            get_profile(m)
        except KeyError:
            raise SimError("--models", f"unknown model {m!r} (known: {', '.join(PROFILES)}, or "
                                       "prior-s<seed>-<i> for a profile sampled from the prior)") from None
    return tuple(dict.fromkeys(names))


@functools.lru_cache(maxsize=1)
def _rule_planner() -> Planner:
    """The built-in planner, scripted once per process: TorchScript runs it ~1.6x faster than eager mode and
    gives the same numbers (the round-trip test checks equality). Falls back to eager mode where scripting is
    unavailable (torch 2.13 deprecates it)."""
    eager = RulePlanner(PlannerConfig())
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            return torch.jit.script(eager)  # type: ignore[no-any-return]
    except Exception:  # noqa: BLE001 - any scripting failure just means eager mode
        return eager


def _make_planner(agent: AgentConfig) -> tuple[Planner, str]:
    if agent.planner == "rule":
        return _rule_planner(), "loopgap-rule"
    try:
        return load_torchscript_planner(agent.planner), f"torchscript:{Path(agent.planner).name}"
    except (RuntimeError, ValueError, OSError) as exc:
        raise SimError("planner", f"cannot load TorchScript planner {agent.planner}: {exc}") from exc


@dataclass(frozen=True)
class _Unit:
    route_id: int
    specs: tuple[EpisodeSpec, ...]
    seed: int
    sim: SimConfig
    agent: AgentConfig
    lidar: bool
    foxglove: bool


def _run_unit(unit: _Unit, on_done: Callable[[EpisodeOutcome], None] | None = None) -> list[EpisodeOutcome]:
    sim = unit.sim
    route = make_route(unit.route_id, sim.route_length_m, unit.seed)
    frames = int(np.ceil((sim.timeout_s_per_m * route.length_m + sim.timeout_offset_s) * sim.hz)) + 2
    traffic = make_traffic(route, unit.seed, frames, 1.0 / sim.hz, sim.traffic_density, sim.jaywalkers)
    planner, planner_name = _make_planner(unit.agent)
    return run_route_batch(route, traffic, unit.specs, seed=unit.seed, sim=sim, agent=unit.agent, planner=planner,
                           planner_name=planner_name, lidar=unit.lidar, foxglove=unit.foxglove,
                           on_episode_done=on_done)


def _worker_init() -> None:
    # Small tensors: threads only add overhead, and the processes already share the cores.
    torch.set_num_threads(1)


def simulate_study(
    out_dir: str | Path,
    *,
    models: int | str | Sequence[str] | None = None,
    routes: int | None = None,
    route_length_m: float | None = None,
    hz: float | None = None,
    seed: int | None = None,
    repetitions: int | None = None,
    jobs: int | None = None,
    lidar: bool = False,
    foxglove: bool = False,
    sim: SimConfig | None = None,
    agent: AgentConfig | None = None,
    progress: Callable[[EpisodeOutcome], None] | None = None,
) -> SimulationResult:
    """Simulate every model on every route and write the episode logs.

    Arguments left at ``None`` take their value from ``sim`` (default: :class:`SimConfig`, the Longest6-like
    study: 16 models x 36 routes x 1 km at 10 Hz).

    Args:
        out_dir: Output directory (created).
        models: A count (the first N of the 16 study models), names, or a comma-separated string.
        routes: Number of routes (ids 0..routes-1; town = ``id // 6 % 6``).
        route_length_m: Length of every route.
        hz: Frame rate.
        seed: Base seed.
        repetitions: Repetitions per (model, route).
        jobs: Worker processes (0: one per core; 1: in this process).
        lidar: Write synthetic point clouds.
        foxglove: Write Foxglove SceneUpdates.
        sim: Simulator settings.
        agent: Agent settings.
        progress: Called once per finished episode.

    Returns:
        The outcomes and written files.

    Raises:
        SimError: Unknown models, impossible sizes, or a planner that cannot be loaded.
    """
    base = sim or SimConfig()
    over: dict[str, object] = {k: v for k, v in (("routes", routes), ("route_length_m", route_length_m), ("hz", hz),
                              ("seed", seed), ("repetitions", repetitions), ("jobs", jobs)) if v is not None}
    cfg = dataclasses.replace(base, **over)  # type: ignore[arg-type]
    agent = agent or AgentConfig()
    names = resolve_models(models if models is not None else cfg.models, cfg.seed)
    if cfg.routes < 1:
        raise SimError("--routes", f"must be >= 1, got {cfg.routes}")
    if not cfg.route_length_m >= 50.0:
        raise SimError("--route-length", f"must be >= 50 m, got {cfg.route_length_m}")
    if not 1.0 <= cfg.hz <= 100.0:
        raise SimError("--hz", f"must be in [1, 100], got {cfg.hz}")
    if cfg.repetitions < 1:
        raise SimError("--repetitions", f"must be >= 1, got {cfg.repetitions}")
    _make_planner(agent)  # fail before any work starts
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    units = [_Unit(r, tuple(EpisodeSpec(m, rep, episode_path(out, m, r, rep)) for m in names
                            for rep in range(cfg.repetitions)), cfg.seed, cfg, agent, lidar, foxglove)
             for r in range(cfg.routes)]
    n_jobs = cfg.jobs if cfg.jobs > 0 else (os.cpu_count() or 1)
    n_jobs = min(n_jobs, len(units))
    t0 = time.perf_counter()
    outcomes: list[EpisodeOutcome] = []
    if n_jobs <= 1:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            for unit in units:
                outcomes.extend(_run_unit(unit, progress))
        finally:
            torch.set_num_threads(threads)
    else:
        # Not fork, though fork started faster: a library caller's parent may hold torch, polars or DuckDB
        # thread pools (see loopgap._procs). The forkserver imports the simulator once, for every worker.
        with process_pool(n_jobs, initializer=_worker_init, preload=["loopgap.sim.study"]) as pool:
            futures = [pool.submit(_run_unit, u) for u in units]
            for fut in cf.as_completed(futures):
                res = fut.result()
                outcomes.extend(res)
                if progress is not None:
                    for o in res:
                        progress(o)
    order = {m: i for i, m in enumerate(names)}
    outcomes.sort(key=lambda e: (order[e.model], e.route_id, e.repetition))
    return SimulationResult(
        out_dir=str(out), episodes=tuple(outcomes), models=names, wall_s=time.perf_counter() - t0,
        frames=sum(e.frames for e in outcomes),
        params={"models": len(names), "routes": cfg.routes, "route_length_m": cfg.route_length_m, "hz": cfg.hz,
                "seed": cfg.seed, "repetitions": cfg.repetitions, "jobs": n_jobs},
    )
