"""Fuzzing ingest with damaged copies of real simulator logs (issue 11, "a standing fuzz suite").

Each case damages one log and ingests it in a batch beside a good log, into a fresh store:

* container damage, located by walking the file's records (opcode, length): truncation at any offset, a bit
  flip in a record of any top-level type (chunks, indexes, summary, footer ...), a duplicated or swapped
  record, bytes appended after the end;
* record damage, for the records inside chunks: the log is read with mcap's StreamReader and written back
  with mcap's Writer under random options, after a bit flip in a Schema, Channel, Message or Metadata record,
  a duplicated, reordered or dropped record, a hostile metadata value (huge numbers, nan, wrong types,
  unicode, very long strings) or a hostile JSON value in a message. With no damage at all the rewrite is a
  valid file from another writer and must be read whole.

Rules checked on every case: no exception escapes (the CLI exits 0, 1 or 3 with one line per problem and no
traceback); each outcome is ok / incomplete / quarantined with one line that names the file; the good file
is stored with exactly the rows of a clean run; the store is consistent (manifest = parts on disk, no
temporary files, ``Store.sql`` sees exactly the committed episodes); nothing is written outside the store;
an ``ok`` episode from damaged bytes that a CRC covers has the original's rows; a listed contract violation
(issue 11, defect 10) is quarantined; a second run changes nothing. Cases that break a rule are collected
with their recipe (enough to rebuild the bytes) and reported together at the end.
"""

from __future__ import annotations

import io
import json
import math
import random
import shutil
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import orjson
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.records import Channel, DataEnd, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer

from loopgap.ingest import ingest_paths
from loopgap.store.manifest import Manifest

pytestmark = pytest.mark.hypothesis

MAGIC = b"\x89MCAP0\r\n"
OPCODES = {0x01: "Header", 0x02: "Footer", 0x03: "Schema", 0x04: "Channel", 0x05: "Message", 0x06: "Chunk",
           0x07: "MessageIndex", 0x08: "ChunkIndex", 0x09: "Attachment", 0x0A: "AttachmentIndex",
           0x0B: "Statistics", 0x0C: "Metadata", 0x0D: "MetadataIndex", 0x0E: "SummaryOffset", 0x0F: "DataEnd"}
_REC = struct.Struct("<BQ")


# --- the file's records ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Rec:
    """A top-level record: where its opcode byte is, and its content length."""

    offset: int
    opcode: int
    length: int

    @property
    def end(self) -> int:
        return self.offset + 9 + self.length

    @property
    def name(self) -> str:
        return OPCODES.get(self.opcode, f"op{self.opcode:#x}")


def top_records(buf: bytes) -> list[Rec]:
    """The records between the magic bytes, by their opcode and length fields (the file must be whole)."""
    out, p = [], len(MAGIC)
    while p + 9 <= len(buf) - len(MAGIC):
        opcode, length = _REC.unpack_from(buf, p)
        out.append(Rec(p, opcode, length))
        p += 9 + length
        if opcode == 0x02:
            break
    return out


def summary_start(buf: bytes, recs: list[Rec]) -> int:
    """Where the summary section begins (the footer's field), or the footer's offset without one."""
    footer = recs[-1]
    (start,) = struct.unpack_from("<Q", buf, footer.offset + 9)
    return start or footer.offset


def events(buf: bytes) -> list[Any]:
    """The data section's Schema, Channel, Message and Metadata records, in file order (chunks opened)."""
    out = []
    for r in StreamReader(io.BytesIO(buf), skip_magic=False).records:
        if isinstance(r, DataEnd):
            break
        if isinstance(r, Schema | Channel | Message | Metadata):
            out.append(r)
    return out


@dataclass(frozen=True)
class WriterOptions:
    """mcap Writer options of a rewrite (every combination is a valid MCAP file)."""

    compression: str = "zstd"
    chunk_size: int = 1 << 20
    use_chunking: bool = True
    index_types: str = "ALL"
    repeat_channels: bool = True
    repeat_schemas: bool = True
    use_statistics: bool = True
    use_summary_offsets: bool = True
    enable_crcs: bool = True
    enable_data_crcs: bool = False


