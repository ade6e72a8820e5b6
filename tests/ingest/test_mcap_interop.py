"""The one hand-written reader (``logs/reader``) against mcap's own library, on files from other writers.

Every file here is valid MCAP written by mcap's Python ``Writer`` (every combination of its options), by
``mcap_ros2``'s writer or by the Foxglove SDK (Rust); each is read message for message against mcap's
``NonSeekingReader`` and must be read as whole (not truncated). Then the damage the reader must catch: a
summary whose CRC does not match, a chunk that declares (or holds) far more than its file, a bare magic.
"""

from __future__ import annotations

import io
import itertools
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path
from typing import Any

import foxglove
import pytest
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, IndexType, Writer
from mcap_ros2.writer import Writer as Ros2Writer

from loopgap.errors import LogReadError
from loopgap.ingest import ingest_paths
from loopgap.logs import read_log, validate_file
from loopgap.logs.contract import METADATA_NAME
from loopgap.logs.reader import LogFile, read_raw
from loopgap.store import open_store

TOPICS = {"/a", "/b", "/no_schema"}
HEAVY = {"/heavy"}
META = {"model": "other-writer", "route_id": "7"}


def _reference(buf: bytes) -> dict[str, list[tuple[int, int, int, bytes]]]:
    """(log time, publish time, sequence, data) per topic in file order, as mcap's own reader sees them."""
    out: dict[str, list[tuple[int, int, int, bytes]]] = {}
    for _, ch, m in NonSeekingReader(io.BytesIO(buf), validate_crcs=True).iter_messages(log_time_order=False):
        out.setdefault(ch.topic, []).append((m.log_time, m.publish_time, m.sequence, m.data))
    return out


def _schemas(buf: bytes) -> dict[str, tuple[str, str]]:
    out = {}
    for schema, ch, _ in NonSeekingReader(io.BytesIO(buf)).iter_messages(log_time_order=False):
        out[ch.topic] = (schema.name, schema.encoding) if schema else ("", "")
    return out


def _assert_same(buf: bytes, path: Path | None, what: str, metadata: dict[str, str] | None = None) -> None:
    """Our reader (on bytes, and through LogFile on disk) gives what mcap's reader gives, and calls it whole."""
    ref = _reference(buf)
    assert ref, what
    raws = [read_raw(buf, what, TOPICS, HEAVY)]
    if path is not None:
        path.write_bytes(buf)
        with LogFile(str(path), HEAVY) as log:
            raws.append(log.read(TOPICS))
    for raw in raws:
        assert not raw.truncated, f"{what}: read as truncated ({raw.stop_reason})"
        for topic in TOPICS:
            got = list(zip(raw.log_times[topic], raw.publish_times[topic], raw.sequences[topic],
                           raw.payloads[topic], strict=True))
            assert got == ref.get(topic, []), f"{what}: {topic}"
        measured = sorted(zip(*raw.sizes["/heavy"], strict=True))
        assert measured == sorted((t, len(d)) for t, _, _, d in ref.get("/heavy", [])), what
        assert {t: (ch.schema_name, ch.schema_encoding) for t, ch in raw.channels.items()} == _schemas(buf), what
        if metadata is not None:
            assert raw.metadata == metadata, what
    if path is not None:
        _assert_read_log_same(path, ref, what, metadata)


def _assert_read_log_same(path: Path, ref: dict[str, list[tuple[int, int, int, bytes]]], what: str,
                          metadata: dict[str, str] | None) -> None:
    """The public ``read_log`` (validate's reader) gives every message, in log-time order, and calls it whole.

    Regression (issue 11, defect 12, in loopgap.logs): it refused a chunked file whose summary does not repeat
    the channels, and called an unchunked or index-less file truncated.
    """
    log = read_log(path)
    assert not log.truncated, f"{what}: read_log calls it truncated ({log.stop_reason})"
    for topic, msgs in ref.items():
        want = sorted(((t, d) for t, _, _, d in msgs), key=lambda m: m[0])
        assert [(m.log_time, m.data) for m in log.messages if m.topic == topic] == want, f"{what}: {topic}"
    if metadata is not None:
        assert log.metadata == metadata, what


