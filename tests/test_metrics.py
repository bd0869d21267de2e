"""Reconstruction metrics: eq. (2) depth vs the alpha-normalised diagnostic, PSNR on valid pixels."""

from __future__ import annotations

import numpy as np

from opengs_fusion.eval.metrics import evaluate_views, psnr
from opengs_fusion.map.hybrid import HybridMap


def test_eq2_depth_counts_missing_opacity_and_the_normalised_depth_does_not() -> None:
    hm = HybridMap()
    # a grid of flat, wide Gaussians on the plane z = 2 m, each with opacity 0.3: alpha stays well below 1
    xs, ys = np.meshgrid(np.linspace(-1.5, 1.5, 31), np.linspace(-1.2, 1.2, 25))
    n = xs.size
    with hm.mutate():
        hm.gaussians.add(
            means=np.column_stack([xs.ravel(), ys.ravel(), np.full(n, 2.0)]).astype(np.float32),
            quats=np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
            scales=np.tile(np.array([0.05, 0.05, 1e-3], np.float32), (n, 1)),
            opacities=np.full(n, 0.3, np.float32),
            colors=np.full((n, 3), 0.5, np.float32),
            voxel_ids=np.arange(n, dtype=np.int64),
            keyframe=0,
        )
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    depth = np.full((48, 64), 2.0, np.float32)
    rgb = np.full((48, 64, 3), 128, np.uint8)
    m = evaluate_views(hm, [(rgb, depth, K, np.eye(4))])
    assert 0.3 < m.alpha_mean < 0.99
    # eq. (2): depth = sum w z = alpha * 2 m, so the error is (1 - alpha) * 2 m; normalised, it vanishes
    assert abs(m.depth_l1_cm - (1 - m.alpha_mean) * 200.0) < 1.0
    assert m.depth_l1_cm_normalized < 0.5
    assert m.views == 1 and m.lpips is None and "LPIPS" in m.note


def test_psnr_uses_only_masked_pixels() -> None:
    gt = np.zeros((4, 4, 3))
    pred = gt.copy()
    pred[0, 0] = 1.0
    mask = np.ones((4, 4), bool)
    mask[0, 0] = False
    assert psnr(pred, gt, mask) == float("inf")
    assert abs(psnr(pred, gt) - 10 * np.log10(16 * 3 / 3)) < 1e-9
