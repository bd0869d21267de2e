"""Densification: back-projection, G-ICP covariances, TSDF gating, overlap rejection and the per-voxel cap."""

from __future__ import annotations

import numpy as np
import torch

from opengs_fusion.datasets.base import Frame
from opengs_fusion.map.hybrid import HybridMap
from opengs_fusion.mapping.densify import backproject, gicp_covariances, overlap_mask, per_voxel_cap
from opengs_fusion.mapping.mapper import Mapper, MapperConfig

K = np.array([[80.0, 0, 32], [0, 80.0, 24], [0, 0, 1]])


def test_backproject_pixel_centres_and_pose():
    depth = np.zeros((48, 64), np.float32)
    depth[4, 4] = 2.0
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[4, 4] = (255, 0, 0)
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    sp = backproject(depth, rgb, K, T, step=8)
    assert len(sp) == 1  # only the valid sampled pixel (offset 4)
    x = (4 + 0.5 - 32) / 80 * 2.0
    y = (4 + 0.5 - 24) / 80 * 2.0
    np.testing.assert_allclose(sp.points[0], [x + 1, y + 2, 2.0 + 3], atol=1e-12)
    np.testing.assert_allclose(sp.colors[0], [1, 0, 0])


def test_gicp_covariances_flatten_along_the_plane_normal():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.5, 0.5, (400, 2))
    pts = np.c_[xy, np.full(400, 1.0)]
    R, s = gicp_covariances(pts, np.full(400, 0.5), k=10)
    normal_axis = np.abs(R[:, 2, :]).argmax(1)  # the local axis that points along world z
    smallest = s.argmin(1)
    assert np.mean(normal_axis == smallest) > 0.95
    assert np.all(s.min(1) <= 1.01e-3)  # clamped minimum along the normal
    assert np.median(s.max(1)) > 0.01
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-5)


def test_overlap_and_per_voxel_cap():
    existing = np.array([[0.0, 0, 0]])
    new = np.array([[0.01, 0, 0], [0.1, 0, 0]])
    assert overlap_mask(new, existing, 0.025).tolist() == [False, True]
    vox = np.array([5, 5, 5, 6, 6])
    assert per_voxel_cap(vox, np.array([1, 1, 1, 0, 0]), cap=2).tolist() == [True, False, False, True, True]


def _plane_frame(z: float, index: int = 0) -> Frame:
    h, w = 48, 64
    rgb = np.full((h, w, 3), 128, np.uint8)
    return Frame(rgb=rgb, depth=np.full((h, w), z, np.float32), K=K, T_wc=np.eye(4), index=index)


def test_tsdf_gating_rejects_points_behind_surfaces():
    """A wall at 2 m is fused over many frames; one frame then claims the wall is at 2.3 m (a ghost behind it)."""
    m = HybridMap()
    for _ in range(10):
        m.integrate(_plane_frame(2.0).depth, K, np.eye(4))
    ghost = backproject(_plane_frame(2.3).depth, _plane_frame(2.3).rgb, K, np.eye(4), 8)
    real = backproject(_plane_frame(2.0).depth, _plane_frame(2.0).rgb, K, np.eye(4), 8)
    cfg = MapperConfig()
    for pts, expect in ((ghost, False), (real, True)):
        look = m.lookup(pts.points)
        gate = (np.abs(look.tsdf) <= cfg.gamma_m) & (look.weight >= cfg.w_min)
        assert gate.mean() == (1.0 if expect else 0.0)


def test_mapper_keyframes_overlap_rejection_and_tsdf_pruning_without_optimisation():
    cfg = MapperConfig(iters_new=0, iters_window=0, keyframe_every=5)
    mapper = Mapper(cfg)
    for i in range(5):
        info = mapper.step(_plane_frame(2.0, i))
        assert info.keyframe == (i == 0)
        if i == 0:
            assert info.added > 0 and info.rejected_gate == 0
    n = len(mapper.map.gaussians)
    # a second keyframe on the same wall adds nothing (overlap rejection)
    info = mapper.step(_plane_frame(2.0, 5))
    assert info.keyframe and info.added == 0 and info.rejected_overlap > 0 and len(mapper.map.gaussians) == n
    # the wall is re-observed 5 cm closer for a long time: the old Gaussians end up behind the surface
    # (their voxels' TSDF drops below theta = -truncation / 2) and are pruned after a keyframe
    pruned = 0
    for i in range(6, 80):
        pruned += mapper.step(_plane_frame(1.95, i)).pruned
    assert pruned > 0.9 * n


def _step_depth() -> np.ndarray:
    """A 1 m x 1 m-ish box at 1.5 m (columns 24-39) in front of a wall at 3 m, 48x64 pixels."""
    depth = np.full((48, 64), 3.0, np.float32)
    depth[:, 24:40] = 1.5
    return depth


def test_depth_edges_mark_both_sides_of_a_jump_only():
    from opengs_fusion.mapping.densify import depth_edges

    e = depth_edges(_step_depth(), 0.05)
    assert e[:, [23, 24, 39, 40]].all()
    assert e.sum() == 4 * 48
    # a slanted plane whose neighbouring pixels differ by 1 cm has no edges; invalid pixels are not edges either
    slope = np.tile(np.linspace(1.0, 1.63, 64, dtype=np.float32), (48, 1))
    slope[10, 10] = 0.0
    assert not depth_edges(slope, 0.05).any()


