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
from loopgap.store.io import read_part
from loopgap.store.schemas import TABLES

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@pytest.mark.hypothesis
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(0, 40), data=st.data())
def test_detections_round_trip(n: int, data: st.DataObject) -> None:
    cols = {
        "episode_id": ["e" * 64] * n, "model": [data.draw(st.text(min_size=1, max_size=12))] * n,
        "route_id": ["RouteScenario_7"] * n,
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
        # The model is in the directory name only (percent-encoded: any text round-trips), not in the file.
        assert "model" not in pq.ParquetFile(path).schema_arrow.names
        back = read_part(path, "detections")
    assert back.schema.equals(TABLES["detections"].schema, check_metadata=True)
    for name in cols:
        got, want = back.column(name).to_pylist(), table.column(name).to_pylist()
        if name in ("x_m", "score", "vx_mps"):
            np.testing.assert_array_equal(np.array(got, dtype=float), np.array(want, dtype=float))
        else:
            assert got == want, name


def test_compression_goes_where_it_pays(tmp_path: Path) -> None:
    # zstd sets up a context per column chunk (~40 us); a base part's per-episode constants and one-row parts
    # skip it, every other column is compressed.
    n = 500
    rng = np.random.default_rng(0)
    cols = {"episode_id": ["e" * 64] * n, "model": ["m"] * n, "route_id": ["RouteScenario_7"] * n,
            "frame_idx": np.arange(n), "timestamp_ns": np.arange(n) * 100, "class": ["car"] * n,
            **{name: rng.normal(size=n) for name in ("x_m", "y_m", "z_m", "length_m", "width_m", "height_m",
                                                       "yaw_rad", "score", "vx_mps", "vy_mps")}}
    path = write_table(tmp_path, "detections", pa.table(cols), name="part", partition={"model": "m"})
    rg = pq.ParquetFile(path).metadata.row_group(0)
    codec = {rg.column(i).path_in_schema: rg.column(i).compression for i in range(rg.num_columns)}
    # The model is the partition's directory name, not a column of the file.
    assert {k for k, v in codec.items() if v == "UNCOMPRESSED"} == {"episode_id", "route_id"}
    assert {v for k, v in codec.items() if k not in ("episode_id", "route_id")} == {"ZSTD"}
    one = write_table(tmp_path, "detections", pa.table({k: v[:1] for k, v in cols.items()}), name="one",
                      partition={"model": "m"})
    rg1 = pq.ParquetFile(one).metadata.row_group(0)
    assert {rg1.column(i).compression for i in range(rg1.num_columns)} == {"UNCOMPRESSED"}


def test_encode_parquet_gives_the_bytes_write_parquet_writes(tmp_path: Path) -> None:
    from loopgap.store.io import encode_parquet, write_parquet
    from loopgap.store.schemas import conform

    n = 50
    table = conform(pa.table({
        "episode_id": ["e" * 64] * n, "model": ["m"] * n, "route_id": ["RouteScenario_7"] * n,
        "frame_idx": np.arange(n), "timestamp_ns": np.arange(n) * 100, "class": ["car"] * n,
        **{c: np.linspace(0.1, 2.0, n) for c in ("x_m", "y_m", "z_m", "length_m", "width_m", "height_m",
                                                   "yaw_rad", "score", "vx_mps", "vy_mps")}}), "detections")
    write_parquet(table, tmp_path / "a.parquet", "detections")
    assert (tmp_path / "a.parquet").read_bytes() == encode_parquet(table, "detections").to_pybytes()
