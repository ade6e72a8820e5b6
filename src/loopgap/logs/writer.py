"""``EpisodeWriter``: record one episode as a contract-conforming MCAP file.

The writer validates every frame before it is encoded (shapes, finite values, positive sizes, known classes,
strictly increasing frame indices) and raises :class:`~loopgap.errors.LogFormatError` naming the topic, frame
and field, so a bad frame never reaches the file. The value checks are the contract's table
(:data:`~loopgap.logs.contract.CHECKS`, :data:`~loopgap.logs.contract.ALLOWED`), the one that ``loopgap
validate`` and ingest apply; here they are compiled once per topic into bound vectors, so that a frame's box
array is checked in one pass (:class:`_Bounds`) and only a frame that fails is looked at column by column to
say which field broke and how.

Chunking is explicit rather than mcap's size-triggered default. The plain writer puts whatever arrived last
into the current chunk, so every chunk ends up holding a frame of boxes *and* a point cloud, and a reader that
wants only the boxes decompresses every cloud (measured: 75x slower than a log without LiDAR). Here the small
topics are buffered in memory and written together as chunks of about ``chunk_size_bytes``; point clouds are
buffered apart and written as chunks of their own (about ``heavy_chunk_size_bytes``). Both buffers are also
flushed every ``flush_every_frames`` frames, so a process killed mid-episode loses at most that many frames:
everything flushed before is a complete chunk that ``loopgap ingest`` salvages.

Output is deterministic: log times derive from frame indices, the header carries no package version, and no
wall-clock time or random id is written.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np
import orjson
from mcap.writer import CompressionType, Writer

from loopgap import routes
from loopgap.errors import LogFormatError
from loopgap.logs import contract as c

#: Columns of a box array, in order: (N, 7) = x, y, z, length, width, height, yaw.
BOX_FIELDS = ("x_m", "y_m", "z_m", "length_m", "width_m", "height_m", "yaw_rad")
_VEL_FIELDS = ("vx_mps", "vy_mps")
_CLASS_INDEX = {name: i for i, name in enumerate(c.CLASSES)}
_CLASS_NAMES = list(c.CLASSES)
_FLOAT_MAX = float(np.finfo(np.float64).max)
# The writer never lets mcap close a chunk on its own; chunk boundaries are ours (see module docstring).
_NO_AUTO_CHUNK = 1 << 62
_FOXGLOVE_SCHEMA = {
    "title": "foxglove.SceneUpdate",
    "description": "Foxglove 3D scene update (JSON encoding of foxglove.SceneUpdate).",
    "type": "object",
    "properties": {"deletions": {"type": "array"}, "entities": {"type": "array"}},
}


def _fail(topic: str, frame: int, field: str, problem: str) -> LogFormatError:
    return LogFormatError(topic, frame, field, problem)


def _first(mask: np.ndarray) -> str:
    idx = np.flatnonzero(mask)
    return f"at index {int(idx[0])}" + (f" (and {idx.size - 1} more)" if idx.size > 1 else "")


def _as_float_array(topic: str, frame: int, field: str, value: Any, shape_tail: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise _fail(topic, frame, field, f"expected numbers ({exc})") from exc
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        want = "(N" + "".join(f", {d}" for d in shape_tail) + ")"
        raise _fail(topic, frame, field, f"expected shape {want}, got {arr.shape}")
    return arr


class _Bounds:
    """A block of float columns checked in one pass: every value finite and within its column's check.

    ``lo <= a <= hi`` per column, with an open lower bound moved to the next float up and unchecked columns
    bounded by the largest finite float, so NaN and infinities fail too: three ufunc calls for a frame's
    (N, k) array, where the column-by-column checks take a dozen. Built once per topic from the contract.
    """

    def __init__(self, spec: c.TopicSpec, names: tuple[str, ...]) -> None:
        lo, hi = [], []
        for name in names:
            check = c.CHECKS.get(next(f for f in spec.fields if f.name == name).check)
            if check is None:
                lo.append(-_FLOAT_MAX)
                hi.append(_FLOAT_MAX)
                continue
            lo.append(float(np.nextafter(check.lo, np.inf)) if check.lo_open else max(check.lo, -_FLOAT_MAX))
            hi.append(min(check.hi, _FLOAT_MAX))
        self.lo = np.array(lo)
        self.hi = np.array(hi)

    def ok(self, a: np.ndarray) -> bool:
        """Whether every value of ``a`` ((N, k), or (N,) for one column) passes."""
        return bool(((a >= self.lo) & (a <= self.hi)).all())


_BOXES = _Bounds(c.GROUND_TRUTH, BOX_FIELDS)  # the same box fields on every box topic (contract._box)
_SCORES = _Bounds(c.DETECTIONS, ("score",))
_SIZES = c.CHECKS[next(f for f in c.GROUND_TRUTH.fields if f.name == "length_m").check]
_YAW = c.CHECKS[next(f for f in c.GROUND_TRUTH.fields if f.name == "yaw_rad").check]
#: Each topic's scalar checks, by field name (None where a field has none).
_ROUTE_SPEED = c.CHECKS[next(f for f in c.ROUTE.fields if f.name == "target_speed_mps").check]
_SCALAR_CHECKS = {spec.topic: {f.name: c.CHECKS.get(f.check) for f in spec.scalars} for spec in c.TOPICS}


def _check_boxes(topic: str, frame: int, boxes: np.ndarray) -> None:
    """Finite, positive sizes, yaw in (-pi, pi]; one pass over all boxes of the frame, then the details."""
    if boxes.size == 0 or _BOXES.ok(boxes):
        return
    finite = np.isfinite(boxes)
    if not finite.all():
        col = int(np.flatnonzero(~finite.all(axis=0))[0])
        kind = "NaN" if np.isnan(boxes[:, col]).any() else "infinite value"
        raise _fail(topic, frame, BOX_FIELDS[col], f"{kind} {_first(~finite[:, col])}")
    sizes = _SIZES.violates(boxes[:, 3:6])
    if sizes.any():
        col = 3 + int(np.flatnonzero(sizes.any(axis=0))[0])
        raise _fail(topic, frame, BOX_FIELDS[col], f"{_SIZES.problem} {_first(sizes[:, col - 3])}")
    yaw_bad = _YAW.violates(boxes[:, 6])
    if yaw_bad.any():
        raise _fail(topic, frame, "yaw_rad", f"{_YAW.problem} {_first(yaw_bad)}")


def _check_scalar(spec: c.TopicSpec, frame: int, name: str, value: float) -> None:
    """A finite scalar held to its field's check; the message shows the value."""
    check = _SCALAR_CHECKS[spec.topic][name]
    if check is not None and not check.holds(value):
        raise _fail(spec.topic, frame, name, f"{check.problem}, got {value}")


