"""Detector profiles: parameterised, vectorised stand-ins for trained LiDAR detectors.

A profile turns the ground truth around the ego into raw detections (before score threshold and NMS). Its
factors vary independently of each other (see ``PRIOR`` and ``docs/detector-profiles.md``):

* **recall** falls with range, ``recall_max / (1 + exp((d - range50) / range_width))`` (pedestrians have
  their own factor and range), and drops further for objects occluded in BEV by closer ones (angular
  shadowing from the sensor);
* **localisation**: centre noise (radial and tangential) and size noise (log-normal) grow linearly with range;
* **heading**: Gaussian noise (three times larger for pedestrians) and occasional pi **flips**;
* **transient false positives**: "ghost sites" of the route (fixed places that fool detectors, shared by all
  profiles) fire with the profile's ghost rate; plus independent clutter anywhere within 40 m;
* **persistent false positives** ("phantoms"): each profile hallucinates its *own* structures, anchored in the
  world along the route (a pole, a bush, a wall corner), ``Poisson(phantom_per_km)`` per km
  (``phantom_sites``). A phantom is visible within a range window ``[r_near, r_far]`` from the sensor and then
  fires in most frames (``phantom_fire``, with a temporally correlated latent) at a nearly fixed place, so
  that the tracker confirms it (it needs consecutive hits) and the planner reacts to it;
* **duplicates**: a second, shifted, lower-scored box for some detections;
* **latency**: a frame's detections describe that frame's world, and are logged with it, but reach the planner
  ``latency_frames`` frames later (``PlannerDelay``); **dropouts**: whole frames without any detection, in
  bursts;
* **scores** never look at the box's true error. A true detection is scored from *observable* visibility
  cues only (range, occlusion, class; ``visibility_logit``) through the profile's calibration:
  ``sigmoid(score_bias + score_temperature * visibility_logit + score_noise * eps)``. A positive bias is
  over-confident, a negative one under-confident; a temperature above 1 spreads the scores (sharp,
  over-confident about what it sees well), below 1 compresses them; ``score_noise`` is per-object noise
  (an AR(1) latent: a detector is consistently unsure about the same object). False positives have their own
  score distributions (``fp_score``, ``phantom_score``).

Misses and noise are temporally correlated (AR(1) Gaussian latents with coefficient ``temporal_corr``, a
Gaussian copula for misses and dropouts), as real detectors err on the same object for several frames.

**Determinism.** The random stream of an episode depends only on (seed, route, model, repetition): every
frame, each episode draws from its own generator a number and shape of variates that depend only on its
route (actors, ghost sites), its own profile and its own phantom count, never on the other episodes in the
batch (``DetectorState.draw``).

**Profiles.** The eight architectures follow the study's list (voxel-based SECOND and Voxel R-CNN,
pillar-based PillarNet, PointPillars, point-voxel PV-RCNN and PV-RCNN++, Part-A², anchor-free CenterPoint),
each with a ``36h`` and a ``72h`` checkpoint (the study's 36 h and 72 h of training). The numbers are not
fitted to those detectors and nothing is tuned toward any metric or driving outcome: the eight ``72h``
profiles sit at the prior's quantiles given by a committed Latin hypercube (``_NAMED_RANKS``, searched by
``named_design`` for low correlation between factors), and each ``36h`` checkpoint is its ``72h`` degraded on
an architecture-specific subset of factors (``_HALF``). ``sample_profiles(n, seed)`` draws any number of
further profiles (``prior-s{seed}-{i:03d}``) from ``PRIOR``, each factor drawn independently.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np
from scipy.special import ndtr, ndtri
from scipy.stats import rankdata

from loopgap._typing import NDArrayBool, NDArrayFloat, NDArrayInt
from loopgap.geometry import (
    BOX_YAW,
    ego_to_world_points,
    ego_to_world_velocities,
    ego_to_world_yaws,
    world_to_ego_points,
    world_to_ego_velocities,
    world_to_ego_yaws,
    wrap_angle,
)

__all__ = [
    "DEFAULT_MODELS",
    "PRIOR",
    "PROFILES",
    "DetectorProfile",
    "DetectorState",
    "Phantoms",
    "PlannerDelay",
    "PriorFactor",
    "detect",
    "get_profile",
    "max_abs_spearman",
    "model_names",
    "named_design",
    "phantom_sites",
    "prior_table_markdown",
    "profile_matrix",
    "profile_table_markdown",
    "sample_profiles",
    "visibility_logit",
]

#: Score logit of a close, unoccluded car (the visibility cue, before the profile's calibration).
VIS_LOGIT_NEAR: Final = 3.0
#: Cue lost per metre of range (fewer points on the object).
VIS_LOGIT_PER_M: Final = 0.05
#: Cue lost by a fully occluded object.
VIS_LOGIT_OCCLUDED: Final = 2.0
#: Cue lost by a pedestrian (a small point cluster).
VIS_LOGIT_PEDESTRIAN: Final = 0.5
#: Position jitter (m) of a firing phantom: small, so that the tracker associates it frame after frame.
PHANTOM_JITTER_M: Final = 0.15


@dataclass(frozen=True)
class DetectorProfile:
    """One detector's error model (see the module docstring); the defaults are a middling detector.

    Attributes:
        name: ``<architecture>@<checkpoint>``, a reference name or ``prior-s<seed>-<index>``; filesystem-safe.
        recall_max: Detection probability of a close, unoccluded car.
        range50_m: Range where the car detection probability halves.
        range_width_m: Softness of the range fall-off.
        ped_recall: Pedestrian detection probability factor.
        ped_range: Factor on ``range50_m`` for pedestrians.
        occlusion: Fraction of the detection probability lost when fully occluded.
        centre_sigma_m: Centre noise (radial) at 0 m; tangential noise is half of it.
        centre_sigma_per_m: Growth of the centre noise per metre of range.
        size_sigma: Log-size noise at 0 m.
        size_sigma_per_m: Its growth per metre.
        yaw_sigma_rad: Heading noise of cars (three times more for pedestrians).
        flip_prob: Per-frame probability of a heading off by pi.
        ghost_rate: Per-frame probability that a (shared) ghost site within ``ghost_range_m`` fires.
        ghost_range_m: Range of ghost sites.
        clutter_rate: Mean number of independent clutter false positives per frame (at most ``n_clutter``).
        phantom_per_km: Mean number of the profile's own world-anchored phantoms per km of route.
        phantom_fire: Per-frame detection probability of a phantom inside its range window.
        phantom_score: Mean score logit of phantoms (each site adds its own offset).
        dup_prob: Probability of a duplicate box per detection.
        dup_offset_m: Centre offset scale of duplicates.
        latency_frames: The planner receives a frame's tracks this many frames later (``PlannerDelay``).
        dropout_prob: Probability that a frame has no detection at all (correlated in time: bursts).
        score_bias: Logit offset of true detections (> 0 over-confident, < 0 under-confident).
        score_temperature: Factor on the visibility cue (> 1 sharp, < 1 flat).
        score_noise: Standard deviation of the per-object score logit noise.
        fp_score: Mean score logit of ghost and clutter false positives.
        temporal_corr: AR(1) coefficient per frame of the noise, miss and dropout latents.
        max_range_m: Nothing is detected beyond this.
        oracle_planner: The planner is handed the ground-truth objects instead of the tracks ("ground truth as
            perception"), so its plan equals the ground-truth plan and ADE = FDE = 0; the detections are
            still generated and logged.
    """

    name: str
    recall_max: float = 0.9
    range50_m: float = 50.0
    range_width_m: float = 6.0
    ped_recall: float = 0.75
    ped_range: float = 0.65
    occlusion: float = 0.6
    centre_sigma_m: float = 0.1
    centre_sigma_per_m: float = 0.0035
    size_sigma: float = 0.05
    size_sigma_per_m: float = 0.0015
    yaw_sigma_rad: float = 0.055
    flip_prob: float = 0.02
    ghost_rate: float = 0.03
    ghost_range_m: float = 45.0
    clutter_rate: float = 0.2
    phantom_per_km: float = 1.0
    phantom_fire: float = 0.9
    phantom_score: float = 0.75
    dup_prob: float = 0.03
    dup_offset_m: float = 0.9
    latency_frames: int = 0
    dropout_prob: float = 0.0
    score_bias: float = 0.0
    score_temperature: float = 1.0
    score_noise: float = 0.6
    fp_score: float = -0.75
    temporal_corr: float = 0.75
    max_range_m: float = 75.0
    oracle_planner: bool = False

    @property
    def architecture(self) -> str:
        """The part before ``@`` (the whole name for reference and sampled profiles)."""
        return self.name.split("@", 1)[0]


# --------------------------------------------------------------------------------------------------- prior


@dataclass(frozen=True)
class PriorFactor:
    """One factor's marginal in the prior.

    Attributes:
        name: A ``DetectorProfile`` field.
        dist: ``"uniform"``, ``"loguniform"`` or ``"integer"`` (uniform over ``low..high`` inclusive).
        low: Lower end of the range.
        high: Upper end.
        worse: +1 when a higher value is a worse detector, -1 when lower is worse, 0 when neither (calibration
            direction, temporal correlation); used to degrade ``36h`` checkpoints.
        reason: Why this range.
    """

    name: str
    dist: str
    low: float
    high: float
    worse: int
    reason: str

    def ppf(self, q: NDArrayFloat) -> NDArrayFloat:
        """Factor values at quantiles ``q`` (any shape, in [0, 1))."""
        if self.dist == "uniform":
            return self.low + (self.high - self.low) * q
        if self.dist == "loguniform":
            return np.exp(np.log(self.low) + (np.log(self.high) - np.log(self.low)) * q)
        if self.dist == "integer":
            return np.minimum(np.floor(self.low + (self.high - self.low + 1) * q), self.high)
        raise ValueError(f"unknown prior distribution {self.dist!r} for {self.name}")


def _f(name: str, dist: str, low: float, high: float, worse: int, reason: str) -> PriorFactor:
    return PriorFactor(name, dist, low, high, worse, reason)


#: The prior over detector factors: independent marginals (``sample_profiles`` draws each factor independently;
#: the order here is the order of the draws and must not change).
PRIOR: tuple[PriorFactor, ...] = (
    _f("recall_max", "uniform", 0.75, 0.98, -1, "close-range car recall of LiDAR detectors on KITTI/nuScenes-"
       "like data: from weak single-stage to strong two-stage"),
    _f("range50_m", "uniform", 30.0, 70.0, -1, "range where recall halves: short-range (sparse far points) to "
       "long-range detectors, within a 75 m sensor"),
    _f("range_width_m", "uniform", 3.0, 10.0, 0, "sharp or gradual fall-off of recall with range"),
    _f("ped_recall", "uniform", 0.5, 0.95, -1, "pedestrians are small point clusters; recall varies widely"),
    _f("ped_range", "uniform", 0.4, 0.9, -1, "pedestrians are lost earlier with range than cars"),
    _f("occlusion", "uniform", 0.3, 0.9, 1, "how much recall a fully occluded object loses"),
    _f("centre_sigma_m", "loguniform", 0.04, 0.25, 1, "centre error at close range, 4 to 25 cm (scale factor: "
       "log-uniform)"),
    _f("centre_sigma_per_m", "loguniform", 0.001, 0.012, 1, "growth of the centre error with range (0.05 to "
       "0.6 m more at 50 m)"),
    _f("size_sigma", "loguniform", 0.02, 0.12, 1, "log-size error at close range, 2 % to 12 %"),
    _f("size_sigma_per_m", "loguniform", 0.0005, 0.005, 1, "growth of the size error with range"),
    _f("yaw_sigma_rad", "loguniform", 0.02, 0.15, 1, "heading noise, 1 to 9 degrees for cars"),
    _f("flip_prob", "loguniform", 0.003, 0.45, 1, "heading flips by pi: rare for heads with a direction "
       "classifier, up to nearly every other box for heads that regress an axis-symmetric angle"),
    _f("ghost_rate", "loguniform", 0.005, 0.2, 1, "how often a shared confusing site fools the detector"),
    _f("clutter_rate", "loguniform", 0.03, 1.0, 1, "transient, unstructured false positives per frame"),
    _f("phantom_per_km", "loguniform", 0.1, 5.0, 1, "the detector's own persistent hallucinations per km; "
       "spans one per ten routes to several per route"),
    _f("phantom_fire", "uniform", 0.8, 0.97, 1, "a persistent false positive fires in most frames of its "
       "window (that is what makes it persistent)"),
    _f("phantom_score", "uniform", -0.5, 2.0, 1, "phantoms are confident: most pass a 0.3 score threshold"),
    _f("dup_prob", "loguniform", 0.005, 0.2, 1, "duplicate boxes per detection (anchor-free heads and weak "
       "NMS produce more)"),
    _f("dup_offset_m", "uniform", 0.4, 1.5, 0, "how far a duplicate sits from its twin"),
    _f("latency_frames", "integer", 0, 3, 1, "0 to 300 ms of pipeline latency at 10 Hz"),
    _f("dropout_prob", "loguniform", 0.001, 0.05, 1, "frames lost entirely (sensor or inference hiccups)"),
    _f("score_bias", "uniform", -1.5, 1.5, 0, "calibration offset: under- to over-confident"),
    _f("score_temperature", "loguniform", 0.5, 2.0, 0, "flat to sharp scores, symmetric in log around 1"),
    _f("score_noise", "uniform", 0.1, 1.2, 1, "per-object score noise: well- to poorly-ranked detections"),
    _f("fp_score", "uniform", -2.0, 0.5, 1, "scores of transient false positives, mostly below threshold"),
    _f("temporal_corr", "uniform", 0.5, 0.95, 0, "per-frame persistence of errors (0.5: about 1.4 frames, "
       "0.95: about 20 frames)"),
)


def _profile_at(name: str, q: NDArrayFloat) -> DetectorProfile:
    """The profile at quantiles ``q`` ``(len(PRIOR),)`` of the prior."""
    values: dict[str, float | int] = {}
    for f, qi in zip(PRIOR, q.tolist(), strict=True):
        v = float(f.ppf(np.array(qi)))
        values[f.name] = int(v) if f.dist == "integer" else v
    return DetectorProfile(name=name, **values)  # type: ignore[arg-type]


#: Mixed into every sampled profile's seed so that its stream differs from any episode's.
_PRIOR_TAG: Final = 0x5EED_DE7


def _prior_quantiles(seed: int, i: int) -> NDArrayFloat:
    """``(len(PRIOR),)`` quantiles of sampled profile ``i``: its own stream, so it does not depend on ``n``."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(i), _PRIOR_TAG])).random(len(PRIOR))


def sample_profiles(n: int, seed: int) -> tuple[DetectorProfile, ...]:
    """``n`` profiles drawn from ``PRIOR`` with ``seed``.

    Every factor of every profile is an independent draw from its marginal in ``PRIOR``; profile ``i`` comes
    from its own stream ``SeedSequence([seed, i, tag])``, so it is the same whatever ``n`` is (64 then 256
    give the same first 64). Plain independent draws, not a quasi-random design: scrambled Sobol points showed
    pairs of factors with ``|Spearman rho|`` up to 0.75 at ``n = 64``; independent draws only show the
    sampling noise (``1 / sqrt(n - 1)`` per pair).

    Args:
        n: How many profiles (>= 0).
        seed: Non-negative seed.

    Returns:
        Profiles named ``prior-s{seed}-{i:03d}``, ``i = 0..n-1``.

    Raises:
        ValueError: ``n`` or ``seed`` negative.
    """
    if n < 0 or seed < 0:
        raise ValueError(f"sample_profiles needs n >= 0 and seed >= 0, got n={n}, seed={seed}")
    return tuple(_sampled(int(seed), i) for i in range(n))


_PRIOR_NAME = re.compile(r"prior-s(\d+)-(\d{3,})")


def _prior_name(seed: int, i: int) -> str:
    return f"prior-s{seed}-{i:03d}"


@functools.lru_cache(maxsize=4096)
def _sampled(seed: int, i: int) -> DetectorProfile:
    return _profile_at(_prior_name(seed, i), _prior_quantiles(seed, i))


def model_names(n: int, seed: int) -> tuple[str, ...]:
    """The models of ``--models N``: the first ``n`` study models for ``n <= 16``, else ``n`` profiles sampled
    from the prior with ``seed`` (``prior-s{seed}-{i:03d}``).

    Raises:
        ValueError: ``n < 1`` or ``seed < 0``.
    """
    if n < 1:
        raise ValueError(f"a model count must be >= 1, got {n}")
    if n <= len(DEFAULT_MODELS):
        return DEFAULT_MODELS[:n]
    if seed < 0:
        raise ValueError(f"a prior seed must be >= 0, got {seed}")
    # The names alone: a profile is drawn when an episode asks for it (get_profile), so naming 100,000 models
    # does not sample them all (8.7 s).
    return tuple(_prior_name(seed, i) for i in range(n))


# -------------------------------------------------------------------------------------------- named profiles

_ARCHITECTURES: Final = ("pointpillars", "second", "voxelrcnn", "pillarnet", "pvrcnn", "pvrcnnpp", "parta2",
                         "centerpoint")
#: Seed of the Latin hypercube that ``named_design`` starts from; the committed ranks below are its result.
_NAMED_SEED: Final = 20240611
#: How far (as a fraction of the way to the worse end, in quantile space) a 36 h checkpoint degrades a factor.
_HALF_STEP: Final = 0.4
#: The factors each architecture's 36 h checkpoint degrades (so the weaker checkpoints differ in kind too).
_HALF: dict[str, tuple[str, ...]] = {
    "pointpillars": ("recall_max", "range50_m", "centre_sigma_m", "ghost_rate"),
    "second": ("recall_max", "flip_prob", "centre_sigma_m", "clutter_rate"),
    "voxelrcnn": ("recall_max", "range50_m", "centre_sigma_per_m", "phantom_per_km"),
    "pillarnet": ("ghost_rate", "clutter_rate", "centre_sigma_m", "dropout_prob"),
    "pvrcnn": ("recall_max", "dup_prob", "yaw_sigma_rad", "range50_m"),
    "pvrcnnpp": ("recall_max", "centre_sigma_m", "latency_frames", "phantom_score"),
    "parta2": ("range50_m", "recall_max", "occlusion", "size_sigma"),
    "centerpoint": ("recall_max", "dup_prob", "clutter_rate", "score_noise"),
}
#: Ranks (0..7) of the eight 72 h profiles (in ``_ARCHITECTURES`` order) on each factor, committed output of
#: ``named_design(_NAMED_SEED)``; the quantile of rank ``r`` is ``(r + 0.5) / 8``.
_NAMED_RANKS: dict[str, str] = {
    "recall_max": "32710546", "range50_m": "52103476", "range_width_m": "14036275", "ped_recall": "60341257",
    "ped_range": "52670143", "occlusion": "35741026", "centre_sigma_m": "74251630",
    "centre_sigma_per_m": "10753426", "size_sigma": "60217345", "size_sigma_per_m": "56140327",
    "yaw_sigma_rad": "50713264", "flip_prob": "12653740", "ghost_rate": "20371654", "clutter_rate": "72435160",
    "phantom_per_km": "53402671", "phantom_fire": "56732140", "phantom_score": "74602135", "dup_prob": "01523764",
    "dup_offset_m": "47502613", "latency_frames": "61475320", "dropout_prob": "21457603",
    "score_bias": "25140763", "score_temperature": "05614372", "score_noise": "74326501", "fp_score": "60413725",
    "temporal_corr": "23706514",
}


def _named_quantiles(ranks: NDArrayInt) -> NDArrayFloat:
    """``(16, len(PRIOR))`` quantiles of the study models (``DEFAULT_MODELS`` order) from 72 h ranks
    ``(8, len(PRIOR))``."""
    return np.stack([_named_quantiles_column(j, ranks[:, j]) for j in range(len(PRIOR))], axis=1)


def max_abs_spearman(values: NDArrayFloat) -> float:
    """Largest ``|Spearman rho|`` between two columns of ``values`` ``(N, F)`` (constant columns skipped)."""
    r = rankdata(np.asarray(values, dtype=np.float64), axis=0)
    r = r - r.mean(axis=0)
    norm = np.linalg.norm(r, axis=0)
    keep = norm > 0
    r = r[:, keep] / norm[keep]
    c = np.abs(r.T @ r)
    np.fill_diagonal(c, 0.0)
    return float(c.max()) if c.size else 0.0


def profile_matrix(profiles: Sequence[DetectorProfile]) -> NDArrayFloat:
    """``(N, len(PRIOR))`` factor values of ``profiles`` (columns in ``PRIOR`` order)."""
    return np.array([[float(getattr(p, f.name)) for f in PRIOR] for p in profiles])


def _design_column(j: int, perm: NDArrayInt) -> NDArrayFloat:
    """Centred, unit-norm ranks over the 16 study models of factor ``j`` when the 72 h ranks are ``perm``."""
    q = _named_quantiles_column(j, perm)
    r = rankdata(PRIOR[j].ppf(q))
    r = r - r.mean()
    return r / np.linalg.norm(r)


def _named_quantiles_column(j: int, perm: NDArrayInt) -> NDArrayFloat:
    """``(16,)`` quantiles of factor ``j`` over the study models from its 72 h ranks ``perm`` ``(8,)``."""
    q72 = (perm + 0.5) / perm.shape[0]
    f = PRIOR[j]
    out = np.empty(2 * perm.shape[0])
    for i, arch in enumerate(_ARCHITECTURES):
        half = f.name in _HALF[arch]
        worse = q72[i] + _HALF_STEP * (1.0 - q72[i]) if f.worse > 0 else q72[i] * (1.0 - _HALF_STEP)
        out[2 * i], out[2 * i + 1] = (worse if half else q72[i]), q72[i]
    return out


def named_design(seed: int = _NAMED_SEED, target: float = 0.5, iters: int = 3000) -> NDArrayInt:
    """Search the 72 h ranks of the study models for factors that are nearly uncorrelated.

    Starts from a Latin hypercube (8 levels per factor, one random permutation per factor from ``seed``) and
    runs a min-conflicts search: while some pair of factors has ``|Spearman rho| > target`` over the 16
    profiles (36 h degradations included), pick one factor of such a pair at random and apply the swap of two
    profiles' ranks in it that leaves the least total excess over ``target`` (recent swaps are tabu for 7
    steps). Only the independence of the factors is searched for; no metric or driving outcome enters.

    Returns:
        ``(8, len(PRIOR))`` ranks: the first design found within ``target``, else the best one seen.
    """
    rng = np.random.default_rng(seed)
    n, d = len(_ARCHITECTURES), len(PRIOR)
    ranks = np.stack([rng.permutation(n) for _ in range(d)], axis=1)
    cols = np.stack([_design_column(j, ranks[:, j]) for j in range(d)], axis=1)
    corr = cols.T @ cols
    np.fill_diagonal(corr, 0.0)
    pairs = [(a, b) for a in range(n) for b in range(a + 1, n)]
    best, best_ranks = float(np.abs(corr).max()), ranks.copy()
    tabu: dict[tuple[int, int, int], int] = {}
    for it in range(iters):
        bad = np.argwhere(np.abs(np.triu(corr, 1)) > target + 1e-9)
        if bad.size == 0:
            return ranks
        j = int(bad[rng.integers(len(bad))][rng.integers(2)])
        choice = None
        for a, b in pairs:
            if tabu.get((j, a, b), -1) > it:
                continue
            cand = ranks[:, j].copy()
            cand[[a, b]] = cand[[b, a]]
            cj = cols.T @ _design_column(j, cand)
            cj[j] = 0.0
            excess = float(np.maximum(np.abs(cj) - target - 1e-9, 0.0).sum()) + 1e-3 * float(rng.random())
            if choice is None or excess < choice[0]:
                choice = (excess, a, b, cand, cj)
        assert choice is not None
        _, a, b, cand, cj = choice
        ranks[:, j] = cand
        cols[:, j] = _design_column(j, cand)
        corr[j], corr[:, j] = cj, cj
        tabu[(j, a, b)] = it + 7
        if float(np.abs(corr).max()) < best:
            best, best_ranks = float(np.abs(corr).max()), ranks.copy()
    return best_ranks


def _decode_ranks(table: dict[str, str]) -> NDArrayInt:
    return np.array([[int(ch) for ch in table[f.name]] for f in PRIOR], dtype=np.int64).T


def _full_profiles(ranks: NDArrayInt) -> tuple[DetectorProfile, ...]:
    q = _named_quantiles(ranks)
    names = [f"{a}@{c}" for a in _ARCHITECTURES for c in ("36h", "72h")]
    return tuple(_profile_at(nm, qi) for nm, qi in zip(names, q, strict=True))


_PERFECT = DetectorProfile("perfect", recall_max=1.0, range50_m=1e4, ped_recall=1.0, ped_range=1.0, occlusion=0.0,
                           centre_sigma_m=0.0, centre_sigma_per_m=0.0, size_sigma=0.0, size_sigma_per_m=0.0,
                           yaw_sigma_rad=0.0, flip_prob=0.0, ghost_rate=0.0, clutter_rate=0.0, phantom_per_km=0.0,
                           phantom_fire=0.0, dup_prob=0.0, latency_frames=0, dropout_prob=0.0, score_bias=4.0,
                           score_temperature=1.0, score_noise=0.0)
#: Reference profiles (tests, sanity checks): perfect, ground truth as perception (oracle), poor, blind, and one
#: with only false positives.
_REFERENCE = (
    _PERFECT,
    dataclasses.replace(_PERFECT, name="oracle", oracle_planner=True),
    DetectorProfile("poor", recall_max=0.7, range50_m=25.0, centre_sigma_m=0.4, centre_sigma_per_m=0.02,
                    size_sigma=0.15, yaw_sigma_rad=0.2, flip_prob=0.15, ghost_rate=0.1, clutter_rate=1.0,
                    phantom_per_km=3.0, dup_prob=0.1, ped_recall=0.5, latency_frames=2, dropout_prob=0.05,
                    score_temperature=0.7, score_noise=1.0, temporal_corr=0.9),
    DetectorProfile("blind", recall_max=0.0, ped_recall=0.0, ghost_rate=0.0, clutter_rate=0.0, phantom_per_km=0.0,
                    dup_prob=0.0),
    DetectorProfile("ghosts", recall_max=0.0, ped_recall=0.0, ghost_rate=0.9, ghost_range_m=40.0,
                    clutter_rate=1.0, phantom_per_km=8.0, phantom_score=1.5, fp_score=1.5, score_noise=0.2,
                    dup_prob=0.0),
)


def get_profile(name: str) -> DetectorProfile:
    """The profile called ``name`` (a named one, or ``prior-s<seed>-<index>`` regenerated from the prior).

    Raises:
        KeyError: Unknown name (the message lists the known ones).
    """
    try:
        return PROFILES[name]
    except KeyError:
        m = _PRIOR_NAME.fullmatch(name)
        if m is not None:
            return _sampled(int(m.group(1)), int(m.group(2)))
        raise KeyError(f"unknown detector profile {name!r} (known: {', '.join(PROFILES)}, or "
                       "prior-s<seed>-<index> sampled from the prior)") from None


def prior_table_markdown() -> str:
    """A Markdown table of ``PRIOR`` (factor, distribution, range, worse direction, reason)."""
    worse = {1: "higher", -1: "lower", 0: "-"}
    rows = [f"| `{f.name}` | {f.dist} | {f.low:g} .. {f.high:g} | {worse[f.worse]} | {f.reason} |" for f in PRIOR]
    return "\n".join(["| factor | distribution | range | worse when | reason |", "|---|---|---|---|---|", *rows])


def profile_table_markdown(profiles: Sequence[DetectorProfile] | None = None) -> str:
    """A Markdown table of ``profiles`` (default: the 16 study models), one row per profile, one column per
    factor of ``PRIOR``; ``docs/detector-profiles.md`` embeds it."""
    profiles = [PROFILES[n] for n in DEFAULT_MODELS] if profiles is None else list(profiles)
    head = "| profile | " + " | ".join(f.name for f in PRIOR) + " |"
    rule = "|---|" + "---:|" * len(PRIOR)
    rows = []
    for p in profiles:
        cells = []
        for f in PRIOR:
            v = getattr(p, f.name)
            cells.append(str(v) if f.dist == "integer" else f"{v:.3g}")
        rows.append(f"| {p.name} | " + " | ".join(cells) + " |")
    return "\n".join([head, rule, *rows])


# ----------------------------------------------------------------------------------------------- phantoms


@dataclass(frozen=True)
class Phantoms:
    """World-anchored persistent false positives of one profile on one route (``P`` sites).

    Attributes:
        s_m: ``(P,)`` arc length along the route.
        offset_m: ``(P,)`` lateral offset from the route centre line, left positive.
        yaw_rel: ``(P,)`` yaw relative to the route heading at ``s_m``.
        size: ``(P, 3)`` length, width, height.
        cls: ``(P,)`` class codes (0 car, 1 pedestrian).
        r_near: ``(P,)`` the phantom vanishes closer than this to the sensor (0: never).
        r_far: ``(P,)`` it appears from this range on.
        score_logit: ``(P,)`` per-site score logit offset.
    """

    s_m: NDArrayFloat
    offset_m: NDArrayFloat
    yaw_rel: NDArrayFloat
    size: NDArrayFloat
    cls: NDArrayInt
    r_near: NDArrayFloat
    r_far: NDArrayFloat
    score_logit: NDArrayFloat

    def __len__(self) -> int:
        return int(self.s_m.shape[0])


_CAR_SIZE: Final = np.array([4.5, 1.9, 1.5])
_PED_SIZE: Final = np.array([0.6, 0.6, 1.75])


def phantom_sites(profile: DetectorProfile, seed_seq: np.random.SeedSequence, length_m: float) -> Phantoms:
    """Draw a profile's phantoms on a route of ``length_m``.

    ``P ~ Poisson(phantom_per_km * length_m / 1000)``; each site is uniform in arc length (from 10 m on),
    has a lateral offset uniform in [-5, 7] m (ego lane, oncoming lane at +3.5 m, kerb and parking lanes),
    is a car in 85 % of cases (mostly aligned with the road, either way) and a pedestrian otherwise, becomes
    visible at ``r_far ~ U(20, 50)`` m and, in 60 % of cases, vanishes again closer than
    ``r_near ~ U(3, 15)`` m (otherwise it never does: ``r_near = 0``).

    Args:
        profile: The detector.
        seed_seq: Its stream for this route (the caller chooses it; drawing it without the repetition keeps
            the phantoms in the same places on every repetition, as a real detector's would be).
        length_m: Route length.

    Returns:
        The sites, sorted by arc length.
    """
    rng = np.random.default_rng(seed_seq)
    p = int(rng.poisson(max(profile.phantom_per_km, 0.0) * max(length_m, 0.0) / 1000.0))
    s = rng.uniform(min(10.0, length_m), length_m, p)
    offset = rng.uniform(-5.0, 7.0, p)
    ped = rng.random(p) < 0.15
    jitter = np.exp(0.1 * rng.standard_normal((p, 3)))
    size = np.where(ped[:, None], _PED_SIZE, _CAR_SIZE) * jitter
    aligned = rng.random(p) < 0.8
    yaw = np.where(aligned, np.where(rng.random(p) < 0.5, 0.0, np.pi) + 0.15 * rng.standard_normal(p),
                   rng.uniform(-np.pi, np.pi, p))
    yaw = wrap_angle(yaw, exact_in_range=True)
    vanish = rng.random(p) < 0.6
    r_near = np.where(vanish, rng.uniform(3.0, 15.0, p), 0.0)
    r_far = rng.uniform(20.0, 50.0, p)
    score = 0.5 * rng.standard_normal(p)
    o = np.argsort(s, kind="stable")
    return Phantoms(s_m=s[o], offset_m=offset[o], yaw_rel=yaw[o], size=size[o], cls=ped[o].astype(np.int64),
                    r_near=r_near[o], r_far=r_far[o], score_logit=score[o])


# --------------------------------------------------------------------------------------------------- detect

_N_LAT: Final = 6  # radial, tangential, size, yaw, miss (fire for ghosts and phantoms), score
_N_UNI: Final = 8


@dataclass
class DetectorState:
    """The temporally correlated latents of ``B`` episodes (one profile each).

    Args:
        profiles: ``B`` profiles.
        rngs: ``B`` generators, one per episode.
        n_actors: Actors of the route.
        n_ghosts: Ghost sites of the route.
        n_phantoms: ``B`` phantom counts, each episode's own (``len(phantom_sites(...))``); default none.
        n_clutter: Clutter slots per frame.
    """

    profiles: list[DetectorProfile]
    rngs: list[np.random.Generator]
    n_actors: int
    n_ghosts: int
    n_phantoms: Sequence[int] | None = None
    n_clutter: int = 4

    def __post_init__(self) -> None:
        b = len(self.profiles)
        if len(self.rngs) != b:
            raise ValueError(f"{b} profiles but {len(self.rngs)} generators")
        counts = np.zeros(b, dtype=np.int64) if self.n_phantoms is None else np.asarray(self.n_phantoms, np.int64)
        if counts.shape != (b,) or (counts < 0).any():
            raise ValueError(f"n_phantoms must be {b} non-negative counts, got {self.n_phantoms!r}")
        self.phantom_counts: NDArrayInt = counts
        self.max_phantoms = int(counts.max()) if b else 0
        slots = self.n_actors + self.n_ghosts + self.max_phantoms
        self.latent = np.zeros((b, slots, _N_LAT))  # padded beyond each episode's own phantom count
        self.frame_latent = np.zeros(b)  # dropout
        self.started = np.zeros(b, dtype=bool)

        names = [f.name for f in dataclasses.fields(DetectorProfile) if f.name != "name"]
        # One (B, F) matrix, so that a frame takes its episodes' rows with one ``take`` rather than one fancy
        # index per factor (26 of them were ~4 % of the simulation).
        self.factor_names: tuple[str, ...] = tuple(names)
        self.factors: NDArrayFloat = np.array([[float(getattr(p, n)) for n in names] for p in self.profiles],
                                              dtype=np.float64).reshape(b, len(names))

    def params(self, idx: NDArrayInt) -> dict[str, NDArrayFloat]:
        """Each factor's ``(len(idx), 1)`` column for episodes ``idx`` (views into one gathered matrix)."""
        rows = self.factors.take(idx, axis=0)
        return {n: rows[:, i:i + 1] for i, n in enumerate(self.factor_names)}

    def draw(self, idx: NDArrayInt) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
        """Advance the AR(1) latents of episodes ``idx`` one frame.

        Each episode draws, from its own generator, ``A + G + P_e`` rows of normals, one more normal (the
        frame's dropout latent) and ``A + G + n_clutter`` rows of uniforms, ``P_e`` being its own phantom count.

        Returns:
            Their latents ``(len(idx), A + G + P_max, 6)`` (rows past an episode's own phantoms are zero), frame
            latents ``(len(idx),)`` and uniforms ``(len(idx), A + G + n_clutter, 8)``.
        """
        ag = self.n_actors + self.n_ghosts
        normals = np.zeros((idx.size, ag + self.max_phantoms, _N_LAT))
        frame = np.zeros(idx.size)
        uniforms = np.empty((idx.size, ag + self.n_clutter, _N_UNI))
        for j, i in enumerate(idx.tolist()):
            rng = self.rngs[i]
            n_own = ag + int(self.phantom_counts[i])
            normals[j, :n_own] = rng.standard_normal((n_own, _N_LAT))
            frame[j] = rng.standard_normal()
            uniforms[j] = rng.random((ag + self.n_clutter, _N_UNI))
        rho = self.factors.take(idx, axis=0)[:, self.factor_names.index("temporal_corr"):][:, :1]
        started = self.started[idx]
        innov = np.sqrt(1 - rho ** 2)
        lat = np.where(started[:, None, None], rho[:, :, None] * self.latent[idx] + innov[:, :, None] * normals,
                       normals)
        frame = np.where(started, rho[:, 0] * self.frame_latent[idx] + innov[:, 0] * frame, frame)
        self.latent[idx] = lat
        self.frame_latent[idx] = frame
        self.started[idx] = True
        return lat, frame, uniforms


def visibility_logit(range_m: NDArrayFloat, occluded: NDArrayFloat, is_pedestrian: NDArrayBool) -> NDArrayFloat:
    """The observable visibility cue a detector's confidence rests on (before calibration): a logit that
    falls with range, occlusion and for pedestrians. It never looks at the box's error.

    Args:
        range_m: ``(...)`` BEV range from the sensor.
        occluded: ``(...)`` occluded fraction of the object's angular extent, in [0, 1].
        is_pedestrian: ``(...)`` class flag.

    Returns:
        ``(...)`` logits.
    """
    return (VIS_LOGIT_NEAR - VIS_LOGIT_PER_M * range_m - VIS_LOGIT_OCCLUDED * occluded
            - VIS_LOGIT_PEDESTRIAN * is_pedestrian)


def _occluded_fraction(xy: NDArrayFloat, half_width: NDArrayFloat, valid: NDArrayBool) -> NDArrayFloat:
    """``(B, A)`` fraction of each object's angular extent shadowed by closer valid objects (BEV, from the
    sensor at the ego origin)."""
    d = np.hypot(xy[..., 0], xy[..., 1])
    theta = np.arctan2(xy[..., 1], xy[..., 0])
    alpha = np.arctan2(half_width, np.maximum(d, 0.1))
    dtheta = wrap_angle(theta[:, None, :] - theta[:, :, None])  # [b, i, j] = j - i
    lo = np.maximum(-alpha[:, :, None], dtheta - alpha[:, None, :])
    hi = np.minimum(alpha[:, :, None], dtheta + alpha[:, None, :])
    overlap = np.maximum(hi - lo, 0.0)
    closer = (d[:, :, None] < d[:, None, :]) & valid[:, :, None]
    shadow = np.where(closer, overlap, 0.0).sum(axis=1)
    return np.clip(shadow / np.maximum(2 * alpha, 1e-6), 0.0, 1.0)


def _sigmoid(x: NDArrayFloat) -> NDArrayFloat:
    return 1.0 / (1.0 + np.exp(-np.clip(x, -50.0, 50.0)))


def detect(
    state: DetectorState,
    idx: NDArrayInt,
    gt_boxes: NDArrayFloat,
    gt_cls: NDArrayInt,
    gt_valid: NDArrayBool,
    ghost_boxes: NDArrayFloat,
    ghost_cls: NDArrayInt,
    actor_cols: NDArrayInt,
    ghost_cols: NDArrayInt,
    phantom_boxes: NDArrayFloat | None = None,
    phantom_cls: NDArrayInt | None = None,
    phantom_logit: NDArrayFloat | None = None,
    phantom_valid: NDArrayBool | None = None,
) -> tuple[NDArrayFloat, NDArrayInt, NDArrayFloat, NDArrayInt]:
    """Raw detections of ``B`` episodes for one frame (advances their latents by one frame).

    Boxes are ``[x, y, z, length, width, height, yaw]`` in each episode's ego frame (x forward, y left).

    Args:
        state: Latents and profiles.
        idx: ``(B,)`` which of the state's episodes these are.
        gt_boxes: ``(B, A, 7)`` ground truth.
        gt_cls: ``(A,)`` class codes.
        gt_valid: ``(B, A)`` present objects.
        ghost_boxes: ``(B, G, 7)`` ghost sites.
        ghost_cls: ``(G,)`` ghost class codes.
        actor_cols: ``(A,)`` which of the route's actors these are (the others are out of range for every
            episode; their latents still advance, so an episode's stream does not depend on the others).
        ghost_cols: ``(G,)`` which of the route's ghost sites these are.
        phantom_boxes: ``(B, P, 7)`` each episode's phantoms, slot ``j`` being its phantom ``j``; ``P`` is the
            largest phantom count in the batch (or less when the last sites are out of range for everyone).
        phantom_cls: ``(B, P)`` their class codes.
        phantom_logit: ``(B, P)`` their sites' score offsets (``Phantoms.score_logit``).
        phantom_valid: ``(B, P)`` inside the visibility window (False for padding).

    Returns:
        ``(boxes (D, 7), classes (D,), scores (D,), episode (D,))`` of every episode, concatenated, sorted by
        episode (an index into ``idx``; stable).

    Raises:
        ValueError: A valid phantom slot beyond its episode's phantom count.
    """
    p = state.params(idx)
    lat_all, frame_lat, uni_all = state.draw(idx)
    b, a = gt_valid.shape
    g = ghost_boxes.shape[1]
    na, nag = state.n_actors, state.n_actors + state.n_ghosts
    if phantom_boxes is None:
        phantom_boxes = np.zeros((b, 0, 7))
        phantom_cls = np.zeros((b, 0), dtype=np.int64)
        phantom_logit = np.zeros((b, 0))
        phantom_valid = np.zeros((b, 0), dtype=bool)
    assert phantom_cls is not None and phantom_logit is not None and phantom_valid is not None
    n_ph = phantom_boxes.shape[1]
    own = np.arange(n_ph)[None, :] < state.phantom_counts[idx][:, None]
    if (phantom_valid & ~own).any():
        raise ValueError("a valid phantom slot lies beyond its episode's phantom count")
    latent = np.concatenate([lat_all[:, actor_cols], lat_all[:, na + ghost_cols]], axis=1)
    uni = np.concatenate([uni_all[:, actor_cols], uni_all[:, na + ghost_cols]], axis=1)
    cu = uni_all[:, nag:]
    plat = lat_all[:, nag:nag + n_ph]
    # A dropped frame (sensor or inference hiccup) has no detection at all; the latent makes drops come in bursts.
    live = (ndtr(frame_lat) >= p["dropout_prob"][:, 0])[:, None]

    d = np.hypot(gt_boxes[..., 0], gt_boxes[..., 1])
    ped = gt_cls[None, :] == 1
    # Recall: range fall-off, pedestrians, occlusion.
    r50 = np.where(ped, p["range50_m"] * p["ped_range"], p["range50_m"])
    z = np.clip((d - r50) / p["range_width_m"], -50, 50)
    prob = p["recall_max"] * np.where(ped, p["ped_recall"], 1.0) / (1.0 + np.exp(z))
    bearing = np.arctan2(gt_boxes[..., 1], gt_boxes[..., 0])
    rel = gt_boxes[..., 6] - bearing
    half_w = 0.5 * (np.abs(gt_boxes[..., 3] * np.sin(rel)) + np.abs(gt_boxes[..., 4] * np.cos(rel)))
    occ = _occluded_fraction(gt_boxes[..., :2], half_w, gt_valid)
    prob = prob * (1.0 - p["occlusion"] * occ)
    seen = live & gt_valid & (d <= p["max_range_m"]) & (ndtr(latent[:, :a, 4]) < prob)
    # No latency here: a box describes the frame whose sensor data it came from (PlannerDelay delays it).
    boxes = gt_boxes.copy()
    # Localisation noise, growing with range; radial/tangential in the sensor's polar frame.
    sig = p["centre_sigma_m"] + p["centre_sigma_per_m"] * d
    er, et = sig * latent[:, :a, 0], 0.5 * sig * latent[:, :a, 1]
    cb, sb = np.cos(bearing), np.sin(bearing)
    boxes[..., 0] += er * cb - et * sb
    boxes[..., 1] += er * sb + et * cb
    ssig = p["size_sigma"] + p["size_sigma_per_m"] * d
    scale = np.exp(ssig * latent[:, :a, 2])
    boxes[..., 3:6] *= scale[..., None]
    boxes[..., 2] = gt_boxes[..., 2] * scale
    flip = uni[:, :a, 0] < p["flip_prob"]
    yaw_err = p["yaw_sigma_rad"] * latent[:, :a, 3] * np.where(ped, 3.0, 1.0)
    boxes[..., 6] = gt_boxes[..., 6] + yaw_err + np.where(flip, np.pi, 0.0)
    # Score: visibility cues through the profile's calibration; never the box's error.
    logit = (p["score_bias"] + p["score_temperature"] * visibility_logit(d, occ, ped)
             + p["score_noise"] * latent[:, :a, 5])
    scores = _sigmoid(logit)
    # Duplicates of seen objects.
    dup = seen & (uni[:, :a, 1] < p["dup_prob"])
    dup_boxes = boxes.copy()
    ang = 2 * np.pi * uni[:, :a, 2]
    off = p["dup_offset_m"] * (0.5 + uni[:, :a, 3])
    dup_boxes[..., 0] += off * np.cos(ang)
    dup_boxes[..., 1] += off * np.sin(ang)
    dup_boxes[..., 6] += 0.3 * (uni[:, :a, 4] - 0.5)
    dup_scores = scores * (0.6 + 0.35 * uni[:, :a, 5])
    # Ghost sites fire with a correlated latent.
    gd = np.hypot(ghost_boxes[..., 0], ghost_boxes[..., 1])
    fires = live & (gd <= p["ghost_range_m"]) & (ndtr(latent[:, a:, 4]) < p["ghost_rate"])
    gboxes = ghost_boxes.copy()
    gsig = 0.3 + 0.005 * gd
    gboxes[..., 0] += gsig * latent[:, a:, 0]
    gboxes[..., 1] += gsig * latent[:, a:, 1]
    g_noise = ndtri(np.clip(uni[:, a:, 6], 1e-12, 1 - 1e-12))
    g_scores = _sigmoid(p["fp_score"] + p["score_noise"] * g_noise - 0.01 * gd)
    # Phantoms: the profile's own persistent hallucinations, stable in place (small AR(1) jitter).
    pd = np.hypot(phantom_boxes[..., 0], phantom_boxes[..., 1])
    p_fire = live & phantom_valid & own & (pd <= p["max_range_m"]) & (ndtr(plat[..., 4]) < p["phantom_fire"])
    pboxes = phantom_boxes.copy()
    pboxes[..., 0] += PHANTOM_JITTER_M * plat[..., 0]
    pboxes[..., 1] += PHANTOM_JITTER_M * plat[..., 1]
    pboxes[..., 6] += 0.2 * PHANTOM_JITTER_M * plat[..., 3]
    p_scores = _sigmoid(p["phantom_score"] + phantom_logit + p["score_noise"] * plat[..., 5])
    # Clutter anywhere within 40 m.
    nc = state.n_clutter
    clutter = live & (cu[..., 0] < p["clutter_rate"] / nc)
    cboxes = np.zeros((b, nc, 7))
    cr = 3.0 + 37.0 * cu[..., 1]
    cth = 2 * np.pi * cu[..., 2]
    ccls = (cu[..., 3] < 0.2).astype(np.int64)
    cboxes[..., 0], cboxes[..., 1] = cr * np.cos(cth), cr * np.sin(cth)
    cboxes[..., 3] = np.where(ccls == 1, 0.5, 3.5 + 1.5 * cu[..., 4])
    cboxes[..., 4] = np.where(ccls == 1, 0.5, 1.6 + 0.5 * cu[..., 5])
    cboxes[..., 5] = np.where(ccls == 1, 1.7, 1.5)
    cboxes[..., 2] = 0.5 * cboxes[..., 5]
    cboxes[..., 6] = 2 * np.pi * cu[..., 6] - np.pi
    c_noise = ndtri(np.clip(cu[..., 7], 1e-12, 1 - 1e-12))
    c_scores = _sigmoid(p["fp_score"] + p["score_noise"] * c_noise)

    def ep(n: int) -> NDArrayInt:
        return np.broadcast_to(np.arange(b)[:, None], (b, n))

    cls_a = np.broadcast_to(gt_cls[None, :], (b, a))
    cls_g = np.broadcast_to(ghost_cls[None, :], (b, g))
    out_boxes = np.concatenate([boxes[seen], dup_boxes[dup], gboxes[fires], pboxes[p_fire], cboxes[clutter]])
    out_cls = np.concatenate([cls_a[seen], cls_a[dup], cls_g[fires], phantom_cls[p_fire].astype(np.int64),
                              ccls[clutter]])
    out_scores = np.concatenate([scores[seen], dup_scores[dup], g_scores[fires], p_scores[p_fire],
                                 c_scores[clutter]])
    out_ep = np.concatenate([ep(a)[seen], ep(a)[dup], ep(g)[fires], ep(n_ph)[p_fire], ep(nc)[clutter]])
    out_boxes[:, BOX_YAW] = wrap_angle(out_boxes[:, BOX_YAW], exact_in_range=True)
    order = np.argsort(out_ep, kind="stable")
    return out_boxes[order], out_cls[order], np.clip(out_scores[order], 0.0, 1.0), out_ep[order]


#: The 16 study models (72 h from the committed design, 36 h degraded from them), ``DEFAULT_MODELS`` order.
_FULL: tuple[DetectorProfile, ...] = _full_profiles(_decode_ranks(_NAMED_RANKS))
#: The study's 16 models, in a fixed order (architecture-major, 36h before 72h).
DEFAULT_MODELS: tuple[str, ...] = tuple(p.name for p in _FULL)
#: Every named profile (the 16 study models and the reference profiles); ``get_profile`` also resolves
#: ``prior-s<seed>-<index>``.
PROFILES: dict[str, DetectorProfile] = {p.name: p for p in (*_FULL, *_REFERENCE)}


class PlannerDelay:
    """Each profile's latency, where a real stack has it: between perception and the planner.

    A detector computes frame ``t``'s boxes from frame ``t``'s sensor data; they are tracked and logged with
    that frame, as a recorder stamps a detection with its sensor time, so offline metrics compare them with the
    ground truth the detector saw (the study's detectors ran synchronously in CARLA; nuScenes and KITTI evaluate
    per sample, where latency cannot show). The planner, though, receives them ``latency_frames`` frames
    later: at frame ``t`` it plans on the confirmed tracks of frame ``t - latency_frames``, where those objects
    were then (world-anchored, seen from the ego's pose now), and nothing in an episode's first frames.

    Args:
        profiles: ``B`` profiles, one per episode.
    """

    #: Columns of a planner row that hold a position, a heading and a velocity (``[x, y, yaw, l, w, vx, vy,
    #: cls]``, the rows ``sim.episode`` hands the planner).
    _XY, _YAW, _VEL = slice(0, 2), 2, slice(5, 7)

    def __init__(self, profiles: Sequence[DetectorProfile]) -> None:
        self.lag: NDArrayInt = np.array([p.latency_frames for p in profiles], dtype=np.int64)
        # One entry per frame (rows in world axes, their episodes); the oldest one any episode needs is kept.
        self._hist: deque[tuple[NDArrayFloat, NDArrayInt]] = deque(maxlen=int(self.lag.max(initial=0)) + 1)

    def step(self, rows: NDArrayFloat, slot: NDArrayInt, ia: NDArrayInt, poses: NDArrayFloat
             ) -> tuple[NDArrayFloat, NDArrayInt]:
        """Record this frame's planner rows and return the ones each episode's planner receives now.

        Args:
            rows: ``(M, 8)`` this frame's planner rows ``[x, y, yaw, length, width, vx, vy, class]`` in each
                episode's ego frame, sorted by ``slot``.
            slot: ``(M,)`` each row's position in ``ia``.
            ia: ``(S,)`` the running episodes (indices into ``profiles``), ascending.
            poses: ``(S, 3)`` their ego poses ``(x, y, yaw)`` in the world.

        Returns:
            The rows the planners receive, in the same layout, sorted by slot (each episode's rows in their
            recorded order).
        """
        if self._hist.maxlen == 1:  # no profile has latency: nothing to convert
            return rows, slot
        now = self.lag[ia[slot]] == 0
        # Only late episodes' rows are kept: an episode without latency never reads them back.
        late = ~now
        world, late_slot = rows[late], slot[late]
        at = poses[late_slot]
        world[:, self._XY] = ego_to_world_points(world[:, self._XY], at)
        world[:, self._YAW] = ego_to_world_yaws(world[:, self._YAW], at)
        world[:, self._VEL] = ego_to_world_velocities(world[:, self._VEL], at)
        self._hist.append((world, ia[late_slot]))
        slot_of = np.full(self.lag.size, -1, dtype=np.int64)
        slot_of[ia] = np.arange(ia.size)
        out_rows, out_slot = [rows[now]], [slot[now]]
        for lag in np.unique(self.lag[ia]).tolist():
            if lag == 0 or lag >= len(self._hist):
                continue
            old, ep = self._hist[-1 - lag]
            keep = (self.lag[ep] == lag) & (slot_of[ep] >= 0)
            r, s = old[keep].copy(), slot_of[ep[keep]]
            r[:, self._XY] = world_to_ego_points(r[:, self._XY], poses[s])
            r[:, self._YAW] = world_to_ego_yaws(r[:, self._YAW], poses[s])
            r[:, self._VEL] = world_to_ego_velocities(r[:, self._VEL], poses[s])
            out_rows.append(r)
            out_slot.append(s)
        all_slot = np.concatenate(out_slot)
        order = np.argsort(all_slot, kind="stable")
        return np.concatenate(out_rows)[order], all_slot[order]
