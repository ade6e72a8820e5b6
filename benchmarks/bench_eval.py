"""Benchmark of ``loopgap eval`` at the devkit's standard thresholds against nuscenes-devkit on the same boxes.

Run: ``python benchmarks/bench_eval.py [--frames 10000] [--objects 25] [--devkit-frames 1000]``

* ``loopgap.evaluate`` on Arrow tables (conversion included), the devkit's quantities only (``kitti=False``):
  mean AP over 0.5/1/2/4 m and TP errors at 2 m, for the whole range and every distance bin;
* the same with loopgap's rows (KITTI AP/AOS, ID variants, NDS variants at 1 m), for information;
* nuscenes-devkit ``accumulate`` at each of the four thresholds + ``calc_ap`` + ``calc_tp`` per class (what
  ``DetectionEval.evaluate`` runs), timed on the first ``--devkit-frames`` frames and scaled linearly (its cost
  is linear in the frames: the matching is per sample), whole range only.

The values are checked to agree with the devkit on the timed subset. Both sides in this process, best of
``--repeat``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_metrics import _NAMES, make_episode  # noqa: E402
from loopgap.pipeline.eval import TP_METRICS, evaluate  # noqa: E402
from loopgap.pipeline.metrics import BoxSet  # noqa: E402

_THS = (0.5, 1.0, 2.0, 4.0)


def to_table(b: BoxSet, is_gt: bool) -> pa.Table:
    cols = {"frame_idx": b.frame_idx, "class": np.asarray(_NAMES)[b.class_id]}
    for j, name in enumerate(("x_m", "y_m", "z_m", "length_m", "width_m", "height_m", "yaw_rad")):
        cols[name] = b.boxes[:, j]
    cols["vx_mps"], cols["vy_mps"] = b.velocity_mps[:, 0], b.velocity_mps[:, 1]
    if not is_gt:
        cols["score"] = b.score
    return pa.table(cols)


def devkit(gt: BoxSet, det: BoxSet) -> tuple[dict[str, float], float]:
    """accumulate x 4 thresholds + calc_ap + calc_tp per class; returns values and seconds."""
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.common.utils import center_distance
    from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp
    from nuscenes.eval.detection.data_classes import DetectionBox

    frames = np.unique(np.r_[gt.frame_idx, det.frame_idx])

    def to_eval(b: BoxSet, is_gt: bool) -> EvalBoxes:
        eb = EvalBoxes()
        half = b.boxes[:, 6] / 2
        for f in frames:
            items = []
            for i in np.flatnonzero(b.frame_idx == f):
                x, y, z, length, width, height, _ = b.boxes[i]
                items.append(DetectionBox(
                    sample_token=str(f), translation=(x, y, z), size=(width, length, height),
                    rotation=(float(np.cos(half[i])), 0.0, 0.0, float(np.sin(half[i]))),
                    velocity=tuple(b.velocity_mps[i]), detection_name=_NAMES[int(b.class_id[i])],
                    detection_score=-1.0 if is_gt else float(b.score[i])))
            eb.add_boxes(str(f), items)
        return eb

    egt, edet = to_eval(gt, True), to_eval(det, False)
    out: dict[str, float] = {}
    t0 = time.perf_counter()
    for name in _NAMES:
        mds = {th: accumulate(egt, edet, name, center_distance, th) for th in _THS}
        for th in _THS:
            out[f"{name}/AP@{th}"] = calc_ap(mds[th], 0.1, 0.1)
        for m in TP_METRICS:
            out[f"{name}/{m}"] = calc_tp(mds[2.0], 0.1, m)
    return out, time.perf_counter() - t0


def ours(gt: pa.Table, det: pa.Table, kitti: bool = False) -> dict[str, float]:
    res = evaluate(gt, det, classes=list(_NAMES), max_range_m=50.0, kitti=kitti)
    s = res.summary
    out = {f"{c}/AP@{th}": s["label_aps"][c][th] for c in _NAMES for th in _THS}
    out.update({f"{c}/{m}": s["label_tp_errors"][c][m] for c in _NAMES for m in TP_METRICS})
    return out


def _best(fn, repeat: int) -> float:  # type: ignore[no-untyped-def]
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10_000)
    parser.add_argument("--objects", type=int, default=25)
    parser.add_argument("--devkit-frames", type=int, default=1000, help="frames the devkit is timed on")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    gt, det = make_episode(args.frames, args.objects)
    print(f"episode: {args.frames} frames x {args.objects} objects: {len(gt)} ground truths, {len(det)} detections")
    tg, td = to_table(gt, True), to_table(det, False)
    t_eval = _best(lambda: ours(tg, td), args.repeat)
    t_full = _best(lambda: ours(tg, td, kitti=True), 1)

    sub = min(args.devkit_frames, args.frames)
    # The devkit gets its loader's range filter (ego distance < 50 m) up front, so both sides see the same boxes.
    g_sub = gt.take((gt.frame_idx < sub) & (gt.dist_m < 50.0))
    d_sub = det.take((det.frame_idx < sub) & (det.dist_m < 50.0))
    runs = [devkit(g_sub, d_sub) for _ in range(max(1, min(args.repeat, 2)))]
    ref, t_dev_sub = runs[0][0], min(t for _, t in runs)
    mine = ours(to_table(g_sub, True), to_table(d_sub, False))
    worst = max(abs(ref[k] - mine[k]) for k in ref)
    t_dev = t_dev_sub * args.frames / sub
    scaled = "" if sub == args.frames else f" (timed on {sub} frames: {t_dev_sub:.2f} s, scaled x{args.frames / sub:g})"
    print(f"loopgap eval, devkit quantities (0.5/1/2/4 m mean, TP @2 m, 4 slices): {t_eval:8.3f} s")
    print(f"loopgap eval with loopgap's rows (KITTI, ID, NDS variants)           : {t_full:8.3f} s")
    print(f"nuscenes-devkit accumulate x4 + calc_ap + calc_tp (whole range)       : {t_dev:8.3f} s{scaled}")
    print(f"speed-up vs devkit                                                  : {t_dev / t_eval:8.1f} x")
    print(f"max |loopgap - devkit| on the timed subset                          : {worst:.2e}")


if __name__ == "__main__":
    main()
