"""One episode log to the rows of every base table (pure in-memory conversion; no store IO here).

Input is the file's bytes; output is an :class:`EpisodeTables` with one Arrow table per base table and the
episode's identity and status. Problems that make the file unusable raise
:class:`~loopgap.errors.CorruptLogError` with one line naming the file and what is wrong.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import orjson
import pyarrow as pa
import pyarrow.compute as pc

from loopgap import routes
from loopgap.errors import CorruptLogError, LogFormatError
from loopgap.ingest.adapters import ADAPTERS, adapter_for
from loopgap.ingest.columns import Decoded, decode_topic
from loopgap.logs import contract as c
from loopgap.logs.reader import LogFile, RawLog, read_raw
from loopgap.logs.writer import lidar_points_from_size

#: Topics decoded into tables (LiDAR is only measured).
DECODED_TOPICS = (c.EGO_STATE, c.ROUTE, c.GROUND_TRUTH, c.DETECTIONS, c.TRACKS, c.WAYPOINTS, c.WAYPOINTS_GT,
                  c.EVENTS, c.OUTCOME)
#: Which base table each adapter-capable table name maps onto, with its native topic.
ADAPTABLE = {"detections": c.DETECTIONS, "ground_truth": c.GROUND_TRUTH, "tracks": c.TRACKS}
_EGO_RENAME = {"x_m": "ego_x_m", "y_m": "ego_y_m", "yaw_rad": "ego_yaw_rad"}


@dataclass
class EpisodeTables:
    """The rows one log contributes, with its identity and completeness."""

    meta: c.EpisodeMeta
    contract_version: int
    tables: dict[str, pa.Table] = field(default_factory=dict)
    truncated: bool = False
    has_outcome: bool = False
    notes: list[str] = field(default_factory=list)
    #: Why the file's summary was not used (see :attr:`RawLog.summary_problem`), or ''.
    summary_problem: str = ""

    @property
    def status(self) -> str:
        """``ok``, or ``incomplete`` for a truncated file, one whose summary is damaged or one without an outcome.

        A damaged summary leaves the data it describes unconfirmed, so such an episode stays out of the
        correlations though every message of its data section was read.
        """
        return "incomplete" if self.truncated or self.summary_problem or not self.has_outcome else "ok"


def _schema_version(ch_schema_data: bytes, ch_metadata: dict[str, str]) -> int | None:
    if "schema_version" in ch_metadata:
        try:
            return int(ch_metadata["schema_version"])
        except ValueError:
            return None
    try:
        v = orjson.loads(ch_schema_data).get("version")
    except (orjson.JSONDecodeError, AttributeError):
        return None
    return v if isinstance(v, int) else None


_ROUTE_IN_NAME = re.compile(r"(\d+)(?!.*\d)")


def _foreign_meta(path: str) -> c.EpisodeMeta:
    """Identity of a log without a ``loopgap.episode`` record: model from its directory, route from its name."""
    p = Path(path)
    m = _ROUTE_IN_NAME.search(p.stem)
    route = routes.route_id(int(m.group(1)) if m else 0)  # the digits in its name, as an index
    return c.EpisodeMeta(model=p.parent.name or "unknown", route_id=route, town="",
                         hz=10.0, planner="", source="foreign")


def _const(value: object, n: int, t: pa.DataType) -> pa.Array:
    """A column holding one value ``n`` times, without a Python list of ``n`` items.

    ``pa.repeat`` fills the buffers in C++, cheaper than casting a one-entry dictionary to a plain column.
    """
    return pa.repeat(pa.scalar(value, t), n)


def _with_keys(table: pa.Table, episode_id: str, meta: c.EpisodeMeta) -> pa.Table:
    n = table.num_rows
    keys = {"episode_id": _const(episode_id, n, pa.string()), "model": _const(meta.model, n, pa.string()),
            "route_id": _const(meta.route_id, n, pa.string())}
    cols = {**keys, **{name: table.column(name) for name in table.schema.names if name not in keys}}
    return pa.table(cols)


def _frame_map(frames: np.ndarray, stamps: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Frame index of each log time (exact timestamp match), -1 where none."""
    if frames.size == 0 or times.size == 0:
        return np.full(times.size, -1, dtype=np.int64)
    order = np.argsort(stamps, kind="stable")
    s = stamps[order]
    pos = np.clip(np.searchsorted(s, times), 0, s.size - 1)
    hit = s[pos] == times
    return np.where(hit, frames[order][pos], -1)


