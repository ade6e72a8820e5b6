"""Detector profiles: parameterised, vectorised stand-ins for trained LiDAR detectors.

A profile turns the ground truth around the ego into raw detections (before score threshold and NMS):

* **recall** falls with range, ``recall_max / (1 + exp((d - range50) / range_width))`` (pedestrians have
  their own factor and range), and drops further for objects occluded in BEV by closer ones (angular
  shadowing from the sensor);
* **centre noise** (radial and tangential) and **size noise** (log-normal) grow linearly with distance;
  **heading noise** with occasional **pi flips**;
* **false positives**: "ghost sites" of the route (fixed places that fool detectors, shared by all
  profiles) fire with the profile's ghost rate; plus independent clutter;
* **duplicates**: a second, shifted, lower-scored box for some detections;
* **scores** calibrated to quality: a logistic function of the box's localisation quality and range.

Misses and noise are temporally correlated (AR(1) Gaussian latents, a Gaussian copula for misses), as real
detectors err on the same object for several frames. The random stream of an episode depends only on
(seed, route, model, repetition), never on which other episodes run alongside it.

The eight architectures follow the study's list (voxel-based SECOND and Voxel R-CNN, pillar-based PillarNet,
PointPillars, point-voxel PV-RCNN and PV-RCNN++, Part-A², anchor-free CenterPoint), each with a ``36h`` and a
``72h`` checkpoint (the study's 36 h and 72 h of training). The numbers are not fitted to those detectors;
they give each profile a different *character* (short-range but precise, high recall with many false
positives, poor headings, duplicates...), so that offline metrics disagree the way real detectors do.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

from loopgap._typing import NDArrayBool, NDArrayFloat, NDArrayInt

__all__ = ["DEFAULT_MODELS", "PROFILES", "DetectorProfile", "DetectorState", "detect", "get_profile"]


@dataclass(frozen=True)
class DetectorProfile:
    """One detector's error model (see the module docstring).

    Attributes:
        name: ``<architecture>@<checkpoint>``; filesystem-safe.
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
        yaw_sigma_rad: Heading noise.
        flip_prob: Per-frame probability of a heading off by pi.
        ghost_rate: Per-frame probability that a ghost site within ``ghost_range_m`` fires.
        ghost_range_m: Range of ghost sites.
        clutter_rate: Mean number of independent clutter false positives per frame.
        dup_prob: Probability of a duplicate box per detection.
        dup_offset_m: Centre offset scale of duplicates.
        score_base: Score logit of a perfect, close detection.
        score_slope: Logit lost per unit of lost quality.
        score_range: Logit lost per metre of range.
        score_noise: Noise of the logit.
        fp_score: Mean score logit of false positives.
        temporal_corr: AR(1) coefficient per frame of the noise and miss latents.
        max_range_m: Nothing is detected beyond this.
        oracle_planner: The planner is handed the ground-truth objects instead of the tracks ("ground truth as
            perception"), so its plan equals the ground-truth plan and ADE = FDE = 0; the detections are
            still generated and logged.
    """

    name: str
    recall_max: float = 0.95
    range50_m: float = 60.0
    range_width_m: float = 6.0
    ped_recall: float = 0.8
    ped_range: float = 0.6
    occlusion: float = 0.6
    centre_sigma_m: float = 0.1
    centre_sigma_per_m: float = 0.005
    size_sigma: float = 0.05
    size_sigma_per_m: float = 0.002
    yaw_sigma_rad: float = 0.05
    flip_prob: float = 0.02
    ghost_rate: float = 0.03
    ghost_range_m: float = 45.0
    clutter_rate: float = 0.2
    dup_prob: float = 0.03
    dup_offset_m: float = 0.8
    score_base: float = 3.0
    score_slope: float = 3.0
    score_range: float = 0.02
    score_noise: float = 0.6
    fp_score: float = -0.8
    temporal_corr: float = 0.8
    max_range_m: float = 75.0
    oracle_planner: bool = False

    @property
    def architecture(self) -> str:
        """The part before ``@``."""
        return self.name.split("@", 1)[0]


def _arch(name: str, **kw: float) -> DetectorProfile:
    return DetectorProfile(name=f"{name}@72h", **kw)


# The fully trained checkpoints. Each architecture has a distinct weakness.
_FULL = (
    _arch("pointpillars", recall_max=0.84, range50_m=45, centre_sigma_m=0.16, centre_sigma_per_m=0.008,
          size_sigma=0.07, yaw_sigma_rad=0.07, flip_prob=0.04, ghost_rate=0.06, clutter_rate=0.3, dup_prob=0.05,
          ped_recall=0.65),
    _arch("second", recall_max=0.88, range50_m=50, centre_sigma_m=0.11, centre_sigma_per_m=0.006,
          yaw_sigma_rad=0.05, flip_prob=0.10, ghost_rate=0.04, clutter_rate=0.2, ped_recall=0.75),
    _arch("voxelrcnn", recall_max=0.92, range50_m=50, centre_sigma_m=0.06, centre_sigma_per_m=0.003,
          size_sigma=0.03, yaw_sigma_rad=0.03, flip_prob=0.02, ghost_rate=0.02, clutter_rate=0.1, dup_prob=0.01,
          score_slope=4.0),
    _arch("pillarnet", recall_max=0.93, range50_m=55, centre_sigma_m=0.12, centre_sigma_per_m=0.005,
          flip_prob=0.01, ghost_rate=0.15, clutter_rate=0.8, fp_score=-0.2, ped_recall=0.85),
    _arch("pvrcnn", recall_max=0.90, range50_m=56, centre_sigma_m=0.07, centre_sigma_per_m=0.003,
          size_sigma=0.04, yaw_sigma_rad=0.04, flip_prob=0.025, ghost_rate=0.03, clutter_rate=0.15, dup_prob=0.06),
    _arch("pvrcnnpp", recall_max=0.95, range50_m=58, centre_sigma_m=0.06, centre_sigma_per_m=0.0025,
          size_sigma=0.03, yaw_sigma_rad=0.03, flip_prob=0.015, ghost_rate=0.02, clutter_rate=0.1, dup_prob=0.02,
          ped_recall=0.9),
    _arch("parta2", recall_max=0.92, range50_m=30, range_width_m=4.0, centre_sigma_m=0.05, centre_sigma_per_m=0.004,
          size_sigma=0.03, yaw_sigma_rad=0.03, flip_prob=0.02, ghost_rate=0.01, clutter_rate=0.05, occlusion=0.8),
    _arch("centerpoint", recall_max=0.92, range50_m=50, centre_sigma_m=0.09, centre_sigma_per_m=0.004,
          flip_prob=0.005, ghost_rate=0.06, clutter_rate=0.4, dup_prob=0.15, dup_offset_m=1.2, score_slope=5.0,
          score_noise=0.3, ped_recall=0.85),
)

# How 36 hours of training differ from 72 (per architecture, so the weaker checkpoints differ in kind too).
_HALF = {
    "pointpillars": {"recall_max": 0.85, "range50_m": 0.75, "centre_sigma_m": 1.6, "ghost_rate": 1.6},
    "second": {"recall_max": 0.88, "flip_prob": 2.0, "centre_sigma_m": 1.4, "clutter_rate": 1.5},
    "voxelrcnn": {"recall_max": 0.92, "range50_m": 0.7, "centre_sigma_per_m": 1.8, "ghost_rate": 1.5},
    "pillarnet": {"ghost_rate": 1.8, "clutter_rate": 1.6, "centre_sigma_m": 1.3, "recall_max": 0.92},
    "pvrcnn": {"recall_max": 0.86, "dup_prob": 2.0, "yaw_sigma_rad": 1.6, "range50_m": 0.85},
    "pvrcnnpp": {"recall_max": 0.95, "centre_sigma_m": 1.5, "range50_m": 0.8, "ghost_rate": 1.5},
    "parta2": {"range50_m": 0.8, "recall_max": 0.86, "occlusion": 1.15},
    "centerpoint": {"recall_max": 0.9, "dup_prob": 1.6, "clutter_rate": 1.8, "centre_sigma_m": 1.4,
                    "score_noise": 2.0},
}


def _half(p: DetectorProfile) -> DetectorProfile:
    changes = {k: getattr(p, k) * f for k, f in _HALF[p.architecture].items()}
    if "recall_max" in changes:
        changes["recall_max"] = min(changes["recall_max"], 1.0)
    if "occlusion" in changes:
        changes["occlusion"] = min(changes["occlusion"], 1.0)
    return dataclasses.replace(p, name=f"{p.architecture}@36h", **changes)


_PERFECT = DetectorProfile("perfect", recall_max=1.0, range50_m=1e4, ped_recall=1.0, ped_range=1.0, occlusion=0.0,
                    centre_sigma_m=0.0, centre_sigma_per_m=0.0, size_sigma=0.0, size_sigma_per_m=0.0,
                    yaw_sigma_rad=0.0, flip_prob=0.0, ghost_rate=0.0, clutter_rate=0.0, dup_prob=0.0,
                    score_base=6.0, score_range=0.0, score_noise=0.0)
#: Reference profiles (tests, sanity checks): perfect, ground truth as perception (oracle), poor, blind, and one
#: with only false positives.
_REFERENCE = (
    _PERFECT,
    dataclasses.replace(_PERFECT, name="oracle", oracle_planner=True),
    DetectorProfile("poor", recall_max=0.7, range50_m=25.0, centre_sigma_m=0.4, centre_sigma_per_m=0.02,
                    size_sigma=0.15, yaw_sigma_rad=0.2, flip_prob=0.15, ghost_rate=0.1, clutter_rate=1.0,
                    dup_prob=0.1, ped_recall=0.5, temporal_corr=0.9),
    DetectorProfile("blind", recall_max=0.0, ped_recall=0.0, ghost_rate=0.0, clutter_rate=0.0, dup_prob=0.0),
    DetectorProfile("ghosts", recall_max=0.0, ped_recall=0.0, ghost_rate=0.9, ghost_range_m=40.0,
                    clutter_rate=1.0, fp_score=1.5, score_noise=0.2, dup_prob=0.0),
)

#: The study's 16 models, in a fixed order (architecture-major, 36h before 72h).
DEFAULT_MODELS: tuple[str, ...] = tuple(n for p in _FULL for n in (f"{p.architecture}@36h", p.name))
#: Every known profile by name.
PROFILES: dict[str, DetectorProfile] = {p.name: p for p in (*_FULL, *map(_half, _FULL), *_REFERENCE)}


def get_profile(name: str) -> DetectorProfile:
    """The profile called ``name``; raises ``KeyError`` listing the known names."""
    try:
        return PROFILES[name]
    except KeyError:
        raise KeyError(f"unknown detector profile {name!r} (known: {', '.join(PROFILES)})") from None


@dataclass
class DetectorState:
    """The temporally correlated latents of ``B`` episodes (one profile each).

    Args:
        profiles: ``B`` profiles.
        rngs: ``B`` generators, one per episode.
        n_actors: Actors of the route.
        n_ghosts: Ghost sites of the route.
    """

    profiles: list[DetectorProfile]
    rngs: list[np.random.Generator]
    n_actors: int
    n_ghosts: int
    n_clutter: int = 4

    def __post_init__(self) -> None:
        b = len(self.profiles)
        slots = self.n_actors + self.n_ghosts
        self.latent = np.zeros((b, slots, 5))  # radial, tangential, size, yaw, miss (ghost fire for ghosts)
        self.started = np.zeros(b, dtype=bool)

        def col(attr: str) -> NDArrayFloat:
            return np.array([getattr(p, attr) for p in self.profiles], dtype=np.float64)[:, None]

        self.p = {f.name: col(f.name) for f in dataclasses.fields(DetectorProfile) if f.name != "name"}

    def draw(self, idx: NDArrayInt) -> tuple[NDArrayFloat, NDArrayFloat]:
        """Advance the AR(1) latents of episodes ``idx`` one frame.

        Returns:
            Their latents ``(len(idx), slots, 5)`` and fresh uniforms ``(len(idx), slots + clutter, 8)``.
        """
        slots = self.n_actors + self.n_ghosts
        normals = np.stack([self.rngs[i].standard_normal((slots, 5)) for i in idx.tolist()])
        uniforms = np.stack([self.rngs[i].random((slots + self.n_clutter, 8)) for i in idx.tolist()])
        rho = self.p["temporal_corr"][idx][:, :, None]
        started = self.started[idx][:, None, None]
        lat = np.where(started, rho * self.latent[idx] + np.sqrt(1 - rho ** 2) * normals, normals)
        self.latent[idx] = lat
        self.started[idx] = True
        return lat, uniforms


def _occluded_fraction(xy: NDArrayFloat, half_width: NDArrayFloat, valid: NDArrayBool) -> NDArrayFloat:
    """``(B, A)`` fraction of each object's angular extent shadowed by closer valid objects (BEV, from the
    sensor at the ego origin)."""
    d = np.hypot(xy[..., 0], xy[..., 1])
    theta = np.arctan2(xy[..., 1], xy[..., 0])
    alpha = np.arctan2(half_width, np.maximum(d, 0.1))
    dtheta = np.mod(theta[:, None, :] - theta[:, :, None] + np.pi, 2 * np.pi) - np.pi  # [b, i, j] = j - i
    lo = np.maximum(-alpha[:, :, None], dtheta - alpha[:, None, :])
    hi = np.minimum(alpha[:, :, None], dtheta + alpha[:, None, :])
    overlap = np.maximum(hi - lo, 0.0)
    closer = (d[:, :, None] < d[:, None, :]) & valid[:, :, None]
    shadow = np.where(closer, overlap, 0.0).sum(axis=1)
    return np.clip(shadow / np.maximum(2 * alpha, 1e-6), 0.0, 1.0)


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
) -> tuple[NDArrayFloat, NDArrayInt, NDArrayFloat, NDArrayInt]:
    """Raw detections of ``B`` episodes for one frame.

    Args:
        state: Latents and profiles (advanced by one frame).
        idx: ``(B,)`` which of the state's episodes these are.
        gt_boxes: ``(B, A, 7)`` ground truth in each episode's ego frame.
        gt_cls: ``(A,)`` class codes.
        gt_valid: ``(B, A)`` present objects.
        ghost_boxes: ``(B, G, 7)`` ghost sites in each ego frame.
        ghost_cls: ``(G,)`` ghost class codes.
        actor_cols: ``(A,)`` which of the route's actors these are (the others are out of range for every
            episode; their latents still advance, so an episode's stream does not depend on the others).
        ghost_cols: ``(G,)`` which of the route's ghost sites these are.

    Returns:
        ``(boxes (D, 7), classes (D,), scores (D,), episode (D,))`` of every episode, concatenated, sorted by
        episode (an index into ``idx``).
    """
    p = {k: v[idx] for k, v in state.p.items()}
    lat_all, uni_all = state.draw(idx)
    b, a = gt_valid.shape
    g = ghost_boxes.shape[1]
    na = state.n_actors
    latent = np.concatenate([lat_all[:, actor_cols], lat_all[:, na + ghost_cols]], axis=1)
    uni = np.concatenate([uni_all[:, actor_cols], uni_all[:, na + ghost_cols],
                          uni_all[:, na + state.n_ghosts:]], axis=1)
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
    seen = gt_valid & (d <= p["max_range_m"]) & (ndtr(latent[:, :a, 4]) < prob)
    # Localisation noise, growing with range; radial/tangential in the sensor's polar frame.
    sig = p["centre_sigma_m"] + p["centre_sigma_per_m"] * d
    er, et = sig * latent[:, :a, 0], 0.5 * sig * latent[:, :a, 1]
    cb, sb = np.cos(bearing), np.sin(bearing)
    boxes = gt_boxes.copy()
    boxes[..., 0] += er * cb - et * sb
    boxes[..., 1] += er * sb + et * cb
    ssig = p["size_sigma"] + p["size_sigma_per_m"] * d
    scale = np.exp(ssig * latent[:, :a, 2])
    boxes[..., 3:6] *= scale[..., None]
    boxes[..., 2] = gt_boxes[..., 2] * scale
    flip = uni[:, :a, 0] < p["flip_prob"]
    yaw_err = p["yaw_sigma_rad"] * latent[:, :a, 3] * np.where(ped, 3.0, 1.0)
    boxes[..., 6] = gt_boxes[..., 6] + yaw_err + np.where(flip, np.pi, 0.0)
    # Score calibrated to quality: centre error relative to the object's size, size error, flips, range.
    centre_err = np.hypot(er, et) / np.where(ped, 0.5, 1.5)
    quality = np.exp(-(centre_err ** 2)) * np.exp(-np.abs(np.log(scale)) * 3.0) * np.where(flip, 0.7, 1.0)
    logit = (p["score_base"] - p["score_slope"] * (1.0 - quality) - p["score_range"] * d
             + p["score_noise"] * (2.0 * uni[:, :a, 1] - 1.0) * 1.7)
    scores = 1.0 / (1.0 + np.exp(-logit))
    # Duplicates of seen objects.
    dup = seen & (uni[:, :a, 2] < p["dup_prob"])
    dup_boxes = boxes.copy()
    ang = 2 * np.pi * uni[:, :a, 3]
    off = p["dup_offset_m"] * (0.5 + uni[:, :a, 4])
    dup_boxes[..., 0] += off * np.cos(ang)
    dup_boxes[..., 1] += off * np.sin(ang)
    dup_boxes[..., 6] += 0.3 * (uni[:, :a, 5] - 0.5)
    dup_scores = scores * (0.6 + 0.35 * uni[:, :a, 6])
    # Ghost sites fire with a correlated latent; clutter anywhere within 40 m.
    gd = np.hypot(ghost_boxes[..., 0], ghost_boxes[..., 1])
    fires = (gd <= p["ghost_range_m"]) & (ndtr(latent[:, a:, 4]) < p["ghost_rate"])
    gboxes = ghost_boxes.copy()
    gsig = 0.3 + 0.005 * gd
    gboxes[..., 0] += gsig * latent[:, a:, 0]
    gboxes[..., 1] += gsig * latent[:, a:, 1]
    g_logit = p["fp_score"] + p["score_noise"] * 1.7 * (2 * uni[:, a:a + g, 1] - 1) - 0.01 * gd
    g_scores = 1.0 / (1.0 + np.exp(-g_logit))
    nc = state.n_clutter
    cu = uni[:, a + g:, :]
    clutter = cu[..., 0] < p["clutter_rate"] / nc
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
    c_scores = 1.0 / (1.0 + np.exp(-(p["fp_score"] + p["score_noise"] * 1.7 * (2 * cu[..., 7] - 1))))

    ep = np.broadcast_to(np.arange(b)[:, None], (b, a))
    gep = np.broadcast_to(np.arange(b)[:, None], (b, g))
    cep = np.broadcast_to(np.arange(b)[:, None], (b, nc))
    cls_a = np.broadcast_to(gt_cls[None, :], (b, a))
    cls_g = np.broadcast_to(ghost_cls[None, :], (b, g))
    out_boxes = np.concatenate([boxes[seen], dup_boxes[dup], gboxes[fires], cboxes[clutter]])
    out_cls = np.concatenate([cls_a[seen], cls_a[dup], cls_g[fires], ccls[clutter]])
    out_scores = np.concatenate([scores[seen], dup_scores[dup], g_scores[fires], c_scores[clutter]])
    out_ep = np.concatenate([ep[seen], ep[dup], gep[fires], cep[clutter]])
    out_boxes[:, 6] = np.mod(out_boxes[:, 6] + np.pi, 2 * np.pi) - np.pi
    out_boxes[:, 6] = np.where(out_boxes[:, 6] <= -np.pi, np.pi, out_boxes[:, 6])
    order = np.argsort(out_ep, kind="stable")
    return out_boxes[order], out_cls[order], np.clip(out_scores[order], 0.0, 1.0), out_ep[order]