def rewrite(recs: list[Any], opts: WriterOptions) -> bytes:
    """Write records with mcap's Writer; schema and channel ids are remapped, unknown ids pass through."""
    out = io.BytesIO()
    w = Writer(out, chunk_size=opts.chunk_size, compression=CompressionType[opts.compression.upper()],
               index_types=IndexType[opts.index_types], repeat_channels=opts.repeat_channels,
               repeat_schemas=opts.repeat_schemas, use_chunking=opts.use_chunking,
               use_statistics=opts.use_statistics, use_summary_offsets=opts.use_summary_offsets,
               enable_crcs=opts.enable_crcs, enable_data_crcs=opts.enable_data_crcs)
    w.start(profile="", library="loopgap-fuzz")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    for r in recs:
        if isinstance(r, Schema):
            schemas[r.id] = w.register_schema(r.name, r.encoding, r.data)
        elif isinstance(r, Channel):
            channels[r.id] = w.register_channel(r.topic, r.message_encoding, schemas.get(r.schema_id, r.schema_id),
                                                dict(r.metadata))
        elif isinstance(r, Message):
            w.add_message(channels.get(r.channel_id, r.channel_id), r.log_time, r.data, r.publish_time, r.sequence)
        elif isinstance(r, Metadata):
            w.add_metadata(r.name, dict(r.metadata))
    w.finish()
    return out.getvalue()


# --- damage ---------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Source:
    """A good log prepared for damage."""

    index: int
    data: bytes = field(repr=False)
    records: tuple[Rec, ...] = field(repr=False, default=())
    summary_start: int = 0
    events: tuple[Any, ...] = field(repr=False, default=())


@dataclass
class Damage:
    """Damaged bytes and what may come of them.

    Attributes:
        data: The damaged file.
        recipe: How it was made from its source log (enough to rebuild it).
        source: Index of the source log.
        strict: The file is valid: it must be stored ``ok`` with the source's rows.
        covered: The damage hit bytes that a CRC covers, so ``ok`` is allowed only with the source's rows.
        summary_crc: The damage hit the summary section (its CRC is wrong): ``ok`` needs a warning.
        invalid: A contract violation issue 11 lists (defect 10): it must be quarantined.
    """

    data: bytes = field(repr=False)
    recipe: str = ""
    source: int = 0
    kind: str = ""
    strict: bool = False
    covered: bool = False
    summary_crc: bool = False
    invalid: str = ""


def _flip(b: bytes, pos: int, bit: int) -> bytes:
    return b[:pos] + bytes([b[pos] ^ (1 << bit)]) + b[pos + 1:]


def _covered(src: Source, rec: Rec, at: int) -> bool:
    """Whether a CRC the simulator's writer stores covers the byte at ``at`` (absolute) of ``rec``."""
    if rec.offset >= src.summary_start or rec.opcode == 0x02:
        return True  # the summary CRC covers the summary section and the footer's fields before it
    # A chunk's compressed records are checked by its CRC, but its start and end times are not.
    return rec.opcode == 0x06 and not (rec.offset + 9 <= at < rec.offset + 9 + 16)


HOSTILE_TEXT = ["", "nan", "NaN", "inf", "-inf", "Infinity", "-1", "-10", "0", "2.5", "1e308", "1e309", "-1e309",
                "99999999999999999999999999", str(2**63), str(-(2**63) - 1), "true", "[1]", "{}", "null", " 3",
                "0x10", "+7", "\u0661\u0662", "1_000", "模型@1h", "\u202eevil", "a\x00b", "../../etc/passwd",
                "a/b", "model=x", "'; drop table episodes; --", "x" * 100_000, "é" * 5000, "\U0001f697" * 300]