def _counts_on(frames: np.ndarray, msg_frames: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    out = np.zeros(frames.size, dtype=np.int32)
    if msg_frames.size and frames.size:
        pos = np.searchsorted(frames, msg_frames)
        ok = (pos < frames.size) & (frames[np.minimum(pos, frames.size - 1)] == msg_frames)
        np.add.at(out, pos[ok], lengths[ok].astype(np.int32))
    return out


#: Topics only measured, never decoded.
HEAVY_TOPICS = frozenset({c.LIDAR.topic})


def convert(log: LogFile | bytes, path: str, episode_id: str,
            adapter_topics: dict[str, str] | None = None) -> EpisodeTables:
    """Convert one MCAP episode log into base-table rows.

    Args:
        log: The opened file (:class:`~loopgap.logs.reader.LogFile`), or its bytes.
        path: The file's path (error messages; identity of foreign logs).
        episode_id: The content hash.
        adapter_topics: ``[ingest] adapter_topics``: table name -> topic of a foreign encoding.

    Returns:
        The rows per table, identity and status.

    Raises:
        CorruptLogError: Not MCAP, corrupt, unknown versions, missing required topics, a bad message.
    """
    adapter_topics = dict(adapter_topics or {})
    unknown = sorted(set(adapter_topics) - set(ADAPTABLE))
    if unknown:
        raise CorruptLogError(path, f"[ingest] adapter_topics: unknown table {unknown[0]!r} "
                              f"(adaptable: {', '.join(ADAPTABLE)})")
    wanted = {s.topic for s in DECODED_TOPICS} | set(adapter_topics.values())
    if isinstance(log, LogFile):
        raw = log.read(wanted)
    else:
        raw = read_raw(log, path, wanted, set(HEAVY_TOPICS))
    if raw.truncated and not any(raw.payloads.values()):
        raise CorruptLogError(path, "truncated before the first complete chunk; nothing to salvage"
                              + (f" ({raw.stop_reason})" if raw.stop_reason else ""))
    _check_log_time_range(raw, path)
    # Adapters replace a native topic only where the native topic is absent.
    adapted = {table: topic for table, topic in adapter_topics.items()
               if topic in raw.channels and ADAPTABLE[table].topic not in raw.channels}
    native = raw.metadata is not None
    if native:
        try:
            meta = c.EpisodeMeta.from_metadata(raw.metadata)  # type: ignore[arg-type]
            contract_version = c.contract_version_of(raw.metadata)  # type: ignore[arg-type]
        except (KeyError, ValueError) as exc:
            raise CorruptLogError(path, f"metadata record {c.METADATA_NAME!r}: bad or missing key {exc}") from None
        if contract_version > c.CONTRACT_VERSION:
            raise CorruptLogError(path, f"unknown contract version {contract_version} "
                                  f"(this loopgap reads up to {c.CONTRACT_VERSION})")
    elif adapted:
        meta, contract_version = _foreign_meta(path), 0
    else:
        raise CorruptLogError(path, f"no {c.METADATA_NAME!r} metadata record: not a loopgap episode log "
                              "(map a foreign log's topics with [ingest] adapter_topics)")
    _check_versions(raw, path)
    if native:
        adapted_native = {ADAPTABLE[t].topic for t in adapted}
        missing = [t for t in c.REQUIRED_TOPICS
                   if t not in raw.channels and t != c.OUTCOME.topic and t not in adapted_native]
        if missing:
            raise CorruptLogError(path, f"required topics missing: {', '.join(missing)}")
    out = EpisodeTables(meta=meta, contract_version=contract_version, truncated=raw.truncated,
                        summary_problem=raw.summary_problem)
    if raw.truncated:
        out.notes.append(f"truncated, salvaged complete chunks ({raw.stop_reason or 'no summary'})")
    if raw.summary_problem:
        out.notes.append(f"damaged summary ({raw.summary_problem}): the file is not truncated; its data section "
                         "was read instead of the summary")
    try:
        _build(raw, out, episode_id, adapted, path)
    except LogFormatError as exc:
        raise CorruptLogError(path, f"message does not match its schema: {exc}") from None
    return out


def _check_versions(raw: RawLog, path: str) -> None:
    for spec in DECODED_TOPICS:
        ch = raw.channels.get(spec.topic)
        if ch is None:
            continue
        if ch.message_encoding != c.MESSAGE_ENCODING:
            raise CorruptLogError(path, f"topic {spec.topic}: message encoding {ch.message_encoding!r}, "
                                  f"expected {c.MESSAGE_ENCODING!r}")
        if ch.schema_name != spec.schema_name:
            raise CorruptLogError(path, f"topic {spec.topic}: schema {ch.schema_name!r}, expected {spec.schema_name!r}")
        version = _schema_version(ch.schema_data, ch.metadata)
        supported = c.SCHEMA_VERSIONS[spec.schema_name]
        if version not in supported:
            raise CorruptLogError(path, f"topic {spec.topic}: unknown schema version {version} of "
                                  f"{spec.schema_name} (supported: {', '.join(map(str, supported))})")


#: ``timestamp_ns`` is an int64 column; MCAP log times are uint64.
_MAX_LOG_TIME_NS = (1 << 63) - 1


def _check_log_time_range(raw: RawLog, path: str) -> None:
    """Refuse log times that ``timestamp_ns`` (int64) cannot hold; a valid MCAP may use all of uint64.

    Raises:
        CorruptLogError: The first such time, with its topic when a message has it.
    """
    for topic, times in raw.log_times.items():
        if times and max(times) > _MAX_LOG_TIME_NS:
            i = next(i for i, x in enumerate(times) if x > _MAX_LOG_TIME_NS)
            raise CorruptLogError(path, f"topic {topic}: message {i} has log time {times[i]} ns, beyond the int64 "
                                  f"range of timestamp_ns (max {_MAX_LOG_TIME_NS})")
    for name in ("start_ns", "end_ns"):
        value = getattr(raw, name)
        if value is not None and value > _MAX_LOG_TIME_NS:
            raise CorruptLogError(path, f"a message has log time {value} ns, beyond the int64 range of "
                                  f"timestamp_ns (max {_MAX_LOG_TIME_NS})")


def _sorted_payloads(raw: RawLog, topic: str) -> list[bytes]:
    """A topic's payloads in log-time order (chunks are read in file order, which need not be time order)."""
    payloads, times = raw.payloads.get(topic, []), raw.log_times.get(topic, [])
    t = np.asarray(times, dtype=np.int64)
    if t.size > 1 and (np.diff(t) < 0).any():
        return [payloads[i] for i in np.argsort(t, kind="stable")]
    return payloads


def _build(raw: RawLog, out: EpisodeTables, episode_id: str, adapted: dict[str, str], path: str) -> None:
    meta = out.meta
    # The route's id comes from the metadata record (``meta``), where it is checked; the /route message's copy,
    # a string or an older log's integer, is not parsed (the validator checks it).
    decoded = {spec.topic: decode_topic(spec, _sorted_payloads(raw, spec.topic),
                                        skip=frozenset({"route_id"}) if spec is c.ROUTE else frozenset())
               for spec in DECODED_TOPICS}
    for topic, d in decoded.items():
        _check_log_times(topic, d, raw.log_times.get(topic, []))
    if raw.truncated:
        decoded = _cut_at_last_whole_frame(decoded, adapted)
    ego = decoded[c.EGO_STATE.topic].messages
    ego_frames = ego.column("frame_idx").to_numpy()
    ego_stamps = ego.column("timestamp_ns").to_numpy()

    boxes: dict[str, pa.Table] = {}
    per_msg: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for table, spec in ADAPTABLE.items():
        if table in adapted:
            topic = adapted[table]
            ch = raw.channels[topic]
            adapter = adapter_for(ch.schema_name, ch.message_encoding, path, topic)
            times = np.asarray(raw.log_times[topic], dtype=np.int64)
            order = np.argsort(times, kind="stable")
            frames = _frame_map(ego_frames, ego_stamps, times[order])
            if ego_frames.size == 0:
                frames = np.arange(times.size, dtype=np.int64)  # a foreign log: frames are messages
            exploded, lengths = ADAPTERS[adapter](
                [raw.payloads[topic][i] for i in order], ch.schema_data, ch.schema_name, times[order], frames, table)
            boxes[table] = exploded
            per_msg[table] = (frames, lengths)
            out.notes.append(f"{table} from {topic} via the {adapter} adapter")
        else:
            d = decoded[spec.topic]
            boxes[table] = d.flat  # type: ignore[assignment]  # box topics always have list fields
            per_msg[table] = (d.frames, d.lengths)

    # frames: one per ego frame; a foreign log without ego state gets one per box-topic frame.
    if ego.num_rows:
        frames_t = ego.rename_columns([_EGO_RENAME.get(n, n) for n in ego.schema.names])
    else:
        fr = np.unique(np.concatenate([per_msg[t][0] for t in per_msg] + [np.zeros(0, np.int64)]))
        stamps = np.full(fr.size, 0, dtype=np.int64)
        for table in per_msg:
            if boxes[table].num_rows:
                bf = boxes[table].column("frame_idx").to_numpy()
                bt = boxes[table].column("timestamp_ns").to_numpy()
                stamps[np.searchsorted(fr, bf)] = bt
        frames_t = pa.table({"frame_idx": pa.array(fr), "timestamp_ns": pa.array(stamps)})
    if not frames_t.num_rows:
        raise CorruptLogError(path, "the episode has no frames (no message on "
                              + (f"{c.EGO_STATE.topic})" if not adapted else f"{', '.join(adapted.values())})"))
    fidx = frames_t.column("frame_idx").to_numpy()
    cols = {name: frames_t.column(name) for name in frames_t.schema.names}
    cols["n_ground_truth"] = pa.array(_counts_on(fidx, *per_msg["ground_truth"]))
    cols["n_detections"] = pa.array(_counts_on(fidx, *per_msg["detections"]))
    cols["n_tracks"] = pa.array(_counts_on(fidx, *per_msg["tracks"]))
    points, sizes = _lidar(raw, fidx, frames_t.column("timestamp_ns").to_numpy(), path)
    cols["lidar_points"], cols["lidar_bytes"] = points, sizes
    frames_table = pa.table(cols)

    wps = []
    for spec, given in ((c.WAYPOINTS, "perception"), (c.WAYPOINTS_GT, "ground_truth")):
        d = decoded[spec.topic]
        if not d.num_messages or d.flat is None:
            continue
        lengths = d.lengths
        flat = d.flat
        starts = np.repeat(np.cumsum(lengths) - lengths, lengths)
        flat = flat.append_column("dt_s", pa.array(np.repeat(d.messages.column("dt_s").to_numpy(), lengths)))
        flat = flat.append_column("given", _const(given, flat.num_rows, pa.string()))
        flat = flat.append_column("waypoint_idx", pa.array((np.arange(flat.num_rows) - starts).astype(np.int32)))
        wps.append(flat)
    waypoints = pa.concat_tables(wps) if wps else None

    outcome = decoded[c.OUTCOME.topic].messages
    if outcome.num_rows > 1:
        raise LogFormatError(c.OUTCOME.topic, outcome.column("frame_idx")[1].as_py(), "status",
                           "more than one outcome in the episode")
    out.has_outcome = outcome.num_rows == 1
    tables: dict[str, pa.Table] = {
        "frames": frames_table,
        "ground_truth": boxes["ground_truth"],
        "detections": boxes["detections"],
        "tracks": boxes["tracks"],
        "events": decoded[c.EVENTS.topic].messages,
    }
    if waypoints is not None:
        tables["waypoints"] = waypoints
    for name, t in list(tables.items()):
        tables[name] = _with_keys(t, episode_id, meta)
    if out.has_outcome:
        tables["outcomes"] = _outcome_row(outcome, decoded[c.EVENTS.topic].messages, episode_id, meta)
    route = decoded[c.ROUTE.topic]
    tables["episodes"] = _episode_row(raw, out, episode_id, frames_table.num_rows, route)
    out.tables = tables


def _check_log_times(topic: str, decoded: Decoded, log_times: list[int]) -> None:
    """``timestamp_ns`` must equal the message's MCAP log time (the contract), message for message.

    Raises:
        LogFormatError: The first message where they differ.
    """
    if not decoded.num_messages:
        return
    stamps = decoded.messages.column("timestamp_ns").to_numpy()
    times = np.sort(np.asarray(log_times, dtype=np.int64), kind="stable")  # the order the payloads were sorted in
    bad = stamps != times
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise LogFormatError(topic, int(decoded.frames[i]), "timestamp_ns",
                           f"{int(stamps[i])} differs from the MCAP log_time {int(times[i])}")


def _cut_at_last_whole_frame(decoded: dict[str, Decoded], adapted: dict[str, str]) -> dict[str, Decoded]:
    """Drop the frames after the last one every required per-frame topic reached.

    The recorder writes a frame's topics one after another, so the last salvaged chunk can end inside a
    frame (its ego state present, its detections lost); such a frame would look like one without objects.
    """
    required = [c.EGO_STATE, c.GROUND_TRUTH, c.DETECTIONS]
    required = [s for s in required if s.topic not in {ADAPTABLE[t].topic for t in adapted}]
    lasts = [decoded[s.topic].frames.max() for s in required if decoded[s.topic].num_messages]
    if len(lasts) < len(required):
        return decoded
    cut = int(min(lasts))
    return {topic: d.up_to_frame(cut) for topic, d in decoded.items()}


def _lidar(raw: RawLog, frames: np.ndarray, stamps: np.ndarray, path: str) -> tuple[pa.Array, pa.Array]:
    """Per-frame point count and message size of the clouds, without decoding them."""
    n = frames.size
    times, sizes = raw.sizes.get(c.LIDAR.topic, ([], []))
    if not times:
        return pa.nulls(n, pa.int64()), pa.nulls(n, pa.int64())
    t = np.asarray(times, dtype=np.int64)
    s = np.asarray(sizes, dtype=np.int64)
    f = _frame_map(frames, stamps, t)
    inferred = np.array([lidar_points_from_size(int(b), int(k), int(ts)) if k >= 0 else None
                         for b, k, ts in zip(s, f, t, strict=True)], dtype=object)
    # The size rule holds for the loopgap writer's encoding; one decoded cloud per file checks it.
    sample = raw.heavy_sample.get(c.LIDAR.topic)
    trusted = False
    if sample is not None:
        try:
            msg = orjson.loads(sample)
            trusted = lidar_points_from_size(len(sample), int(msg["frame_idx"]), int(msg["timestamp_ns"])) \
                == int(msg["num_points"])
        except (orjson.JSONDecodeError, KeyError, TypeError, ValueError):
            trusted = False
    pos = np.searchsorted(frames, f)
    ok = (f >= 0) & (pos < n)
    pts = np.full(n, -1, dtype=np.int64)
    byt = np.full(n, -1, dtype=np.int64)
    byt[pos[ok]] = s[ok]
    if trusted:
        vals = np.array([-1 if v is None else v for v in inferred], dtype=np.int64)
        pts[pos[ok]] = vals[ok]
    return (pa.array(pts, mask=pts < 0), pa.array(byt, mask=byt < 0))


_OUTCOME_COLS = ("status", "driving_score", "route_completion", "infraction_penalty", "collisions_vehicle",
                 "collisions_pedestrian", "collisions_static", "red_light", "stop_sign", "route_deviation",
                 "blocked", "timeout", "route_length_m", "duration_s")


def _outcome_row(outcome: pa.Table, events: pa.Table, episode_id: str, meta: c.EpisodeMeta) -> pa.Table:
    row = {name: outcome.column(name) for name in _OUTCOME_COLS}
    # OutsideRouteLanesTest reports once, at the end, as an event (like the leaderboard's infraction list).
    outside = 0
    if events.num_rows and "type" in events.column_names:
        outside = int(pc.sum(pc.equal(events.column("type"), "outside_route_lanes")).as_py() or 0)
    collisions = pc.add(pc.add(row["collisions_vehicle"], row["collisions_pedestrian"]), row["collisions_static"])
    return pa.table({
        "episode_id": [episode_id], "model": [meta.model], "route_id": pa.array([meta.route_id], pa.string()),
        "repetition": pa.array([meta.repetition], pa.int32()), "origin": ["log"], "source_id": [episode_id],
        **row, "collisions": collisions, "outside_route_lanes": pa.array([outside], pa.int64()),
    })


def _episode_row(raw: RawLog, out: EpisodeTables, episode_id: str, n_frames: int, route: Decoded) -> pa.Table:
    m = out.meta
    lidar_frames = len(raw.sizes.get(c.LIDAR.topic, ([], []))[0])
    route_len = route.messages.column("length_m")[0].as_py() if route.num_messages else None
    vertices = int(route.lengths[0]) if route.num_messages else 0
    return pa.table({
        "episode_id": [episode_id], "model": [m.model], "route_id": pa.array([m.route_id], pa.string()),
        "town": [m.town], "repetition": pa.array([m.repetition], pa.int32()), "hz": [float(m.hz)],
        "detector": [m.detector], "planner": [m.planner], "source": [m.source], "seed": [m.seed],
        "contract_version": pa.array([out.contract_version], pa.int32()), "status": [out.status],
        "truncated": [out.truncated], "has_outcome": [out.has_outcome], "n_frames": [n_frames],
        "start_ns": pa.array([raw.start_ns], pa.int64()), "end_ns": pa.array([raw.end_ns], pa.int64()),
        "route_length_m": pa.array([route_len], pa.float64()), "route_vertices": [vertices],
        "lidar_frames": [lidar_frames],
    })
