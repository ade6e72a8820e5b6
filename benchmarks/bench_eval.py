"""Benchmark of ``loopgap eval`` at the devkit's standard thresholds against nuscenes-devkit and av2-api on the
same boxes.

Run: ``python benchmarks/bench_eval.py [--frames 10000] [--objects 25] [--devkit-frames 1000] [--av2-frames 2000]``

* ``loopgap.evaluate`` on Arrow tables (conversion included), the devkit's quantities only (``kitti=False``):
  mean AP over 0.5/1/2/4 m and TP errors at 2 m, for the whole range and every distance bin;
* the same with loopgap's rows (KITTI AP/AOS, ID variants, NDS variants at 1 m), for information;
* nuscenes-devkit ``accumulate`` at each of the four thresholds + ``calc_ap`` + ``calc_tp`` per class (what
  ``DetectionEval.evaluate`` runs), timed on the first ``--devkit-frames`` frames and scaled linearly (its cost
  is linear in the frames: the matching is per sample), whole range only;
* av2-api's ``av2.evaluation.detection.eval.evaluate`` at its standard 0.5/1/2/4 m centre-distance thresholds
  (AP, ATE/ASE/AOE at 2 m; it has no velocity error), whole range only, with one process: its own code run in
  this process (its pool of ``n_jobs`` spawned workers replaced by a plain ``starmap``, so no worker start-up or
  pickling is counted), timed on the first ``--av2-frames`` frames and scaled linearly (its ``accumulate`` is
  per sweep). ``evaluate(..., n_jobs=1)`` as shipped (one spawned worker) is timed on the same subset, for
  information. No map is available, so its region-of-interest filter is off; its range filter (3D centre
  distance) is set to the same 50 m, which every box here is within, and its cap of 100 detections per sweep
  and class does not bind (at most 27 here).

The values are checked to agree with the devkit on the timed subset. av2's AP is another definition (see
``av2_agreement``): its differences from loopgap's are printed, and its matching is checked to equal loopgap's
where the two matching rules cannot differ. Its TP errors are not compared: its ATE is 3D and its errors are
means over the true positives, the devkit's means over the recall curve. All sides in this process, best of
``--repeat``.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
import pandas as pd
import pyarrow as pa
from scipy.spatial import cKDTree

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


def to_av2(b: BoxSet, is_gt: bool) -> pd.DataFrame:
    """av2's cuboid columns: ego frame (x forward, y left, z up, as loopgap's tables), length along x, yaw as a
    unit quaternion (w, x, y, z) about z; one log, the frame index as the timestamp."""
    half = b.boxes[:, 6] / 2
    cols: dict[str, Any] = {"log_id": "bench", "timestamp_ns": b.frame_idx.astype(np.int64),
                            "category": np.asarray(_NAMES)[b.class_id]}
    for j, name in enumerate(("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m")):
        cols[name] = b.boxes[:, j]
    cols["qw"], cols["qx"], cols["qy"], cols["qz"] = np.cos(half), 0.0, 0.0, np.sin(half)
    if is_gt:
        cols["num_interior_pts"] = 1  # av2 drops annotations with no LiDAR point inside; these have no sweep
    else:
        cols["score"] = b.score
    return pd.DataFrame(cols)


def _av2() -> tuple[Any, Any]:
    try:
        import av2.evaluation.detection.eval as av2_eval
        from av2.evaluation.detection.utils import DetectionCfg
    except ImportError as e:
        sys.exit(f"bench_eval.py: av2 is not importable ({e}); `make install-dev` installs it (--no-deps)")
    return av2_eval, DetectionCfg


def av2_cfg() -> Any:
    _, DetectionCfg = _av2()
    # Its default thresholds are the devkit's 0.5/1/2/4 m and its TP threshold 2 m; checked, not assumed.
    cfg = DetectionCfg(categories=_NAMES, eval_only_roi_instances=False, max_range_m=50.0)
    assert cfg.affinity_thresholds_m == _THS and cfg.tp_threshold_m == 2.0, cfg
    return cfg


class _InProcess:
    """Stands in for ``multiprocessing`` in av2's ``evaluate``, which always starts a spawn pool (even for
    ``n_jobs=1``): its ``accumulate`` then runs over the sweeps in this process, its code unchanged."""

    def get_context(self, method: str) -> _InProcess:
        return self

    def Pool(self, processes: int) -> _InProcess:  # multiprocessing's name
        return self

    def __enter__(self) -> _InProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def starmap(self, fn: Any, args: Any) -> list[Any]:
        return list(itertools.starmap(fn, args))


def av2(dg: pd.DataFrame, dd: pd.DataFrame, cfg: Any, shipped: bool = False) -> tuple[Any, Any, Any, float]:
    """av2's ``evaluate`` with one job; returns its detections and annotations (with the matching's columns),
    its summary unrounded (``evaluate`` rounds to 3 decimals) and the seconds of ``evaluate``."""
    av2_eval, _ = _av2()
    t0 = time.perf_counter()
    if shipped:
        dts, gts, _ = av2_eval.evaluate(dd, dg, cfg, n_jobs=1)
    else:
        with mock.patch.object(av2_eval, "mp", _InProcess()):
            dts, gts, _ = av2_eval.evaluate(dd, dg, cfg, n_jobs=1)
    seconds = time.perf_counter() - t0
    return dts, gts, av2_eval.summarize_metrics(dts, gts, cfg), seconds


def devkit_ap_of_flags(tp: np.ndarray, n_gt: int) -> float:
    """The devkit's AP (``accumulate``'s precision at 101 recalls, ``calc_ap`` with min recall/precision 0.1) of
    true-positive flags in descending score order: scores another matching with the devkit's AP."""
    from nuscenes.eval.detection.algo import calc_ap
    from nuscenes.eval.detection.data_classes import DetectionMetricData

    ctp, cfp = np.cumsum(tp).astype(float), np.cumsum(~tp).astype(float)
    recall = np.linspace(0, 1, DetectionMetricData.nelem)
    precision = np.interp(recall, ctp / n_gt, ctp / (ctp + cfp), right=0)
    z = np.zeros_like(recall)
    md = DetectionMetricData(recall=recall, precision=precision, confidence=z, trans_err=z, vel_err=z,
                             scale_err=z, orient_err=z, attr_err=z)
    return float(calc_ap(md, 0.1, 0.1))


