"""Tracker: identity through crossings and brief misses, the speed heuristic, the 4-frame rule, batching."""

from __future__ import annotations

import numpy as np

from loopgap.agent.tracker import Tracker, TrackerConfig

DT = 0.1


def _car(x: float, y: float, yaw: float = 0.0) -> list[float]:
    return [x, y, 0.8, 4.5, 1.9, 1.6, yaw]


def test_speed_on_constant_velocity() -> None:
    # A car at 8 m/s forward and 0.5 m/s left, seen from a static ego: the last two centres are
    # (0.8, 0.05) m apart per 0.1 s -> |v| = hypot(8, 0.5) = 8.0156 m/s, direction as the displacement.
    trk = Tracker(TrackerConfig(), DT)
    for k in range(6):
        out = trk.update(np.array([_car(10 + 0.8 * k, 2 + 0.05 * k)]), np.array([0]), (0.0, 0.0, 0.0))
    np.testing.assert_allclose(out.velocities, [[8.0, 0.5]], atol=1e-9)
    np.testing.assert_allclose(np.hypot(*out.velocities[0]), np.hypot(8.0, 0.5))


def test_speed_is_over_ground_under_ego_motion() -> None:
    # The ego drives at 10 m/s along world +y (yaw 90 deg); a parked car is at world (5, 30). Its ego-frame
    # position changes every frame but its ground speed is 0.
    trk = Tracker(TrackerConfig(), DT)
    for k in range(5):
        ey = 1.0 * k
        pose = (0.0, ey, np.pi / 2)
        # World (5, 30) in an ego frame at (0, ey) facing +y: x_ego = 30 - ey, y_ego = -5.
        out = trk.update(np.array([_car(30 - ey, -5.0, -np.pi / 2)]), np.array([0]), pose)
    np.testing.assert_allclose(out.velocities, [[0.0, 0.0]], atol=1e-9)
    np.testing.assert_allclose(out.boxes[0, :2], [30 - 4.0, -5.0], atol=1e-9)


def test_four_frame_rule() -> None:
    trk = Tracker(TrackerConfig(min_hits=4), DT)
    seen = []
    for k in range(5):
        out = trk.update(np.array([_car(10 + 0.5 * k, 0)]), np.array([0]), (0.0, 0.0, 0.0))
        seen.append(bool(out.confirmed[0]))
    # Matched in frames 0..3 -> 4 consecutive hits at frame 3.
    assert seen == [False, False, False, True, True]


def test_flickering_detection_never_confirmed() -> None:
    trk = Tracker(TrackerConfig(min_hits=4, max_misses=2), DT)
    for k in range(12):
        det = np.array([_car(10, 0)]) if k % 2 == 0 else np.zeros((0, 7))
        out = trk.update(det, np.zeros(det.shape[0], int), (0.0, 0.0, 0.0))
        assert not out.confirmed.any()
        assert out.hits.max(initial=0) <= 1


def test_identity_through_brief_miss() -> None:
    trk = Tracker(TrackerConfig(max_misses=2), DT)
    ids = []
    for k in range(10):
        det = np.array([_car(10 + 0.8 * k, 0)]) if k not in (5, 6) else np.zeros((0, 7))
        out = trk.update(det, np.zeros(det.shape[0], int), (0.0, 0.0, 0.0))
        ids.append(out.track_ids.tolist())
        if k in (5, 6):
            # Coasting on the constant-velocity prediction (0.8 m per frame).
            np.testing.assert_allclose(out.boxes[0, 0], 10 + 0.8 * k, atol=1e-9)
            assert out.confirmed[0]
    assert all(i == [0] for i in ids)


def test_track_dies_after_max_misses() -> None:
    trk = Tracker(TrackerConfig(max_misses=2), DT)
    trk.update(np.array([_car(10, 0)]), np.array([0]), (0.0, 0.0, 0.0))
    for _ in range(2):
        out = trk.update(np.zeros((0, 7)), np.zeros(0, int), (0.0, 0.0, 0.0))
        assert out.track_ids.size == 1
    out = trk.update(np.zeros((0, 7)), np.zeros(0, int), (0.0, 0.0, 0.0))
    assert out.track_ids.size == 0
    # A new detection then starts a new identity.
    out = trk.update(np.array([_car(10, 0)]), np.array([0]), (0.0, 0.0, 0.0))
    assert out.track_ids.tolist() == [1]