def _mcap_file(**options: Any) -> bytes:
    b = io.BytesIO()
    w = Writer(b, **options)
    w.start(profile="", library="test")
    w.add_metadata(METADATA_NAME, META)
    s1 = w.register_schema("test.A", "jsonschema", b'{"type": "object"}')
    s2 = w.register_schema("test.B", "jsonschema", b'{"type": "object", "version": 2}')
    channels = [w.register_channel("/a", "json", s1), w.register_channel("/b", "json", s2, {"k": "v"}),
                w.register_channel("/no_schema", "json", 0), w.register_channel("/heavy", "json", s1),
                w.register_channel("/other", "json", s1)]
    for i in range(60):
        cid = channels[i % len(channels)]
        # Log times not in file order, publish times and sequences of their own.
        w.add_message(cid, log_time=1_000 + (i * 37) % 60, data=b'{"i": %d, "pad": "%s"}' % (i, b"x" * (i % 7)),
                      publish_time=5_000 - i, sequence=i * 3)
    w.finish()
    return b.getvalue()


_MATRIX = list(itertools.product(
    [CompressionType.NONE, CompressionType.LZ4, CompressionType.ZSTD],
    [(True, 200), (True, 1 << 20), (False, 0)],
    [IndexType.ALL, IndexType.NONE, IndexType.CHUNK, IndexType.MESSAGE | IndexType.METADATA],
    [True, False], [True, False], [True, False], [True, False]))


@pytest.mark.parametrize(("compression", "chunking", "index_types", "repeat_channels", "repeat_schemas",
                          "use_statistics", "use_summary_offsets"), _MATRIX)
def test_every_mcap_writer_option_reads_as_mcap_reads_it(tmp_path: Path, compression: CompressionType,
                                                         chunking: tuple[bool, int], index_types: IndexType,
                                                         repeat_channels: bool, repeat_schemas: bool,
                                                         use_statistics: bool, use_summary_offsets: bool) -> None:
    use_chunking, chunk_size = chunking
    for enable_crcs, enable_data_crcs in itertools.product([True, False], repeat=2):
        options = dict(compression=compression, use_chunking=use_chunking, chunk_size=chunk_size or 1 << 20,
                       index_types=index_types, repeat_channels=repeat_channels, repeat_schemas=repeat_schemas,
                       use_statistics=use_statistics, use_summary_offsets=use_summary_offsets,
                       enable_crcs=enable_crcs, enable_data_crcs=enable_data_crcs)
        _assert_same(_mcap_file(**options), tmp_path / "f.mcap", repr(options), META)


def test_ros2_writer_file_reads_as_mcap_reads_it(tmp_path: Path) -> None:
    for compression in CompressionType:
        b = io.BytesIO()
        w = Ros2Writer(b, chunk_size=300, compression=compression)
        schema = w.register_msgdef("std_msgs/String", "string data")
        for i in range(40):
            w.write_message("/a" if i % 3 else "/b", schema, {"data": f"hello {i}"}, log_time=i * 10,
                            publish_time=i * 10 + 1, sequence=i)
        w.finish()
        _assert_same(b.getvalue(), tmp_path / "ros2.mcap", f"mcap_ros2 {compression}")


_FOXGLOVE = list(itertools.product([None, MCAPCompression.Lz4, MCAPCompression.Zstd], [True, False],
                                   [True, False], [True, False], [True, False], [True, False]))


@pytest.mark.parametrize(("compression", "use_chunks", "repeat_channels", "repeat_schemas", "indexes",
                          "statistics"), _FOXGLOVE)
