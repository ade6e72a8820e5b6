"""The ``matches`` table: the kernels' :class:`~loopgap.pipeline.metrics.Matches` as store rows, and back.

:func:`matches_table` writes, for one episode, one row per (side, protocol, distance bin, box): the kernel's
per-detection and per-ground-truth evidence (``DetMatches``/``GtMatches``) plus what a reader needs to find
the boxes (``row_idx`` in the episode's ``detections``/``ground_truth`` part, the ground truth's actor id, the
partner's row). :func:`matches_from_table` rebuilds the exact arrays from those rows, so every metric
summarised from the table (the ``episode_metrics`` stage, ``model_metrics``' pooled rows) equals the one
summarised from the kernel's own output, bit for bit (tests/pipeline/test_match_table.py).

Protocols: ``kitti`` (KITTI's 3D metric, 3D IoU), ``kitti_bev`` (KITTI's BEV metric: the same matching by
rotated BEV IoU, the same columns with ``iou`` the BEV IoU) and ``nuscenes``.

Row order is part of the contract: detection rows, then ground-truth rows; within a side, the ``kitti``
rows, then the ``kitti_bev`` rows, then the ``nuscenes`` rows; within those, the kernel's canonical order
(slice, frame, input order).
A part is read back in the order it was written.

Pure: numpy and pyarrow in memory, no files.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from loopgap._typing import NDArrayAny, NDArrayBool, NDArrayFloat, NDArrayInt
from loopgap.config import MetricsConfig
from loopgap.pipeline.metrics import BoxSet, Matches
from loopgap.pipeline.metrics.matching import DetMatches, GtMatches, slice_masks
from loopgap.store.io import key_runs
from loopgap.store.schemas import spec

PROTOCOLS = ("kitti", "kitti_bev", "nuscenes")
#: The prefix of the DetMatches / GtMatches fields of each KITTI protocol's rows.
_KITTI_PREFIX = {"kitti": "kitti_", "kitti_bev": "kitti_bev_"}
SIDES = ("detection", "ground_truth")

#: Kernel-only columns of detection rows: table column -> DetMatches field (without its protocol prefix for the
#: KITTI protocols), per protocol.
_KITTI_DET = {"pass1_tp": "pass1_tp", "pass1_gt_weight": "pass1_gt_weight", "d_tp": "d_tp", "d_fp": "d_fp",
              "d_sim": "d_sim", "d_tp_w": "d_tp_w", "d_fp_w": "d_fp_w"}
_NUSC_DET = {"gt_weight": "nusc_gt_weight", "scale_err": "scale_err", "orient_err_rad": "orient_err_rad",
             "vel_err_mps": "vel_err_mps"}


#: The columns :func:`matches_from_table` reads (the others are for readers of the table).
REBUILD_COLUMNS = ("protocol", "distance_bin", "side", "frame_idx", "row_idx", "class", "partner_row_idx", "tp",
                   "score", "dist_m", "weight", "iou", "center_dist_m", *_KITTI_DET, *_NUSC_DET)


def source_rows(boxes: BoxSet, matched: DetMatches | GtMatches, cfg: MetricsConfig) -> NDArrayInt:
    """The input row of every match row: ``(N,)`` indices into ``boxes`` in the matches' order.

    ``match_episode`` keeps the boxes of a known class within range, sorts them by frame (stable) and cuts
    them into slices by distance; this replays that selection and checks it against the matches.

    Raises:
        ValueError: The replay disagrees with the matches (the kernel's selection changed).
    """
    masks = slice_masks(boxes.dist_m, boxes.class_id, cfg)
    keep = np.flatnonzero(masks[0])
    keep = keep[np.argsort(boxes.frame_idx[keep], kind="stable")]
    parts = [keep[m[keep]] for m in masks]
    rows = np.concatenate(parts) if parts else np.zeros(0, np.int64)
    if (rows.shape != matched.frame_idx.shape or not np.array_equal(boxes.frame_idx[rows], matched.frame_idx)
            or not np.array_equal(boxes.class_id[rows], matched.class_id)):
        raise ValueError("matches do not follow the boxes' selection (slice, frame, input order)")
    return rows.astype(np.int64)


def _nullable(values: NDArrayFloat) -> pa.Array:
    """Float64 with NaN as null (SQL readers expect null for "no match")."""
    return pa.array(values, pa.float64(), mask=np.isnan(values))


def _partner_of_gt(det_partner: NDArrayInt, n_gt: int) -> NDArrayInt:
    """For each ground-truth row, the detection row matched to it (-1: none); matches are one-to-one."""
    out = np.full(n_gt, -1, dtype=np.int64)
    hit = np.flatnonzero(det_partner >= 0)
    out[det_partner[hit]] = hit
    return out


def matches_table(
    m: Matches,
    *,
    episode_id: str,
    model: str,
    route_id: str,
    config_hash: str,
    det_rows: NDArrayInt,
    gt_rows: NDArrayInt,
    gt_ids: NDArrayInt,
    cfg: MetricsConfig,
) -> pa.Table:
    """One episode's matches as ``matches`` rows (schema in :mod:`loopgap.store.schemas`).

    Args:
        m: The kernel's matches of the episode.
        episode_id: Its id.
        model: Its model.
        route_id: Its route.
        config_hash: Hash of the metric configuration (``stages.config_hash``).
        det_rows: ``(N,)`` row in the episode's detections of each detection match row (:func:`source_rows`).
        gt_rows: ``(M,)`` row in the episode's ground truth of each ground-truth match row.
        gt_ids: ``(M,)`` actor id of each ground-truth match row.
        cfg: The metric configuration (thresholds).

    Returns:
        ``3 * (N + M)`` rows (one per protocol) in the order the module docstring gives.
    """
    d, g = m.det, m.gt
    n, k = len(d), len(g)
    classes = pa.array(m.classes, pa.string())
    slices = pa.array(m.slices, pa.string())
    iou_th = np.array([cfg.kitti_min_overlap[c] for c in m.classes], dtype=np.float64)
    blocks: list[dict[str, pa.Array | np.ndarray | list]] = []
    for protocol in PROTOCOLS:
        pre = _KITTI_PREFIX.get(protocol)
        partner = getattr(d, f"{pre}gt") if pre else d.nusc_gt
        tp = getattr(d, f"{pre}tp") if pre else d.nusc_tp
        has = partner >= 0
        safe = np.maximum(partner, 0)
        block: dict[str, pa.Array | np.ndarray | list] = {
            "protocol": _repeat(protocol, n), "distance_bin": _labels(slices, d.slice_id),
            "side": _repeat("detection", n), "frame_idx": d.frame_idx, "row_idx": det_rows,
            "class": _labels(classes, d.class_id),
            "gt_id": pa.array(gt_ids[safe] if k else np.zeros(n, np.int64), pa.int64(), mask=~has),
            "partner_row_idx": pa.array(gt_rows[safe] if k else np.zeros(n, np.int64), pa.int64(), mask=~has),
            "tp": tp, "score": pa.array(d.score, pa.float64()), "dist_m": d.dist_m, "weight": d.weight,
        }
        if pre:
            block["iou"] = _nullable(getattr(d, f"{pre}iou"))
            block["iou_threshold"] = iou_th[d.class_id]
            block.update({col: (_nullable(getattr(d, pre + f)) if col != "pass1_tp" else getattr(d, pre + f))
                          for col, f in _KITTI_DET.items()})
        else:
            block["center_dist_m"] = _nullable(d.trans_err_m)
            block["center_dist_threshold_m"] = np.full(n, cfg.nusc_dist_th_m)
            block.update({col: _nullable(getattr(d, f)) for col, f in _NUSC_DET.items()})
        blocks.append(block)
    for protocol in PROTOCOLS:
        pre = _KITTI_PREFIX.get(protocol)
        det_partner = getattr(d, f"{pre}gt") if pre else d.nusc_gt
        back = _partner_of_gt(det_partner, k)
        has = back >= 0
        safe = np.maximum(back, 0)
        block = {
            "protocol": _repeat(protocol, k), "distance_bin": _labels(slices, g.slice_id),
            "side": _repeat("ground_truth", k), "frame_idx": g.frame_idx, "row_idx": gt_rows,
            "class": _labels(classes, g.class_id),
            "gt_id": pa.array(gt_ids, pa.int64()),
            "partner_row_idx": pa.array(det_rows[safe] if n else np.zeros(k, np.int64), pa.int64(), mask=~has),
            "tp": getattr(g, f"{pre}matched") if pre else g.nusc_matched,
            "score": pa.nulls(k, pa.float64()), "dist_m": g.dist_m, "weight": g.weight,
        }
        # The partner's affinity on the ground truth's row too, so either side answers "how good a match".
        if pre:
            block["iou"] = _nullable(np.where(has, getattr(d, f"{pre}iou")[safe] if n else np.nan, np.nan))
            block["iou_threshold"] = iou_th[g.class_id]
        else:
            block["center_dist_m"] = _nullable(np.where(has, d.trans_err_m[safe] if n else np.nan, np.nan))
            block["center_dist_threshold_m"] = np.full(k, cfg.nusc_dist_th_m)
        blocks.append(block)
    schema = spec("matches").schema
    total = len(PROTOCOLS) * (n + k)
    columns: dict[str, pa.Array] = {}
    for f in schema:
        if f.name in ("episode_id", "model", "route_id", "config_hash"):
            value = {"episode_id": episode_id, "model": model, "route_id": route_id,
                     "config_hash": config_hash}[f.name]
            columns[f.name] = pa.repeat(pa.scalar(value, f.type), total)
            continue
        parts = [_as_arrow(b[f.name], f.type) if f.name in b else pa.nulls(_len(b), f.type) for b in blocks]
        columns[f.name] = pa.concat_arrays(parts) if parts else pa.array([], f.type)
    return pa.Table.from_arrays(list(columns.values()), schema=schema)


def _labels(labels: pa.Array, codes: NDArrayInt) -> pa.Array:
    """The label of each code as a string array (a take in Arrow: a Python list of strings per row costs a
    quarter of the table's build time)."""
    return labels.take(pa.array(codes, pa.int64()))


def _repeat(value: str, n: int) -> pa.Array:
    """``n`` copies of one string."""
    return _labels(pa.array([value], pa.string()), np.zeros(n, np.int64))


def _len(block: Mapping[str, object]) -> int:
    return len(block["protocol"])  # type: ignore[arg-type]


def _as_arrow(values: object, t: pa.DataType) -> pa.Array:
    if isinstance(values, pa.Array):
        return values if values.type == t else values.cast(t)
    return pa.array(values, t)


def _float(col: pa.ChunkedArray | pa.Array) -> NDArrayFloat:
    """Float64 with null as NaN (the kernels' "no value")."""
    return col.to_numpy(zero_copy_only=False).astype(np.float64) if col.null_count == 0 else \
        np.asarray(col.fill_null(np.nan).to_numpy(zero_copy_only=False), dtype=np.float64)


def _int(col: pa.ChunkedArray | pa.Array, missing: int = -1) -> NDArrayInt:
    return np.asarray(col.fill_null(missing).to_numpy(zero_copy_only=False), dtype=np.int64)


def _bool(col: pa.ChunkedArray | pa.Array) -> NDArrayBool:
    return np.asarray(col.fill_null(False).to_numpy(zero_copy_only=False), dtype=bool)


def _block(t: pa.Table, side: str, protocol: str) -> pa.Table:
    mask = pc.and_(pc.equal(t.column("side"), side), pc.equal(t.column("protocol"), protocol))
    return t.filter(mask)


def _blocks(t: pa.Table) -> dict[tuple[str, str], pa.Table]:
    """Each (side, protocol)'s rows, in order: a zero-copy slice where they are one run, as
    :func:`matches_table` writes them and a pack gives them back, else filtered (any other order). Six
    filters of the whole table cost 0.06 s per 10,000 frames of a Longest6 episode, the slices nothing."""
    wanted = [(side, p) for side in ("detection", "ground_truth") for p in PROTOCOLS]
    found = key_runs(t, ("side", "protocol"))
    runs = {value: (a, b) for value, a, b in found}
    if len(runs) != len(found):  # a (side, protocol) in two runs: not the written order
        return {k: _block(t, *k) for k in wanted}
    return {k: t.slice(runs[k][0], runs[k][1] - runs[k][0]) if k in runs else t.slice(0, 0) for k in wanted}


def _codes(col: pa.ChunkedArray, labels: tuple[str, ...], what: str) -> NDArrayInt:
    codes = pc.index_in(col, value_set=pa.array(list(labels), pa.string()))
    if codes.null_count:
        bad = pc.filter(col, pc.is_null(codes))[0].as_py()
        raise ValueError(f"matches: {what} {bad!r} is not one of {', '.join(labels)}")
    return np.asarray(codes.to_numpy(zero_copy_only=False), dtype=np.int64)


def _gt_index(slice_id: NDArrayInt, rows: NDArrayInt) -> tuple[NDArrayInt, NDArrayInt]:
    """A sorted key per ground-truth match row, and its position: to find a partner by (slice, row_idx)."""
    key = slice_id * (int(rows.max(initial=0)) + 1) + rows
    order = np.argsort(key, kind="stable")
    return key[order], order


def _lookup(sorted_key: NDArrayInt, order: NDArrayInt, width: int, slice_id: NDArrayInt,
            partner_row: NDArrayInt) -> NDArrayInt:
    out = np.full(len(partner_row), -1, dtype=np.int64)
    has = np.flatnonzero(partner_row >= 0)
    if len(has) == 0:
        return out
    key = slice_id[has] * width + partner_row[has]
    pos = np.searchsorted(sorted_key, key)
    if (pos >= len(sorted_key)).any() or not np.array_equal(sorted_key[np.minimum(pos, len(sorted_key) - 1)], key):
        raise ValueError("matches: a detection's partner_row_idx names no ground-truth row of its bin")
    out[has] = order[pos]
    return out


def matches_from_table(t: pa.Table, *, slices: tuple[str, ...], classes: tuple[str, ...]) -> Matches:
    """Rebuild one episode's :class:`Matches` from its ``matches`` rows (as :func:`matches_table` wrote them).

    Args:
        t: The rows of one episode and configuration, in the order they were written.
        slices: Slice labels (``slice_labels(cfg)``); a row's ``distance_bin`` is its slice.
        classes: Class names (``cfg.classes``).

    Returns:
        The matches, equal array for array to the kernel's.

    Raises:
        ValueError: Rows of a bin or class the configuration does not have, or the protocols' rows of
            a side disagree (not one episode's rows, or out of order).
    """
    blocks = _blocks(t)
    dk, db, dn = (blocks["detection", p] for p in PROTOCOLS)
    gk, gb, gn = (blocks["ground_truth", p] for p in PROTOCOLS)
    for a, others in ((dk, (db, dn)), (gk, (gb, gn))):
        for b in others:
            if a.num_rows != b.num_rows or not (a.column("frame_idx").equals(b.column("frame_idx"))
                                                and a.column("row_idx").equals(b.column("row_idx"))):
                raise ValueError("matches: the kitti, kitti_bev and nuscenes rows of a side do not line up")
    gt_slice = _codes(gk.column("distance_bin"), slices, "distance_bin")
    gt_rows = _int(gk.column("row_idx"))
    det_slice = _codes(dk.column("distance_bin"), slices, "distance_bin")
    sorted_key, order = _gt_index(gt_slice, gt_rows)
    width = int(gt_rows.max(initial=0)) + 1

    def kitti_fields(block: pa.Table, pre: str) -> dict[str, NDArrayAny]:
        return {
            f"{pre}tp": _bool(block.column("tp")),
            f"{pre}gt": _lookup(sorted_key, order, width, det_slice, _int(block.column("partner_row_idx"))),
            f"{pre}iou": _float(block.column("iou")),
            f"{pre}pass1_tp": _bool(block.column("pass1_tp")),
            **{pre + f: _float(block.column(col)) for col, f in _KITTI_DET.items() if col != "pass1_tp"},
        }

    nusc_fields: dict[str, NDArrayAny] = {f: _float(dn.column(col)) for col, f in _NUSC_DET.items()}
    det = DetMatches(
        slice_id=det_slice,
        frame_idx=_int(dk.column("frame_idx")),
        class_id=_codes(dk.column("class"), classes, "class"),
        score=_float(dk.column("score")),
        dist_m=_float(dk.column("dist_m")),
        weight=_float(dk.column("weight")),
        nusc_tp=_bool(dn.column("tp")),
        nusc_gt=_lookup(sorted_key, order, width, det_slice, _int(dn.column("partner_row_idx"))),
        trans_err_m=_float(dn.column("center_dist_m")),
        **nusc_fields,
        **kitti_fields(dk, "kitti_"),
        **kitti_fields(db, "kitti_bev_"),
    )
    gt = GtMatches(
        slice_id=gt_slice,
        frame_idx=_int(gk.column("frame_idx")),
        class_id=_codes(gk.column("class"), classes, "class"),
        dist_m=_float(gk.column("dist_m")),
        weight=_float(gk.column("weight")),
        nusc_matched=_bool(gn.column("tp")),
        kitti_matched=_bool(gk.column("tp")),
        kitti_bev_matched=_bool(gb.column("tp")),
    )
    return Matches(det=det, gt=gt, slices=tuple(slices), classes=tuple(classes))