def _number(spec: c.TopicSpec, frame: int, name: str, value: Any) -> float:
    """``value`` as a finite float (its field's bounds are not checked yet)."""
    try:
        val = float(value)
    except (TypeError, ValueError) as exc:
        raise _fail(spec.topic, frame, name, f"expected a number, got {value!r}") from exc
    if not math.isfinite(val):
        raise _fail(spec.topic, frame, name, f"non-finite value {val}")
    return val


def _finite(spec: c.TopicSpec, frame: int, name: str, value: Any) -> float:
    """``value`` as a finite float held to its field's check."""
    val = _number(spec, frame, name, value)
    _check_scalar(spec, frame, name, val)
    return val


def _class_names(topic: str, frame: int, classes: Any, n: int) -> list[str]:
    arr = np.asarray(classes)
    if arr.shape != (n,):
        raise _fail(topic, frame, "class", f"expected {n} classes, got shape {arr.shape}")
    if arr.dtype.kind in "iu":
        if n and (arr.min() < 0 or arr.max() >= len(c.CLASSES)):
            bad = (arr < 0) | (arr >= len(c.CLASSES))
            raise _fail(topic, frame, "class", f"unknown class code {int(arr[bad][0])} {_first(bad)}")
        return [_CLASS_NAMES[i] for i in arr.tolist()]
    names = arr.tolist()
    unknown = np.array([name not in _CLASS_INDEX for name in names], dtype=bool)
    if unknown.any():
        raise _fail(topic, frame, "class", f"{c.unknown_value('class', names[int(np.flatnonzero(unknown)[0])])} "
                    f"{_first(unknown)}")
    return [str(x) for x in names]