def test_foxglove_sdk_file_reads_as_mcap_reads_it(tmp_path: Path, compression: Any, use_chunks: bool,
                                                  repeat_channels: bool, repeat_schemas: bool, indexes: bool,
                                                  statistics: bool) -> None:
    options = MCAPWriteOptions(compression=compression, use_chunks=use_chunks, chunk_size=256,
                               repeat_channels=repeat_channels, repeat_schemas=repeat_schemas,
                               emit_message_indexes=indexes, emit_chunk_indexes=indexes,
                               emit_statistics=statistics)
    ctx = foxglove.Context()
    b = io.BytesIO()
    writer = foxglove.open_mcap(b, context=ctx, writer_options=options)
    schema = foxglove.Schema(name="test.A", encoding="jsonschema", data=b'{"type": "object"}')
    a = foxglove.Channel("/a", schema=schema, message_encoding="json", context=ctx)
    heavy = foxglove.Channel("/heavy", schema=schema, message_encoding="json", context=ctx)
    for i in range(40):
        (heavy if i % 4 == 0 else a).log(b'{"i": %d}' % i, log_time=1_000 + i)
    writer.close()
    _assert_same(b.getvalue(), tmp_path / "fox.mcap", repr((compression, use_chunks, repeat_channels,
                                                            repeat_schemas, indexes, statistics)))


def _rewrite(src: Path, dst: Path, *, log_time: Any = None, **options: Any) -> None:
    """The same log (schemas, channels, metadata, messages) through mcap's Writer with other options;
    ``log_time(i, t)`` may change the log time of message ``i``."""
    buf = src.read_bytes()
    w = Writer(str(dst), **options)
    w.start()
    r = NonSeekingReader(io.BytesIO(buf))
    for m in r.iter_metadata():
        w.add_metadata(m.name, m.metadata)
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    for i, (schema, ch, msg) in enumerate(NonSeekingReader(io.BytesIO(buf)).iter_messages(log_time_order=False)):
        if ch.id not in channel_ids:
            if schema is not None and schema.id not in schema_ids:
                schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            channel_ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding,
                                                    schema_ids[schema.id] if schema else 0, ch.metadata)
        t = msg.log_time if log_time is None else log_time(i, msg.log_time)
        w.add_message(channel_ids[ch.id], t, msg.data, msg.publish_time, msg.sequence)
    w.finish()


def test_log_time_beyond_int64_is_one_clear_line(tmp_path: Path, make_episode: Any) -> None:
    # Regression (fuzz suite): MCAP log times are uint64; one >= 2**63 gave "cannot ingest (OverflowError:
    # Python int too large to convert to C long)". The good file beside it is still ingested.
    make_episode(tmp_path / "orig.mcap", frames=10)
    (tmp_path / "runs").mkdir()
    _rewrite(tmp_path / "orig.mcap", tmp_path / "runs" / "late.mcap",
             log_time=lambda i, t: t | (1 << 63) if i == 5 else t)
    _rewrite(tmp_path / "orig.mcap", tmp_path / "runs" / "good.mcap", chunk_size=4096)
    files = {Path(f.path).name: f for f in ingest_paths([tmp_path / "runs"], tmp_path / "store").files}
    assert files["good.mcap"].status == "ok"
    bad = files["late.mcap"]
    assert bad.action == "quarantined"
    assert "beyond the int64 range of timestamp_ns" in bad.error and "Error" not in bad.error, bad.error
    assert "\n" not in bad.error


