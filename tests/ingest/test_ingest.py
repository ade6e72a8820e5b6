"""Ingest end to end: row counts equal message contents, re-ingest is a no-op, salvage, replace, heal."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest

from loopgap.ingest import heal, ingest_paths
from loopgap.logs.writer import lidar_points_from_size
from loopgap.store import open_store
from loopgap.store.io import commit, stage
from loopgap.store.layout import table_files


def _count(store_root: Path, sql: str) -> list[tuple]:
    return [tuple(r.values()) for r in open_store(store_root).sql(sql).to_pylist()]


def test_row_counts_equal_message_contents(tmp_path: Path, logs_dir: tuple[Path, list[Any]]) -> None:
    d, written = logs_dir
    root = tmp_path / "store"
    report = ingest_paths([d], root)
    assert [f.action for f in report.files] == ["ingested"] * 3
    assert report.exit_code == 0
    store = open_store(root)
    for w in written:
        per_ep = {r["m"]: r for r in store.sql(
            "select e.model as m, e.n_frames, e.status, e.lidar_frames, "
            "(select count(*) from ground_truth g where g.episode_id = e.episode_id) as gt, "
            "(select count(*) from detections x where x.episode_id = e.episode_id) as det, "
            "(select count(*) from tracks t where t.episode_id = e.episode_id) as tr, "
            "(select count(*) from waypoints p where p.episode_id = e.episode_id) as wp, "
            "(select count(*) from events v where v.episode_id = e.episode_id) as ev, "
            "(select count(*) from outcomes o where o.episode_id = e.episode_id) as oc "
            "from episodes e where e.model = $m and e.route_id = $r",
            {"m": w.meta.model, "r": w.meta.route_id}).to_pylist()}
        row = per_ep[w.meta.model]
        assert row["n_frames"] == w.frames
        assert row["gt"] == sum(w.n_gt)
        assert row["det"] == sum(w.n_det)
        assert row["tr"] == sum(w.n_tracks)
        assert row["wp"] == w.n_waypoints
        assert row["ev"] == w.n_events
        assert row["oc"] == 1
        assert row["status"] == "ok"
        assert row["lidar_frames"] == len(w.lidar_points)
    # Per-frame counts and LiDAR sizes line up frame by frame (first episode has LiDAR).
    w = written[0]
    rows = store.sql("select frame_idx, n_ground_truth, n_detections, n_tracks, lidar_points, lidar_bytes "
                     "from frames where model = 'pointpillars@80h' and route_id = 'RouteScenario_0' "
                     "order by frame_idx").to_pylist()
    assert [r["n_ground_truth"] for r in rows] == list(w.n_gt)
    assert [r["n_detections"] for r in rows] == list(w.n_det)
    assert [r["n_tracks"] for r in rows] == list(w.n_tracks)
    assert [r["lidar_points"] for r in rows] == list(w.lidar_points)
    assert all(r["lidar_bytes"] > 16 * r["lidar_points"] for r in rows)
    # Values round-trip in frame order; unknown detector velocities are null.
    det = store.table("detections").collect()
    det = det.filter((det["model"] == "pointpillars@80h") & (det["route_id"] == "RouteScenario_0"))
    np.testing.assert_array_equal(det["x_m"].to_numpy(), np.array(w.det_x))
    assert det["vx_mps"].null_count() > 0
    assert report.rows["detections"] == sum(sum(x.n_det) for x in written)


def test_reingest_is_a_noop(tmp_path: Path, logs_dir: tuple[Path, list[Any]]) -> None:
    d, _ = logs_dir
    root = tmp_path / "store"
    ingest_paths([d], root)
    before = {p: p.stat().st_mtime_ns for p in root.rglob("*.parquet")}
    manifest = sorted((root / "manifest").iterdir())
    again = ingest_paths([d], root)
    assert [f.action for f in again.files] == ["skipped"] * 3
    assert again.bytes_read == 0  # the stat check skips without reading
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*.parquet")} == before
    assert sorted((root / "manifest").iterdir()) == manifest
    # A touched file with the same content is hashed, found, and skipped too.
    f = d / "a" / "ep1.mcap"
    os.utime(f, ns=(f.stat().st_atime_ns, f.stat().st_mtime_ns + 10**9))
    touched = ingest_paths([d], root)
    assert [x.action for x in touched.files] == ["skipped"] * 3
    assert _count(root, "select count(*) from episodes") == [(3,)]


def test_truncated_file_is_salvaged_as_incomplete(tmp_path: Path, make_episode: Any) -> None:
    src = tmp_path / "logs" / "crash.mcap"
    src.parent.mkdir()
    w = make_episode(src, frames=60, flush_every_frames=10, seed=5)
    data = src.read_bytes()
    src.write_bytes(data[: int(len(data) * 0.6)])
    report = ingest_paths([src.parent], tmp_path / "store")
    (f,) = report.files
    assert f.action == "ingested"
    assert f.status == "incomplete"
    assert "truncated" in f.error
    rows = _count(tmp_path / "store", "select status, truncated, has_outcome, n_frames from episodes")
    status, truncated, has_outcome, n_frames = rows[0]
    assert (status, truncated, has_outcome) == ("incomplete", True, False)
    assert 0 < n_frames < w.frames
    # Complete chunks are salvaged whole: each frame that survived has all its boxes.
    per_frame = _count(tmp_path / "store", "select n_detections from frames order by frame_idx")
    assert [r[0] for r in per_frame] == list(w.n_det[:n_frames])
    assert _count(tmp_path / "store", "select count(*) from outcomes") == [(0,)]


def test_a_log_caught_mid_write_is_replaced_by_its_finished_self(tmp_path: Path, make_episode: Any) -> None:
    # A scheduled run that lists the log directory while a recorder still writes a log stores what is there
    # (truncated, incomplete); the next run must take the finished file, not quarantine it as a second file
    # of the same identity. A truncated log from another path still needs --replace.
    src = tmp_path / "logs" / "ep.mcap"
    src.parent.mkdir()
    make_episode(src, frames=60, flush_every_frames=10, seed=5)
    whole = src.read_bytes()
    src.write_bytes(whole[: int(len(whole) * 0.6)])
    root = tmp_path / "store"
    (first,) = ingest_paths([src.parent], root).files
    assert (first.action, first.status) == ("ingested", "incomplete")
    src.write_bytes(whole)
    (done,) = ingest_paths([src.parent], root).files
    assert (done.action, done.status) == ("replaced", "ok"), done
    assert _count(root, "select status, truncated from episodes") == [("ok", False)]
    other = tmp_path / "elsewhere" / "ep.mcap"
    other.parent.mkdir()
    other.write_bytes(whole[: int(len(whole) * 0.5)])
    (refused,) = ingest_paths([other], root).files
    assert refused.action == "quarantined" and "use --replace" in refused.error


def test_truncated_lidar_log_keeps_cloud_sizes(tmp_path: Path, make_episode: Any) -> None:
    src = tmp_path / "crash.mcap"
    w = make_episode(src, frames=30, flush_every_frames=5, lidar=True, seed=9)
    data = src.read_bytes()
    src.write_bytes(data[: int(len(data) * 0.7)])
    (f,) = ingest_paths([src], tmp_path / "store").files
    assert (f.action, f.status) == ("ingested", "incomplete")
    rows = _count(tmp_path / "store", "select lidar_points from frames order by frame_idx")
    n = len(rows)
    assert 0 < n < w.frames
    # The salvage scan reads clouds as it goes; where a cloud survived, its count is the one written.
    got = [r[0] for r in rows]
    assert all(g is None or g == e for g, e in zip(got, w.lidar_points, strict=False))
    assert sum(g is not None for g in got) >= n - 1


def test_log_without_outcome_is_incomplete(tmp_path: Path, make_episode: Any) -> None:
    make_episode(tmp_path / "e.mcap", outcome=False)
    (f,) = ingest_paths([tmp_path / "e.mcap"], tmp_path / "store").files
    assert (f.action, f.status) == ("ingested", "incomplete")
    assert "no /episode/outcome" in f.error


def test_same_identity_is_refused_unless_replace(tmp_path: Path, make_episode: Any) -> None:
    root = tmp_path / "store"
    make_episode(tmp_path / "old.mcap", seed=1)
    ingest_paths([tmp_path / "old.mcap"], root)
    make_episode(tmp_path / "new.mcap", seed=2, frames=9)  # same model, route, repetition; other content
    refused = ingest_paths([tmp_path / "new.mcap"], root)
    assert refused.exit_code == 3
    (f,) = refused.files
    assert f.action == "quarantined"
    assert "same episode identity" in f.error and "--replace" in f.error
    assert _count(root, "select n_frames from episodes") == [(20,)]
    replaced = ingest_paths([tmp_path / "new.mcap"], root, replace=True)
    assert [x.action for x in replaced.files] == ["replaced"]
    assert _count(root, "select n_frames from episodes") == [(9,)]
    assert _count(root, "select count(distinct episode_id) from detections") == [(1,)]
    assert len(table_files(root, "frames")) == 1


def test_heal_removes_parts_without_manifest_entry(tmp_path: Path, make_episode: Any) -> None:
    root = tmp_path / "store"
    make_episode(tmp_path / "e.mcap")
    ingest_paths([tmp_path / "e.mcap"], root)
    # A run killed between its renames and its manifest write leaves parts no entry owns.
    orphan = stage(root, "frames", open_store(root).sql("from frames"), name="f" * 64,
                   partition={"model": "pointpillars@80h"})
    commit([orphan])
    (orphan.final.parent / ".x.parquet.123.tmp").write_bytes(b"partial")
    assert heal(root) == 2
    assert not orphan.final.exists()
    assert _count(root, "select count(*) from frames") == [(20,)]


def test_parquet_writer_settings(tmp_path: Path, make_episode: Any) -> None:
    make_episode(tmp_path / "e.mcap")
    ingest_paths([tmp_path / "e.mcap"], tmp_path / "store")
    (part,) = table_files(tmp_path / "store", "detections")
    meta = pq.ParquetFile(part).metadata
    assert meta.num_row_groups == 1
    cols = {meta.row_group(0).column(i).path_in_schema: meta.row_group(0).column(i)
            for i in range(meta.num_columns)}
    assert cols["x_m"].compression == "ZSTD"
    assert "BYTE_STREAM_SPLIT" in cols["x_m"].encodings
    assert any("DICT" in e for e in cols["class"].encodings)
    assert not any("DICT" in e for e in cols["x_m"].encodings)
    assert part.parent.name == "model=pointpillars@80h"
    # One-row parts are not compressed (nothing to gain, and zstd's per-column set-up is most of their cost).
    for table in ("episodes", "outcomes"):
        (one,) = table_files(tmp_path / "store", table)
        meta = pq.ParquetFile(one).metadata
        assert meta.num_rows == 1
        assert {meta.row_group(0).column(i).compression for i in range(meta.num_columns)} == {"UNCOMPRESSED"}


@pytest.mark.parametrize("n", [0, 1, 2, 3, 7, 100, 4095, 65536, 123457])
def test_lidar_point_count_from_size(n: int) -> None:
    import base64

    import orjson

    for frame, ts in ((0, 0), (12, 1_200_000_000), (123456, 9_999_999_999_999)):
        msg = orjson.dumps({"frame_idx": frame, "timestamp_ns": ts, "num_points": n, "point_format": "xyzi-f32le",
                            "data": base64.b64encode(b"\0" * (16 * n)).decode()})
        assert lidar_points_from_size(len(msg), frame, ts) == n


def test_parallel_jobs_give_the_same_store(tmp_path: Path, logs_dir: tuple[Path, list[Any]]) -> None:
    d, _ = logs_dir
    one = ingest_paths([d], tmp_path / "one", jobs=1)
    two = ingest_paths([d], tmp_path / "two", jobs=2)
    assert [f.action for f in two.files] == ["ingested"] * 3
    assert [f.path for f in two.files] == [f.path for f in one.files]  # committed in path order
    assert open_store(tmp_path / "one").row_counts() == open_store(tmp_path / "two").row_counts()


def test_replace_interrupted_after_its_manifest_entry_is_healed(tmp_path: Path, make_episode: Any,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    import loopgap.ingest.commit as commit

    root = tmp_path / "store"
    make_episode(tmp_path / "old.mcap", seed=1)
    ingest_paths([tmp_path / "old.mcap"], root)
    make_episode(tmp_path / "new.mcap", seed=2, frames=9)

    def crash(*_: object) -> None:
        raise KeyboardInterrupt  # killed after the new entry was written, before the old parts went

    monkeypatch.setattr(commit, "_remove_parts", crash)
    with pytest.raises(KeyboardInterrupt):
        ingest_paths([tmp_path / "new.mcap"], root, replace=True)
    monkeypatch.undo()
    # Both episodes' parts are on disk now; the next run's heal removes the superseded one.
    assert len(table_files(root, "frames")) == 2
    again = ingest_paths([tmp_path / "new.mcap"], root)
    assert [f.action for f in again.files] == ["skipped"]
    assert len(table_files(root, "frames")) == 1
    assert _count(root, "select n_frames from episodes") == [(9,)]


def test_no_lidar_only_chunk_is_decompressed_whole(tmp_path: Path, make_episode: Any,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    # Regression: the sample cloud that checks the size rule used to cost a whole ~4 MiB chunk's
    # decompression and CRC (1.34x on the simulator's LiDAR logs); only the chunk's head is read now.
    from loopgap.logs import reader as mcapread

    (tmp_path / "runs").mkdir()
    w = make_episode(tmp_path / "runs" / "ep.mcap", frames=60, lidar=True, points=3000, seed=4)
    lidar_chunks = []
    real = mcapread._decompress

    def spy(buf: Any, ci: Any, path: str, validate_crcs: bool) -> Any:
        with mcapread.LogFile(path, set()) as log:
            lidar_id = next(cid for cid, ch in log.summary.channels.items() if ch.topic == "/lidar/points")
        if set(ci.message_index_offsets) == {lidar_id}:
            lidar_chunks.append(ci.chunk_start_offset)
        return real(buf, ci, path, validate_crcs)

    monkeypatch.setattr(mcapread, "_decompress", spy)
    ingest_paths([tmp_path / "runs"], tmp_path / "store")
    assert lidar_chunks == []
    got = [r[0] for r in _count(tmp_path / "store", "select lidar_points from frames order by frame_idx")]
    assert got == list(w.lidar_points) == [3000] * 60
