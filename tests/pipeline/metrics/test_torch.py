"""The torch IoU mirror agrees with the NumPy kernels of loopgap.geometry (CPU, float64)."""

from __future__ import annotations

import numpy as np
import torch

from loopgap.geometry import bev_iou_matrix, bev_iou_pairs, iou3d_matrix, iou3d_pairs
from loopgap.pipeline.metrics._torch import (
    bev_iou_matrix_torch,
    bev_iou_pairs_torch,
    iou3d_matrix_torch,
    iou3d_pairs_torch,
)


def _boxes(rng: np.random.Generator, n: int, three_d: bool) -> np.ndarray:
    xy = rng.uniform(-3, 3, (n, 2))
    if three_d:
        return np.c_[xy, rng.uniform(-1, 1, n), rng.uniform(0.1, 5, (n, 3)), rng.uniform(-4, 4, n)]
    return np.c_[xy, rng.uniform(0.1, 5, (n, 2)), rng.uniform(-4, 4, n)]


def test_pairs_allclose_numpy() -> None:
    rng = np.random.default_rng(0)
    a, b = _boxes(rng, 3000, False), _boxes(rng, 3000, False)
    # Coincident, flipped, touching and degenerate rows on top of the random ones.
    a[:4] = [[0, 0, 2, 2, 0.3], [1, 1, 4, 2, 0.7], [0, 0, 2, 2, 0], [0, 0, 0, 2, 0]]
    b[:4] = [[0, 0, 2, 2, 0.3], [1, 1, 4, 2, 0.7 + np.pi], [2, 0, 2, 2, 0], [0, 0, 2, 2, 0]]
    got = bev_iou_pairs_torch(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    np.testing.assert_allclose(got, bev_iou_pairs(a, b), atol=1e-12, rtol=0)
    np.testing.assert_allclose(got[:4], [1.0, 1.0, 0.0, 0.0], atol=1e-12)
    a3, b3 = _boxes(rng, 3000, True), _boxes(rng, 3000, True)
    got3 = iou3d_pairs_torch(torch.from_numpy(a3), torch.from_numpy(b3)).numpy()
    np.testing.assert_allclose(got3, iou3d_pairs(a3, b3), atol=1e-12, rtol=0)


def test_matrices_allclose_numpy() -> None:
    rng = np.random.default_rng(1)
    a, b = _boxes(rng, 30, False), _boxes(rng, 20, False)
    np.testing.assert_allclose(
        bev_iou_matrix_torch(torch.from_numpy(a), torch.from_numpy(b)).numpy(), bev_iou_matrix(a, b), atol=1e-12
    )
    a3, b3 = _boxes(rng, 30, True), _boxes(rng, 20, True)
    np.testing.assert_allclose(
        iou3d_matrix_torch(torch.from_numpy(a3), torch.from_numpy(b3)).numpy(), iou3d_matrix(a3, b3), atol=1e-12
    )