def _flags_ap(dts: pd.DataFrame, gts: pd.DataFrame) -> dict[str, float]:
    out = {}
    for c in _NAMES:
        d = dts[dts["category"] == c].sort_values("score", ascending=False, kind="stable")
        n_gt = int((gts["category"] == c).sum())
        for th in _THS:
            out[f"{c}/AP@{th}"] = devkit_ap_of_flags(d[th].to_numpy().astype(bool), n_gt)
    return out


def near_only(gt: BoxSet, det: BoxSet) -> BoxSet:
    """The detections where the two matching rules pick the same pairs: within 0.5 m (3D, so also BEV) of a
    ground truth of their frame and class, and 4 m (BEV, so also 3D) or more from every other one. av2 gives
    each ground truth to the best-scored detection whose nearest ground truth it is, and counts it if within
    the threshold; the devkit matches each detection, best score first, to its nearest free ground truth within
    the threshold. They differ for a detection far from its nearest ground truth (it takes that ground truth
    in av2, none in the devkit) and for one whose nearest ground truth is taken while another is within the
    threshold (a false positive in av2, a match in the devkit)."""

    def shifted(b: BoxSet, dims: int) -> np.ndarray:
        # Frames and classes 10 km apart along x: a box's nearest neighbours are of its own frame and class.
        return np.c_[b.boxes[:, 0] + (b.frame_idx * len(_NAMES) + b.class_id) * 1e4, b.boxes[:, 1:dims]]

    nearest, _ = cKDTree(shifted(gt, 3)).query(shifted(det, 3))
    bev, _ = cKDTree(shifted(gt, 2)).query(shifted(det, 2), k=2)
    return det.take((nearest < 0.5) & (bev[:, 1] >= max(_THS)))


