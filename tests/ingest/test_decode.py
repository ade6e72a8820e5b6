"""decode_topic: the one-call struct conversion gives exactly what the field-by-field path gives.

The struct path cannot tell a missing key from a null, so on anything unusual it hands the topic to the
field-by-field path; these tests force that path as the reference and compare tables and error messages.
"""

from __future__ import annotations

from typing import Any

import orjson
import pyarrow as pa
import pytest

from loopgap.ingest import columns
from loopgap.ingest.columns import MessageError, decode_topic
from loopgap.logs import contract as c


def _det(k: int, n: int) -> dict[str, Any]:
    return {"frame_idx": k, "timestamp_ns": 100 * k, "class": ["car", "pedestrian"] * (n // 2) + ["car"] * (n % 2),
            "x_m": [0.5 + i for i in range(n)], "y_m": [-1.25] * n, "z_m": [0.0] * n,
            "length_m": [4.0] * n, "width_m": [1.8] * n, "height_m": [1.5] * n, "yaw_rad": [0.1] * n,
            "vx_mps": [1.0] * n, "vy_mps": [0.0] * n, "score": [0.9] * n}


def _payloads(msgs: list[dict[str, Any]]) -> list[bytes]:
    return [orjson.dumps(m) for m in msgs]


def _reference(monkeypatch: pytest.MonkeyPatch, spec: c.TopicSpec, payloads: list[bytes]) -> Any:
    with monkeypatch.context() as m:
        m.setattr(columns, "_by_struct", lambda *a: None)
        try:
            return decode_topic(spec, payloads)
        except MessageError as exc:
            return str(exc)


def _fast(spec: c.TopicSpec, payloads: list[bytes]) -> Any:
    try:
        return decode_topic(spec, payloads)
    except MessageError as exc:
        return str(exc)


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
    return msgs


VARIANTS = ["valid", "ints_in_float_fields", "null_velocity", "missing_key", "null_list", "null_scalar",
            "missing_scalar", "unequal_lengths", "string_in_floats", "float_in_ints", "extra_key", "not_an_object",
            "bad_value", "unknown_class"]


@pytest.mark.parametrize("name", VARIANTS)
def test_struct_path_equals_field_path(monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    payloads = _payloads(_variant(name))
    _same(_fast(c.DETECTIONS, payloads), _reference(monkeypatch, c.DETECTIONS, payloads))


def test_struct_path_is_taken_on_clean_input(monkeypatch: pytest.MonkeyPatch) -> None:
    # A struct path that always fell back would pass the comparison above and be useless.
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
    calls = []
    real = columns._by_field
    monkeypatch.setattr(columns, "_by_field", lambda *a: calls.append(1) or real(*a))
    with pytest.raises(MessageError):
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
