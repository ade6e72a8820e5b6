"""Detector profiles: independent factors, a documented prior, calibration without the true error, persistent
phantoms, latency and dropouts, and per-episode determinism."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from loopgap.sim.detector import (
    DEFAULT_MODELS,
    PRIOR,
    PROFILES,
    DetectorProfile,
    DetectorState,
    Phantoms,
    PlannerDelay,
    detect,
    get_profile,
    max_abs_spearman,
    model_names,
    named_design,
    phantom_sites,
    profile_matrix,
    profile_table_markdown,
    sample_profiles,
    visibility_logit,
)

PERFECT = get_profile("perfect")


def _scene(b: int, xs: list[float], ys: list[float] | None = None) -> dict[str, np.ndarray]:
    """``b`` copies of one frame with cars at ``(xs, ys)`` (ego frame), no ghost sites, no phantoms."""
    a = len(xs)
    gt = np.zeros((b, a, 7))
    gt[..., 0] = xs
    gt[..., 1] = ys if ys is not None else 0.0
    gt[..., 2], gt[..., 3:6], gt[..., 6] = 0.75, (4.5, 1.9, 1.5), 0.3
    return {"gt_boxes": gt, "gt_cls": np.zeros(a, dtype=np.int64),
            "gt_valid": np.ones((b, a), dtype=bool), "ghost_boxes": np.zeros((b, 0, 7)),
            "ghost_cls": np.zeros(0, dtype=np.int64), "actor_cols": np.arange(a), "ghost_cols": np.zeros(0, int)}


def _state(profiles: list[DetectorProfile], seeds: list[int], n_actors: int, n_ghosts: int = 0,
           n_phantoms: list[int] | None = None) -> DetectorState:
    return DetectorState(profiles, [np.random.default_rng(s) for s in seeds], n_actors, n_ghosts, n_phantoms)


def _run(state: DetectorState, scene: dict[str, np.ndarray], **kw: object) -> tuple[np.ndarray, ...]:
    b = scene["gt_boxes"].shape[0]
    return detect(state, np.arange(b), **scene, **kw)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------- calibration


def test_scores_do_not_depend_on_the_true_error() -> None:
    # Two detectors identical but for localisation, size and heading quality: same streams, same scores.
    base = dataclasses.replace(get_profile("pvrcnn@72h"), dup_prob=0.0, clutter_rate=0.0)
    sloppy = dataclasses.replace(base, centre_sigma_m=1.5, centre_sigma_per_m=0.05, size_sigma=0.5,
                                 yaw_sigma_rad=0.8, flip_prob=0.5)
    scene = _scene(1, [5.0, 12.0, 20.0, 33.0, 41.0, 50.0], [0.0, 3.0, -4.0, 1.0, 6.0, -2.0])
    s1, s2 = _state([base], [3], 6), _state([sloppy], [3], 6)
    moved = False
    for _ in range(5):
        b1, c1, sc1, _ = _run(s1, scene)
        b2, c2, sc2, _ = _run(s2, scene)
        np.testing.assert_array_equal(sc1, sc2)
        np.testing.assert_array_equal(c1, c2)
        moved |= not np.allclose(b1, b2)
    assert moved


def test_scores_ignore_the_latents_that_drive_box_errors() -> None:
    prof = dataclasses.replace(get_profile("second@36h"), dup_prob=0.0, clutter_rate=0.0)
    scene = _scene(1, [8.0, 25.0, 40.0], [1.0, -2.0, 3.0])
    s1, s2 = _state([prof], [11], 3), _state([prof], [11], 3)
    _run(s1, scene), _run(s2, scene)
    s2.latent[..., :4] += 3.0  # radial, tangential, size, yaw latents
    b1, _, sc1, _ = _run(s1, scene)
    b2, _, sc2, _ = _run(s2, scene)
    np.testing.assert_array_equal(sc1, sc2)
    assert not np.allclose(b1, b2)


def test_over_and_under_confidence_as_documented() -> None:
    # score = sigmoid(bias + temperature * visibility_logit): an over-confident (bias +1, temperature 2)
    # detector's logits spread 4x as much as an under-confident one's (bias -1, temperature 0.5).
    r, th = np.array([5.0, 15.0, 25.0, 35.0, 45.0, 55.0]), np.radians([0.0, 60.0, 120.0, 180.0, 240.0, 300.0])
    xs, ys = list(r * np.cos(th)), list(r * np.sin(th))  # far apart in bearing: nobody is occluded
    over = dataclasses.replace(PERFECT, score_bias=1.0, score_temperature=2.0)
    under = dataclasses.replace(PERFECT, score_bias=-1.0, score_temperature=0.5)
    scene = _scene(2, xs, ys)
    _, _, sc, ep = _run(_state([over, under], [0, 1], 6), scene)
    logit = np.log(sc / (1 - sc))
    lo, lu = logit[ep == 0], logit[ep == 1]
    np.testing.assert_allclose(lo - 1.0, 4.0 * (lu + 1.0), atol=1e-6)
    cue = visibility_logit(r, np.zeros(6), np.zeros(6, dtype=bool))
    np.testing.assert_allclose(lu, -1.0 + 0.5 * cue, atol=1e-6)
    assert lo.std() == pytest.approx(4.0 * lu.std())
    assert sc[ep == 0].min() > sc[ep == 1].max()  # over-confident scores everything higher here
    # Noisy calibration: same visibility, different scores.
    noisy = dataclasses.replace(PERFECT, score_bias=-2.0, score_noise=1.0)
    _, _, sc_n, _ = _run(_state([noisy], [2], 4), _scene(1, [20.0, 0.0, -20.0, 0.0], [0.0, 20.0, 0.0, -20.0]))
    assert np.ptp(sc_n) > 0.05


# ---------------------------------------------------------------------------------------------- reference


def test_perfect_is_the_ground_truth_with_constant_score_at_equal_visibility() -> None:
    # Four unoccluded cars at 20 m in four directions: equal visibility, equal scores.
    scene = _scene(1, [20.0, 0.0, -20.0, 0.0], [0.0, 20.0, 0.0, -20.0])
    ph = np.zeros((1, 1, 7))
    ph[0, 0, :] = [15.0, 1.0, 0.75, 4.5, 1.9, 1.5, 0.0]
    state = _state([PERFECT], [5], 4, 0, [1])
    for _ in range(10):
        boxes, cls, sc, ep = _run(state, scene, phantom_boxes=ph, phantom_cls=np.zeros((1, 1), int),
                                  phantom_logit=np.zeros((1, 1)), phantom_valid=np.ones((1, 1), bool))
        np.testing.assert_array_equal(boxes, scene["gt_boxes"][0])
        np.testing.assert_array_equal(cls, 0)
        np.testing.assert_array_equal(ep, 0)
        assert np.ptp(sc) == 0.0 and sc[0] > 0.9


def test_reference_profiles_have_no_false_positives_noise_latency_or_dropouts() -> None:
    for name in ("perfect", "oracle"):
        p = get_profile(name)
        assert p.ghost_rate == p.clutter_rate == p.phantom_per_km == p.dup_prob == 0.0
        assert p.centre_sigma_m == p.size_sigma == p.yaw_sigma_rad == p.flip_prob == p.score_noise == 0.0
        assert p.latency_frames == 0 and p.dropout_prob == 0.0
    assert get_profile("oracle").oracle_planner and not PERFECT.oracle_planner
    assert {"poor", "blind", "ghosts"} <= set(PROFILES)
    archs = ("pointpillars", "second", "voxelrcnn", "pillarnet", "pvrcnn", "pvrcnnpp", "parta2", "centerpoint")
    assert tuple(f"{a}@{c}" for a in archs for c in ("36h", "72h")) == DEFAULT_MODELS
    assert get_profile("parta2@36h").architecture == "parta2"


# ---------------------------------------------------------------------------------------- latency, dropout


def test_latency_leaves_the_boxes_on_their_own_frame() -> None:
    # A late detector's boxes still describe the frame whose sensor data they came from (that frame's
    # ground truth is what offline metrics compare them with); only the planner gets them late.
    lag = dataclasses.replace(PERFECT, latency_frames=3)
    scene = _scene(1, [20.0, 30.0], [0.0, 5.0])
    boxes, *_ = _run(_state([lag], [0], 2), scene)
    np.testing.assert_array_equal(boxes, scene["gt_boxes"][0])


def _rows(xs: list[float], vx: float = 0.0) -> np.ndarray:
    """Planner rows ``[x, y, yaw, l, w, vx, vy, cls]`` of cars at ``(x, 0)`` heading along the ego's x axis."""
    r = np.zeros((len(xs), 8))
    r[:, 0], r[:, 3], r[:, 4], r[:, 5] = xs, 4.5, 1.9, vx
    return r


