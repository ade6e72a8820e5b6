"""Parquet writes round-trip under conform (hypothesis): what goes in comes back, types and nulls included."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from loopgap.store import write_table
from loopgap.store.schemas import TABLES

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@pytest.mark.hypothesis
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(0, 40), data=st.data())
def test_detections_round_trip(n: int, data: st.DataObject) -> None:
    cols = {
        "episode_id": ["e" * 64] * n, "model": [data.draw(st.text(min_size=1, max_size=12))] * n,
        "route_id": pa.array([7] * n, pa.int32()),
        "frame_idx": data.draw(st.lists(st.integers(0, 2**40), min_size=n, max_size=n)),
        "timestamp_ns": data.draw(st.lists(st.integers(0, 2**62), min_size=n, max_size=n)),
        "class": data.draw(st.lists(st.sampled_from(["car", "pedestrian"]), min_size=n, max_size=n)),
    }
    for name in ("x_m", "y_m", "z_m", "length_m", "width_m", "height_m", "yaw_rad", "score"):
        cols[name] = data.draw(st.lists(finite, min_size=n, max_size=n))
    for name in ("vx_mps", "vy_mps"):
        cols[name] = data.draw(st.lists(st.none() | finite, min_size=n, max_size=n))
    table = pa.table(cols)
    with tempfile.TemporaryDirectory() as tmp:
        path = write_table(Path(tmp), "detections", table, name="part", partition={"model": cols["model"][0] if n
                                                                                    else "m"})
        back = pq.read_table(path)
    assert back.schema.equals(TABLES["detections"].schema, check_metadata=True)
    for name in cols:
        got, want = back.column(name).to_pylist(), table.column(name).to_pylist()
        if name in ("x_m", "score", "vx_mps"):
            np.testing.assert_array_equal(np.array(got, dtype=float), np.array(want, dtype=float))
        else:
            assert got == want, name