@pytest.mark.parametrize("options", [
    {"repeat_channels": False},
    {"repeat_channels": False, "repeat_schemas": False, "chunk_size": 4096},
    {"use_chunking": False},
    {"index_types": IndexType.NONE},
    {"index_types": IndexType.CHUNK, "use_statistics": False},
    {"enable_data_crcs": True, "compression": CompressionType.LZ4},
    # Regression (fuzz suite): no Statistics and small chunks, the first of them holding only the messages
    # logged at time 0 (one message per chunk here), which declares start 0 and end 0 and was skipped:
    # start_ns came out as 1e8.
    {"use_statistics": False, "index_types": IndexType.NONE, "chunk_size": 1},
], ids=repr)
def test_simulator_log_rewritten_by_mcap_ingests_ok_and_validates(tmp_path: Path, make_episode: Any,
                                                                  options: dict[str, Any]) -> None:
    # Regression: with repeat_channels=False ingest said "required topics missing" and validate
    # "corrupt chunk: KeyError: 1"; unchunked or index-less files were stored as incomplete (truncated).
    make_episode(tmp_path / "orig.mcap", frames=30, lidar=True, flush_every_frames=10)
    (tmp_path / "runs").mkdir()
    log = tmp_path / "runs" / "ep.mcap"
    _rewrite(tmp_path / "orig.mcap", log, **options)
    (f,) = ingest_paths([tmp_path / "runs"], tmp_path / "store").files
    assert (f.action, f.status, f.error) == ("ingested", "ok", "")
    (o,) = ingest_paths([tmp_path / "orig.mcap"], tmp_path / "store0").files
    assert f.rows == o.rows
    times = [open_store(tmp_path / st).table("episodes").select("start_ns", "end_ns").collect().rows()
             for st in ("store", "store0")]
    assert times[0] == times[1]
    report = validate_file(log)
    assert report.ok, report.errors
    assert not report.truncated


# --- damage the reader must catch ------------------------------------------------------------------------


def _summary_start(buf: bytes) -> int:
    return int.from_bytes(buf[-8 - 20:-8 - 12], "little")


def _rename_in_summary(buf: bytes, old: bytes, new: bytes) -> bytes:
    """One changed byte in the summary's repeated channel record (the data section is left as it was)."""
    start = _summary_start(buf)
    at = buf.index(old, start)
    assert len(old) == len(new) and sum(x != y for x, y in zip(old, new, strict=True)) == 1
    return buf[:at] + new + buf[at + len(old):]


def test_flipped_summary_byte_is_not_a_silent_ok(tmp_path: Path, make_episode: Any) -> None:
    # Regression (issue 11, defect 3): one flipped byte in the summary renamed a channel;
    # /planner/waypoints_gt was dropped, ingest said ok and validate said valid.
    make_episode(tmp_path / "good.mcap", frames=20)
    buf = (tmp_path / "good.mcap").read_bytes()
    (tmp_path / "runs").mkdir()
    bad = tmp_path / "runs" / "ep.mcap"
    bad.write_bytes(_rename_in_summary(buf, b"/planner/waypoints_gt", b"/planner/waypoints_gu"))
    raw = read_raw(bad.read_bytes(), str(bad), {"/planner/waypoints_gt"}, set())
    assert "summary CRC mismatch" in raw.summary_problem
    # Read through the data section: every message is there, under its real name.
    assert len(raw.payloads["/planner/waypoints_gt"]) == 20
    assert "/planner/waypoints_gu" not in raw.channels
    (f,) = ingest_paths([tmp_path / "runs"], tmp_path / "store").files
    assert f.status == "incomplete" and "summary CRC mismatch" in f.error
    report = validate_file(bad)
    assert not report.ok and any("summary CRC mismatch" in e for e in report.errors)


