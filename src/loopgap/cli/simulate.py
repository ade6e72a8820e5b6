"""``loopgap simulate``: drive every detector profile through the synthetic routes and write episode logs."""

from __future__ import annotations

import click
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from loopgap.cli._common import loaded_config, make_console


@click.command(name="simulate")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output directory; logs go to OUT/<model>/route<NN>_rep<R>.mcap.")
@click.option("--models", default=None,
              help="A count (N <= 16: the first N study models; N > 16: N profiles sampled from the prior "
                   "with --seed, named prior-s<seed>-<i>) or comma-separated names (e.g. "
                   "pointpillars@36h,pvrcnn@72h; also perfect, blind, ghosts). Default: all 16.")
@click.option("--routes", type=int, default=None, help="Number of routes (default 36: 6 per town).")
@click.option("--route-length", "route_length_m", type=float, default=None, help="Route length in m (default 1000).")
@click.option("--hz", type=float, default=None, help="Frame rate (default 10).")
@click.option("--seed", type=int, default=None, help="Base seed (default 0); same seed, same files.")
@click.option("--repetitions", type=int, default=None, help="Repetitions per model and route (default 1).")
@click.option("--jobs", type=int, default=None, help="Worker processes (default: one per core).")
@click.option("--lidar", is_flag=True, help="Also write a synthetic point cloud per frame (/lidar/points).")
@click.option("--foxglove", is_flag=True, help="Also write a foxglove.SceneUpdate per frame (/foxglove/scene).")
@click.pass_context
def command(ctx: click.Context, out_dir: str, models: str | None, routes: int | None, route_length_m: float | None,
            hz: float | None, seed: int | None, repetitions: int | None, jobs: int | None, lidar: bool,
            foxglove: bool) -> None:
    """Simulate a closed-loop study: every detector profile on every route.

    Each frame the world's ground truth goes through the detector profile, the score threshold (0.3)
    and NMS (0.2), the Hungarian tracker (4-frame rule), the planner and PlanT's PID; the planner also
    runs on ground truth (logged only). Outcomes follow the CARLA leaderboard 1.0 rules. Unset options
    come from the [sim] section of loopgap.toml.

    \b
    Example:
      loopgap simulate --out runs/                         # the default 16 x 36 x 1 km study
      loopgap simulate --out runs/ --models 4 --routes 6 --route-length 300
      loopgap simulate --out runs/ --models 64 --routes 12 --seed 3    # 64 profiles from the prior
      loopgap simulate --out runs/ --models perfect,blind --routes 2 --foxglove
    """
    # Imported here, not at module level: `loopgap --help` should not pay for torch.
    from loopgap.sim import resolve_models, simulate_study, summary_table
    from loopgap.sim.summary import plural
    from loopgap.tabular import fit_width

    cfg = loaded_config(ctx).config
    names = resolve_models(models if models is not None else cfg.sim.models,
                           seed if seed is not None else cfg.sim.seed)
    total = len(names) * (routes if routes is not None else cfg.sim.routes) * (
        repetitions if repetitions is not None else cfg.sim.repetitions)
    console = make_console()
    with Progress(TextColumn("simulating"), BarColumn(), MofNCompleteColumn(), TextColumn("episodes"),
                  TimeElapsedColumn(), console=console, transient=True) as bar:
        task = bar.add_task("simulate", total=total)
        result = simulate_study(out_dir, models=names, routes=routes, route_length_m=route_length_m, hz=hz,
                                seed=seed, repetitions=repetitions, jobs=jobs, lidar=lidar, foxglove=foxglove,
                                sim=cfg.sim, agent=cfg.agent, progress=lambda _o: bar.advance(task))
    view = summary_table(result)
    fit_width(console, view)
    console.print(view)
    console.print(f"{plural(len(result.files), 'log')} written under {result.out_dir}")