def av2_agreement(gt: BoxSet, det: BoxSet, dts: pd.DataFrame, gts: pd.DataFrame, summary: pd.DataFrame,
                  cfg: Any) -> list[str]:
    """What av2 and loopgap share on the timed subset, as printable lines.

    * av2 evaluated every box, and its yaw read back from the quaternions is the boxes' yaw;
    * the mean AP over 0.5/1/2/4 m per class, each by its own definition: av2 counts a ground truth for the
      best-scored detection whose nearest ground truth (3D centre distance) it is, and averages the VOC-style
      envelope of the precision over 101 recalls in [0, 1]; the devkit matches greedily to the nearest free
      ground truth (BEV) and averages the raw precision over recalls above 0.1, less 0.1;
    * av2's own matching (its per-detection flags) scored with the devkit's AP, against loopgap's: the matching
      rule's part of the difference;
    * the same on the detections where the two matching rules coincide (``near_only``): equal to rounding.
    """
    _av2()
    from av2.geometry.geometry import mat_to_xyz, quat_to_mat

    if not (dts["is_evaluated"].all() and gts["is_evaluated"].all()):
        sys.exit("bench_eval.py: av2 left boxes out of the evaluation; its range or ROI filter is not off")
    yaw = mat_to_xyz(quat_to_mat(dts[["qw", "qx", "qy", "qz"]].to_numpy()))[:, 2]
    want = det.boxes[dts.index.to_numpy(), 6]  # av2 sorts the rows and keeps their index
    yaw_err = float(np.abs(np.angle(np.exp(1j * (yaw - want)))).max())
    mine = ours(to_table(gt, True), to_table(det, False))
    lines = [f"av2 evaluated all {len(gts)} ground truths and {len(dts)} detections; "
             f"yaw from its quaternions vs the boxes': {yaw_err:.1e} rad"]
    for c in _NAMES:
        m_ours = float(np.mean([mine[f"{c}/AP@{th}"] for th in _THS]))
        lines.append(f"{c}: mean AP 0.5/1/2/4 m, loopgap (= devkit) {m_ours:.4f}, av2 {summary.loc[c, 'AP']:.4f} "
                     f"(difference {m_ours - summary.loc[c, 'AP']:+.4f}: another AP and matching)")
    flags = _flags_ap(dts, gts)
    diff = [flags[k] - mine[k] for k in flags]
    lines.append(f"av2's matching scored with the devkit's AP vs loopgap, per class and threshold: "
                 f"{min(diff):+.4f} to {max(diff):+.4f} (av2's rule loses ground truths to far detections)")
    near = near_only(gt, det)
    n_dts, n_gts, _, _ = av2(to_av2(gt, True), to_av2(near, False), cfg)
    mine_near = ours(to_table(gt, True), to_table(near, False))
    flags_near = _flags_ap(n_dts, n_gts)
    worst = max(abs(flags_near[k] - mine_near[k]) for k in flags_near)
    lines.append(f"the same on the {len(near)} detections where the two rules coincide (``near_only``): "
                 f"max |difference| {worst:.1e}")
    return lines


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
    parser.add_argument("--av2-frames", type=int, default=2000, help="frames av2 is timed on")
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

    cfg = av2_cfg()
    sub2 = min(args.av2_frames, args.frames)
    g2, d2 = gt.take(gt.frame_idx < sub2), det.take(det.frame_idx < sub2)
    dg, dd = to_av2(g2, True), to_av2(d2, False)
    runs2 = [av2(dg, dd, cfg) for _ in range(max(1, min(args.repeat, 2)))]
    dts, gts, summary, _ = runs2[0]
    t_av2_sub = min(r[3] for r in runs2)
    t_av2 = t_av2_sub * args.frames / sub2
    t_shipped = av2(dg, dd, cfg, shipped=True)[3]
    agreement = av2_agreement(g2, d2, dts, gts, summary, cfg)

    def scaled(n: int, t: float) -> str:
        return "" if n == args.frames else f" (timed on {n} frames: {t:.2f} s, scaled x{args.frames / n:g})"

    print(f"loopgap eval, devkit quantities (0.5/1/2/4 m mean, TP @2 m, 4 slices): {t_eval:8.3f} s")
    print(f"loopgap eval with loopgap's rows (KITTI, ID, NDS variants)           : {t_full:8.3f} s")
    print(f"nuscenes-devkit accumulate x4 + calc_ap + calc_tp (whole range)       : {t_dev:8.3f} s"
          f"{scaled(sub, t_dev_sub)}")
    print(f"av2 evaluate, 0.5/1/2/4 m, one process, in this process (whole range) : {t_av2:8.3f} s"
          f"{scaled(sub2, t_av2_sub)}")
    print(f"av2 evaluate(n_jobs=1) as shipped (one spawned worker), {sub2} frames  : {t_shipped:8.3f} s (not scaled)")
    print(f"speed-up vs devkit                                                  : {t_dev / t_eval:8.1f} x")
    print(f"speed-up vs av2 (in this process)                                   : {t_av2 / t_eval:8.1f} x")
    print(f"max |loopgap - devkit| on the timed subset                          : {worst:.2e}")
    print(f"av2 vs loopgap on its timed subset ({sub2} frames):")
    for line in agreement:
        print(f"  {line}")


if __name__ == "__main__":
    main()