def test_summary_crc_mismatch_is_its_own_note_not_truncated_11(tmp_path: Path, make_episode: Any) -> None:
    # Follow-up of defect 3: a summary CRC mismatch was stored as "truncated, salvaged complete chunks (summary
    # CRC mismatch ...)" with truncated = true, though the data section was read to its end.
    make_episode(tmp_path / "good.mcap", frames=20)
    (tmp_path / "runs").mkdir()
    bad = tmp_path / "runs" / "ep.mcap"
    bad.write_bytes(_rename_in_summary((tmp_path / "good.mcap").read_bytes(), b"/planner/waypoints_gt",
                                       b"/planner/waypoints_gu"))
    raw = read_raw(bad.read_bytes(), str(bad), {"/planner/waypoints_gt"}, set())
    assert not raw.truncated and raw.stop_reason == ""
    (f,) = ingest_paths([tmp_path / "runs"], tmp_path / "store").files
    assert f.status == "incomplete"  # its summary is damaged: left out of the correlations
    assert "salvaged" not in f.error and f.error.startswith("damaged summary (summary CRC mismatch"), f.error
    assert "the file is not truncated; its data section was read instead of the summary" in f.error
    episodes = open_store(tmp_path / "store").sql("select truncated, status from episodes")
    assert episodes.to_pylist() == [{"truncated": False, "status": "incomplete"}]


def test_summary_crc_is_checked_on_the_footer_alone_too(tmp_path: Path) -> None:
    # An unchunked file without a summary still has a summary CRC over its footer's fields.
    buf = bytearray(_mcap_file(use_chunking=False, index_types=IndexType.NONE, repeat_channels=False,
                               repeat_schemas=False, use_statistics=False, use_summary_offsets=False))
    assert _summary_start(bytes(buf)) == 0
    buf[-8 - 12] ^= 1  # summary_offset_start, covered by the CRC
    raw = read_raw(bytes(buf), "f", TOPICS, HEAVY)
    assert not raw.truncated and "summary CRC mismatch" in raw.summary_problem


def test_data_section_crc_mismatch_is_an_error() -> None:
    def damaged(**options: Any) -> bytes:
        buf = _mcap_file(enable_data_crcs=True, compression=CompressionType.NONE, **options)
        at = buf.index(b'"i": 5') + 5
        return buf[:at] + b"6" + buf[at + 1:]

    # Without chunk CRCs only the data section's CRC sees a changed payload byte; with them, the chunk's.
    with pytest.raises(LogReadError, match="data section CRC mismatch"):
        read_raw(damaged(enable_crcs=False), "f", TOPICS, HEAVY)
    with pytest.raises(LogReadError, match="CRC mismatch"):
        read_raw(damaged(), "f", TOPICS, HEAVY)


def test_bare_magic_is_a_one_line_error_not_errno_22(tmp_path: Path) -> None:
    # Regression (issue 11, defect 10): an 8-byte file gave "OSError: [Errno 22]".
    p = tmp_path / "magic.mcap"
    p.write_bytes(b"\x89MCAP0\r\n")
    with LogFile(str(p), set()) as log:
        raw = log.read(TOPICS)
    assert raw.truncated and not any(raw.payloads.values())
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "m.mcap").write_bytes(p.read_bytes())
    (f,) = ingest_paths([tmp_path / "runs"], tmp_path / "store").files
    assert f.action == "quarantined" and "\n" not in f.error and "Errno" not in f.error


def _bomb(declared: int, actual: int) -> bytes:
    """A small valid file whose one zstd chunk declares ``declared`` bytes and holds ``actual`` zero bytes.

    The frame carries its content size (``actual``), as a one-shot compression writes it, so a decompressor
    that trusts the frame allocates ``actual`` whatever the chunk declares.
    """
    import zstandard

    good = _mcap_file(compression=CompressionType.ZSTD, index_types=IndexType.NONE, repeat_channels=False)
    at = 8
    while good[at] != 0x06:  # walk the data section's records to the chunk
        at += 9 + int.from_bytes(good[at + 1:at + 9], "little")
    rec_len = int.from_bytes(good[at + 1:at + 9], "little")
    block = bytes(1 << 20)
    z = zstandard.ZstdCompressor(level=1).compressobj(size=actual)
    parts, crc = [], 0
    for _ in range(actual >> 20):
        parts.append(z.compress(block))
        crc = zlib.crc32(block, crc)
    data = b"".join(parts) + z.flush()
    body = ((0).to_bytes(8, "little") * 2 + declared.to_bytes(8, "little") + crc.to_bytes(4, "little")
            + (4).to_bytes(4, "little") + b"zstd" + len(data).to_bytes(8, "little") + data)
    return good[:at] + b"\x06" + len(body).to_bytes(8, "little") + body + good[at + 9 + rec_len:]