HOSTILE_JSON = ["NaN", "Infinity", "-Infinity", "1e400", "-1e400", "-1", "0", "2.5", "-0.0", "true", "false",
                "null", '"x"', '""', "[]", "{}", "[[1]]", '{"a":1}', str(2**70), str(-(2**64)), "1" * 400,
                json.dumps("é" * 20_000), json.dumps("\u0000"), "1e-400"]
META_KEYS = ["contract_version", "model", "route_id", "town", "repetition", "hz", "detector", "planner", "source",
             "seed"]


def _invalid_meta(key: str, value: str) -> str:
    """The contract violation a metadata value makes, among those issue 11 lists, else ''."""
    if key == "hz":
        try:
            hz = float(value)
        except ValueError:
            return ""
        return f"hz {value!r}" if not (math.isfinite(hz) and hz > 0) else ""
    if key in ("route_id", "repetition", "contract_version"):
        try:
            n = int(value)
        except ValueError:
            return ""
        return f"{key} {value!r}" if n < 0 else ""
    return ""


def _invalid_field(key: str, old: Any, token: str, in_list: bool) -> str:
    """The contract violation a hostile JSON value makes, among those issue 11 lists, else ''."""
    if key == "frame_idx" and not in_list and token == "2.5":
        return "frame_idx 2.5"
    if key == "timestamp_ns" and not in_list and token not in ("null",):
        try:
            if json.loads(token) != old:
                return f"timestamp_ns {token[:20]} is not the log time"
        except ValueError:
            pass
    if in_list and isinstance(old, float) and token == "true":
        return f"true in the float list {key}"
    return ""


@st.composite
def writer_options(draw: st.DrawFn) -> WriterOptions:
    return WriterOptions(
        compression=draw(st.sampled_from(["none", "lz4", "zstd"])),
        chunk_size=draw(st.sampled_from([256, 4096, 65536, 1 << 20])),
        use_chunking=draw(st.booleans()),
        index_types=draw(st.sampled_from(["ALL", "NONE", "MESSAGE", "CHUNK", "ATTACHMENT"])),
        repeat_channels=draw(st.booleans()), repeat_schemas=draw(st.booleans()),
        use_statistics=draw(st.booleans()), use_summary_offsets=draw(st.booleans()),
        enable_crcs=draw(st.booleans()), enable_data_crcs=draw(st.booleans()))


def container_damage(draw: st.DrawFn, src: Source) -> Damage:
    """Damage to the file's bytes, located by its records."""
    buf, recs = src.data, src.records
    kind = draw(st.sampled_from(["truncate", "truncate_at_record", "flip", "duplicate", "swap", "append"]))
    if kind == "truncate":
        n = draw(st.integers(0, len(buf) - 1))
        return Damage(buf[:n], f"truncate to {n} of {len(buf)} bytes", src.index, kind, covered=True)
    if kind == "truncate_at_record":
        r = draw(st.sampled_from(recs))
        n = max(0, min(len(buf) - 1, r.offset + draw(st.integers(-2, 12))))
        return Damage(buf[:n], f"truncate to {n} bytes (near the {r.name} at {r.offset})", src.index, kind,
                      covered=True)
    if kind == "flip":
        name = draw(st.sampled_from(sorted({r.name for r in recs} | {"magic"})))
        if name == "magic":
            pos = draw(st.sampled_from([*range(8), *range(len(buf) - 8, len(buf))]))
            bit = draw(st.integers(0, 7))
            return Damage(_flip(buf, pos, bit), f"flip bit {bit} of magic byte {pos}", src.index, kind)
        r = draw(st.sampled_from([r for r in recs if r.name == name]))
        pos = r.offset + draw(st.integers(0, 8 + r.length))
        bit = draw(st.integers(0, 7))
        return Damage(_flip(buf, pos, bit), f"flip bit {bit} of byte {pos} ({pos - r.offset} into the {r.name} "
                      f"at {r.offset})", src.index, kind, covered=_covered(src, r, pos),
                      summary_crc=r.offset >= src.summary_start)
    if kind == "duplicate":
        r = draw(st.sampled_from(recs))
        return Damage(buf[:r.end] + buf[r.offset:r.end] + buf[r.end:], f"duplicate the {r.name} at {r.offset}",
                      src.index, kind)
    if kind == "swap":
        i = draw(st.integers(0, len(recs) - 2))
        a, b = recs[i], recs[i + 1]
        return Damage(buf[:a.offset] + buf[b.offset:b.end] + buf[a.offset:a.end] + buf[b.end:],
                      f"swap the {a.name} at {a.offset} with the {b.name} after it", src.index, kind)
    tail = draw(st.sampled_from([b"\x00" * 9, MAGIC, buf[recs[0].offset:recs[0].end], b"\xff" * 64]))
    return Damage(buf + tail, f"append {len(tail)} bytes after the trailing magic", src.index, kind)