def test_the_planner_receives_a_late_detectors_tracks_late_where_the_objects_were() -> None:
    # Episode 0 has no latency, episode 1 two frames. The egos drive along world x at 1 m per frame and
    # each sees one car; the tracks are in each ego frame. Frame k: ego at (k, 0), car at (20 + 2k, 0) in the
    # world, so the car is at 20 + k in the ego frame and moves at 20 m/s (2 m per 0.1 s frame).
    delay = PlannerDelay([PERFECT, dataclasses.replace(PERFECT, latency_frames=2)])
    ia = np.array([0, 1])
    got = []
    for k in range(4):
        poses = np.array([[k, 0.0, 0.0], [k, 0.0, 0.0]])
        rows, slot = delay.step(np.concatenate([_rows([20.0 + k], 20.0), _rows([20.0 + k], 20.0)]),
                                np.array([0, 1]), ia, poses)
        got.append((rows, slot))
    # Episode 0 sees the car of the current frame; episode 1 nothing in frames 0 and 1, then frame k - 2's
    # car: world x = 20 + 2(k - 2), seen from the ego at x = k, i.e. 20 + 2k - 4 - k = 16 + k.
    for k, (rows, slot) in enumerate(got):
        np.testing.assert_allclose(rows[slot == 0][:, 0], [20.0 + k])
        late = rows[slot == 1]
        if k < 2:
            assert late.shape == (0, 8)
        else:
            np.testing.assert_allclose(late[:, [0, 1, 2, 5, 6]], [[16.0 + k, 0.0, 0.0, 20.0, 0.0]], atol=1e-12)
    # Only the late episode's rows are kept for later frames (episode 0 never reads any back).
    assert all(set(ep.tolist()) == {1} for _rows_world, ep in delay._hist)


