"""The leaderboard 1.0 criteria, on constructed situations, by scenario_runner's rules (``atomic_criteria.py``
of the carla-scenario-runner wheel; see loopgap.sim.scoring)."""

from __future__ import annotations

import numpy as np
import pytest

from loopgap.sim.scoring import (
    EpisodeScore,
    InRouteTest,
    OutsideRouteLanesTest,
    RedLightTest,
    StopTest,
)

ONE = np.array([0])


def test_pinned_ego_counts_once() -> None:
    # The ego stands against the same car for 20 s at 10 Hz: the contact event fires every frame. The last id
    # is forgotten after 5 s, but the ego's own registered location (within 3 m) still rules it out.
    sc = EpisodeScore()
    counted = 0
    for k in range(200):
        t = 0.1 * k
        sc.collisions.update(t, 10.0, 0.0)
        counted += sc.collision(k, t, "collision_vehicle", 7, 10.0, 0.0) is not None
    assert counted == 1
    assert sc.counts["collisions_vehicle"] == 1 and sc.penalty == pytest.approx(0.6)


def test_same_actor_again_after_five_seconds_and_elsewhere() -> None:
    sc = EpisodeScore()
    assert sc.collision(0, 0.0, "collision_vehicle", 7, 0.0, 0.0) is not None
    sc.collisions.update(4.9, 10.0, 0.0)  # moved 10 m: the location is forgotten (> 5 m), the id is not (< 5 s)
    assert sc.collision(1, 4.9, "collision_vehicle", 7, 10.0, 0.0) is None
    sc.collisions.update(5.01, 10.0, 0.0)  # 5.01 s > MAX_ID_TIME: the id is forgotten too
    assert sc.collision(2, 5.01, "collision_vehicle", 7, 10.0, 0.0) is not None
    # 0.6 x 0.6 = 0.36.
    assert sc.penalty == pytest.approx(0.36)


def test_only_the_last_actor_is_remembered() -> None:
    # A, then B, then A again, each 10 m apart and within 5 s: scenario_runner keeps one last id, so the
    # second contact with A counts.
    sc = EpisodeScore()
    assert sc.collision(0, 0.0, "collision_vehicle", 1, 0.0, 0.0) is not None
    sc.collisions.update(0.5, 10.0, 0.0)
    assert sc.collision(1, 0.5, "collision_vehicle", 2, 10.0, 0.0) is not None
    sc.collisions.update(1.0, 20.0, 0.0)
    assert sc.collision(2, 1.0, "collision_vehicle", 1, 20.0, 0.0) is not None


def test_a_new_actor_near_a_registered_ego_location_is_ignored_until_forgotten() -> None:
    sc = EpisodeScore()
    sc.collision(0, 0.0, "collision_vehicle", 1, 0.0, 0.0)
    assert sc.collision(1, 0.1, "collision_pedestrian", 2, 3.0, 0.0) is None  # 3.0 <= MIN_AREA (<=)
    sc.collisions.update(0.2, 4.0, 0.0)  # 4 m away: still registered (forgotten beyond 5 m)
    assert sc.collision(2, 0.2, "collision_pedestrian", 2, 2.9, 0.0) is None
    sc.collisions.update(0.3, 6.0, 0.0)
    assert sc.collision(3, 0.3, "collision_pedestrian", 2, 6.0, 0.0) is not None


def test_static_contacts_do_not_set_the_last_id() -> None:
    sc = EpisodeScore()
    assert sc.collision(0, 0.0, "collision_static", -1, 0.0, 0.0) is not None
    assert sc.collisions.last_id is None
    assert sc.collision(1, 0.1, "collision_static", -1, 3.5, 0.0) is not None  # 3.5 m from the registration


def test_penalties_multiply_and_driving_score() -> None:
    sc = EpisodeScore()
    sc.collision(0, 0.0, "collision_pedestrian", 1, 0.0, 0.0)
    sc.collision(1, 1.0, "collision_static", -1, 50.0, 0.0)
    sc.infraction(2, "red_light", 90.0, 0.0, "Agent ran a red light 0")
    sc.infraction(3, "stop_sign", 120.0, 0.0, "Agent ran a stop with id=1")
    # 0.50 x 0.65 x 0.70 x 0.80 = 0.182; DS = 80 x 0.182 = 14.56.
    assert sc.penalty == pytest.approx(0.182)
    assert sc.driving_score(80.0) == pytest.approx(14.56)
    assert sc.counts["red_light"] == 1 and sc.counts["stop_sign"] == 1