def record_damage(draw: st.DrawFn, src: Source) -> Damage:
    """Damage to the records inside the chunks, written back with mcap's Writer (CRCs valid)."""
    recs = list(src.events)
    opts = draw(writer_options())
    kind = draw(st.sampled_from(["identity", "flip", "duplicate", "reorder", "drop", "hostile_meta",
                                 "hostile_field"]))
    meta_at = [i for i, r in enumerate(recs) if isinstance(r, Metadata)]
    msg_at = [i for i, r in enumerate(recs) if isinstance(r, Message)]
    invalid = ""
    if kind == "identity":
        return Damage(rewrite(recs, opts), f"rewrite with {opts}", src.index, kind, strict=True)
    if kind == "flip":
        i = draw(st.integers(0, len(recs) - 1))
        r = recs[i]
        fields = {Schema: ["name", "encoding", "data", "id"], Channel: ["topic", "message_encoding", "schema_id",
                  "id", "metadata"], Message: ["data", "data", "data", "log_time", "channel_id", "sequence"],
                  Metadata: ["name", "metadata"]}[type(r)]
        name = draw(st.sampled_from(fields))
        value = getattr(r, name)
        bit = draw(st.integers(0, 7))
        if isinstance(value, int):
            width = {"id": 16, "schema_id": 16, "channel_id": 16, "sequence": 32}.get(name, 64)
            new: Any = value ^ (1 << draw(st.integers(0, width - 1)))
        elif isinstance(value, dict):
            if not value:
                return Damage(rewrite(recs, opts), f"rewrite with {opts}", src.index, "identity", strict=True)
            k = draw(st.sampled_from(sorted(value)))
            raw = value[k].encode()
            if not raw:
                new = {**value, k: "\x01"}
            else:
                new = {**value, k: _flip(raw, draw(st.integers(0, len(raw) - 1)), bit).decode(errors="replace")}
            name = f"metadata[{k!r}]"
            recs[i] = type(r)(**{**r.__dict__, "metadata": new})
            return Damage(rewrite(recs, opts), f"record {i} ({type(r).__name__}): flip bit {bit} in {name}; "
                          f"writer {opts}", src.index, kind)
        else:
            raw = value if isinstance(value, bytes) else value.encode()
            if not raw:
                return Damage(rewrite(recs, opts), f"rewrite with {opts}", src.index, "identity", strict=True)
            raw = _flip(raw, draw(st.integers(0, len(raw) - 1)), bit)
            new = raw if isinstance(value, bytes) else raw.decode(errors="replace")
        recs[i] = type(r)(**{**r.__dict__, name: new})
        what = f"{name} {value} -> {new}" if isinstance(value, int) else f"bit {bit} in {name}"
        return Damage(rewrite(recs, opts), f"record {i} ({type(r).__name__}): flip {what}; writer {opts}",
                      src.index, kind)
    if kind == "duplicate":
        i = draw(st.integers(0, len(recs) - 1))
        j = draw(st.sampled_from([i + 1, len(recs), 0]))
        copy = recs[i]
        what = ""
        if isinstance(copy, Metadata) and draw(st.booleans()):
            k = draw(st.sampled_from(sorted(copy.metadata) or ["model"]))
            copy = Metadata(name=copy.name, metadata={**copy.metadata, k: "other"})
            what = f" with {k} = 'other'"
        recs.insert(j, copy)
        return Damage(rewrite(recs, opts), f"duplicate record {i} ({type(copy).__name__}){what} at {j}; writer "
                      f"{opts}", src.index, kind)
    if kind == "reorder":
        how = draw(st.sampled_from(["swap", "to_end", "reverse"]))
        i, j = sorted(draw(st.lists(st.sampled_from(msg_at), min_size=2, max_size=2, unique=True)))
        if how == "swap":
            recs[i], recs[j] = recs[j], recs[i]
        elif how == "to_end":
            recs.append(recs.pop(i))
        else:
            recs[i:j + 1] = recs[i:j + 1][::-1]
        return Damage(rewrite(recs, opts), f"reorder ({how}) records {i}..{j}; writer {opts}", src.index, kind)
    if kind == "drop":
        i = draw(st.integers(0, len(recs) - 1))
        r = recs.pop(i)
        return Damage(rewrite(recs, opts), f"drop record {i} ({type(r).__name__}); writer {opts}", src.index, kind)
    if kind == "hostile_meta":
        i = meta_at[0]
        meta = dict(recs[i].metadata)
        op = draw(st.sampled_from(["set", "set", "set", "text", "delete", "extra", "rename"]))
        if op in ("set", "text"):
            key = draw(st.sampled_from(META_KEYS))
            value = draw(st.sampled_from(HOSTILE_TEXT)) if op == "set" else draw(st.text(max_size=40))
            meta[key] = value
            invalid = _invalid_meta(key, value)
            what = f"{key} = {value[:40]!r}{'...' if len(value) > 40 else ''} ({len(value)} chars)"
        elif op == "delete":
            key = draw(st.sampled_from(META_KEYS))
            meta.pop(key, None)
            what = f"delete {key}"
        elif op == "extra":
            meta["k" * draw(st.sampled_from([1, 1000, 100_000]))] = draw(st.sampled_from(HOSTILE_TEXT))
            what = "an extra key"
        else:
            name = draw(st.sampled_from(["", "loopgap.Episode", "loopgap.episode\x00"]))
            recs[i] = Metadata(name=name, metadata=meta)
            what = f"metadata record renamed {recs[i].name!r}"
        if op != "rename":
            recs[i] = Metadata(name=recs[i].name, metadata=meta)
        return Damage(rewrite(recs, opts), f"hostile metadata: {what}; writer {opts}", src.index, kind,
                      invalid=invalid)
    # hostile_field: one JSON value in one message replaced by a hostile token.
    i = draw(st.sampled_from(msg_at))
    r = recs[i]
    try:
        doc = orjson.loads(r.data)
    except orjson.JSONDecodeError:
        doc = None
    if not isinstance(doc, dict) or not doc:
        return Damage(rewrite(recs, opts), f"rewrite with {opts}", src.index, "identity", strict=True)
    key = draw(st.sampled_from(sorted(doc)))
    token = draw(st.sampled_from(HOSTILE_JSON))
    mark = "\u0001HOSTILE\u0001"
    old = doc[key]
    in_list = isinstance(old, list) and bool(old) and draw(st.booleans())
    if in_list:
        k = draw(st.integers(0, len(old) - 1))
        invalid = _invalid_field(key, old[k], token, True)
        doc[key] = [*old[:k], mark, *old[k + 1:]]
        where = f"{key}[{k}]"
    else:
        invalid = _invalid_field(key, old, token, False)
        doc[key] = mark
        where = key
    text = json.dumps(doc, separators=(",", ":"), allow_nan=True).replace(json.dumps(mark), token)
    recs[i] = Message(channel_id=r.channel_id, sequence=r.sequence, log_time=r.log_time,
                      publish_time=r.publish_time, data=text.encode())
    return Damage(rewrite(recs, opts), f"message record {i}: {where} = {token[:30]}; writer {opts}", src.index,
                  kind, invalid=invalid)


