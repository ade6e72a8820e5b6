"""``loopgap simulate``: drive every detector profile through the synthetic routes and write episode logs."""

from __future__ import annotations

import click
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from loopgap.cli._common import JOBS, FiniteFloat, loaded_config, make_console

#: The bounds ``simulate_study`` enforces (``SimError``), checked here first so that a bad value is a usage
#: error naming its option (exit 2) before any worker starts; tests/test_cli_usage.py holds both to the same
#: values.
MIN_ROUTE_LENGTH_M = 50.0
MIN_HZ, MAX_HZ = 1.0, 100.0
MAX_MODEL_COUNT = 100_000


@click.command(name="simulate")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Output directory; logs go to OUT/<model>/route<NN>_rep<R>.mcap.")
@click.option("--models", default=None,
              help="A count (N <= 16: the first N study models; N > 16, up to 100000: N profiles sampled from "
                   "the prior with --seed, named prior-s<seed>-<i>, without the study models) or "
                   "comma-separated names (e.g. pointpillars@36h,pvrcnn@72h; also perfect, blind, ghosts, "
                   "prior-s<seed>-<i>). Default: all 16.")
@click.option("--routes", type=click.IntRange(min=1), default=None, help="Number of routes (default 36: 6 per town).")
@click.option("--route-length", "route_length_m", type=FiniteFloat(min=MIN_ROUTE_LENGTH_M), default=None,
              help=f"Route length in m, >= {MIN_ROUTE_LENGTH_M:g} (default 1000).")
@click.option("--hz", type=FiniteFloat(min=MIN_HZ, max=MAX_HZ), default=None,
              help=f"Frame rate, {MIN_HZ:g} to {MAX_HZ:g} (default 10).")
@click.option("--seed", type=click.IntRange(min=0), default=None, help="Base seed (default 0); same seed, same files.")
@click.option("--repetitions", type=click.IntRange(min=1), default=None,
              help="Repetitions per model and route (default 1).")
@click.option("--jobs", "-j", type=JOBS, default=None, help="Worker processes (default: sim.jobs; 0 = one per core).")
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
    from loopgap.sim import DEFAULT_MODELS, resolve_models, simulate_study, summary_table
    from loopgap.sim.summary import plural
    from loopgap.tabular import fit_width

    cfg = loaded_config(ctx).config
    base_seed = seed if seed is not None else cfg.sim.seed
    names = _resolve(models, base_seed) if models is not None else resolve_models(cfg.sim.models, base_seed)
    total = len(names) * (routes if routes is not None else cfg.sim.routes) * (
        repetitions if repetitions is not None else cfg.sim.repetitions)
    console = make_console()
    if models is not None and models.strip().isdigit() and len(names) > len(DEFAULT_MODELS):
        # A count above 16 is easily read as "the 16 study models and more"; say what it is before hours of work.
        console.print(f"{len(names)} detector profiles sampled from the prior with seed {base_seed} "
                      f"({names[0]} .. {names[-1]}); the study's own models are --models {len(DEFAULT_MODELS)}")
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


def _resolve(models: str, seed: int) -> tuple[str, ...]:
    """``--models`` as model names; a count out of range or an unknown name is a usage error naming it."""
    from loopgap.errors import SimError
    from loopgap.sim import resolve_models

    text = models.strip()
    # "-1" would otherwise be looked up as a model name ("unknown model '-1'").
    if text.lstrip("+-").isdigit() and not 1 <= int(text) <= MAX_MODEL_COUNT:
        raise click.BadParameter(f"a count must be in 1..{MAX_MODEL_COUNT}, got {int(text)}",
                                 param_hint="'--models'")
    try:
        return resolve_models(text, seed)
    except SimError as exc:
        raise click.BadParameter(exc.problem, param_hint="'--models'") from None
