"""Leaderboard 1.0 scoring rules, hand-derived."""

from __future__ import annotations

import pytest

from loopgap.sim.scoring import EpisodeScore


def test_same_actor_once_per_five_seconds() -> None:
    sc = EpisodeScore()
    assert sc.collision(0, 0.0, "collision_vehicle", 7, 0.0, 0.0) is not None
    sc.forget_far(10.0, 0.0)  # the ego moved on: the location is forgotten
    assert sc.collision(1, 4.9, "collision_vehicle", 7, 10.0, 0.0) is None  # same actor, < 5 s
    ev = sc.collision(2, 5.0, "collision_vehicle", 7, 10.0, 0.0)
    assert ev is not None and ev.penalty == 0.6
    assert sc.counts["collisions_vehicle"] == 2
    assert sc.penalty == pytest.approx(0.6 * 0.6)


def test_nearby_collision_with_other_actor_ignored_until_forgotten() -> None:
    sc = EpisodeScore()
    sc.collision(0, 0.0, "collision_vehicle", 1, 0.0, 0.0)
    assert sc.collision(1, 0.1, "collision_pedestrian", 2, 2.0, 0.0) is None  # within 3 m of a registration
    sc.forget_far(4.0, 0.0)  # 4 m away: still remembered (forgotten beyond 5 m)
    assert sc.collision(2, 0.2, "collision_pedestrian", 2, 2.9, 0.0) is None
    sc.forget_far(6.0, 0.0)
    assert sc.collision(3, 0.3, "collision_pedestrian", 2, 2.9, 0.0) is not None


def test_penalties_multiply_and_driving_score() -> None:
    sc = EpisodeScore()
    sc.collision(0, 0.0, "collision_pedestrian", 1, 0.0, 0.0)
    sc.collision(1, 1.0, "collision_static", -1, 50.0, 0.0)
    # 0.50 x 0.65 = 0.325; DS = 80 x 0.325 = 26.
    assert sc.penalty == pytest.approx(0.325)
    assert sc.driving_score(80.0) == pytest.approx(26.0)
    assert sc.counts["collisions_pedestrian"] == 1 and sc.counts["collisions_static"] == 1


def test_terminations_carry_no_penalty() -> None:
    sc = EpisodeScore()
    ev = sc.termination(10, "blocked", 0.0, 0.0, "Agent got blocked")
    assert ev.penalty == 1.0 and sc.penalty == 1.0 and sc.counts["blocked"] == 1