def test_identity_through_crossing() -> None:
    # Two cars cross an X: A goes (0,-5)->(+x,+y), B goes (0,+5)->(+x,-y), passing 1 m apart laterally at the
    # crossing (they meet at x=8 with y=+-0.5 offsets by construction); constant velocity keeps them apart.
    trk = Tracker(TrackerConfig(), DT)
    first = None
    for k in range(40):
        ya = -5 + 0.25 * k + 0.5
        yb = 5 - 0.25 * k - 0.5
        x = 0.6 * k
        dets = np.array([_car(x, yb, -0.4), _car(x + 1.0, ya, 0.4)])  # B listed first on purpose
        if k % 7 == 3:
            dets = dets[::-1]
        out = trk.update(dets, np.zeros(2, int), (-20.0, 0.0, 0.0))
        by_id = {int(i): out.boxes[j] for j, i in enumerate(out.track_ids)}
        if first is None:
            first = {i: np.sign(b[1]) for i, b in by_id.items()}
        else:
            # Before the crossing B is left (y > 0); afterwards right. A does the opposite.
            assert set(by_id) == set(first)
    final = {i: np.sign(b[1]) for i, b in by_id.items()}
    assert first is not None and all(final[i] == -first[i] for i in first)


def test_classes_never_associate() -> None:
    trk = Tracker(TrackerConfig(), DT)
    trk.update(np.array([_car(10, 0)]), np.array([0]), (0.0, 0.0, 0.0))
    out = trk.update(np.array([_car(10, 0)]), np.array([1]), (0.0, 0.0, 0.0))
    # The car track coasts (hits 0) and the pedestrian starts a track of its own.
    assert out.track_ids.tolist() == [0, 1]
    assert out.classes.tolist() == [0, 1]
    assert out.hits.tolist() == [0, 1]


def test_batch_equals_single_scenes() -> None:
    rng = np.random.default_rng(3)
    n_scenes, frames = 4, 25
    singles = [Tracker(TrackerConfig(), DT) for _ in range(n_scenes)]
    batch = Tracker(TrackerConfig(), DT, n_scenes=n_scenes)
    truth = rng.uniform(-20, 20, (n_scenes, 6, 2))
    vel = rng.uniform(-3, 3, (n_scenes, 6, 2))
    for k in range(frames):
        boxes, cls, scene = [], [], []
        poses = np.stack([np.full(n_scenes, 0.5 * k), np.zeros(n_scenes), np.full(n_scenes, 0.01 * k)], axis=1)
        per = []
        for s in range(n_scenes):
            seen = rng.random(6) < 0.8
            xy = truth[s] + vel[s] * k * DT + rng.normal(0, 0.1, (6, 2))
            b = np.array([_car(x, y) for x, y in xy[seen]]).reshape(-1, 7)
            c = rng.integers(0, 2, b.shape[0])
            per.append((b, c))
            boxes.append(b)
            cls.append(c)
            scene.append(np.full(b.shape[0], s))
        active = np.array([s for s in range(n_scenes) if not (s == 2 and k % 5 == 0)])  # scene 2 skips frames
        sel = np.isin(np.concatenate(scene), active)
        got = batch.update_batch(
            np.concatenate(boxes)[sel], np.concatenate(cls)[sel], np.concatenate(scene)[sel], active, poses[active]
        )
        for j, s in enumerate(active.tolist()):
            want = singles[s].update(per[s][0], per[s][1], tuple(poses[s]))
            for name in ("track_ids", "classes", "boxes", "velocities", "ages", "hits", "confirmed"):
                np.testing.assert_array_equal(getattr(got[j], name), getattr(want, name))


def test_speed_after_a_miss_uses_the_elapsed_time() -> None:
    # Seen at frames 0, 1, 3 moving 0.8 m per frame: the last two centres are 1.6 m apart over 0.2 s -> 8 m/s.
    trk = Tracker(TrackerConfig(), DT)
    for k in (0, 1, 2, 3):
        det = np.array([_car(10 + 0.8 * k, 0)]) if k != 2 else np.zeros((0, 7))
        out = trk.update(det, np.zeros(det.shape[0], int), (0.0, 0.0, 0.0))
    np.testing.assert_allclose(out.velocities, [[8.0, 0.0]], atol=1e-9)
    assert out.hits.tolist() == [1] and out.ages.tolist() == [3]


def test_detection_velocities_come_from_the_tracks_they_update() -> None:
    # Regression: the simulator logged no detection velocities, so AVE was 1 for every model. Each detection
    # now carries the velocity of the track it updated, in its ego axes. The ego drives at 10 m/s along world
    # +y (yaw 90 deg) and a car moves at 8 m/s along world +x: in ego axes (x = world +y, y = world -x) that
    # is (0, -8) m/s. A detection that starts a track has no velocity yet (NaN).
    trk = Tracker(TrackerConfig(), DT)
    first = None
    for k in range(4):
        ey = 1.0 * k
        cx = 0.8 * k  # world x of the car
        # World (cx, 30) seen from (0, ey) facing +y: x_ego = 30 - ey, y_ego = -cx.
        trk.update_batch_flat(np.array([_car(30 - ey, -cx, -np.pi / 2)]), np.array([0]), np.array([0]),
                              np.array([0]), np.array([[0.0, ey, np.pi / 2]]))
        if first is None:
            first = trk.last_detection_velocity_mps.copy()
    assert first is not None and np.isnan(first).all()
    np.testing.assert_allclose(trk.last_detection_velocity_mps, [[0.0, -8.0]], atol=1e-9)