def test_backproject_samples_finer_near_depth_edges():
    depth = _step_depth()
    rgb = np.zeros((48, 64, 3), np.uint8)
    plain = backproject(depth, rgb, K, np.eye(4), step=8)
    fine = backproject(depth, rgb, K, np.eye(4), step=8, edge_step=2, edge_threshold=0.05)
    n = len(plain)
    # the regular grid comes first and is unchanged
    np.testing.assert_array_equal(fine.points[:n], plain.points)
    assert np.all(plain.stride == 8)
    extra_u = fine.u[n:]
    assert len(fine) > n
    band = 8 // 2 + 1
    near = np.minimum(np.abs(extra_u - 23.5), np.abs(extra_u - 39.5)) <= band + 0.5
    assert near.all()  # extra samples only in the band around the two silhouettes
    assert np.all(fine.stride[n:] == 2)
    assert np.all(fine.u[n:] % 2 == 1) and np.all(fine.v[n:] % 2 == 1)  # the fine grid, offset 2 // 2
    # regular samples inside the band carry the fine stride, the others keep 8
    inside = np.minimum(np.abs(fine.u[:n] - 23.5), np.abs(fine.u[:n] - 39.5)) <= band + 0.5
    assert np.all(fine.stride[:n][inside] == 2) and np.all(fine.stride[:n][~inside] == 8)
    np.testing.assert_allclose(fine.footprint(80.0), fine.z * fine.stride / 80.0)


def test_gicp_footprint_radius_keeps_silhouette_gaussians_on_their_surface():
    """A small box (2 x 2 samples) at 1.5 m in front of a wall at 3 m: its samples' 10 nearest include wall samples,
    and a plain kNN stretches them across the 1.5 m gap; the footprint radius keeps them flat on the box face."""
    depth = np.full((48, 64), 3.0, np.float32)
    depth[16:24, 28:36] = 1.5
    sp = backproject(depth, np.zeros((48, 64, 3), np.uint8), K, np.eye(4), step=4)
    fg = sp.z < 2.0
    assert fg.sum() == 4
    R0, s0 = gicp_covariances(sp.points, sp.z, k=10, shrink=False)
    R1, s1 = gicp_covariances(sp.points, sp.z, k=10, shrink=False, footprint=sp.footprint(80.0), radius=2.5,
                              camera_center=np.zeros(3))

    def z_extent(R, s):  # std-dev of each Gaussian along world z (the optical axis here)
        cov = np.einsum("pij,pj,pkj->pik", R, s**2, R)
        return np.sqrt(cov[:, 2, 2])

    assert z_extent(R0, s0)[fg].max() > 0.1  # bridging Gaussians without the radius
    assert z_extent(R1, s1)[fg].max() < 0.01
    assert np.allclose(np.linalg.det(R1), 1.0, atol=1e-5)


def test_gicp_isolated_points_become_camera_facing_discs():
    pts = np.array([[0.0, 0, 2.0], [1.0, 0, 2.0], [0, 1.0, 2.0], [1.0, 1.0, 2.0]])
    view = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    foot = np.full(4, 0.02)
    R, s = gicp_covariances(pts, pts[:, 2], k=3, shrink=False, footprint=foot, radius=2.5, camera_center=np.zeros(3))
    np.testing.assert_allclose(np.abs(np.einsum("pi,pi->p", R[:, :, 2], view)), 1.0, atol=1e-6)
    np.testing.assert_allclose(s[:, :2], 0.01, atol=1e-7)
    assert np.all(s[:, 2] <= 1.01e-3)
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-5)


def test_snap_to_surface_moves_noisy_points_onto_the_fused_wall_and_keeps_outliers_out():
    """A wall at 2 m fused over 10 frames: a sample 5 cm off it (sensor noise) lands on the wall along its ray; a
    ghost 30 cm behind and a flying pixel 50 cm in front have no zero crossing within a truncation, stay put."""
    from functools import partial

    from opengs_fusion.mapping.densify import snap_to_surface

    m = HybridMap()
    for _ in range(10):
        m.integrate(_plane_frame(2.0).depth, K, np.eye(4))
    ray = np.array([0.1, -0.05, 1.0])
    ray /= np.linalg.norm(ray)
    r_wall = 2.0 / ray[2]
    pts = np.stack([ray * (r_wall + 0.05), ray * (r_wall - 0.04), ray * (r_wall + 0.3), ray * (r_wall - 0.5)])
    trunc = m.tsdf.config.truncation
    out, ok = snap_to_surface(partial(m.tsdf.lookup, interpolate=True), pts, np.zeros(3), trunc,
                              m.tsdf.config.voxel_size / 5)
    assert ok.tolist() == [True, True, False, False]
    np.testing.assert_allclose(out[:2, 2], 2.0, atol=0.01)
    np.testing.assert_allclose(np.cross(out[:2], ray), 0.0, atol=1e-9)  # moved along the ray only
    np.testing.assert_array_equal(out[2:], pts[2:])


def test_mapper_snaps_noisy_candidates_instead_of_dropping_them():
    """With gating on, a keyframe whose depth is 5 cm off a well-fused wall adds Gaussians on the wall (snapped),
    where gate_snap=False drops them all."""
    added = {}
    for snap in (False, True):
        mapper = Mapper(MapperConfig(iters_new=0, iters_window=0, keyframe_every=10, gate_snap=snap))
        for i in range(10):
            mapper.step(_plane_frame(2.0, i))
        n0 = len(mapper.map.gaussians)
        mapper.map.gaussians.keep(torch.zeros(n0, dtype=torch.bool))  # empty the map so overlap cannot reject
        info = mapper.step(_plane_frame(2.05, 10))
        assert info.keyframe
        added[snap] = (info, mapper.map.gaussians.means.detach().numpy().copy())
    assert added[False][0].added == 0 and added[False][0].rejected_gate > 0
    info, means = added[True]
    assert info.added > 0 and info.snapped == info.added
    np.testing.assert_allclose(means[:, 2], 2.0, atol=0.01)
