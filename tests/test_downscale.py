"""Coarse training views for the window iterations: block-averaged targets and the matching intrinsics."""

from __future__ import annotations

import numpy as np
import pytest

from opengs_fusion.mapping.mapper import downscale_target


def test_intrinsics_map_pixel_centres_to_block_centres_and_targets_are_block_means() -> None:
    K = np.array([[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    rgb = rng.random((240, 320, 3)).astype(np.float32)
    depth = rng.uniform(1.0, 1.05, (240, 320)).astype(np.float32)
    depth[10, 11] = 0.0  # one invalid pixel invalidates its 2x2 block
    depth[100:102, 40] = 3.0  # a depth edge inside a block
    K2, c2, d2 = downscale_target(K, rgb, depth, 2)
    assert c2.shape == (120, 160, 3) and d2.shape == (120, 160)
    np.testing.assert_allclose(c2[7, 9], rgb[14:16, 18:20].reshape(-1, 3).mean(0), rtol=1e-6)
    np.testing.assert_allclose(d2[7, 9], depth[14:16, 18:20].mean(), rtol=1e-6)
    assert d2[5, 5] == 0.0 and d2[50, 20] == 0.0
    # a 3D point seen at full-resolution pixel coordinate x is at (x + 0.5) / 2 - 0.5 in the coarse image
    X = np.column_stack([rng.uniform(-1, 1, 50), rng.uniform(-1, 1, 50), rng.uniform(1, 4, 50)])
    full = (K @ X.T).T
    coarse = (K2 @ X.T).T
    np.testing.assert_allclose(coarse[:, :2] / coarse[:, 2:], (full[:, :2] / full[:, 2:] + 0.5) / 2 - 0.5, atol=1e-9)
    K1, c1, d1 = downscale_target(K, rgb, depth, 1)
    np.testing.assert_array_equal(c1, rgb)
    np.testing.assert_allclose(K1, K)
    with pytest.raises(ValueError, match="scale"):
        downscale_target(K, rgb, depth, 0)
