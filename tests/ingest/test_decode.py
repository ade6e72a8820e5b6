"""decode_topic: the simdjson path and the struct path give exactly what the field-by-field path gives.

The simdjson path copies numeric lists straight into buffers and the struct path converts batches of parsed
dicts in one pyarrow call; on anything unusual each hands the topic to the next. These tests force the
field-by-field path as the reference and compare tables and error messages, with the simdjson path on
(``decode_topic`` as ingest runs it) and off (the struct path alone).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import orjson
import pyarrow as pa
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from loopgap.errors import LogFormatError
from loopgap.ingest import columns
from loopgap.ingest.columns import decode_topic
from loopgap.logs import contract as c


def _det(k: int, n: int) -> dict[str, Any]:
    return {"frame_idx": k, "timestamp_ns": 100 * k, "class": ["car", "pedestrian"] * (n // 2) + ["car"] * (n % 2),
            "x_m": [0.5 + i for i in range(n)], "y_m": [-1.25] * n, "z_m": [0.0] * n,
            "length_m": [4.0] * n, "width_m": [1.8] * n, "height_m": [1.5] * n, "yaw_rad": [0.1] * n,
            "vx_mps": [1.0] * n, "vy_mps": [0.0] * n, "score": [0.9] * n}


def _payloads(msgs: list[dict[str, Any]]) -> list[bytes]:
    return [orjson.dumps(m) for m in msgs]


def _decode(spec: c.TopicSpec, payloads: list[bytes]) -> Any:
    try:
        return decode_topic(spec, payloads)
    except LogFormatError as exc:
        return str(exc)


def _reference(monkeypatch: pytest.MonkeyPatch, spec: c.TopicSpec, payloads: list[bytes]) -> Any:
    with monkeypatch.context() as m:
        m.setattr(columns, "_by_simdjson", lambda *a: None)
        m.setattr(columns, "_by_struct", lambda *a: None)
        return _decode(spec, payloads)


def _struct_only(monkeypatch: pytest.MonkeyPatch, spec: c.TopicSpec, payloads: list[bytes]) -> Any:
    with monkeypatch.context() as m:
        m.setattr(columns, "_by_simdjson", lambda *a: None)
        return _decode(spec, payloads)


def _fast(spec: c.TopicSpec, payloads: list[bytes]) -> Any:
    return _decode(spec, payloads)


def _same(a: Any, b: Any) -> None:
    if isinstance(a, str) or isinstance(b, str):
        assert a == b
        return
    assert a.messages.schema == b.messages.schema and a.messages.equals(b.messages)
    assert (a.flat is None) == (b.flat is None)
    if a.flat is not None:
        assert a.flat.schema == b.flat.schema and a.flat.equals(b.flat)
    assert a.lengths.tolist() == b.lengths.tolist()


def _variant(name: str) -> list[dict[str, Any]]:
    msgs = [_det(k, n) for k, n in enumerate((3, 0, 2))]
    m = msgs[2]
    if name == "valid":
        pass
    elif name == "ints_in_float_fields":  # JSON 1 for 1.0: both paths convert to float64
        m["x_m"] = [1, 2]
    elif name == "null_velocity":  # detections may lack a velocity: null inside the list
        m["vx_mps"] = [None, 1.0]
    elif name == "missing_key":
        del m["score"]
    elif name == "null_list":
        m["score"] = None
    elif name == "null_scalar":
        m["frame_idx"] = None
    elif name == "missing_scalar":
        del m["timestamp_ns"]
    elif name == "unequal_lengths":
        m["y_m"] = [1.0]
    elif name == "string_in_floats":
        m["x_m"] = ["far", 1.0]
    elif name == "float_in_ints":
        m["frame_idx"] = 2.5
    elif name == "extra_key":
        m["comment"] = "ignored"
    elif name == "not_an_object":
        msgs[2] = [1, 2]  # type: ignore[call-overload]
    elif name == "bad_value":
        m["width_m"] = [1.0, -2.0]
    elif name == "unknown_class":
        m["class"] = ["car", "truck"]
    elif name == "nested_floats":  # simdjson's buffer copy would flatten this; the length check must not
        m["x_m"] = [[1.0], [2.0]]
    elif name == "nested_uneven":
        m["x_m"] = [[1.0, 2.0], []]
    elif name == "object_in_list":
        m["x_m"] = [{"v": 1.0}, 2.0]
    elif name == "object_for_list":
        m["x_m"] = {"v": 1.0}
    elif name == "bool_in_floats":
        m["score"] = [True, 0.5]
    elif name == "huge_int_in_floats":  # past int64: simdjson reads it as a double, pyarrow must decide
        m["x_m"] = [2**64 - 1, 1.0]
    elif name == "all_null_velocity":
        m["vy_mps"] = [None, None]
    elif name == "null_class":
        m["class"] = ["car", None]
    elif name == "number_for_class":
        m["class"] = ["car", 3]
    elif name == "list_for_scalar":
        m["frame_idx"] = [2]
    elif name == "object_for_scalar":
        m["timestamp_ns"] = {"t": 1}
    elif name == "string_for_scalar":
        m["frame_idx"] = "2"
    elif name == "infinite":
        m["y_m"] = [1e400, 0.0]
    elif name == "negative_zero":
        m["z_m"] = [-0.0, 0.0]
    elif name == "duplicate_scalar":  # frame 2 given again as 7: the frames still increase either way
        m["DUPLICATE"] = '"frame_idx":7'
    elif name == "duplicate_list":
        m["DUPLICATE"] = '"score":[0.1,0.2]'
    return msgs


VARIANTS = ["valid", "ints_in_float_fields", "null_velocity", "missing_key", "null_list", "null_scalar",
            "missing_scalar", "unequal_lengths", "string_in_floats", "float_in_ints", "extra_key", "not_an_object",
            "bad_value", "unknown_class", "nested_floats", "nested_uneven", "object_in_list", "object_for_list",
            "bool_in_floats", "huge_int_in_floats", "all_null_velocity", "null_class", "number_for_class",
            "list_for_scalar", "object_for_scalar", "string_for_scalar", "infinite", "negative_zero",
            "duplicate_scalar", "duplicate_list"]


def _dumps(msgs: list[Any]) -> list[bytes]:
    # orjson refuses ints past 64 bits and writes no infinities; such values are spliced in as text.
    out = []
    for m in msgs:
        if isinstance(m, dict) and any(v == [2**64 - 1, 1.0] for v in m.values()):
            out.append(orjson.dumps({k: ("HUGE" if v == [2**64 - 1, 1.0] else v) for k, v in m.items()})
                       .replace(b'"HUGE"', b"[18446744073709551615,1.0]"))
        elif isinstance(m, dict) and any(v == [1e400, 0.0] for v in m.values()):
            out.append(orjson.dumps({k: ("INF" if v == [1e400, 0.0] else v) for k, v in m.items()})
                       .replace(b'"INF"', b"[1e400,0.0]"))
        elif isinstance(m, dict) and "DUPLICATE" in m:
            # A key given twice (JSON leaves the meaning open; orjson keeps the last value, simdjson would
            # find the first), appended as raw text.
            text = orjson.dumps({k: v for k, v in m.items() if k != "DUPLICATE"})
            out.append(text[:-1] + b"," + m["DUPLICATE"].encode() + b"}")
        else:
            out.append(orjson.dumps(m))
    return out


@pytest.mark.parametrize("name", [v for v in VARIANTS if v != "huge_int_in_floats"])
def test_fast_paths_equal_field_path(monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    payloads = _dumps(_variant(name))
    ref = _reference(monkeypatch, c.DETECTIONS, payloads)
    _same(_fast(c.DETECTIONS, payloads), ref)
    _same(_struct_only(monkeypatch, c.DETECTIONS, payloads), ref)


def test_integer_past_64_bits_in_a_float_list_is_read_as_a_double(monkeypatch: pytest.MonkeyPatch) -> None:
    # The one documented difference: an integer a double cannot hold exactly (past 2^53) becomes the nearest
    # double (2^64 - 1 rounds to 2^64), as any JSON reader does; pyarrow's conversion in the orjson paths
    # refuses it.
    payloads = _dumps(_variant("huge_int_in_floats"))
    assert isinstance(_reference(monkeypatch, c.DETECTIONS, payloads), str)
    x = _fast(c.DETECTIONS, payloads).flat.column("x_m").to_pylist()
    assert x[3:] == [2.0**64, 1.0]


def test_simdjson_path_is_taken_on_clean_input_and_on_nulls(monkeypatch: pytest.MonkeyPatch) -> None:
    # A fast path that always fell back would pass the comparisons and be useless.
    monkeypatch.setattr(columns, "_by_struct", lambda *a: pytest.fail("simdjson path fell back"))
    for name in ("valid", "null_velocity", "all_null_velocity", "ints_in_float_fields", "negative_zero"):
        d = decode_topic(c.DETECTIONS, _payloads(_variant(name)))
        assert d.flat.num_rows == 5
    d = decode_topic(c.DETECTIONS, _payloads(_variant("null_velocity")))
    # 3 boxes of frame 0, then frame 2's [null, 1.0]: a JSON null stays a null, never a NaN.
    assert d.flat.column("vx_mps").to_pylist() == [1.0, 1.0, 1.0, None, 1.0]
    assert d.flat.column("vx_mps").null_count == 1
    neg = decode_topic(c.DETECTIONS, _payloads(_variant("negative_zero"))).flat.column("z_m").to_numpy()
    assert np.signbit(neg[3]) and not np.signbit(neg[4])


@pytest.mark.parametrize("spec", [c.GROUND_TRUTH, c.TRACKS, c.WAYPOINTS, c.ROUTE], ids=lambda s: s.topic)
def test_simdjson_path_on_every_list_topic(monkeypatch: pytest.MonkeyPatch, spec: c.TopicSpec) -> None:
    rng = np.random.default_rng(3)
    msgs = []
    for k in range(5):
        n = int(rng.integers(0, 6))
        m: dict[str, Any] = {"frame_idx": k, "timestamp_ns": 50 * k}
        for f in spec.fields:
            if f.name in m:
                continue
            if f.column:
                m[f.name] = (["car", "pedestrian"] * n)[:n] if f.dtype == "str" else (
                    rng.integers(0, 99, n).tolist() if f.dtype == "int" else rng.uniform(0.1, 3.0, n).tolist())
            else:
                m[f.name] = "Town01" if f.dtype == "str" else (7 if f.dtype == "int" else 1.5)
        msgs.append(m)
    payloads = _payloads(msgs)
    ref = _reference(monkeypatch, spec, payloads)
    assert not isinstance(ref, str), ref
    monkeypatch.setattr(columns, "_by_struct", lambda *a: pytest.fail("simdjson path fell back"))
    _same(_fast(spec, payloads), ref)


_value = st.one_of(st.none(), st.booleans(), st.integers(-(2**53), 2**53), st.floats(allow_nan=False, width=64),
                   st.text(max_size=3), st.just([1.0]), st.just({"a": 1}))


@settings(max_examples=int(os.environ.get("LOOPGAP_HYPOTHESIS_EXAMPLES", "150")), deadline=None)
@given(st.lists(st.tuples(st.integers(0, 2), st.sampled_from([f.name for f in c.DETECTIONS.fields]), _value),
                max_size=3),
       st.lists(st.integers(0, 3), min_size=3, max_size=3))
def test_any_damage_decodes_as_the_field_path_does(damage: list[tuple[int, str, Any]], sizes: list[int]) -> None:
    # Random damage to random fields: whatever comes out (rows or an error) is the field path's.
    msgs = [_det(k, n) for k, n in enumerate(sizes)]
    for i, name, value in damage:
        spec_field = next(f for f in c.DETECTIONS.fields if f.name == name)
        if spec_field.column and isinstance(msgs[i][name], list) and msgs[i][name]:
            msgs[i][name] = [*msgs[i][name][:-1], value]  # one bad element in the list
        else:
            msgs[i][name] = value
    payloads = _payloads(msgs)
    with pytest.MonkeyPatch.context() as mp:
        _same(_fast(c.DETECTIONS, payloads), _reference(mp, c.DETECTIONS, payloads))


def test_struct_path_is_taken_on_clean_input(monkeypatch: pytest.MonkeyPatch) -> None:
    # A struct path that always fell back would pass the comparison above and be useless.
    monkeypatch.setattr(columns, "_by_simdjson", lambda *a: None)
    calls = []
    monkeypatch.setattr(columns, "_by_field", lambda *a: calls.append(1) or pytest.fail("fell back"))
    d = decode_topic(c.DETECTIONS, _payloads(_variant("valid")))
    assert calls == []
    # 3 + 0 + 2 boxes, frames repeated per box.
    assert d.flat.num_rows == 5 and d.flat.column("frame_idx").to_pylist() == [0, 0, 0, 2, 2]
    assert d.flat.column("x_m").to_pylist() == [0.5, 1.5, 2.5, 0.5, 1.5]
    assert d.flat.schema.field("class").type == pa.string()


@pytest.mark.parametrize("name", ["missing_key", "null_list", "unequal_lengths", "not_an_object"])
def test_unusual_input_falls_back(monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    monkeypatch.setattr(columns, "_by_simdjson", lambda *a: None)
    calls = []
    real = columns._by_field
    monkeypatch.setattr(columns, "_by_field", lambda *a: calls.append(1) or real(*a))
    with pytest.raises(LogFormatError):
        decode_topic(c.DETECTIONS, _payloads(_variant(name)))
    assert calls == [1]


def _many(n: int = 70) -> list[bytes]:
    # More messages than one batch (_BATCH = 32): three batches, the last one partial.
    return _payloads([_det(k, k % 4) for k in range(n)])


@pytest.mark.parametrize("case", ["valid", "late_unequal", "late_null_scalar", "bad_json_after_null_list",
                                  "bad_json_last"])
def test_batches_equal_field_path(monkeypatch: pytest.MonkeyPatch, case: str) -> None:
    assert columns._BATCH < 70
    payloads = _many()
    if case == "late_unequal":
        m = orjson.loads(payloads[40])
        m["y_m"] = m["y_m"] + [1.0]
        payloads[40] = orjson.dumps(m)
    elif case == "late_null_scalar":
        m = orjson.loads(payloads[66])
        m["timestamp_ns"] = None
        payloads[66] = orjson.dumps(m)
    elif case == "bad_json_after_null_list":
        # The struct path gives up in the first batch; the JSON error two batches later must still be found.
        m = orjson.loads(payloads[5])
        m["score"] = None
        payloads[5] = orjson.dumps(m)
        payloads[65] = b'{"frame_idx": 65, '
    elif case == "bad_json_last":
        payloads[-1] = b"[1, 2"
    fast, ref = _fast(c.DETECTIONS, payloads), _reference(monkeypatch, c.DETECTIONS, payloads)
    _same(fast, ref)
    if case == "valid":
        assert fast.flat.num_rows == sum(k % 4 for k in range(70))
    else:
        assert isinstance(fast, str)


@pytest.mark.parametrize("batch", [1, 2, 5, 8, 9, 32])
def test_every_batch_size_gives_the_same_result(monkeypatch: pytest.MonkeyPatch, batch: int) -> None:
    # Messages of very different sizes (40 boxes, none, a few) and batch sizes that do and do not divide 9.
    payloads = _payloads([_det(k, n) for k, n in enumerate((40, 0, 1, 1, 40, 2, 0, 0, 3))])
    ref = _reference(monkeypatch, c.DETECTIONS, payloads)
    monkeypatch.setattr(columns, "_BATCH", batch)
    _same(_fast(c.DETECTIONS, payloads), ref)
    assert not isinstance(ref, str) and ref.flat.num_rows == 87


def test_whole_episode_converts_identically_on_both_paths(tmp_path: Any, make_episode: Any,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    # Every table of a written episode (null detection velocities, empty frames, LiDAR) is the same whether
    # its list topics go through simdjson or through orjson; and simdjson takes every list topic.
    from loopgap.ingest.episode import HEAVY_TOPICS, convert
    from loopgap.logs.reader import LogFile

    path = tmp_path / "ep.mcap"
    make_episode(path, frames=40, lidar=True, seed=11)
    real = columns._by_simdjson
    outcomes: list[bool] = []
    monkeypatch.setattr(columns, "_by_simdjson", lambda *a: outcomes.append(real(*a) is not None) or real(*a))
    with LogFile(str(path), set(HEAVY_TOPICS)) as log:
        fast = convert(log, str(path), log.source_id)
    assert outcomes and all(outcomes)
    monkeypatch.setattr(columns, "_by_simdjson", lambda *a: None)
    with LogFile(str(path), set(HEAVY_TOPICS)) as log:
        slow = convert(log, str(path), log.source_id)
    assert fast.tables.keys() == slow.tables.keys()
    for name, table in fast.tables.items():
        assert table.equals(slow.tables[name]), name
    assert fast.tables["detections"].column("vx_mps").null_count > 0


@pytest.mark.parametrize("values", [[1.5, None, 2.5], [None, None], [True, 0.5, None], [1, None, -3]])
def test_floats_with_nulls_converts_as_pyarrow_does(values: list[Any]) -> None:
    # The null fallback of the simdjson path must read a list exactly as pa.array(..., float64) would.
    got = np.frombuffer(columns._floats_with_nulls(values), dtype=np.float64)
    want = pa.array(values, type=pa.float64()).to_numpy(zero_copy_only=False)
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("values", [["1.5", None], [[1.0], None], [{"v": 1.0}, None]])
def test_floats_with_nulls_refuses_what_pyarrow_refuses(values: list[Any]) -> None:
    with pytest.raises(TypeError):
        columns._floats_with_nulls(values)
    with pytest.raises((pa.ArrowInvalid, pa.ArrowTypeError)):
        pa.array(values, type=pa.float64())
