"""The compiled per-pixel loops of the tracker and the ray-cast agree with plain numpy references: the
point-to-plane information, the model fit (fitness, RMS, colour NCC) and the cell / block classification of the
dense TSDF copy (a cell is "band" when a trilinear read from inside it can touch a surface voxel)."""

from __future__ import annotations

import numpy as np
import pytest

from opengs_fusion.map.raycast import ModelView
from opengs_fusion.map.raymarch import scatter_blocks
from opengs_fusion.tracking.tracker import _Input, colour_ncc, model_fit, point_to_plane_information


def _information_reference(depth: np.ndarray, K: np.ndarray, s: float, max_jump: float = 0.1) -> np.ndarray:
    h, w = depth.shape
    z = depth.astype(np.float64)
    v, u = np.mgrid[0:h, 0:w]
    P = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)
    dx = P[1:-1, 2:] - P[1:-1, :-2]
    dy = P[2:, 1:-1] - P[:-2, 1:-1]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1)
    ok = (z[1:-1, 1:-1] > 0) & (z[1:-1, 2:] > 0) & (z[1:-1, :-2] > 0) & (z[2:, 1:-1] > 0) & (z[:-2, 1:-1] > 0)
    ok &= (np.abs(dx[..., 2]) < max_jump) & (np.abs(dy[..., 2]) < max_jump) & (norm > 1e-12)
    p = P[1:-1, 1:-1][ok]
    n = n[ok] / norm[ok][:, None]
    J = np.concatenate([np.cross(p, n), n * s], 1)
    return J.T @ J / J.shape[0]


def _fit_reference(inp: _Input, T: np.ndarray, view: ModelView, inlier: float, depth_max: float
                   ) -> tuple[float, float, float]:
    valid = (inp.depth > 0) & (inp.depth < depth_max)
    v, u = np.nonzero(valid)
    z = inp.depth[v, u].astype(np.float64)
    K = inp.K
    q = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1) @ T[:3, :3].T + T[:3, 3]
    front = q[:, 2] > 1e-3
    zq = np.where(front, q[:, 2], 1.0)
    uq = np.rint(K[0, 0] * q[:, 0] / zq + K[0, 2]).astype(np.int64)
    vq = np.rint(K[1, 1] * q[:, 1] / zq + K[1, 2]).astype(np.int64)
    inside = front & (uq >= 0) & (uq < inp.width) & (vq >= 0) & (vq < inp.height)
    zm = np.zeros(len(z))
    zm[inside] = view.depth[vq[inside], uq[inside]]
    diff = np.abs(zm - q[:, 2])
    inl = inside & (zm > 0) & (diff < inlier)
    seen = inside & (zm > 0)
    rmse = float(np.sqrt(np.mean(diff[inl] ** 2))) if inl.any() else 0.0
    return inl.sum() / len(z), rmse, colour_ncc(inp.color[v[seen], u[seen]], view.color[vq[seen], uq[seen]])


def _scene(h: int = 60, w: int = 80, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A depth view of a tilted plane with a box in front, holes and noise; colour; K (Open3D convention)."""
    rng = np.random.default_rng(seed)
    K = np.array([[70.0, 0, w / 2], [0, 70.0, h / 2], [0, 0, 1]])
    v, u = np.mgrid[0:h, 0:w]
    depth = 2.0 + 0.01 * u + 0.005 * v
    depth[20:40, 30:50] = 1.2
    depth += rng.normal(0, 0.002, depth.shape)
    depth[rng.random(depth.shape) < 0.05] = 0.0
    color = np.stack([(u % 7) / 7, (v % 5) / 5, ((u + v) % 9) / 9], -1)
    return depth.astype(np.float32), color.astype(np.float32), K


def test_point_to_plane_information_matches_numpy() -> None:
    depth, _, K = _scene()
    ref = _information_reference(depth, K, 2.0)
    got = point_to_plane_information(depth, K, 2.0)
    assert got.shape == (6, 6)
    assert np.allclose(got, ref, rtol=1e-9, atol=1e-12)
    assert np.all(point_to_plane_information(np.zeros_like(depth), K, 2.0) == 0)


def test_model_fit_matches_numpy() -> None:
    depth, color, K = _scene()
    inp = _Input(depth=depth, color=color, K=K)
    mdepth, mcolor, _ = _scene(seed=1)
    view = ModelView(depth=mdepth, color=0.8 * mcolor + 0.1)
    from scipy.spatial.transform import Rotation

    for rot, shift in ((0.0, 0.0), (0.02, 0.01), (0.1, 0.05)):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec([rot, -rot, 0.5 * rot]).as_matrix()
        T[:3, 3] = [shift, 0.0, -shift]
        got = model_fit(inp, T, view, 0.03, 8.0)
        assert got == pytest.approx(_fit_reference(inp, T, view, 0.03, 8.0), rel=1e-7, abs=1e-9)
    empty = ModelView(depth=np.zeros_like(mdepth), color=np.zeros_like(mcolor))
    assert model_fit(inp, np.eye(4), empty, 0.03, 8.0) == (0.0, 0.0, 1.0)


def test_scatter_classifies_cells_as_a_one_voxel_reach() -> None:
    """Reference: every observed voxel flags the cells and blocks holding it or a neighbour (observed; and band
    when its normalised TSDF is below 0.999)."""
    rng = np.random.default_rng(3)
    res, cell = 8, 4
    nb = np.array([3, 2, 4])
    keys = np.array([[0, 0, 0], [1, 0, 1], [2, 1, 3], [0, 1, 2], [2, 0, 0]], np.int64)
    active = np.array([4, 0, 2, 1, 3], np.int64)
    t_all = np.where(rng.random((5, res**3)) < 0.03, rng.uniform(-1, 0.99, (5, res**3)), 1.0).astype(np.float32)
    w_all = np.where(rng.random((5, res**3)) < 0.6, 2.0, 0.0).astype(np.float32)
    tsdf, obs, block_row, cell_kind, block_kind = scatter_blocks(keys, active, t_all, w_all, nb, res, 1.0, cell)
    X, Y, Z = nb * res
    want = {n: (np.zeros((X // n, Y // n, Z // n), bool), np.zeros((X // n, Y // n, Z // n), bool))
            for n in (cell, res)}
    for b, blk in enumerate(active):
        for i in range(res**3):
            if w_all[blk, i] < 1.0:
                continue
            x, y, z = i % res, (i // res) % res, i // res**2
            vx, vy, vz = keys[b] * res + (x, y, z)
            idx = (vx * Y + vy) * Z + vz
            assert tsdf[idx] == t_all[blk, i] and obs[idx] == 1.0
            for n, (seen, band) in want.items():
                sl = tuple(slice(max(a - 1, 0) // n, min(a + 1, m - 1) // n + 1)
                           for a, m in zip((vx, vy, vz), (X, Y, Z), strict=True))
                seen[sl] = True
                if t_all[blk, i] < 0.999:
                    band[sl] = True
    assert int(obs.sum()) == int((w_all[active] >= 1.0).sum())
    rows = np.full(tuple(nb), -1)
    rows[tuple(keys.T)] = active
    assert np.array_equal(block_row, rows)
    for n, got in ((cell, cell_kind), (res, block_kind)):
        seen, band = want[n]
        assert np.array_equal(got, np.where(band, 0, np.where(seen, 1, 2)).astype(np.int8))