def test_a_late_track_is_seen_from_the_turned_ego_and_keeps_its_world_heading() -> None:
    # The ego turns by 90 degrees between the frames: a car 10 m ahead (world (10, 0), heading and moving
    # along world x) is then 10 m to the ego's right, heading right, moving right.
    delay = PlannerDelay([dataclasses.replace(PERFECT, latency_frames=1)])
    ia, slot = np.array([0]), np.array([0])
    delay.step(_rows([10.0], 5.0), slot, ia, np.array([[0.0, 0.0, 0.0]]))
    rows, s = delay.step(np.zeros((0, 8)), np.zeros(0, np.int64), ia, np.array([[0.0, 0.0, np.pi / 2]]))
    np.testing.assert_array_equal(s, [0])
    np.testing.assert_allclose(rows[0, [0, 1, 2, 5, 6]], [0.0, -10.0, -np.pi / 2, 0.0, -5.0], atol=1e-12)


def test_without_latency_the_planner_rows_pass_through_untouched() -> None:
    delay = PlannerDelay([PERFECT, PERFECT])
    rows, slot = _rows([5.0, 7.0, 9.0]), np.array([0, 0, 1])
    got_rows, got_slot = delay.step(rows, slot, np.array([0, 3]), np.zeros((2, 3)))
    assert got_rows is rows and got_slot is slot