def _int_column(topic: str, frame: int, field: str, value: Any, n: int) -> list[int]:
    arr = np.asarray(value)
    if arr.shape != (n,):
        raise _fail(topic, frame, field, f"expected {n} values, got shape {arr.shape}")
    if arr.dtype.kind == "u" or (arr.dtype.kind == "i" and (not n or arr.min() >= 0)):
        return arr.tolist()  # the common case: integers, none negative
    integral = arr.dtype.kind in "iu" or (
        arr.dtype.kind == "f" and bool(np.all(np.isfinite(arr))) and not np.any(arr != np.round(arr)))
    if arr.size and not integral:
        raise _fail(topic, frame, field, "expected integers")
    ints = arr.astype(np.int64)
    if (ints < 0).any():
        raise _fail(topic, frame, field, f"must be >= 0 {_first(ints < 0)}")
    return ints.tolist()


def _lidar_body(points: np.ndarray) -> dict[str, Any]:
    """The body of a ``/lidar/points`` message: (P, 4) float32 x, y, z, intensity as base64."""
    return {"num_points": int(points.shape[0]), "point_format": c.POINT_FORMAT,
            "data": base64.b64encode(points.tobytes()).decode("ascii")}


# An empty cloud's message less its three one-digit numbers: what every cloud's message holds besides its
# frame index, log time, point count and base64 (``_emit`` puts the header first; orjson writes no spaces).
_LIDAR_FIXED = len(orjson.dumps({"frame_idx": 0, "timestamp_ns": 0, **_lidar_body(np.zeros((0, 4), "<f4"))})) - 3


