"""Can the simulated world express what the study measures? (issue 10)

Simulates a 16 x 12 x 400 m study at three seeds, runs the whole pipeline on each (ingest, recompute) and
prints, per seed and pooled:

* the share of episodes with route completion below 100, and how often every leaderboard criterion fired
  (collisions by kind, red light, stop sign, outside route lanes, route deviation, blocked, timeout);
* the episode-level Pearson r between driving score and the collision count;
* across models: Spearman(AP, AOS), Spearman(ADE, FDE), and the share of variance of the first principal
  component of the standardised per-model matrix of AP, AOS, nuScenes AP, NDS, ATE, ASE, AOE, AVE, ID-AP,
  ID-NDS, ADE and FDE;
* the resulting Table 1 (|r| of each offline metric with DS and #collisions over the models, with the
  pipeline's bootstrap intervals). It is what comes out; nothing in the world is tuned towards it.

    python benchmarks/bench_study_fidelity.py [--seeds 0 1 2] [--models 16] [--routes 12] [--route-length 400]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
import polars as pl
from scipy import stats

from loopgap.config import AppConfig
from loopgap.ingest import ingest_paths
from loopgap.pipeline.runner import recompute
from loopgap.sim import simulate_study
from loopgap.sim.detector import get_profile
from loopgap.store import open_store

#: The per-model metrics whose first principal component is measured (issue 10's list).
PCA_METRICS = ("AP", "AOS", "nuScenes-AP", "NDS", "ATE", "ASE", "AOE", "AVE", "ID-AP", "ID-NDS", "ADE", "FDE")
CRITERIA = ("collisions_vehicle", "collisions_pedestrian", "collisions_static", "red_light", "stop_sign",
            "outside_route_lanes", "route_deviation", "blocked", "timeout")


def run_seed(tmp: Path, seed: int, args: argparse.Namespace) -> dict[str, object]:
    t0 = time.perf_counter()
    sim = simulate_study(tmp / f"logs{seed}", models=args.models, routes=args.routes, route_length_m=args.route_length,
                         seed=seed, jobs=0)
    t_sim = time.perf_counter() - t0
    store_dir = tmp / f"store{seed}"
    ingest_paths([tmp / f"logs{seed}"], store_dir, jobs=0)
    cfg = AppConfig()
    cfg = dataclasses.replace(cfg, store=dataclasses.replace(cfg.store, root=str(store_dir)))
    recompute(store_dir, cfg, jobs=0)
    store = open_store(store_dir)
    out = store.table("outcomes").collect()
    mm = (store.table("model_metrics").filter((pl.col("class") == "all") & (pl.col("distance_bin") == "all"))
          .collect())
    cor = (store.table("correlations").filter((pl.col("level") == "model") & (pl.col("method") == "pearson"))
           .collect())
    return {"seed": seed, "sim_s": t_sim, "frames": sim.frames, "outcomes": out, "model_metrics": mm,
            "correlations": cor}


def _wide(mm: pl.DataFrame) -> pl.DataFrame:
    agg = mm.filter(pl.col("aggregation") == "route_mean")
    return agg.pivot(on="metric", index="model", values="value", aggregate_function="first").sort("model")


def summarise(res: dict[str, object]) -> dict[str, float]:
    out = res["outcomes"]
    assert isinstance(out, pl.DataFrame)
    n = out.height
    rc_lost = float((out["route_completion"] < 100.0).mean())
    fired = {c: int(out[c].gt(0).sum()) for c in CRITERIA}
    r_ds_col = float(stats.pearsonr(out["driving_score"].to_numpy(), out["collisions"].to_numpy()).statistic)
    wide = _wide(res["model_metrics"])  # type: ignore[arg-type]
    sp_ap_aos = float(stats.spearmanr(wide["AP"], wide["AOS"]).statistic)
    sp_ade_fde = float(stats.spearmanr(wide["ADE"], wide["FDE"]).statistic)
    cols = [c for c in PCA_METRICS if c in wide.columns]
    missing = [c for c in PCA_METRICS if c not in wide.columns]
    if missing:
        raise SystemExit(f"model_metrics lacks {missing}; it has {wide.columns}")
    x = wide.select(cols).to_numpy().astype(float)
    x = (x - x.mean(axis=0)) / np.where(x.std(axis=0) > 0, x.std(axis=0), 1.0)
    ev = np.linalg.svd(x - x.mean(axis=0), compute_uv=False) ** 2
    pc1 = float(ev[0] / ev.sum())
    print(f"seed {res['seed']}: {n} episodes, {res['frames']} frames simulated in {res['sim_s']:.0f} s")
    print(f"  RC < 100 in {100 * rc_lost:.1f} % of episodes (target >= 15 %)")
    print("  episodes where each criterion fired: " + ", ".join(f"{c} {v}" for c, v in fired.items()))
    print(f"  episode-level r(DS, #collisions) = {r_ds_col:+.3f} (target |r| <= 0.85)")
    print(f"  across models: Spearman(AP, AOS) = {sp_ap_aos:.3f}, Spearman(ADE, FDE) = {sp_ade_fde:.3f} "
          f"(targets <= 0.97); PC1 of {len(cols)} metrics = {100 * pc1:.1f} % (target <= 65 %)")
    # Why metrics agree: the spread of each ratio across models against the spread of the metric itself.
    aos_ap = (wide["AOS"] / wide["AP"]).to_numpy()
    fde_ade = (wide["FDE"] / wide["ADE"]).to_numpy()
    ap, ade = wide["AP"], wide["ADE"]
    print(f"  across models: AP {ap.min():.3f}..{ap.max():.3f} with AOS/AP {aos_ap.min():.2f}..{aos_ap.max():.2f}; "
          f"ADE {ade.min():.2f}..{ade.max():.2f} m with FDE/ADE {fde_ade.min():.2f}..{fde_ade.max():.2f}")
    lat = np.array([get_profile(m).latency_frames for m in wide["model"]], dtype=float)
    if np.ptp(lat) > 0:
        print(f"  Spearman(AP, detector latency) = {stats.spearmanr(wide['AP'], lat).statistic:+.3f} "
              "(latency reaches only the planner: the logged boxes are their sensor frame's)")
    cor = res["correlations"]
    assert isinstance(cor, pl.DataFrame)
    t1 = (cor.filter(pl.col("outcome").is_in(["DS", "collisions"]) & pl.col("metric").is_in(
        ["NDS", "AP", "ADE", "AOS", "FDE", "ID-AP", "ID-NDS"]))
          .select("metric", "outcome", "abs_r", "ci_low", "ci_high").sort("metric", "outcome"))
    for row in t1.iter_rows(named=True):
        if row["abs_r"] is None or row["ci_low"] is None:
            print(f"    |r|({row['metric']:>6}, {row['outcome']:<10}) undefined")
            continue
        print(f"    |r|({row['metric']:>6}, {row['outcome']:<10}) = {row['abs_r']:.3f}  "
              f"r CI [{row['ci_low']:+.2f}, {row['ci_high']:+.2f}]")
    return {"rc_lost": rc_lost, "r_ds_col": r_ds_col, "sp_ap_aos": sp_ap_aos, "sp_ade_fde": sp_ade_fde, "pc1": pc1,
            **{f"fired_{c}": float(v) for c, v in fired.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--models", type=int, default=16)
    ap.add_argument("--routes", type=int, default=12)
    ap.add_argument("--route-length", type=float, default=400.0)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            rows.append(summarise(run_seed(Path(tmp), seed, args)))
    print(f"over {len(rows)} seeds:")
    for key in ("rc_lost", "r_ds_col", "sp_ap_aos", "sp_ade_fde", "pc1"):
        vals = [r[key] for r in rows]
        print(f"  {key}: " + ", ".join(f"{v:.3f}" for v in vals))
    never = [c for c in CRITERIA if sum(r[f"fired_{c}"] for r in rows) == 0]
    print("  every criterion fired at least once" if not never else f"  never fired: {', '.join(never)}")


if __name__ == "__main__":
    main()