def test_a_stopped_episode_drops_out_of_the_delay() -> None:
    # Episode 1 (lag 1) stops after frame 0; at frame 1 only episode 0 runs, and frame 0's rows of episode 1
    # must not reach episode 0.
    delay = PlannerDelay([dataclasses.replace(PERFECT, latency_frames=1)] * 2)
    delay.step(_rows([5.0, 6.0]), np.array([0, 1]), np.array([0, 1]), np.zeros((2, 3)))
    rows, slot = delay.step(_rows([8.0]), np.array([0]), np.array([0]), np.zeros((1, 3)))
    np.testing.assert_allclose(rows[:, 0], [5.0])
    np.testing.assert_array_equal(slot, [0])


def test_dropout_one_gives_no_detections_at_all() -> None:
    drop = dataclasses.replace(get_profile("ghosts"), dropout_prob=1.0, recall_max=1.0)
    scene = _scene(1, [10.0, 20.0])
    scene["ghost_boxes"] = np.tile([[[12.0, 3.0, 0.75, 4.5, 1.9, 1.5, 0.0]]], (1, 1, 1))
    scene["ghost_cls"], scene["ghost_cols"] = np.zeros(1, int), np.arange(1)
    state = _state([drop], [1], 2, 1, [1])
    for _ in range(20):
        boxes, *_ = _run(state, scene, phantom_boxes=scene["ghost_boxes"] + 5.0,
                         phantom_cls=np.zeros((1, 1), int), phantom_logit=np.zeros((1, 1)),
                         phantom_valid=np.ones((1, 1), bool))
        assert boxes.shape == (0, 7)


def test_dropouts_come_in_bursts() -> None:
    drop = dataclasses.replace(PERFECT, dropout_prob=0.2, temporal_corr=0.9)
    state = _state([drop] * 50, list(range(50)), 1)
    scene = _scene(50, [10.0])
    seen = np.array([np.bincount(_run(state, scene)[3], minlength=50) for _ in range(60)]) > 0  # (frames, B)
    lost = ~seen
    assert 0.1 < lost.mean() < 0.3
    # P(lost at t+1 | lost at t) is far above the marginal rate.
    assert (lost[1:] & lost[:-1]).sum() / lost[:-1].sum() > 0.5


# ---------------------------------------------------------------------------------------------- phantoms


def test_phantom_fires_in_consecutive_frames_inside_its_window_only() -> None:
    b, frames = 200, 30
    prof = dataclasses.replace(get_profile("blind"), phantom_fire=0.9, phantom_score=1.0, score_noise=0.3,
                               temporal_corr=0.75)
    state = _state([prof] * b, list(range(b)), 0, 0, [1] * b)
    scene = _scene(b, [])
    ph = np.tile([[[18.0, 0.5, 0.75, 4.5, 1.9, 1.5, 0.1]]], (b, 1, 1))
    fired = np.zeros((frames, b), dtype=bool)
    for k in range(frames):
        inside = k < 20
        boxes, cls, sc, ep = _run(state, scene, phantom_boxes=ph, phantom_cls=np.zeros((b, 1), int),
                                  phantom_logit=np.full((b, 1), 0.2), phantom_valid=np.full((b, 1), inside))
        fired[k, ep] = True
        if not inside:
            assert ep.size == 0
        else:
            # Stable in place (the tracker can associate it), scored from its own distribution.
            assert np.abs(boxes[:, :2] - ph[0, 0, :2]).max() < 1.0
            np.testing.assert_array_equal(cls, 0)
            assert sc.mean() > 0.6
    assert 0.85 < fired[:20].mean() < 0.95
    # A run of >= 4 consecutive hits (what the tracker needs to confirm a track) in almost every episode.
    run = np.zeros(b, dtype=int)
    longest = np.zeros(b, dtype=int)
    for k in range(20):
        run = np.where(fired[k], run + 1, 0)
        longest = np.maximum(longest, run)
    assert (longest >= 4).mean() > 0.97


