"""``loopgap eval``: detections against ground truth without the closed loop
(:func:`loopgap.pipeline.eval.evaluate`)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from loopgap.cli._common import loaded_config, make_console
from loopgap.tabular import Column, TableSpec, fit_width, plain, to_rich

#: Short labels of the devkit's TP errors (its TP_METRICS order: trans, scale, orient, vel, attr).
_TP_LABELS = {"trans_err": "ATE", "scale_err": "ASE", "orient_err": "AOE", "vel_err": "AVE", "attr_err": "AAE"}


def _floats(text: str, option: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise click.BadParameter(f"{text!r} is not a comma-separated list of numbers", param_hint=option) from None
    if not values or any(not (v > 0 and math.isfinite(v)) for v in values):
        raise click.BadParameter(f"{text!r}: every threshold must be a positive number", param_hint=option)
    return values


def _range(text: str | None) -> float | str | dict[str, float] | None:
    """``--range``: a preset name, a number of metres, or ``class=metres,...``."""
    if text is None:
        return None
    try:
        if "=" in text:
            pairs = [p.split("=", 1) for p in text.split(",") if p.strip()]
            return {k.strip(): float(v) for k, v in pairs}
        return float(text)
    except ValueError:
        if "=" in text:
            raise click.BadParameter(f"{text!r} is not class=metres,...", param_hint="--range") from None
        return text  # a preset name; an unknown one is reported by the configuration check


if TYPE_CHECKING:  # the command imports the engine when it runs: `loopgap --help` should not pay for it
    from loopgap.pipeline.eval import EvalResult


def class_spec(res: EvalResult) -> TableSpec:
    """One row per class: the devkit's AP per threshold, its mean and TP errors, and loopgap's KITTI AP/AOS."""
    from loopgap.pipeline.eval import TP_METRICS

    s = res.summary
    ths = [str(t) for t in s["cfg"]["dist_ths"]]
    kitti = {(r["class"], r["metric"]): r["value"] for r in res.rows
             if r["group"] == "all" and r["distance_bin"] == "all"}
    rows = []
    for cname, aps in s["label_aps"].items():
        row: dict[str, Any] = {"class": cname}
        row.update({f"ap_{t}": aps[float(t)] for t in ths})
        row["mean_ap"] = s["mean_dist_aps"][cname]
        row.update({m: s["label_tp_errors"][cname][m] for m in TP_METRICS})
        row["kitti_ap"], row["aos"] = kitti.get((cname, "AP")), kitti.get((cname, "AOS"))
        rows.append(row)
    mean = {"class": "mean", **{f"ap_{t}": sum(r[f"ap_{t}"] for r in rows) / len(rows) for t in ths},
            "mean_ap": s["mean_ap"], **s["tp_errors"], "kitti_ap": kitti.get(("all", "AP")),
            "aos": kitti.get(("all", "AOS"))}
    rows.append(mean)
    cols = [Column("class", ("class",), align="left")]
    cols += [Column(f"AP@{float(t):g}m", (f"ap_{t}",), plain) for t in ths]
    cols += [Column("mean AP", ("mean_ap",), plain)]
    cols += [Column(f"{_TP_LABELS[m]}@{s['cfg']['dist_th_tp']:g}m", (m,), plain) for m in TP_METRICS]
    if res.rows:
        cols += [Column("KITTI AP", ("kitti_ap",), plain), Column("AOS", ("aos",), plain)]
    return TableSpec(name="eval_classes", title="per class, whole range (nuScenes devkit quantities; KITTI AP R40 "
                     "and AOS at 3D IoU)", caption="", columns=tuple(cols), rows=tuple(rows))


def slice_spec(res: EvalResult) -> TableSpec:
    """One row per (group, distance bin): mAP and NDS as the devkit computes them."""
    rows = []
    for grp, bins in res.summary["loopgap"]["devkit"].items():
        for label, f in bins.items():
            rows.append({"group": grp, "distance_bin": label, "mean_ap": f["mean_ap"], "nd_score": f["nd_score"]})
    cols = (Column("group", ("group",), align="left"), Column("distance bin", ("distance_bin",), align="left"),
            Column("mAP", ("mean_ap",), plain), Column("NDS", ("nd_score",), plain))
    return TableSpec(name="eval_slices", title="per frame group and distance bin (devkit mAP and NDS)", caption="",
                     columns=cols, rows=tuple(rows))


@click.command(name="eval")
@click.option("--gt", "ground_truth", required=True, type=click.Path(exists=True),
              help="Ground truth: nuScenes results-layout JSON, or Parquet/Arrow table (one row per box).")
@click.option("--det", "detections", required=True, type=click.Path(exists=True),
              help="Detections, in the same layout as --gt.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=".", show_default=True,
              help="Folder that receives metrics_summary.json.")
@click.option("--classes", default=None,
              help="Comma-separated classes (default: the 10 nuScenes classes for JSON, [metrics] classes otherwise).")
@click.option("--range", "range_", default=None,
              help="Evaluation range: devkit, kitti, study, metres, or class=metres,... (default: devkit for JSON, "
                   "[metrics] max_range_m otherwise).")
@click.option("--thresholds", default="0.5,1,2,4", show_default=True,
              help="Centre-distance thresholds of the mean AP (m).")
@click.option("--tp-threshold", type=float, default=2.0, show_default=True, help="Threshold of the TP errors (m).")
@click.option("--group-by", default=None, help="Column (tables) or box key (JSON) naming each frame's group.")
@click.option("--ego-frame", is_flag=True, help="JSON: translations are ego-relative (no ego_translation needed).")
@click.option("--no-kitti", is_flag=True, help="Only the devkit's quantities (skip loopgap's KITTI/ID/NDS rows).")
@click.pass_context
def command(ctx: click.Context, ground_truth: str, detections: str, out_dir: str, classes: str | None,
            range_: str | None, thresholds: str, tp_threshold: float, group_by: str | None, ego_frame: bool,
            no_kitti: bool) -> None:
    """Evaluate detections against ground truth, offline: nuscenes-devkit's metrics_summary.json (mAP over
    0.5/1/2/4 m, TP errors at 2 m, NDS) plus loopgap's metrics (KITTI AP/AOS, ID variants), per class,
    distance bin and frame group. docs/eval.md lists the input columns and where it equals the devkit.

    \b
    Example:
      loopgap eval --gt gt.json --det results_nusc.json --out eval/
      loopgap eval --gt gt.parquet --det det.parquet --classes car,pedestrian --range devkit
      loopgap eval --gt gt.json --det results.json --group-by scene_token --thresholds 1 --tp-threshold 1
    """
    from loopgap.pipeline.eval import evaluate

    ths = _floats(thresholds, "--thresholds")
    if tp_threshold not in ths:
        raise click.BadParameter(f"{tp_threshold:g} is not one of --thresholds ({thresholds})",
                                 param_hint="--tp-threshold")
    cls = [c.strip() for c in classes.split(",") if c.strip()] if classes is not None else None
    res = evaluate(ground_truth, detections, classes=cls, max_range_m=_range(range_), dist_ths=ths,
                   dist_th_tp=tp_threshold, group_by=group_by, ego_frame=ego_frame, kitti=not no_kitti,
                   config=loaded_config(ctx).config.metrics)
    path = res.write(Path(out_dir))
    console = make_console()
    views = [to_rich(class_spec(res)), to_rich(slice_spec(res))]
    fit_width(console, *views)
    for view in views:
        console.print(view)
    s = res.summary
    inp = s["loopgap"]["input"]
    console.print(f"mAP {plain(s['mean_ap'])}  NDS {plain(s['nd_score'])}  ({inp['frames']} frames, "
                  f"{inp['ground_truth_boxes']} ground truths, {inp['detection_boxes']} detections evaluated)")
    console.print(f"wrote {path}")
