"""Trilinear TSDF lookup (used to gate and prune Gaussians): exact on a plane, where the nearest voxel is not."""

from __future__ import annotations

import numpy as np

from opengs_fusion.map.tsdf import TSDFConfig, TSDFVolume

K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])


def _plane_volume(z: float) -> TSDFVolume:
    vol = TSDFVolume(TSDFConfig())
    for _ in range(3):
        vol.integrate(np.full((48, 64), z, np.float32), K, np.eye(4))
    return vol


def test_trilinear_value_is_the_signed_distance_to_a_plane_off_the_voxel_grid() -> None:
    z0 = 2.013  # not on a voxel centre (centres at k * 0.05)
    vol = _plane_volume(z0)
    rng = np.random.default_rng(0)
    d = rng.uniform(-0.03, 0.03, 200)  # signed offsets along the optical axis (positive = behind the plane)
    xy = rng.uniform(-0.2, 0.2, (200, 2))
    pts = np.column_stack([xy, z0 + d])
    tri = vol.lookup(pts, interpolate=True)
    near = vol.lookup(pts)
    assert tri.observed.all()
    np.testing.assert_allclose(tri.tsdf, -d, atol=2e-3)  # in front of the surface is positive
    assert np.abs(near.tsdf + d).max() > 0.015  # the nearest voxel centre is up to half a voxel off
    np.testing.assert_allclose(tri.weight, 3.0, atol=1e-5)


def test_trilinear_renormalises_over_observed_corners_and_reports_unobserved_points() -> None:
    vol = _plane_volume(2.0)
    far = np.array([[5.0, 5.0, 5.0], [0.0, 0.0, 0.5]])
    look = vol.lookup(far, interpolate=True)
    assert not look.observed.any()
    np.testing.assert_allclose(look.tsdf, vol.config.truncation)
    np.testing.assert_allclose(look.weight, 0.0)
    # at the border of the observed band some corners are unobserved: the value is the trilinear mean over the
    # observed corners only (hand-computed from the 8 corner voxels)
    q = np.array([0.012, -0.021, 2.0 + 0.074])
    u = q / vol.config.voxel_size
    base = np.floor(u).astype(np.int64)
    offs = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    t8, w8 = vol._voxel_values(base + offs)
    f = np.where(offs == 1, u - base, 1 - (u - base)).prod(1) * (w8 > 0)
    assert 0 < (w8 > 0).sum() < 8
    got = vol.lookup(q[None], interpolate=True)
    assert got.observed[0]
    np.testing.assert_allclose(got.tsdf[0], (f * t8).sum() / f.sum(), atol=1e-5)
    assert len(vol.lookup(np.zeros((0, 3)), interpolate=True).tsdf) == 0