def test_outside_route_lanes_multiplies_by_the_share_driven_outside() -> None:
    # Lanes: ego lane at 0 and oncoming at +3.5 (3.5 m wide), parking at -3.05 (2.6 m wide).
    lanes = np.array([[0.0, 3.5], [3.5, 3.5], [-3.05, 2.6]])
    test = OutsideRouteLanesTest(1, lanes, 1.75)
    no = np.array([False])
    for _ in range(180):  # 180 m in the ego lane
        test.step(ONE, np.array([1.0]), np.array([0.2]), no)
    for _ in range(20):  # 20 m in the oncoming lane, outside a junction
        test.step(ONE, np.array([1.0]), np.array([3.4]), no)
    for _ in range(10):  # the oncoming lane inside a junction does not count
        test.step(ONE, np.array([1.0]), np.array([3.4]), np.array([True]))
    for _ in range(10):  # 7 m right of the centre: 2.65 m beyond the parking lane's edge (> 1.3 m)
        test.step(ONE, np.array([1.0]), np.array([-7.0]), no)
    assert test.wrong_m[0] == pytest.approx(30.0) and test.total_m[0] == pytest.approx(220.0)
    sc = EpisodeScore()
    ev = sc.outside_lanes(5, float(test.wrong_m[0]), float(test.total_m[0]), 0.0, 0.0)
    # 30 / 220 = 13.636 %; penalty 1 - 0.13636 = 0.86364.
    assert ev is not None and ev.type == "outside_route_lanes"
    assert sc.penalty == pytest.approx(1 - 30 / 220)
    assert EpisodeScore().outside_lanes(5, 0.0, 220.0, 0.0, 0.0) is None


def test_a_red_light_crossing_counts_once() -> None:
    test = RedLightTest(np.array([50.0, 150.0]), np.array([True, False]), 1, 1.4)
    red = np.array([True, True])
    tail = np.arange(40.0, 60.0, 0.7)
    hits = []
    for a, b in zip(tail[:-1], tail[1:], strict=True):
        hits += test.step(ONE, np.array([a]), np.array([b]), np.array([0.0]), red)
    assert hits == [(0, 0)]
    # Green: nothing. In the other lane (3.5 m left): nothing. Junction 1 has no light.
    again = RedLightTest(np.array([50.0, 150.0]), np.array([True, False]), 1, 1.4)
    assert again.step(ONE, np.array([49.5]), np.array([50.5]), np.array([0.0]), np.array([False, True])) == []
    assert again.step(ONE, np.array([49.5]), np.array([50.5]), np.array([3.5]), red) == []
    assert again.step(ONE, np.array([149.5]), np.array([150.5]), np.array([0.0]), red) == []


def _drive_stop(speeds: np.ndarray, s0: float = 0.0) -> int:
    test = StopTest(np.array([60.0]), np.array([True]), 4.0, 1)
    s = s0
    n = 0
    for v in speeds:
        n += len(test.step(ONE, np.array([s]), np.array([v]), np.array([True])))
        s += 0.1 * v
    return n


def test_running_a_stop_sign_counts_once_and_stopping_does_not() -> None:
    assert _drive_stop(np.full(1000, 8.0)) == 1
    # 71 frames at 0.8 m: stop for 1 s with the centre at 56.8 m (inside the 56-60 m trigger volume), then go.
    speeds = np.concatenate([np.full(71, 8.0), np.zeros(10), np.full(300, 8.0)])
    assert _drive_stop(speeds) == 0
    # scenario_runner counts a stop anywhere within the 20 m before the volume as obeying it.
    early = np.concatenate([np.full(50, 8.0), np.zeros(10), np.full(300, 8.0)])  # stops at 40 m
    assert _drive_stop(early) == 0


def test_driving_against_the_lane_is_not_checked_for_stop_signs() -> None:
    test = StopTest(np.array([60.0]), np.array([True]), 4.0, 1)
    n = 0
    for s in np.arange(0.0, 100.0, 0.8):
        n += len(test.step(ONE, np.array([s]), np.array([8.0]), np.array([False])))
    assert n == 0


def test_in_route_test_deviation_rules() -> None:
    far = InRouteTest(1, 100.0)
    assert not far.step(ONE, np.array([1.0]), np.array([29.9]))[0]
    assert far.step(ONE, np.array([1.0]), np.array([30.0]))[0]
    # 15-30 m off the route for more than 30 % of its length is a deviation too.
    wide = InRouteTest(1, 100.0)
    flags = [wide.step(ONE, np.array([1.0]), np.array([16.0]))[0] for _ in range(31)]
    assert not any(flags[:30]) and flags[30]


def test_terminations_carry_no_penalty() -> None:
    sc = EpisodeScore()
    ev = sc.termination(10, "blocked", 0.0, 0.0, "Agent got blocked")
    assert ev.penalty == 1.0 and sc.penalty == 1.0 and sc.counts["blocked"] == 1