@st.composite
def damaged(draw: st.DrawFn, sources: list[Source]) -> Damage:
    src = draw(st.sampled_from(sources))
    if draw(st.booleans()):
        return container_damage(draw, src)
    return record_damage(draw, src)


# --- one case -------------------------------------------------------------------------------------------------


@dataclass
class Tally:
    """What the cases gave: counters, and the cases that broke a rule."""

    counts: Counter[str] = field(default_factory=Counter)
    failures: list[tuple[str, str, str]] = field(default_factory=list)  # (rule, recipe, detail)

    def fail(self, rule: str, dmg: Damage, detail: str) -> None:
        self.counts[rule] += 1
        self.failures.append((rule, f"log {dmg.source}: {dmg.recipe}", detail[:400]))


#: Rules whose breach fails the test (the figures `make fuzz` prints).
RULES = ("tracebacks", "unclear messages", "lost good files", "half-visible states", "escapes",
         "silent corruption", "valid files refused", "listed violations accepted", "second run changed the store")


def _one_line(text: str) -> bool:
    return bool(text) and "\n" not in text and "Traceback" not in text


def _listing(*dirs: Path) -> set[str]:
    return {str(p) for d in dirs for p in d.rglob("*")}


def run_case(kit: SimpleNamespace, good_logs: list[Any], dmg: Damage, case_dir: Path, tally: Tally, *,
             cli: bool, jobs: int, good_index: int, copies: int, rerun: bool) -> None:
    """Ingest one damaged log beside a good one into a fresh store and check every rule."""
    good = good_logs[good_index]
    case_dir.mkdir(parents=True)
    paths = []
    for k in range(copies):
        p = case_dir / f"damaged{k}.mcap"
        p.write_bytes(dmg.data)
        paths.append(p)
    store = case_dir.parent / f"{case_dir.name}.store"
    watched = (case_dir, good.path.parent)
    before = _listing(*watched)
    tally.counts["damaged logs"] += 1
    tally.counts[f"kind {dmg.kind}"] += 1
    args = [str(good.path), *map(str, paths)]
    outcomes: dict[str, tuple[str, str, str, tuple[str, ...]]] = {}  # path -> (action, status, error, notes)
    if cli:
        tally.counts["through the CLI"] += 1
        r = kit.loopgap_cli("ingest", *args, "--store", str(store), "--jobs", str(jobs))
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        if r.returncode not in (0, 1, 3) or "Traceback" in r.stderr:
            tally.fail("tracebacks", dmg, f"exit {r.returncode}: {r.stderr[-600:]}")
            return
        if r.returncode == 1 and len(lines) != 1:
            tally.fail("unclear messages", dmg, f"exit 1 with {len(lines)} lines: {r.stderr[-300:]}")
        for ln in lines:
            if ln.startswith(("quarantined", "incomplete")) and str(case_dir) not in ln and str(good.path) not in ln:
                tally.fail("unclear messages", dmg, f"a line that names no file: {ln[:200]}")
        # The CLI's per-file outcomes are its stderr lines (checked above); the stored ones are in the manifest.
        # A copy reported as a duplicate has no entry of its own, so only files with an entry are judged.
        for p, e in (Manifest(store).by_path() if store.is_dir() else {}).items():
            outcomes[p] = ("quarantined" if e.status == "quarantined" else "ingested", e.status, e.error, ())
    else:
        try:
            rep = ingest_paths(args, store, jobs=jobs)
        except Exception as exc:  # noqa: BLE001 - any exception out of the API is the finding
            tally.fail("tracebacks", dmg, f"{type(exc).__name__}: {exc}")
            return
        for f in rep.files:
            outcomes[f.path] = (f.action, f.status, f.error, f.notes)
    # The good file: stored ok, with a clean run's bytes.
    act, status, _err, _ = outcomes.get(str(good.path), ("missing", "", "", ()))
    entry = Manifest(store).entries.get(good.source_id) if store.is_dir() else None
    if status != "ok" or entry is None or entry.status != "ok":
        tally.fail("lost good files", dmg, f"good file {good.path.name}: {act} {status} {_err}")
    else:
        from loopgap.store.layout import part_path

        got = {t: kit.part_digest(part_path(store, t, good.source_id, {"model": m}), t) for t, m in entry.parts}
        if got != good.parts:
            tally.fail("lost good files", dmg, f"good file {good.path.name}: rows differ from a clean run in "
                       f"{sorted(k for k in got.keys() | good.parts.keys() if got.get(k) != good.parts.get(k))}")
    # The damaged copies.
    stored_sids = set()
    for p in map(str, paths):
        act, status, err, notes = outcomes.get(p, ("missing", "", "", ()))
        tally.counts[f"outcome {status or act}"] += 1
        if act == "missing":
            if not cli:
                tally.fail("lost good files" if dmg.strict else "unclear messages", dmg, f"{p}: no outcome reported")
            continue
        if status == "quarantined" or (status == "incomplete" and act != "skipped"):
            if not _one_line(err) or p not in err and Path(p).name not in err and status == "quarantined":
                tally.fail("unclear messages", dmg, f"{status} without a one-line message naming the file: {err!r}")
            elif "cannot ingest (" in err:
                tally.fail("unclear messages", dmg, f"an internal error, not the problem: {err}")
        if dmg.invalid and status in ("ok", "incomplete") and act in ("ingested", "replaced"):
            tally.fail("listed violations accepted", dmg, f"{dmg.invalid}: stored {status}")
        if dmg.strict and (status != "ok" or act not in ("ingested", "skipped", "replaced")) and p == str(paths[0]):
            tally.fail("valid files refused", dmg, f"{act} {status}: {err}")
        if status in ("ok", "incomplete") and act in ("ingested", "replaced"):
            sid = next((sid for sid, e in Manifest(store).entries.items() if e.path == p), None)
            if sid is None:
                continue
            stored_sids.add(sid)
            rows = kit.entry_rows(store, Manifest(store).entries[sid])
            ref = good_logs[dmg.source].rows
            if status == "ok" and (dmg.strict or dmg.covered):
                diff = sorted(t for t in rows.keys() | ref.keys()
                              if t not in rows or t not in ref or not rows[t].equals(ref[t]))
                if diff:
                    tally.fail("valid files refused" if dmg.strict else "silent corruption", dmg,
                               f"stored ok, but {diff} differ from the log's clean rows")
                elif dmg.summary_crc and not notes and not cli:
                    tally.fail("silent corruption", dmg, "a damaged summary was stored ok without a warning")
            elif status == "ok" and not dmg.covered:
                tally.counts["ok from undetectable damage"] += 1
    if len(stored_sids) > 1:
        tally.fail("half-visible states", dmg, f"{copies} identical copies stored {len(stored_sids)} times")
    problems = kit.store_problems(store)
    for pr in problems:
        tally.fail("half-visible states", dmg, pr)
    after = _listing(*watched)
    if after != before:
        tally.fail("escapes", dmg, f"files appeared outside the store: {sorted(after - before)[:3]}")
    if rerun and not problems:
        tally.counts["second runs"] += 1
        snap = kit.snapshot(store)
        try:
            rep2 = ingest_paths(args, store, jobs=1)
        except Exception as exc:  # noqa: BLE001
            tally.fail("tracebacks", dmg, f"second run: {type(exc).__name__}: {exc}")
            return
        changed = kit.snapshot_diff(snap, kit.snapshot(store))
        if changed or any(f.action == "ingested" for f in rep2.files):
            tally.fail("second run changed the store", dmg,
                       f"{changed[:3]}; {[(f.action, f.status) for f in rep2.files]}")


