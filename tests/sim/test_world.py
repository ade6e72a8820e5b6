"""Routes, traffic and detector profiles: seeded per route, shared by every detector."""

from __future__ import annotations

import numpy as np
import pytest

from loopgap.errors import SimError
from loopgap.sim import DEFAULT_MODELS, PROFILES, resolve_models
from loopgap.sim.detector import Phantoms, phantom_sites
from loopgap.sim.episode import _PhantomTable
from loopgap.sim.routes import CONTROL_NONE, TOWNS, Route, make_route
from loopgap.sim.traffic import KIND_CROSSING, KIND_LEAD, KIND_ONCOMING, KIND_PARKED, KIND_PEDESTRIAN, make_traffic


def test_route_geometry() -> None:
    r = make_route(7, 1000.0, seed=0)
    assert r.town is TOWNS[1]
    assert r.length_m == pytest.approx(1000.0)
    steps = np.hypot(*np.diff(r.xy, axis=0).T)
    np.testing.assert_allclose(steps, 1.0, atol=1e-6)
    assert r.junction_s.size >= 3
    # Turns are slower than straights. This route (7, seed 0) turns at a junction, so the check is never vacuous.
    turning = np.abs(np.diff(r.heading, append=r.heading[-1])) > 1e-6
    assert (r.junction_turn != 0).any() and turning.any()
    assert r.target_speed[turning].max() < r.town.speed_mps
    assert r.target_speed[~turning].max() == r.town.speed_mps


def test_routes_and_traffic_are_seeded_per_route() -> None:
    a, b = make_route(3, 500.0, 0), make_route(3, 500.0, 0)
    np.testing.assert_array_equal(a.xy, b.xy)
    assert not np.array_equal(make_route(4, 500.0, 0).xy, a.xy)
    assert not np.array_equal(make_route(3, 500.0, 1).xy, a.xy)
    ta, tb = make_traffic(a, 0, 500, 0.1, 2.0), make_traffic(b, 0, 500, 0.1, 2.0)
    np.testing.assert_array_equal(ta.s_table, tb.s_table)
    np.testing.assert_array_equal(ta.p0, tb.p0)


def test_traffic_has_every_kind() -> None:
    kinds: set[int] = set()
    for rid in range(6):
        r = make_route(rid, 1000.0, 0)
        kinds |= set(make_traffic(r, 0, 1000, 0.1, 2.0).kind.tolist())
    assert {KIND_LEAD, KIND_ONCOMING, KIND_PARKED, KIND_CROSSING, KIND_PEDESTRIAN} <= kinds


def test_lead_vehicles_never_overlap() -> None:
    r = make_route(0, 1000.0, 0)
    t = make_traffic(r, 0, 3000, 0.1, 2.0)
    lead = np.flatnonzero(t.kind == KIND_LEAD)
    s = t.s_table[:, lead]
    gaps = s[:, :-1] - s[:, 1:] - 0.5 * (t.size[lead[:-1], 0] + t.size[lead[1:], 0])
    assert np.nanmin(gaps) > 0.5


def test_sixteen_models_named_like_the_study() -> None:
    assert len(DEFAULT_MODELS) == 16
    archs = {m.split("@")[0] for m in DEFAULT_MODELS}
    assert len(archs) == 8
    assert {m.split("@")[1] for m in DEFAULT_MODELS} == {"36h", "72h"}
    assert all(m in PROFILES for m in DEFAULT_MODELS)
    assert resolve_models(2) == DEFAULT_MODELS[:2]
    assert resolve_models("perfect, blind") == ("perfect", "blind")
    with pytest.raises(SimError, match="unknown model"):
        resolve_models("nope@1h")


def test_phantoms_are_placed_on_the_route_and_seen_in_their_window() -> None:
    s = np.arange(0.0, 101.0)
    z = np.zeros(0)
    route = Route(0, TOWNS[0], np.stack([np.zeros_like(s), s], axis=1), s, np.full_like(s, np.pi / 2),
                  np.full_like(s, 8.0), z, z.astype(np.int64), np.full(0, CONTROL_NONE), z, z, z)  # straight north
    ph = Phantoms(s_m=np.array([10.0, 50.5]), offset_m=np.array([2.0, -1.0]), yaw_rel=np.array([0.0, np.pi / 2]),
                  size=np.ones((2, 3)), cls=np.zeros(2, np.int64), r_near=np.array([0.0, 5.0]),
                  r_far=np.array([30.0, 40.0]), score_logit=np.zeros(2))
    none = phantom_sites(PROFILES["perfect"], np.random.SeedSequence(0), 100.0)  # perfect has no phantoms
    table = _PhantomTable.build(route, [ph, none])
    # 2 m left of a northbound route is 2 m west.
    np.testing.assert_allclose(table.xy[0], [[-2.0, 10.0], [1.0, 50.5]], atol=1e-12)
    np.testing.assert_allclose(table.yaw[0], [np.pi / 2, np.pi], atol=1e-12)
    np.testing.assert_array_equal(table.in_window(np.array([0, 0]), np.array([[2.0, 2.0], [31.0, 31.0]])),
                                  [[True, False], [False, True]])
    # The second episode has no phantoms: its padded slots are never visible.
    assert table.counts == [2, 0]
    assert not table.in_window(np.array([1]), np.zeros((1, 2))).any()