def lidar_points_from_size(data_bytes: int, frame_idx: int, timestamp_ns: int) -> int | None:
    """The point count of a ``loopgap.PointCloud`` message as :meth:`EpisodeWriter.write_lidar` encodes it,
    from its size alone (ingest measures clouds through the MessageIndex and never decompresses them).

    The message is compact JSON ``{"frame_idx":K,"timestamp_ns":T,"num_points":N,"point_format":
    "xyzi-f32le","data":"<base64 of 16 N bytes>"}`` and base64 takes ``4 ceil(16 N / 3)`` characters, so for
    each possible digit count of N the size fixes N; the digit count must then agree.

    Returns:
        N, or None when no N fits (not the loopgap writer's encoding).
    """
    rest = data_bytes - _LIDAR_FIXED - len(str(frame_idx)) - len(str(timestamp_ns))
    for digits in range(1, 12):
        b64 = rest - digits
        if b64 < 0 or b64 % 4:
            continue
        # 4 ceil(16N/3) = b64  <=>  16N in (3 (b64/4 - 1), 3 b64/4]
        hi = 3 * (b64 // 4)
        n = hi // 16
        if n * 16 > 3 * (b64 // 4 - 1) and len(str(n)) == digits:
            return n
    return None


class EpisodeWriter:
    """Context manager that records one episode.

    Example:
        >>> meta = EpisodeMeta(model="pointpillars@72h", route_id=3, town="Town01")  # doctest: +SKIP
        >>> with EpisodeWriter("ep.mcap", meta) as w:                                  # doctest: +SKIP
        ...     w.write_route(0, route_id=3, town="Town01", x_m=xs, y_m=ys, target_speed_mps=v)
        ...     for k in range(n_frames):
        ...         w.write_ego(k, x_m=..., y_m=..., yaw_rad=..., speed_mps=...)
        ...         w.write_ground_truth(k, ids=ids, classes=cls, boxes=boxes, velocities=vel)
        ...         w.write_detections(k, classes=dcls, boxes=dboxes, scores=scores)
        ...     w.write_outcome(k, status="Completed", driving_score=100.0, ...)

    Args:
        path: Output file, or a binary stream.
        meta: Episode identity (the Metadata record).
        chunk_size_bytes: Target uncompressed size of the small-topic chunks.
        heavy_chunk_size_bytes: Target uncompressed size of the point-cloud chunks.
        flush_every_frames: The small-topic buffer is written at least this often (crash salvage bound).
        compression: ``zstd``, ``lz4`` or ``none``.
    """

    def __init__(
        self,
        path: str | Path | IO[bytes],
        meta: c.EpisodeMeta,
        *,
        chunk_size_bytes: int = 1 << 20,
        heavy_chunk_size_bytes: int = 4 << 20,
        flush_every_frames: int = 100,
        compression: str = "zstd",
    ) -> None:
        if not (math.isfinite(meta.hz) and meta.hz > 0):
            # inf passed ``hz > 0``, gave every frame log time 0, and the reader refuses the record it wrote.
            raise LogFormatError("metadata", None, "hz", f"must be a finite number > 0, got {meta.hz}")
        self.meta = meta
        self._own_stream = not hasattr(path, "write")
        self._path = str(path) if self._own_stream else "<stream>"
        self._stream: IO[bytes] = (
            open(path, "wb") if self._own_stream else path  # type: ignore[arg-type,assignment]  # noqa: SIM115
        )
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise LogFormatError("writer", None, "compression", f"unknown {compression!r} (zstd, lz4, none)")
        self._writer = Writer(self._stream, chunk_size=_NO_AUTO_CHUNK, compression=comp[compression])
        self._chunk_size = chunk_size_bytes
        self._flush_every = max(1, flush_every_frames)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._last_frame: dict[str, int] = {}
        self._pending: list[tuple[int, int, bytes]] = []
        self._heavy: list[tuple[int, int, bytes]] = []
        self._heavy_bytes = 0
        self._heavy_chunk_size = heavy_chunk_size_bytes
        self._pending_bytes = 0
        self._pending_since: int | None = None
        self._outcome_written = False
        self._closed = False
        self._writer.start(profile=c.PROFILE, library=c.LIBRARY)
        self._writer.add_metadata(c.METADATA_NAME, meta.to_metadata())
        # Channels are registered up front in contract order so that channel ids do not depend on which
        # topic happens to be written first (the golden file relies on it).
        for spec in c.TOPICS:
            if spec.required:
                self._channel(spec)

    # --- plumbing ------------------------------------------------------------------------------------------

    def _channel(self, spec: c.TopicSpec) -> int:
        cid = self._channels.get(spec.topic)
        if cid is None:
            sid = self._schemas.get(spec.schema_name)
            if sid is None:
                sid = self._writer.register_schema(
                    spec.schema_name, c.SCHEMA_ENCODING, orjson.dumps(c.json_schema(spec), option=orjson.OPT_SORT_KEYS)
                )
                self._schemas[spec.schema_name] = sid
            cid = self._writer.register_channel(
                spec.topic, c.MESSAGE_ENCODING, sid, {"schema_version": str(spec.version)})
            self._channels[spec.topic] = cid
        return cid

    def timestamp_ns(self, frame_idx: int) -> int:
        """Log time of a frame: ``round(frame_idx * 1e9 / hz)``."""
        return round(frame_idx * 1e9 / self.meta.hz)

    def _frame(self, spec: c.TopicSpec, frame_idx: int) -> int:
        if self._closed:
            raise LogFormatError(spec.topic, frame_idx, "frame_idx", "the writer is closed")
        if isinstance(frame_idx, bool) or not isinstance(frame_idx, int | np.integer):
            raise LogFormatError(spec.topic, None, "frame_idx", f"expected an integer, got {frame_idx!r}")
        frame_idx = int(frame_idx)
        if frame_idx < 0:
            raise LogFormatError(spec.topic, frame_idx, "frame_idx", "must be >= 0")
        last = self._last_frame.get(spec.topic)
        if spec.per_frame and last is not None and frame_idx <= last:
            raise LogFormatError(spec.topic, frame_idx, "frame_idx", f"must increase (previous frame {last})")
        if not spec.per_frame and last is not None and frame_idx < last:
            raise LogFormatError(spec.topic, frame_idx, "frame_idx", f"must not decrease (previous frame {last})")
        return frame_idx

    def _emit(self, spec: c.TopicSpec, frame_idx: int, body: dict[str, Any]) -> None:
        ts = self.timestamp_ns(frame_idx)
        message = {"frame_idx": frame_idx, "timestamp_ns": ts, **body}
        data = orjson.dumps(message)
        cid = self._channel(spec)
        self._last_frame[spec.topic] = frame_idx
        if spec.heavy:
            # Clouds are buffered apart from the small topics and written as chunks of their own, a few MiB
            # each: a box reader skips them through the chunk index, and fewer, larger cloud chunks keep that
            # index (which every reader parses) short.
            self._heavy.append((cid, ts, data))
            self._heavy_bytes += len(data)
            if self._heavy_bytes >= self._heavy_chunk_size:
                self._write_chunk(self._heavy)
                self._heavy_bytes = 0
            return
        self._pending.append((cid, ts, data))
        self._pending_bytes += len(data)
        if self._pending_since is None:
            self._pending_since = frame_idx
        if self._pending_bytes >= self._chunk_size or frame_idx - self._pending_since >= self._flush_every:
            self.flush()

    def _write_chunk(self, messages: list[tuple[int, int, bytes]]) -> None:
        """Write buffered messages as one chunk (mcap's chunk builder is empty between calls)."""
        if not messages:
            return
        for cid, ts, data in messages:
            self._writer.add_message(cid, ts, data, ts)
        messages.clear()
        self._writer.flush()

    def flush(self) -> None:
        """Write the buffered clouds and small-topic messages as chunks of their own and flush the stream."""
        self._write_chunk(self._heavy)
        self._heavy_bytes = 0
        self._write_chunk(self._pending)
        self._pending_bytes = 0
        self._pending_since = None

    # --- topics --------------------------------------------------------------------------------------------

    def write_route(
        self,
        frame_idx: int,
        *,
        route_id: str | int,
        town: str,
        x_m: Sequence[float] | np.ndarray,
        y_m: Sequence[float] | np.ndarray,
        target_speed_mps: Sequence[float] | np.ndarray,
        length_m: float | None = None,
    ) -> None:
        """Write the route polyline (world frame). ``length_m`` defaults to the polyline's length; ``route_id``
        is written as :func:`loopgap.routes.route_id` reads it (an index 3 as ``RouteScenario_3``)."""
        spec = c.ROUTE
        frame_idx = self._frame(spec, frame_idx)
        x = _as_float_array(spec.topic, frame_idx, "x_m", x_m, ())
        y = _as_float_array(spec.topic, frame_idx, "y_m", y_m, ())
        v = _as_float_array(spec.topic, frame_idx, "target_speed_mps", target_speed_mps, ())
        if not (x.shape == y.shape == v.shape) or x.size < 2:
            raise _fail(spec.topic, frame_idx, "x_m", f"x, y, target speed need equal length >= 2, got "
                        f"{x.size}, {y.size}, {v.size}")
        for name, arr in (("x_m", x), ("y_m", y), ("target_speed_mps", v)):
            if not np.isfinite(arr).all():
                raise _fail(spec.topic, frame_idx, name, f"non-finite value {_first(~np.isfinite(arr))}")
        speed_bad = _ROUTE_SPEED.violates(v)
        if speed_bad.any():
            raise _fail(spec.topic, frame_idx, "target_speed_mps", f"{_ROUTE_SPEED.problem} {_first(speed_bad)}")
        length = _finite(spec, frame_idx, "length_m",
                         np.hypot(np.diff(x), np.diff(y)).sum() if length_m is None else length_m)
        try:
            route = routes.route_id(route_id)
        except routes.RouteIdError as exc:
            raise _fail(spec.topic, frame_idx, "route_id", str(exc)) from None
        self._emit(spec, frame_idx, {"route_id": route, "town": str(town), "length_m": length,
                                     "x_m": x.tolist(), "y_m": y.tolist(), "target_speed_mps": v.tolist()})

    def write_ego(
        self,
        frame_idx: int,
        *,
        x_m: float,
        y_m: float,
        yaw_rad: float,
        speed_mps: float,
        steer: float = 0.0,
        throttle: float = 0.0,
        brake: float = 0.0,
    ) -> None:
        """Write the ego state (world frame)."""
        spec = c.EGO_STATE
        frame_idx = self._frame(spec, frame_idx)
        values = {"x_m": x_m, "y_m": y_m, "yaw_rad": yaw_rad, "speed_mps": speed_mps, "steer": steer,
                  "throttle": throttle, "brake": brake}
        body = {name: _number(spec, frame_idx, name, value) for name, value in values.items()}
        for name, val in body.items():  # after every value is known finite, in field order
            _check_scalar(spec, frame_idx, name, val)
        self._emit(spec, frame_idx, body)

    def _box_body(
        self, spec: c.TopicSpec, frame_idx: int, classes: Any, boxes: Any, velocities: Any, nullable_vel: bool
    ) -> tuple[dict[str, Any], int]:
        b = _as_float_array(spec.topic, frame_idx, "boxes", boxes, (7,))
        n = b.shape[0]
        _check_boxes(spec.topic, frame_idx, b)
        names = _class_names(spec.topic, frame_idx, classes, n)
        if velocities is None:
            if not nullable_vel:
                raise _fail(spec.topic, frame_idx, "vx_mps", "velocities are required on this topic")
            vel = np.full((n, 2), np.nan)
        else:
            vel = _as_float_array(spec.topic, frame_idx, "velocities", velocities, (2,))
            if vel.shape[0] != n:
                raise _fail(spec.topic, frame_idx, "vx_mps", f"has {vel.shape[0]} rows but there are {n} boxes")
        # Velocities carry no check but finiteness, which one isfinite pass settles faster than bounds.
        if not (nullable_vel and velocities is None) and not np.isfinite(vel).all():
            if np.isinf(vel).any():
                raise _fail(spec.topic, frame_idx, "vx_mps" if np.isinf(vel[:, 0]).any() else "vy_mps",
                            "infinite value")
            nan = np.isnan(vel)
            if nan.any() and not nullable_vel:
                col = 0 if nan[:, 0].any() else 1
                raise _fail(spec.topic, frame_idx, _VEL_FIELDS[col], f"NaN {_first(nan[:, col])}")
        body: dict[str, Any] = {"class": names}
        # One tolist per array, not per column: the values (and so the bytes) are the same.
        body.update(zip(BOX_FIELDS, b.T.tolist(), strict=True))
        # JSON has no NaN; orjson writes NaN as null, which is how the contract spells "unknown".
        body.update(zip(_VEL_FIELDS, vel.T.tolist(), strict=True))
        return body, n

    def write_ground_truth(self, frame_idx: int, *, ids: Any, classes: Any, boxes: Any, velocities: Any) -> None:
        """Write the ground-truth objects of a frame.

        Args:
            frame_idx: Frame index.
            ids: (N,) actor ids, >= 0.
            classes: (N,) class names, or integer codes into ``CLASSES``.
            boxes: (N, 7) x, y, z, length, width, height, yaw in the ego frame.
            velocities: (N, 2) vx, vy over ground in ego axes.
        """
        spec = c.GROUND_TRUTH
        frame_idx = self._frame(spec, frame_idx)
        body, n = self._box_body(spec, frame_idx, classes, boxes, velocities, nullable_vel=False)
        self._emit(spec, frame_idx, {"id": _int_column(spec.topic, frame_idx, "id", ids, n), **body})

    def write_detections(
        self, frame_idx: int, *, classes: Any, boxes: Any, scores: Any, velocities: Any = None
    ) -> None:
        """Write the detector output of a frame (after score threshold and NMS).

        Args:
            frame_idx: Frame index.
            classes: (N,) class names or codes.
            boxes: (N, 7) in the ego frame.
            scores: (N,) confidences in [0, 1].
            velocities: (N, 2), NaN where unknown; ``None`` means all unknown.
        """
        spec = c.DETECTIONS
        frame_idx = self._frame(spec, frame_idx)
        body, n = self._box_body(spec, frame_idx, classes, boxes, velocities, nullable_vel=True)
        s = _as_float_array(spec.topic, frame_idx, "score", scores, ())
        if s.shape[0] != n:
            raise _fail(spec.topic, frame_idx, "score", f"has {s.shape[0]} values but there are {n} boxes")
        if not _SCORES.ok(s):
            bad = ~np.isfinite(s) | c.CHECKS["unit"].violates(s)
            raise _fail(spec.topic, frame_idx, "score", f"must be finite and in [0, 1] {_first(bad)}")
        body["score"] = s.tolist()
        self._emit(spec, frame_idx, body)

    def write_tracks(
        self, frame_idx: int, *, track_ids: Any, classes: Any, boxes: Any, velocities: Any, ages: Any, hits: Any
    ) -> None:
        """Write the tracks the planner saw in a frame.

        Args:
            frame_idx: Frame index.
            track_ids: (N,) track ids.
            classes: (N,) class names or codes.
            boxes: (N, 7) in the ego frame.
            velocities: (N, 2) tracker velocity estimates.
            ages: (N,) frames since birth.
            hits: (N,) consecutive matched frames.
        """
        spec = c.TRACKS
        frame_idx = self._frame(spec, frame_idx)
        body, n = self._box_body(spec, frame_idx, classes, boxes, velocities, nullable_vel=False)
        self._emit(spec, frame_idx, {
            "track_id": _int_column(spec.topic, frame_idx, "track_id", track_ids, n),
            **body,
            "age": _int_column(spec.topic, frame_idx, "age", ages, n),
            "hits": _int_column(spec.topic, frame_idx, "hits", hits, n),
        })

    def write_waypoints(self, frame_idx: int, xy_m: Any, *, dt_s: float = 0.5, given: str = "perception") -> None:
        """Write a plan: (K, 2) waypoints in the ego frame, ``dt_s`` apart.

        Args:
            frame_idx: Frame index.
            xy_m: (K, 2) waypoints.
            dt_s: Time between waypoints.
            given: ``perception`` (``/planner/waypoints``) or ``ground_truth`` (``/planner/waypoints_gt``).
        """
        spec = {"perception": c.WAYPOINTS, "ground_truth": c.WAYPOINTS_GT}.get(given)
        if spec is None:
            raise LogFormatError("/planner/waypoints", frame_idx, "given",
                                 f"expected 'perception' or 'ground_truth', got {given!r}")
        frame_idx = self._frame(spec, frame_idx)
        wp = _as_float_array(spec.topic, frame_idx, "x_m", xy_m, (2,))
        if wp.shape[0] == 0:
            raise _fail(spec.topic, frame_idx, "x_m", "a plan needs at least one waypoint")
        if not np.isfinite(wp).all():
            col = 0 if not np.isfinite(wp[:, 0]).all() else 1
            bad = ~np.isfinite(wp[:, col])
            raise _fail(spec.topic, frame_idx, ("x_m", "y_m")[col], f"non-finite value {_first(bad)}")
        dt = _finite(spec, frame_idx, "dt_s", dt_s)
        xs, ys = wp.T.tolist()
        self._emit(spec, frame_idx, {"dt_s": dt, "x_m": xs, "y_m": ys})

    def write_event(
        self,
        frame_idx: int,
        type: str,  # noqa: A002 - the contract's field name
        *,
        x_m: float,
        y_m: float,
        actor_id: int = -1,
        penalty: float = 1.0,
        description: str = "",
    ) -> None:
        """Write an infraction or termination event (position in the world frame)."""
        spec = c.EVENTS
        frame_idx = self._frame(spec, frame_idx)
        if type not in c.ALLOWED["event"]:
            raise _fail(spec.topic, frame_idx, "type", c.unknown_value("event", type))
        if not (np.isfinite(x_m) and np.isfinite(y_m)):
            raise _fail(spec.topic, frame_idx, "x_m", "non-finite position")
        self._emit(spec, frame_idx, {"type": type, "actor_id": int(actor_id), "x_m": float(x_m), "y_m": float(y_m),
                                     "penalty": _finite(spec, frame_idx, "penalty", penalty),
                                     "description": str(description)})

    def write_outcome(
        self,
        frame_idx: int,
        *,
        status: str,
        driving_score: float,
        route_completion: float,
        infraction_penalty: float,
        route_length_m: float,
        duration_s: float,
        collisions_vehicle: int = 0,
        collisions_pedestrian: int = 0,
        collisions_static: int = 0,
        red_light: int = 0,
        stop_sign: int = 0,
        route_deviation: int = 0,
        blocked: int = 0,
        timeout: int = 0,
    ) -> None:
        """Write the episode outcome (once, at the end). Scores follow the leaderboard: DS and RC in [0, 100]."""
        spec = c.OUTCOME
        frame_idx = self._frame(spec, frame_idx)
        if self._outcome_written:
            raise _fail(spec.topic, frame_idx, "status", "the outcome was already written")
        if status not in c.ALLOWED["status"]:
            raise _fail(spec.topic, frame_idx, "status", c.unknown_value("status", status))
        body: dict[str, Any] = {"status": status}
        for name, value in (("driving_score", driving_score), ("route_completion", route_completion),
                            ("infraction_penalty", infraction_penalty)):
            body[name] = _finite(spec, frame_idx, name, value)
        counts = {"collisions_vehicle": collisions_vehicle, "collisions_pedestrian": collisions_pedestrian,
                  "collisions_static": collisions_static, "red_light": red_light, "stop_sign": stop_sign,
                  "route_deviation": route_deviation, "blocked": blocked, "timeout": timeout}
        for name, value in counts.items():
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
                raise _fail(spec.topic, frame_idx, name, f"must be an integer >= 0, got {value!r}")
            body[name] = int(value)
        body["route_length_m"] = _finite(spec, frame_idx, "route_length_m", route_length_m)
        body["duration_s"] = _finite(spec, frame_idx, "duration_s", duration_s)
        self._emit(spec, frame_idx, body)
        self._outcome_written = True

    def write_lidar(self, frame_idx: int, points: Any) -> None:
        """Write a point cloud: (P, 4) x, y, z (ego frame, m) and intensity, stored as float32."""
        spec = c.LIDAR
        frame_idx = self._frame(spec, frame_idx)
        pts = _as_float_array(spec.topic, frame_idx, "data", points, (4,)).astype("<f4")
        if not np.isfinite(pts).all():
            raise _fail(spec.topic, frame_idx, "data", "non-finite point")
        self._emit(spec, frame_idx, _lidar_body(pts))

    def write_foxglove(self, frame_idx: int, scene_update: dict[str, Any]) -> None:
        """Write a JSON ``foxglove.SceneUpdate`` for viewing the episode in Foxglove (not part of the contract)."""
        if c.FOXGLOVE_TOPIC not in self._channels:
            sid = self._writer.register_schema("foxglove.SceneUpdate", c.SCHEMA_ENCODING,
                                               orjson.dumps(_FOXGLOVE_SCHEMA, option=orjson.OPT_SORT_KEYS))
            self._channels[c.FOXGLOVE_TOPIC] = self._writer.register_channel(c.FOXGLOVE_TOPIC, c.MESSAGE_ENCODING, sid)
        ts = self.timestamp_ns(frame_idx)
        self._pending.append((self._channels[c.FOXGLOVE_TOPIC], ts, orjson.dumps(scene_update)))
        self._pending_bytes += len(self._pending[-1][2])

    # --- lifecycle -----------------------------------------------------------------------------------------

    def close(self) -> None:
        """Flush, write the summary and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.flush()
            self._writer.finish()
        finally:
            if self._own_stream:
                self._stream.close()

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        # On an exception the episode still gets a readable file: everything written so far plus a summary.
        # It has no outcome, which ``loopgap validate`` reports and ingest marks as incomplete.
        self.close()