# --- the tests ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sources(good_logs: list[Any]) -> list[Source]:
    out = []
    for i, g in enumerate(good_logs):
        recs = top_records(g.data)
        assert recs[-1].name == "Footer" and recs[0].name == "Header"
        out.append(Source(i, g.data, tuple(recs), summary_start(g.data, recs), tuple(events(g.data))))
    return out


def _report(tally: Tally, title: str) -> str:
    lines = [f"{title}: " + ", ".join(f"{k} {v}" for k, v in sorted(tally.counts.items()))]
    by_rule: dict[str, list[tuple[str, str]]] = {}
    for rule, recipe, detail in tally.failures:
        by_rule.setdefault(rule, []).append((recipe, detail))
    for rule, cases in by_rule.items():
        lines.append(f"-- {rule}: {len(cases)} case(s); first ones:")
        lines += [f"   {recipe[:300]}\n      -> {detail}" for recipe, detail in cases[:4]]
    return "\n".join(lines)


def _record_totals(kit: SimpleNamespace, test: str, tally: Tally) -> None:
    figures = {"cases": tally.counts["damaged logs"], **{r: tally.counts[r] for r in RULES}}
    kit.TOTALS.add(test, **figures)


@pytest.mark.long
def test_damaged_logs_never_lose_data(kit_dirs: tuple[SimpleNamespace, Path], good_logs: list[Any],
                                      sources: list[Source]) -> None:
    """Damaged and hostile logs in the Python API (a sample of them through the CLI, some with --jobs 2)."""
    kit, work = kit_dirs
    tally = Tally()
    counter = iter(range(10**9))
    cli_every = 20 if kit.FULL else 55

    @settings(kit.PROFILE)
    @given(dmg=damaged(sources), good=st.integers(0, len(good_logs) - 1), copies=st.sampled_from([1, 1, 1, 2, 3]),
           seed=st.integers(0, 2**32 - 1))
    def case(dmg: Damage, good: int, copies: int, seed: int) -> None:
        n = next(counter)
        rng = random.Random(seed)
        good = good if good != dmg.source else (good + 1) % len(good_logs)
        cli = n % cli_every == cli_every - 1
        jobs = 2 if (cli and rng.random() < 0.5) or copies > 1 and rng.random() < 0.1 else 1
        case_dir = work / f"z{n:05d}"
        failed = len(tally.failures)
        run_case(kit, good_logs, dmg, case_dir, tally, cli=cli, jobs=jobs, good_index=good, copies=copies,
                 rerun=n % 8 == 0)
        if len(tally.failures) > failed and len(list(work.glob("failure-*.mcap"))) < 20:
            (work / f"failure-{n:05d}.mcap").write_bytes(dmg.data)
            (work / f"failure-{n:05d}.txt").write_text(f"log {dmg.source}: {dmg.recipe}\n"
                                                       + "\n".join(d for _r, _c, d in tally.failures[failed:]))
        shutil.rmtree(case_dir, ignore_errors=True)
        shutil.rmtree(case_dir.parent / f"{case_dir.name}.store", ignore_errors=True)

    case()
    _record_totals(kit, "damaged logs", tally)
    report = _report(tally, f"{tally.counts['damaged logs']} damaged logs (reproductions kept in {work})")
    print(report)
    if tally.failures:
        pytest.fail(report, pytrace=False)


@pytest.fixture
def kit_dirs(fuzz_kit: SimpleNamespace, tmp_path_factory: pytest.TempPathFactory) -> tuple[SimpleNamespace, Path]:
    # Named to sort after the good logs' directory, so that in each batch the good file is committed first.
    return fuzz_kit, tmp_path_factory.mktemp("fuzz_z")