_BOMB_SCRIPT = textwrap.dedent("""
    import resource, sys
    from loopgap.errors import LogReadError
    from loopgap.logs.reader import LogFile
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    try:
        with LogFile(sys.argv[1], set()) as log:
            log.read({"/a"})
        print("read", end=" ")
    except LogReadError as exc:
        print("refused", str(exc).replace(" ", "_"), end=" ")
    print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) // 1024)
""")


@pytest.mark.parametrize(("declared", "actual"), [(3 << 29, 3 << 29), (4096, 3 << 28)],
                         ids=["declares-1.5GiB", "declares-4KiB-holds-768MiB"])
def test_chunk_bomb_is_refused_with_bounded_memory(tmp_path: Path, declared: int, actual: int) -> None:
    # Regression (issue 11, defect 9): a 253 KB file declaring a 1.5 GiB chunk took 4.85 GB of RAM before it
    # was quarantined. Peak RSS growth of a fresh process reading it must stay far below the chunk's size.
    p = tmp_path / "bomb.mcap"
    p.write_bytes(_bomb(declared, actual))
    assert p.stat().st_size < 300_000
    out = subprocess.run([sys.executable, "-c", _BOMB_SCRIPT, str(p)], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out[0] == "refused", out
    assert "declares" in out[1], out
    assert int(out[-1]) < 64, f"peak RSS grew by {out[-1]} MiB"


_VALIDATE_BOMB_SCRIPT = textwrap.dedent("""
    import resource, sys
    from loopgap.logs import validate_file
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    report = validate_file(sys.argv[1])
    print(*[e.replace(" ", "_") for e in report.errors[:1]], end=" ")
    print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) // 1024)
""")


@pytest.mark.parametrize(("declared", "actual"), [(3 << 29, 3 << 29), (4096, 3 << 28)],
                         ids=["declares-1.5GiB", "declares-4KiB-holds-768MiB"])
def test_validate_refuses_a_chunk_bomb_with_bounded_memory_11(tmp_path: Path, declared: int, actual: int) -> None:
    # Regression (issue 11, defect 9 in `loopgap validate`): mcap's stream reader decompressed the chunk
    # to its full size before anything was checked. Now the same bound as ingest's applies.
    p = tmp_path / "bomb.mcap"
    p.write_bytes(_bomb(declared, actual))
    out = subprocess.run([sys.executable, "-c", _VALIDATE_BOMB_SCRIPT, str(p)], capture_output=True, text=True,
                         check=True).stdout.split()
    assert len(out) == 2 and "declares" in out[0], out
    assert int(out[-1]) < 64, f"peak RSS grew by {out[-1]} MiB"


def test_validate_reads_chunk_limits_from_config(tmp_path: Path) -> None:
    from loopgap.config import IngestConfig

    p = tmp_path / "f.mcap"
    p.write_bytes(_mcap_file(compression=CompressionType.ZSTD, chunk_size=1 << 20))
    assert not any("declares" in e for e in validate_file(p).errors)
    (problem,) = [e for e in validate_file(p, IngestConfig(max_chunk_ratio=1)).errors if "declares" in e]
    assert "max_chunk_ratio" in problem


def test_chunk_limit_is_configurable(tmp_path: Path) -> None:
    from loopgap.config import IngestConfig

    buf = _mcap_file(compression=CompressionType.ZSTD, chunk_size=1 << 20)
    assert not read_raw(buf, "f", TOPICS, HEAVY).truncated
    with pytest.raises(LogReadError, match="max_chunk_ratio"):
        read_raw(buf, "f", TOPICS, HEAVY, limits=IngestConfig(max_chunk_ratio=1))