def test_phantom_sites_follow_the_profile_and_the_seed() -> None:
    prof = dataclasses.replace(PERFECT, phantom_per_km=4.0)
    counts = [len(phantom_sites(prof, np.random.SeedSequence([0, i]), 1500.0)) for i in range(300)]
    assert np.mean(counts) == pytest.approx(6.0, rel=0.1)
    ph = phantom_sites(prof, np.random.SeedSequence(7), 20000.0)
    again = phantom_sites(prof, np.random.SeedSequence(7), 20000.0)
    for f in dataclasses.fields(Phantoms):
        np.testing.assert_array_equal(getattr(ph, f.name), getattr(again, f.name))
    p = len(ph)
    assert ph.size.shape == (p, 3) and np.all(np.diff(ph.s_m) >= 0)
    assert ph.offset_m.min() >= -5.0 and ph.offset_m.max() <= 7.0
    assert (np.abs(ph.offset_m) < 1.5).any() and (np.abs(ph.offset_m - 3.5) < 1.0).any()
    assert 0.05 < ph.cls.mean() < 0.3
    assert 0.2 < (ph.r_near == 0).mean() < 0.6 and np.all(ph.r_near < ph.r_far)
    assert len(phantom_sites(PERFECT, np.random.SeedSequence(7), 20000.0)) == 0


def test_valid_phantom_beyond_own_count_is_refused() -> None:
    state = _state([PERFECT, PERFECT], [0, 1], 0, 0, [2, 0])
    with pytest.raises(ValueError, match="phantom count"):
        _run(state, _scene(2, []), phantom_boxes=np.zeros((2, 2, 7)), phantom_cls=np.zeros((2, 2), int),
             phantom_logit=np.zeros((2, 2)), phantom_valid=np.array([[True, True], [True, False]]))


# ------------------------------------------------------------------------------------------- determinism


def test_episode_stream_does_not_depend_on_its_batch() -> None:
    # Episode "x" alone, then in a batch with other profiles and phantom counts (7 and 0); only some
    # episodes running on some frames. Its detections must be identical.
    x = get_profile("centerpoint@36h")
    others = [get_profile("poor"), get_profile("ghosts")]
    xs, ys = [6.0, 15.0, 22.0, 38.0], [0.5, -3.0, 4.0, 1.0]
    rng = np.random.default_rng(0)

    def phantoms(b: int, p: int) -> tuple[np.ndarray, ...]:
        box = np.zeros((b, p, 7))
        box[..., 0] = np.linspace(10.0, 40.0, p)
        box[..., 1], box[..., 2:6] = 1.0, (0.75, 4.5, 1.9, 1.5)
        return box, np.zeros((b, p), int), np.full((b, p), 0.3)

    alone = _state([x], [42], 4, 2, [3])
    batch = _state([others[0], x, others[1]], [7, 42, 9], 4, 2, [7, 3, 0])
    for k in range(12):
        scene = _scene(1, xs, ys)
        scene["ghost_boxes"] = np.tile([[[12.0, -3.0, 0.75, 4.5, 1.9, 1.5, 0.0]]], (1, 1, 1))
        scene["ghost_cls"], scene["ghost_cols"] = np.zeros(1, int), np.array([1])
        win = np.array([[True, k % 3 != 0, True]])
        box, pcls, plog = phantoms(1, 3)
        got = detect(alone, np.array([0]), **scene, phantom_boxes=box, phantom_cls=pcls, phantom_logit=plog,
                     phantom_valid=win)  # type: ignore[arg-type]
        idx = np.array([0, 1, 2]) if k % 2 == 0 else np.array([1, 2])
        b = idx.size
        big = {key: (np.repeat(v, b, axis=0) if key in ("gt_boxes", "gt_valid", "ghost_boxes") else v)
               for key, v in scene.items()}
        bbox, bcls, blog = phantoms(b, 7)
        bbox[..., 0] += rng.uniform(0, 5, (b, 7))  # other episodes' phantoms elsewhere
        valid = np.zeros((b, 7), bool)
        valid[idx == 0] = True
        valid[idx == 1, :3] = win
        bbox[idx == 1, :3] = box[0]
        both = detect(batch, idx, **big, phantom_boxes=bbox, phantom_cls=bcls, phantom_logit=blog,
                      phantom_valid=valid)  # type: ignore[arg-type]
        mine = both[3] == int(np.flatnonzero(idx == 1)[0])
        for g, w in zip(got[:3], both[:3], strict=True):
            np.testing.assert_array_equal(g, w[mine])


