"""Reading ground truth and detections for ``loopgap eval``: Parquet/Arrow tables or nuScenes results JSON.

The IO edge of :mod:`loopgap.pipeline.eval`: each reader returns a :class:`RawBoxes` (plain arrays, class names
still strings); :mod:`~loopgap.pipeline.eval.engine` does the rest. The layouts are documented in docs/eval.md.

Tables hold one row per box in the store's column names (``loopgap schema detections``): ``frame_idx``,
``class``, ``x_m`` ... ``yaw_rad`` (ego frame), optional ``vx_mps``/``vy_mps``, ``score`` (detections), and
optionally ``num_pts`` and ``attribute``. A frame is identified by ``frame_idx`` together with ``episode_id``
(when the table has it) and the ``group_by`` column.

nuScenes JSON is the ``results`` layout of a submission, ``{"results": {sample_token: [box, ...]}}``, for both
files; boxes are global (``translation``, ``size`` as w, l, h, ``rotation`` as a w, x, y, z quaternion,
``velocity``), so each sample's ego position comes from a box's ``ego_translation`` (the devkit's field, set by
its ``add_center_dist``: the box centre minus the ego position) unless ``ego_frame`` says the translations are
already ego-relative.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from loopgap._typing import NDArrayAny, NDArrayFloat, NDArrayInt
from loopgap.errors import LoopgapError

__all__ = ["TABLE_COLUMNS", "EvalInputError", "RawBoxes", "read_boxes"]

#: Table columns: name -> (required for ground truth, required for detections, meaning).
TABLE_COLUMNS: dict[str, tuple[bool, bool, str]] = {
    "frame_idx": (True, True, "frame of the box (integer or string); with episode_id and --group-by, the frame key"),
    "class": (True, True, "class name (e.g. car, pedestrian, or a nuScenes detection class)"),
    "x_m": (True, True, "box centre, forward (m, ego frame)"),
    "y_m": (True, True, "box centre, left (m, ego frame)"),
    "z_m": (True, True, "box centre, up (m, ego frame)"),
    "length_m": (True, True, "extent along the heading (m)"),
    "width_m": (True, True, "extent across the heading (m)"),
    "height_m": (True, True, "vertical extent (m)"),
    "yaw_rad": (True, True, "heading, counter-clockwise from +x (rad)"),
    "vx_mps": (False, False, "velocity over ground, forward (m/s); null or absent = unknown"),
    "vy_mps": (False, False, "velocity over ground, left (m/s); null or absent = unknown"),
    "score": (False, True, "detection confidence"),
    "num_pts": (False, False, "LiDAR points in the box; ground truth with 0 is dropped, as the devkit does"),
    "attribute": (False, False, "nuScenes attribute name, for AAE ('' or null = none)"),
}

_BOX_COLUMNS = ("x_m", "y_m", "z_m", "length_m", "width_m", "height_m", "yaw_rad")


class EvalInputError(LoopgapError):
    """A ground-truth or detection file that ``loopgap eval`` cannot read (one line naming the file)."""

    def __init__(self, source: str | Path, problem: str) -> None:
        self.source = str(source)
        self.problem = problem
        super().__init__(f"{self.source}: {problem}")


@dataclass(frozen=True, kw_only=True)
class RawBoxes:
    """The boxes of one input, classes still names.

    Attributes:
        source: The file (or ``"<table>"``), for messages.
        frame_key: ``(N,)`` frame of each box (a sample token, a ``frame_idx``, or the key columns joined).
        frames: Every frame of the input in its order, those without boxes included (a JSON sample with an
            empty list: the devkit's sample order); ``None`` for tables (the order of first appearance).
        class_name: ``(N,)`` class names.
        boxes: ``(N, 7)`` ``x, y, z, l, w, h, yaw``, ego-centred (nuScenes JSON: global axes).
        velocity_mps: ``(N, 2)``, NaN where unknown.
        score: ``(N,)`` confidence (ground truth: 1).
        attribute: ``(N,)`` object array of attribute names (``""`` = none).
        num_pts: ``(N,)`` LiDAR points (-1 = unknown).
        group: ``(N,)`` group label of each box's frame (only with ``group_by``; JSON: null where the sample
            names none).
    """

    source: str
    frame_key: pa.Array
    frames: pa.Array | None
    class_name: pa.Array
    boxes: NDArrayFloat
    velocity_mps: NDArrayFloat
    score: NDArrayFloat
    attribute: NDArrayAny
    num_pts: NDArrayInt
    group: pa.Array | None

    def __len__(self) -> int:
        return int(self.boxes.shape[0])


def read_boxes(
    source: str | Path | pa.Table | Mapping[str, Any],
    *,
    is_gt: bool,
    group_by: str | None = None,
    ego_frame: bool = False,
) -> tuple[str, RawBoxes, dict[Any, NDArrayFloat]]:
    """Read one input.

    Args:
        source: A ``.parquet``/``.arrow``/``.feather`` file or folder of Parquet files, a ``.json`` results
            file, a ``pyarrow.Table`` (or anything ``pyarrow.table`` accepts), or a loaded results dict.
        is_gt: Ground truth (scores not required) or detections.
        group_by: Column (tables) or box key (JSON) naming each frame's group.
        ego_frame: JSON only: translations are already ego-relative (no ``ego_translation`` needed).

    Returns:
        ``(format, boxes, ego)``: ``"table"`` or ``"nuscenes-json"``, the boxes (JSON: still global, see
        :func:`centre_on_ego`), and per JSON sample the ego positions its boxes give (empty for tables).

    Raises:
        EvalInputError: A missing file, column or key, a malformed file, a bad value.
    """
    if isinstance(source, Mapping):
        return ("nuscenes-json", *_from_results(source, "<results>", is_gt, group_by, ego_frame))
    if isinstance(source, str | Path):
        path = Path(source)
        if not path.exists():
            raise EvalInputError(path, "no such file")
        if path.suffix.lower() == ".json":
            return ("nuscenes-json", *_from_results(_load_json(path), str(path), is_gt, group_by, ego_frame))
        return "table", _from_table(_load_table(path), str(path), is_gt, group_by), {}
    try:
        table = source if isinstance(source, pa.Table) else pa.table(source)
    except (TypeError, ValueError, pa.ArrowException) as exc:
        raise EvalInputError("<table>", f"not a table: {exc}") from None
    return "table", _from_table(table, "<table>", is_gt, group_by), {}


def _load_json(path: Path) -> Mapping[str, Any]:
    try:
        text = path.read_bytes()
    except OSError as exc:
        raise EvalInputError(path, f"cannot read: {exc.strerror or exc}") from None
    try:
        import orjson

        data = orjson.loads(text)
    except ValueError:
        # orjson refuses NaN, which Python's json (and so the devkit) writes for unknown velocities.
        try:
            data = json.loads(text)
        except (ValueError, UnicodeDecodeError) as exc:
            raise EvalInputError(path, f"not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise EvalInputError(path, "expected a JSON object with a 'results' key (a nuScenes results file)")
    return data


def _load_table(path: Path) -> pa.Table:
    try:
        if path.is_dir() or path.suffix.lower() in (".parquet", ".pq"):
            import pyarrow.dataset as ds

            return ds.dataset(path, format="parquet", partitioning="hive").to_table()
        if path.suffix.lower() in (".arrow", ".feather", ".ipc"):
            import pyarrow.feather as feather

            return feather.read_table(path)
    except (OSError, pa.ArrowException) as exc:
        raise EvalInputError(path, f"not a readable table: {str(exc).splitlines()[0]}") from None
    raise EvalInputError(path, "unknown format (expected .json, .parquet, .arrow/.feather, or a folder of Parquet)")


# --- tables -------------------------------------------------------------------------------------------------


def _column(table: pa.Table, name: str, source: str, fill: float = np.nan) -> NDArrayFloat:
    col = table.column(name)
    if not (pa.types.is_integer(col.type) or pa.types.is_floating(col.type) or pa.types.is_null(col.type)):
        raise EvalInputError(source, f"column '{name}' must be numeric, got {col.type}")
    if col.null_count == 0 and pa.types.is_float64(col.type):
        return np.asarray(col.to_numpy(), dtype=np.float64)  # the common case: no cast, no fill
    return np.asarray(pc.fill_null(col.cast(pa.float64()), fill).to_numpy(zero_copy_only=False), dtype=np.float64)


def _from_table(table: pa.Table, source: str, is_gt: bool, group_by: str | None) -> RawBoxes:
    names = set(table.column_names)
    required = [c for c, (g, d, _) in TABLE_COLUMNS.items() if (g if is_gt else d)]
    if group_by is not None:
        required.append(group_by)
    missing = [c for c in required if c not in names]
    if missing:
        what = "ground truth" if is_gt else "detections"
        raise EvalInputError(source, f"missing column '{missing[0]}' ({what} need: {', '.join(required)})")
    if "model" in names and not is_gt and pc.count_distinct(table.column("model")).as_py() > 1:
        raise EvalInputError(source, "holds the detections of several models (column 'model'); evaluate one at a "
                                     "time (filter the table first)")
    n = table.num_rows
    boxes = np.stack([_column(table, c, source) for c in _BOX_COLUMNS], axis=1) if n else np.zeros((0, 7))
    if not np.isfinite(boxes).all():
        bad = int(np.flatnonzero(~np.isfinite(boxes).all(axis=1))[0])
        raise EvalInputError(source, f"row {bad}: box columns must be finite and not null")
    vel = np.stack([_column(table, c, source) if c in names else np.full(n, np.nan) for c in ("vx_mps", "vy_mps")],
                   axis=1)
    score = _column(table, "score", source) if "score" in names and not is_gt else np.ones(n)
    if not np.isfinite(score).all():
        raise EvalInputError(source, f"row {int(np.flatnonzero(~np.isfinite(score))[0])}: score must be finite")
    num_pts = _column(table, "num_pts", source, fill=-1).astype(np.int64) if "num_pts" in names else np.full(n, -1)
    attribute = (_decoded(pc.fill_null(table.column("attribute").cast(pa.string()), ""))
                 if "attribute" in names else np.full(n, "", dtype=object))
    classes = table.column("class")
    if classes.null_count:
        raise EvalInputError(source, "column 'class' has nulls")
    key_cols = list(dict.fromkeys(c for c in (group_by, "episode_id", "frame_idx") if c is not None and c in names))
    for c in key_cols:
        if table.column(c).null_count:
            raise EvalInputError(source, f"column '{c}' has nulls")
    if len(key_cols) == 1:
        frame_key = table.column(key_cols[0]).combine_chunks()
    else:  # one string key per frame; the separator cannot occur in a printed number or a sane name
        frame_key = pc.binary_join_element_wise(*(table.column(c).cast(pa.string()) for c in key_cols),
                                                "\x1f").combine_chunks()
    group = table.column(group_by).cast(pa.string()).combine_chunks() if group_by is not None else None
    return RawBoxes(source=source, frame_key=frame_key, frames=None,
                    class_name=classes.cast(pa.string()).combine_chunks(), boxes=boxes, velocity_mps=vel,
                    score=score, attribute=attribute, num_pts=num_pts, group=group)


def _decoded(column: pa.ChunkedArray) -> NDArrayAny:
    """A string column as an object array, decoding each distinct value once."""
    enc = column.combine_chunks().dictionary_encode()
    return np.asarray(enc.dictionary.to_pylist() + [""], dtype=object)[enc.indices.to_numpy(zero_copy_only=False)]


# --- nuScenes results JSON ----------------------------------------------------------------------------------


def _vector(box: Mapping[str, Any], key: str, n: int, where: str, source: str) -> list[float]:
    try:
        v = [float(x) for x in box[key]]
    except KeyError:
        raise EvalInputError(source, f"{where}: missing '{key}'") from None
    except (TypeError, ValueError):
        raise EvalInputError(source, f"{where}: '{key}' must be a list of {n} numbers") from None
    if len(v) != n:
        raise EvalInputError(source, f"{where}: '{key}' must be a list of {n} numbers, got {len(v)}")
    return v


def _yaw(q: NDArrayFloat) -> NDArrayFloat:
    """Yaw of ``(N, 4)`` w, x, y, z quaternions: the devkit's ``quaternion_yaw`` (the heading of the rotated
    x axis), from the rotation matrix's first column; any scale of q gives the same angle."""
    w, x, y, z = q.T
    return np.arctan2(2.0 * (x * y + w * z), w * w + x * x - y * y - z * z)


