"""Benchmark of the metric kernels against nuscenes-devkit on the same boxes.

Run: ``python benchmarks/bench_metrics.py [--frames 10000] [--objects 25] [--devkit-frames 1000]``

Prints, for one synthetic episode of ``--frames`` frames with ``--objects`` ground-truth objects per frame
(80 % cars, 20 % pedestrians, detections = 85 % of them with 0.3 m noise plus 3 false positives per frame,
in frame order):

* the nuScenes family (AP, ATE, ASE, AOE, AVE at 1 m, NDS) with loopgap, whole range only;
* the same with nuscenes-devkit ``accumulate`` + ``calc_ap`` + ``calc_tp`` per class, timed on the first
  ``--devkit-frames`` frames and scaled linearly to ``--frames`` when fewer (its cost is linear in the frames:
  the loop over predictions scans one sample's ground truth each);
* the KITTI family (AP R40 and AOS, 3D IoU), whole range only, and the same with BEV AP/AOS beside it (one
  BEV intersection per pair serves both IoUs; a second matching);
* everything ``evaluate_episode`` computes (both families, ID variants, ablations, the 3 distance bins);
* ``summarize`` alone on that episode's matches: every metric from the matching's sufficient statistics
  (where the variants that need no matching of their own, AP-R11, AOS-R11 and the second NDS weighting, cost;
  the BEV AP/AOS add one more kitti_ap per group);
* where ``evaluate_episode``'s time goes, per 10,000 frames: the candidate pairs of each protocol (centre
  distance; near pairs, their bound and the one BEV intersection that gives the 3D and the BEV IoU), each
  protocol's greedy matching on the whole range, what the 3 distance bins and the assembly of the columns add,
  and the summary's KITTI curves, nuScenes curves and the rest (NDS variants, class means, rows);
* the ``matches`` rows of the match stage (``matches_table``) and their read-back (``matches_from_table``), the
  Arrow side of ``loopgap recompute``'s per-episode work.

The two families are checked to agree with the devkit on the timed subset. Single-threaded: set
``OMP_NUM_THREADS=1`` etc. for a one-core figure (the kernels are NumPy without threads anyway).
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import numpy as np
import pyarrow as pa

from loopgap.config import MetricsConfig
from loopgap.pipeline.metrics import BoxSet, evaluate_episode, match_episode, summarize
from loopgap.pipeline.metrics import summary as summary_module
from loopgap.pipeline.metrics._greedy import frame_class_keys
from loopgap.pipeline.metrics._kitti_matching import _kitti_candidates_3d_bev, _kitti_match, _kitti_resolve
from loopgap.pipeline.metrics._nusc_matching import _nusc_candidates, _nusc_errors, _nusc_match, _nusc_resolve
from loopgap.pipeline.metrics.kitti import kitti_ap
from loopgap.pipeline.metrics.matching import _canonical, id_weight
from loopgap.pipeline.metrics.nuscenes import nusc_ap_and_errors
from loopgap.pipeline.metrics.summary import nds_score

_SIZES = np.array([[4.5, 1.9, 1.6], [0.6, 0.6, 1.8]])
_NAMES = ("car", "pedestrian")


def make_episode(frames: int, objects: int, seed: int = 0) -> tuple[BoxSet, BoxSet]:
    """One synthetic episode: ground truth and noisy detections with false positives (all within 50 m)."""
    rng = np.random.default_rng(seed)
    n = frames * objects
    frame = np.repeat(np.arange(frames), objects)
    cls = (rng.random(n) < 0.2).astype(np.int64)
    size = _SIZES[cls] * rng.uniform(0.85, 1.15, (n, 3))
    xy = rng.uniform(-35, 35, (n, 2))
    boxes = np.c_[xy, rng.uniform(-0.3, 0.3, n), size, rng.uniform(-np.pi, np.pi, n)]
    vel = rng.normal(0, 3, (n, 2))
    gt = BoxSet.create(frame, cls, boxes, vel)
    keep = rng.random(n) < 0.85
    k = int(keep.sum())
    det_boxes = boxes[keep].copy()
    det_boxes[:, :2] += rng.normal(0, 0.3, (k, 2))
    det_boxes[:, 2] += rng.normal(0, 0.1, k)
    det_boxes[:, 3:6] *= rng.uniform(0.9, 1.1, (k, 3))
    det_boxes[:, 6] += rng.normal(0, 0.1, k)
    n_fp = 3 * frames
    fp_cls = (rng.random(n_fp) < 0.2).astype(np.int64)
    fp_boxes = np.c_[rng.uniform(-35, 35, (n_fp, 2)), np.zeros(n_fp), _SIZES[fp_cls], rng.uniform(-3, 3, n_fp)]
    det = BoxSet.create(
        np.r_[frame[keep], np.repeat(np.arange(frames), 3)],
        np.r_[cls[keep], fp_cls],
        np.r_[det_boxes, fp_boxes],
        np.r_[vel[keep] + rng.normal(0, 0.5, (k, 2)), rng.normal(0, 3, (n_fp, 2))],
        rng.random(k + n_fp),
    )
    # Detections arrive frame by frame (as the store holds them): false positives inside their frame.
    return gt, det.take(np.argsort(det.frame_idx, kind="stable"))


def _range_m(cfg: MetricsConfig) -> float:
    """The one range of every class (the benchmark's configuration has one)."""
    return max(cfg.class_ranges_m)


def _keys(gt: BoxSet, det: BoxSet) -> tuple[np.ndarray, np.ndarray]:
    return frame_class_keys(gt.frame_idx, gt.class_id, det.frame_idx, det.class_id, len(_NAMES))


def nuscenes_family(gt: BoxSet, det: BoxSet, cfg: MetricsConfig) -> dict[str, float]:
    """The nuScenes family over the whole range (range filter included), per class and NDS."""
    g = _canonical(gt, gt.dist_m < _range_m(cfg))
    d = _canonical(det, det.dist_m < _range_m(cfg))
    matched = _nusc_match(g, d, *_keys(g, d), cfg)
    errors = _nusc_errors(g, d, matched)
    out = {}
    err = np.stack([errors[k] for k in ("trans_err_m", "scale_err", "orient_err_rad", "vel_err_mps")])
    for c, name in enumerate(cfg.classes):
        sel = d.class_id == c
        r = nusc_ap_and_errors(d.score[sel], matched[sel] >= 0, err[:, sel], float((g.class_id == c).sum()))
        out[f"{name}/AP"] = r.ap
        out.update({f"{name}/{k}": v for k, v in r.errors.items()})
        out[f"{name}/NDS"] = nds_score(r.ap, r.errors, cfg.nds_tp_metrics, cfg)
    return out


def kitti_family(gt: BoxSet, det: BoxSet, cfg: MetricsConfig) -> dict[str, float]:
    """KITTI AP R40 and AOS over the whole range, per class."""
    g = _canonical(gt, gt.dist_m < _range_m(cfg))
    d = _canonical(det, det.dist_m < _range_m(cfg))
    k = _kitti_match(g, d, *_keys(g, d), id_weight(g.dist_m, cfg), id_weight(d.dist_m, cfg), cfg)
    out = {}
    for c, name in enumerate(cfg.classes):
        sel = d.class_id == c
        r = kitti_ap(
            d.score[sel], np.asarray(k["kitti_d_tp"])[sel], np.asarray(k["kitti_d_fp"])[sel],
            np.asarray(k["kitti_d_sim"])[sel], np.asarray(k["kitti_pass1_tp"])[sel], float((g.class_id == c).sum()),
        )  # fmt: skip
        out[f"{name}/AP"], out[f"{name}/AOS"] = r.ap, r.aos
    return out


def kitti_3d_bev_family(gt: BoxSet, det: BoxSet, cfg: MetricsConfig) -> dict[str, float]:
    """KITTI AP R40 and AOS over the whole range, per class, with the 3D and with the BEV IoU."""
    g = _canonical(gt, gt.dist_m < _range_m(cfg))
    d = _canonical(det, det.dist_m < _range_m(cfg))
    wg, wd = id_weight(g.dist_m, cfg), id_weight(d.dist_m, cfg)
    pairs_3d, pairs_bev = _kitti_candidates_3d_bev(g, d, *_keys(g, d), cfg)
    out = {}
    for tag, pairs in (("3D", pairs_3d), ("BEV", pairs_bev)):
        k = _kitti_resolve(g, d, *pairs, wg, wd)
        for c, name in enumerate(cfg.classes):
            sel = d.class_id == c
            r = kitti_ap(
                d.score[sel], np.asarray(k["kitti_d_tp"])[sel], np.asarray(k["kitti_d_fp"])[sel],
                np.asarray(k["kitti_d_sim"])[sel], np.asarray(k["kitti_pass1_tp"])[sel],
                float((g.class_id == c).sum()),
            )  # fmt: skip
            out[f"{name}/AP-{tag}"], out[f"{name}/AOS-{tag}"] = r.ap, r.aos
    return out


def devkit_family(gt: BoxSet, det: BoxSet) -> tuple[dict[str, float], float]:
    """nuscenes-devkit accumulate + calc_ap + calc_tp per class at 1 m; returns values and seconds."""
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.common.utils import center_distance
    from nuscenes.eval.detection.algo import accumulate, calc_ap, calc_tp
    from nuscenes.eval.detection.data_classes import DetectionBox

    def to_eval(b: BoxSet, is_gt: bool) -> EvalBoxes:
        eb = EvalBoxes()
        order = np.argsort(b.frame_idx, kind="stable")
        frames = np.unique(np.r_[gt.frame_idx, det.frame_idx])
        starts = np.searchsorted(b.frame_idx[order], frames, side="left")
        ends = np.searchsorted(b.frame_idx[order], frames, side="right")
        half = b.boxes[:, 6] / 2
        for f, s, e in zip(frames, starts, ends, strict=True):
            items = []
            for i in order[s:e]:
                x, y, z, length, width, height, _ = b.boxes[i]
                items.append(
                    DetectionBox(
                        sample_token=str(f), translation=(x, y, z), size=(width, length, height),
                        rotation=(float(np.cos(half[i])), 0.0, 0.0, float(np.sin(half[i]))),
                        velocity=tuple(b.velocity_mps[i]), detection_name=_NAMES[int(b.class_id[i])],
                        detection_score=-1.0 if is_gt else float(b.score[i]),
                    )
                )  # fmt: skip
            eb.add_boxes(str(f), items)
        return eb

    egt, edet = to_eval(gt, True), to_eval(det, False)
    out = {}
    t0 = time.perf_counter()
    for name in _NAMES:
        md = accumulate(egt, edet, name, center_distance, 1.0)
        out[f"{name}/AP"] = calc_ap(md, 0.1, 0.1)
        for ours, theirs in (("ATE", "trans_err"), ("ASE", "scale_err"), ("AOE", "orient_err"), ("AVE", "vel_err")):
            out[f"{name}/{ours}"] = calc_tp(md, 0.1, theirs)
    return out, time.perf_counter() - t0


def breakdown(gt: BoxSet, det: BoxSet, cfg: MetricsConfig, repeat: int) -> list[tuple[str, float]]:
    """Seconds of each part of ``evaluate_episode`` on one episode (best of ``repeat``)."""
    g = _canonical(gt, gt.dist_m < _range_m(cfg))
    d = _canonical(det, det.dist_m < _range_m(cfg))
    keys = _keys(g, d)
    wg, wd = id_weight(g.dist_m, cfg), id_weight(d.dist_m, cfg)
    t_nc, _ = _best(lambda: _nusc_candidates(g, d, *keys, cfg), repeat)
    nusc = _nusc_candidates(g, d, *keys, cfg)
    t_kc, _ = _best(lambda: _kitti_candidates_3d_bev(g, d, *keys, cfg), repeat)
    k3, kb = _kitti_candidates_3d_bev(g, d, *keys, cfg)
    t_nr, _ = _best(lambda: _nusc_errors(g, d, _nusc_resolve(len(g), d.score, *nusc)), repeat)
    t_k3, _ = _best(lambda: _kitti_resolve(g, d, *k3, wg, wd), repeat)
    t_kb, _ = _best(lambda: _kitti_resolve(g, d, *kb, wg, wd, prefix="kitti_bev_"), repeat)
    t_match, matches = _best(lambda: match_episode(gt, det, cfg=cfg), repeat)
    # The summary's kernels, timed inside one summarize call.
    spent = {"kitti": 0.0, "nusc": 0.0}
    originals = {"kitti": summary_module.kitti_ap, "nusc": summary_module.nusc_ap_and_errors}

    def timed(name: str):  # type: ignore[no-untyped-def]
        def call(*args, **kwargs):  # type: ignore[no-untyped-def]
            t0 = time.perf_counter()
            out = originals[name](*args, **kwargs)
            spent[name] += time.perf_counter() - t0
            return out
        return call

    t_sum = float("inf")
    for _ in range(repeat):
        spent.update(kitti=0.0, nusc=0.0)
        summary_module.kitti_ap, summary_module.nusc_ap_and_errors = timed("kitti"), timed("nusc")  # type: ignore[assignment]
        try:
            t0 = time.perf_counter()
            summarize(matches, cfg=cfg)  # type: ignore[arg-type]
            t = time.perf_counter() - t0
        finally:
            summary_module.kitti_ap, summary_module.nusc_ap_and_errors = originals["kitti"], originals["nusc"]  # type: ignore[assignment]
        if t < t_sum:
            t_sum, kit, nus = t, spent["kitti"], spent["nusc"]
    whole = t_nc + t_kc + t_nr + t_k3 + t_kb
    return [
        ("match: nuScenes candidates (centre distance)", t_nc),
        ("match: KITTI candidates (near pairs, bound, BEV + 3D IoU)", t_kc),
        ("match: nuScenes greedy + TP errors, whole range", t_nr),
        ("match: KITTI 3D greedy + count deltas, whole range", t_k3),
        ("match: KITTI BEV greedy + count deltas, whole range", t_kb),
        ("match: 3 distance bins, slicing, columns", t_match - whole),
        ("summary: KITTI curves (AP/AOS R40+R11, BEV, ID-AP)", kit),
        ("summary: nuScenes curves (AP, TP errors, ID)", nus),
        ("summary: grouping, NDS variants, class means, rows", t_sum - kit - nus),
    ]


def arrow_rows(gt: BoxSet, det: BoxSet, cfg: MetricsConfig, repeat: int) -> tuple[float, float, int]:
    """Seconds to build the episode's ``matches`` rows and to read them back, and their count."""
    from loopgap.pipeline.match_table import matches_from_table, matches_table, source_rows
    from loopgap.pipeline.metrics import slice_labels
    from loopgap.store.schemas import spec

    m = match_episode(gt, det, cfg=cfg)
    gt_rows, det_rows = source_rows(gt, m.gt, cfg), source_rows(det, m.det, cfg)
    route = "0" if spec("matches").schema.field("route_id").type == pa.string() else 0
    t_build, table = _best(lambda: matches_table(
        m, episode_id="bench", model="bench", route_id=route, config_hash="0" * 16,  # type: ignore[arg-type]
        det_rows=det_rows, gt_rows=gt_rows, gt_ids=gt_rows, cfg=cfg), repeat)
    t_read, _ = _best(lambda: matches_from_table(table, slices=slice_labels(cfg), classes=tuple(cfg.classes)),  # type: ignore[arg-type]
                      repeat)
    return t_build, t_read, table.num_rows  # type: ignore[attr-defined]


def _best(fn, repeat: int) -> tuple[float, object]:  # type: ignore[no-untyped-def]
    best, result = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10_000)
    parser.add_argument("--objects", type=int, default=25)
    parser.add_argument("--devkit-frames", type=int, default=1000, help="frames the devkit is timed on")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    cfg = MetricsConfig()
    gt, det = make_episode(args.frames, args.objects)
    print(f"episode: {args.frames} frames x {args.objects} objects: {len(gt)} ground truths, {len(det)} detections")

    t_nus, _ = _best(lambda: nuscenes_family(gt, det, cfg), args.repeat)
    t_kit, _ = _best(lambda: kitti_family(gt, det, cfg), args.repeat)
    t_kit_bev, _ = _best(lambda: kitti_3d_bev_family(gt, det, cfg), args.repeat)
    t_all, _ = _best(lambda: evaluate_episode(gt, det, cfg=cfg), args.repeat)
    matches = match_episode(gt, det, cfg=cfg)
    t_sum, summary = _best(lambda: summarize(matches, cfg=cfg), args.repeat)

    sub = min(args.devkit_frames, args.frames)
    # The devkit gets the range filter its own loader applies (filter_eval_boxes: ego distance < class range),
    # so both sides see the same boxes; detection noise can push a box just past 50 m.
    g_sub = gt.take((gt.frame_idx < sub) & (gt.dist_m < _range_m(cfg)))
    d_sub = det.take((det.frame_idx < sub) & (det.dist_m < _range_m(cfg)))
    runs = [devkit_family(g_sub, d_sub) for _ in range(max(1, min(args.repeat, 3)))]
    ref, t_dev_sub = runs[0][0], min(t for _, t in runs)  # best of a few runs, as for loopgap
    mine_sub = nuscenes_family(g_sub, d_sub, cfg)
    worst = max(abs(ref[k] - mine_sub[k]) for k in ref)
    t_dev = t_dev_sub * args.frames / sub
    scaled = "" if sub == args.frames else f" (timed on {sub} frames: {t_dev_sub:.2f} s, scaled x{args.frames / sub:g})"
    print(f"nuScenes family (AP, ATE, ASE, AOE, AVE @1 m, NDS), loopgap : {t_nus:8.3f} s")
    print(f"nuScenes devkit accumulate + calc_ap + calc_tp        : {t_dev:8.3f} s{scaled}")
    print(f"speed-up vs devkit                                     : {t_dev / t_nus:8.1f} x")
    print(f"max |loopgap - devkit| on the timed subset             : {worst:.2e}")
    print(f"KITTI AP R40 + AOS (3D IoU), loopgap                   : {t_kit:8.3f} s")
    print(f"KITTI AP R40 + AOS, 3D and BEV IoU, loopgap            : {t_kit_bev:8.3f} s")
    print(f"evaluate_episode (both families, ID, ablations, 4 slices): {t_all:8.3f} s")
    n_rows = len(summary.rows)  # type: ignore[attr-defined]
    print(f"summarize alone ({n_rows} rows: R40 + R11, 3D + BEV, both NDS weightings): {t_sum:8.3f} s")
    rate = len(gt) / t_all
    print(f"throughput of evaluate_episode                         : {rate:,.0f} ground truths / s")
    per_10k = 10_000 / args.frames
    print(f"where evaluate_episode's time goes (per 10,000 frames, best of {args.repeat}):")
    parts = breakdown(gt, det, cfg, args.repeat)
    for name, t in parts:
        print(f"  {name:<58}: {t * per_10k:8.3f} s")
    print(f"  {'total':<58}: {sum(t for _, t in parts) * per_10k:8.3f} s")
    t_build, t_read, n_rows = arrow_rows(gt, det, cfg, args.repeat)
    print(f"match stage's matches rows ({n_rows:,}): build {t_build * per_10k:.3f} s, "
          f"read back {t_read * per_10k:.3f} s per 10,000 frames")
    # Memory must be linear in the size of one episode: the peak of evaluate_episode on an episode and on one
    # twice as long should differ by about 2x (quadratic matching would give 4x).
    peaks = []
    for frames in (args.frames // 4, args.frames // 2):
        g, d = make_episode(frames, args.objects)
        tracemalloc.start()
        evaluate_episode(g, d, cfg=cfg)
        peaks.append(tracemalloc.get_traced_memory()[1] / 1e6)
        tracemalloc.stop()
    print(f"peak memory of evaluate_episode, {args.frames // 4} / {args.frames // 2} frames  : "
          f"{peaks[0]:.0f} / {peaks[1]:.0f} MB -> x{peaks[1] / peaks[0]:.2f} for 2x the episode (linear: ~2)")


if __name__ == "__main__":
    main()
