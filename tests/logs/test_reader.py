"""The one MCAP reader (``logs/reader``) as ``read_log`` and the writer's side of it.

Its conformance against mcap's own library, over every writer option, is ``tests/ingest/test_mcap_interop.py``;
its salvage under damage is the fuzz suite (``tests/fuzz``).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.writer import Writer

from loopgap.errors import LogFormatError, LogReadError
from loopgap.logs import EpisodeMeta, EpisodeWriter, read_log, reader
from loopgap.logs import contract as c
from loopgap.logs.writer import lidar_points_from_size


def test_topic_filtered_read_skips_every_chunk_without_the_topic_12(tmp_path: Path, episode_factory: Any,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    # Regression (issue 12): read_log with a topic filter decompressed every chunk (0.004 s -> 0.23 s for
    # /events of a 63 MB LiDAR log); the chunk index now says which chunks hold the topic.
    path = tmp_path / "ep.mcap"
    episode_factory(path, frames=40, flush_every_frames=10)
    whole = read_log(path)
    opened: list[int] = []
    real = reader._decompress

    def spy(mv: memoryview, ci: Any, *args: Any) -> bytes:
        opened.append(ci.chunk_start_offset)
        return real(mv, ci, *args)

    monkeypatch.setattr(reader, "_decompress", spy)
    events = read_log(path, topics=[c.EVENTS.topic])
    assert [m.data for m in events.messages] == [m.data for m in whole.messages if m.topic == c.EVENTS.topic]
    assert len(events.messages) == 1 and not events.truncated
    assert events.schemas == whole.schemas, "every topic's schema, whatever was read"
    assert len(opened) == 1, "only the chunk holding the event"
    opened.clear()
    boxes = read_log(path, topics=[c.GROUND_TRUTH.topic])
    assert len(boxes.messages) == 40 and opened, "box chunks are read"
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    lidar_id = next(i for i, ch in summary.channels.items() if ch.topic == c.LIDAR.topic)
    lidar_chunks = {ci.chunk_start_offset for ci in summary.chunk_indexes
                    if set(ci.message_index_offsets) == {lidar_id}}
    assert lidar_chunks and not lidar_chunks & set(opened), "no cloud is decompressed for a box read"


def test_unfiltered_read_walks_the_data_section_like_validate(tmp_path: Path, episode_factory: Any) -> None:
    path = tmp_path / "ep.mcap"
    episode_factory(path, frames=12)
    log = read_log(path)
    assert not log.truncated and log.summary_problem == ""
    assert log.metadata is not None and log.metadata["model"] == "pointpillars@80h"
    assert [m.log_time for m in log.messages] == sorted(m.log_time for m in log.messages)
    assert {m.topic for m in log.messages} == {t.topic for t in c.TOPICS}


def test_message_before_its_channel_is_one_line_12(tmp_path: Path) -> None:
    # The data section holds a message whose channel record never came (its opcode made unknown, which a
    # reader must skip): validate's reader refused it before the readers were one, and still does.
    b = io.BytesIO()
    w = Writer(b, use_chunking=False)
    w.start()
    sid = w.register_schema("s", "jsonschema", b"{}")
    cid = w.register_channel("/a", "json", sid)
    w.add_message(cid, 1, b"{}", 1)
    w.finish()
    buf = bytearray(b.getvalue())
    p = 8
    while buf[p] != Opcode.CHANNEL:
        p += 9 + int.from_bytes(buf[p + 1:p + 9], "little")
    buf[p] = 0x80  # a private opcode: skipped
    path = tmp_path / "orphan.mcap"
    path.write_bytes(bytes(buf))
    with pytest.raises(LogReadError, match=f"message on channel {cid} before its channel record"):
        read_log(path)


def test_lidar_size_rule_inverts_the_writer(tmp_path: Path) -> None:
    out = io.BytesIO()
    with EpisodeWriter(out, EpisodeMeta(model="m@1", route_id=0, town="T")) as w:
        for k, n in enumerate((0, 1, 2, 3, 99, 1000, 12345)):
            w.write_lidar(k * 997, np.zeros((n, 4)))
    path = tmp_path / "l.mcap"
    path.write_bytes(out.getvalue())
    msgs = read_log(path, topics=[c.LIDAR.topic]).messages
    assert len(msgs) == 7
    for m, n in zip(msgs, (0, 1, 2, 3, 99, 1000, 12345), strict=True):
        frame = m.log_time // 100_000_000
        assert lidar_points_from_size(len(m.data), frame, m.log_time) == n


def test_steer_outside_its_range_is_refused_by_the_contract_table_12() -> None:
    # The writer refused |steer| > 1 on its own; the contract's table now says so for validate and ingest too.
    w = EpisodeWriter(io.BytesIO(), EpisodeMeta(model="m@1", route_id=0, town="T"))
    with pytest.raises(LogFormatError, match=r"field 'steer': must be in \[-1, 1\], got 1.5"):
        w.write_ego(0, x_m=0, y_m=0, yaw_rad=0, speed_mps=1, steer=1.5)
    assert next(f for f in c.EGO_STATE.fields if f.name == "steer").check == "signed_unit"