def _from_results(
    data: Mapping[str, Any], source: str, is_gt: bool, group_by: str | None, ego_frame: bool
) -> tuple[RawBoxes, dict[Any, NDArrayFloat]]:
    results = data.get("results")
    if not isinstance(results, Mapping):
        raise EvalInputError(source, "no 'results' object (expected a nuScenes results file: "
                                     "{\"results\": {sample_token: [box, ...]}})")
    tokens: list[str] = []
    trans: list[list[float]] = []
    size: list[list[float]] = []
    rot: list[list[float]] = []
    vel: list[list[float]] = []
    names: list[Any] = []
    score: list[float] = []
    attr: list[str] = []
    pts: list[int] = []
    ego_of: dict[Any, NDArrayFloat] = {}
    group: dict[str, str] | None = {} if group_by is not None else None
    for token, boxes in results.items():
        if not isinstance(boxes, Sequence) or isinstance(boxes, str):
            raise EvalInputError(source, f"results['{token}']: expected a list of boxes")
        for i, box in enumerate(boxes):
            where = f"results['{token}'][{i}]"
            if not isinstance(box, Mapping):
                raise EvalInputError(source, f"{where}: expected a box object")
            tokens.append(token)
            t = _vector(box, "translation", 3, where, source)
            trans.append(t)
            size.append(_vector(box, "size", 3, where, source))
            rot.append(_vector(box, "rotation", 4, where, source))
            vel.append(_vector(box, "velocity", 2, where, source) if box.get("velocity") is not None
                       else [np.nan, np.nan])
            if "detection_name" not in box:
                raise EvalInputError(source, f"{where}: missing 'detection_name'")
            names.append(box["detection_name"])
            if not is_gt:
                if "detection_score" not in box:
                    raise EvalInputError(source, f"{where}: missing 'detection_score'")
                try:
                    score.append(float(box["detection_score"]))
                except (TypeError, ValueError):
                    raise EvalInputError(source, f"{where}: 'detection_score' must be a number") from None
            attr.append(str(box.get("attribute_name") or ""))
            pts.append(int(box.get("num_pts", -1)))
            et = box.get("ego_translation")
            # The devkit's default (0, 0, 0) means "not computed" (DetectionBox.deserialize without the key).
            if et is not None and token not in ego_of:
                e = _vector(box, "ego_translation", 3, where, source)
                if any(e):
                    ego_of[token] = np.asarray(t) - np.asarray(e)
            if group is not None:
                if group_by not in box:
                    continue
                label = str(box[group_by])
                if group.setdefault(token, label) != label:
                    raise EvalInputError(source, f"{where}: '{group_by}' is {label!r}, another box of the sample "
                                                 f"says {group[token]!r}")
    n = len(tokens)
    s = np.asarray(size, dtype=np.float64).reshape(n, 3)
    boxes_arr = np.zeros((n, 7))
    boxes_arr[:, 0:3] = np.asarray(trans, dtype=np.float64).reshape(n, 3)
    # nuScenes sizes are width, length, height; ours length, width, height.
    boxes_arr[:, 3], boxes_arr[:, 4], boxes_arr[:, 5] = s[:, 1], s[:, 0], s[:, 2]
    boxes_arr[:, 6] = _yaw(np.asarray(rot, dtype=np.float64).reshape(n, 4))
    if not np.isfinite(boxes_arr).all():
        bad = int(np.flatnonzero(~np.isfinite(boxes_arr).all(axis=1))[0])
        raise EvalInputError(source, f"sample '{tokens[bad]}': a box with a non-finite translation, size or rotation")
    sc = np.asarray(score, dtype=np.float64) if not is_gt else np.ones(n)
    if not np.isfinite(sc).all():
        raise EvalInputError(source, f"sample '{tokens[int(np.flatnonzero(~np.isfinite(sc))[0])]}': "
                                     "detection_score must be finite")
    if ego_frame:
        ego_of = {}
    if not all(isinstance(c, str) for c in dict.fromkeys(names)):
        raise EvalInputError(source, "every 'detection_name' must be a string")
    labels = pa.array([group.get(t) for t in tokens], pa.string()) if group is not None else None
    raw = RawBoxes(source=source, frame_key=pa.array(tokens, pa.string()),
                   frames=pa.array([str(t) for t in results], pa.string()),
                   class_name=pa.array(names, pa.string()), boxes=boxes_arr,
                   velocity_mps=np.asarray(vel, dtype=np.float64).reshape(n, 2), score=sc,
                   attribute=np.asarray(attr, dtype=object), num_pts=np.asarray(pts, dtype=np.int64), group=labels)
    return raw, ego_of