# ------------------------------------------------------------------------------------------------- prior


def test_sample_profiles_reproducible_prefix_stable_and_resolvable() -> None:
    a, b = sample_profiles(64, seed=3), sample_profiles(256, seed=3)
    assert a == b[:64] == sample_profiles(64, seed=3)
    assert sample_profiles(4, seed=4) != a[:4]
    assert [p.name for p in a[:2]] == ["prior-s3-000", "prior-s3-001"]
    assert get_profile("prior-s3-200") == b[200]
    assert get_profile("prior-s3-017") is get_profile("prior-s3-017")  # cached
    with pytest.raises(KeyError, match="prior-s"):
        get_profile("prior-x")
    m = profile_matrix(b)
    for j, f in enumerate(PRIOR):
        assert m[:, j].min() >= f.low and m[:, j].max() <= f.high, f.name
    assert model_names(5, seed=0) == DEFAULT_MODELS[:5]
    assert model_names(64, seed=9) == tuple(f"prior-s9-{i:03d}" for i in range(64))


def test_sampled_factors_are_independent() -> None:
    # Independent draws: each of the 325 pairs has rho ~ N(0, 1/255) at n = 256, so the largest |rho| is about
    # 0.19 (a bound of 0.25 fails with a probability of about 1 %); the mean |rho| is about 0.05.
    for seed in (0, 1, 2):
        m = profile_matrix(sample_profiles(256, seed))
        assert max_abs_spearman(m) < 0.25
        r = np.corrcoef(np.argsort(np.argsort(m, axis=0), axis=0), rowvar=False)
        assert np.abs(r[np.triu_indices_from(r, 1)]).mean() < 0.07
    assert max_abs_spearman(profile_matrix(sample_profiles(256, 0))) < 0.2


def test_named_profiles_have_independent_factors() -> None:
    # The committed design keeps every pair of factors within |Spearman rho| <= 0.5 over the 16 study models.
    named = [PROFILES[n] for n in DEFAULT_MODELS]
    assert max_abs_spearman(profile_matrix(named)) <= 0.5 + 1e-9
    # Every factor takes several values; 36 h and 72 h differ on their architecture's factors.
    m = profile_matrix(named)
    assert all(np.unique(m[:, j]).size >= 4 for j in range(len(PRIOR)))
    assert all(PROFILES[f"{a}@36h"] != dataclasses.replace(PROFILES[f"{a}@72h"], name=f"{a}@36h")
               for a in {p.architecture for p in named})
    assert PROFILES["pvrcnnpp@36h"].latency_frames >= PROFILES["pvrcnnpp@72h"].latency_frames
    assert PROFILES["voxelrcnn@36h"].phantom_per_km > PROFILES["voxelrcnn@72h"].phantom_per_km


def test_committed_design_regenerates() -> None:
    from loopgap.sim.detector import _NAMED_RANKS, _NAMED_SEED

    ranks = named_design(_NAMED_SEED)
    assert {f.name: "".join(map(str, ranks[:, j])) for j, f in enumerate(PRIOR)} == _NAMED_RANKS


def test_profile_table_markdown() -> None:
    table = profile_table_markdown().splitlines()
    assert len(table) == 2 + 16
    assert table[0].count("|") == len(PRIOR) + 2
    assert table[2].startswith("| pointpillars@36h |")


def test_36h_degradations_have_a_direction() -> None:
    from loopgap.sim.detector import _HALF

    worse = {f.name: f.worse for f in PRIOR}
    assert all(worse[name] != 0 for names in _HALF.values() for name in names)