def centre_on_ego(raw: RawBoxes, ego: Mapping[Any, NDArrayFloat], *, what: str) -> RawBoxes:
    """Global boxes moved so that each sample's ego is at the origin (axes kept: distances, yaw and velocity
    differences do not depend on them).

    Args:
        raw: Boxes of a nuScenes JSON input.
        ego: Sample -> ego position (both files' ``ego_translation`` combined).
        what: ``"ground truth"`` or ``"detections"``, for the message.

    Raises:
        EvalInputError: A sample with boxes whose ego position no box gives.
    """
    if not len(raw):
        return raw
    keys = raw.frame_key.to_pylist()
    for key in dict.fromkeys(keys):
        if key not in ego:
            raise EvalInputError(raw.source, f"sample '{key}': no box of the sample has 'ego_translation', so the "
                                             "distance to the ego is unknown (add it to the ground truth, as the "
                                             "devkit's add_center_dist does, or pass --ego-frame if translations "
                                             "are ego-relative)")
    uniq = list(dict.fromkeys(keys))
    idx = {k: i for i, k in enumerate(uniq)}
    codes = np.fromiter((idx[k] for k in keys), dtype=np.int64, count=len(keys))
    origin = np.stack([ego[k] for k in uniq])[codes]
    boxes = raw.boxes.copy()
    boxes[:, 0:3] -= origin
    return RawBoxes(source=raw.source, frame_key=raw.frame_key, frames=raw.frames, class_name=raw.class_name,
                    boxes=boxes, velocity_mps=raw.velocity_mps, score=raw.score, attribute=raw.attribute,
                    num_pts=raw.num_pts, group=raw.group)
