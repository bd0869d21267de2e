"""Gaussian densification from a keyframe's depth (paper Sec. III-C.2, DESIGN.md step 4).

Pure functions: back-projection of a downsampled depth image, G-ICP-style covariances from the k nearest
neighbours, and the TSDF / overlap gates.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree


@dataclasses.dataclass
class SampledPoints:
    """Downsampled, back-projected pixels of one frame.

    Attributes:
        points: float64 [P, 3] world coordinates, metres.
        z: float32 [P] camera depth, metres.
        v, u: int64 [P] pixel row / column.
        colors: float32 [P, 3] RGB in [0, 1].
    """

    points: np.ndarray
    z: np.ndarray
    v: np.ndarray
    u: np.ndarray
    colors: np.ndarray

    def select(self, m: np.ndarray) -> SampledPoints:
        return SampledPoints(self.points[m], self.z[m], self.v[m], self.u[m], self.colors[m])

    def __len__(self) -> int:
        return int(self.z.shape[0])


def backproject(
    depth: np.ndarray, rgb: np.ndarray, K: np.ndarray, T_wc: np.ndarray, step: int, offset: int | None = None
) -> SampledPoints:
    """Back-project every ``step``-th pixel with valid depth.

    Args:
        depth: float32 [H, W] metres (0 invalid). rgb: uint8 [H, W, 3]. K: [3, 3]. T_wc: [4, 4] camera-to-world.
        step: sampling stride in pixels. offset: first sampled row/column (default step // 2).
    Returns:
        :class:`SampledPoints` for the pixel centres (u + 0.5, v + 0.5).
    """
    off = step // 2 if offset is None else offset
    H, W = depth.shape
    vv, uu = np.meshgrid(np.arange(off, H, step), np.arange(off, W, step), indexing="ij")
    v = vv.ravel()
    u = uu.ravel()
    z = depth[v, u]
    ok = np.isfinite(z) & (z > 0)
    v, u, z = v[ok], u[ok], z[ok].astype(np.float32)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    xc = np.stack([(u + 0.5 - cx) / fx * z, (v + 0.5 - cy) / fy * z, z], 1).astype(np.float64)
    pw = xc @ T_wc[:3, :3].T + T_wc[:3, 3]
    cols = rgb[v, u].astype(np.float32) / 255.0
    return SampledPoints(points=pw, z=z, v=v.astype(np.int64), u=u.astype(np.int64), colors=cols)


def gicp_covariances(
    points: np.ndarray, z: np.ndarray, k: int = 10, min_scale: float = 1e-3, max_scale: float = 0.25,
    shrink: bool = True,
    factor: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """G-ICP-style Gaussian shapes from the k nearest neighbours (GS-ICP SLAM's initialisation).

    C = sum_j d_j d_j^T / k over the k neighbours (d_j = neighbour - point); SVD C = U diag(s) U^T; scale = sqrt(s)
    divided by max(2 z^1.5, 1) (GS-ICP's depth-dependent shrink); rotation = U with det fixed to +1.

    Args:
        points: float [P, 3] world metres. z: float [P] camera depth (metres).
        k: neighbours (10). min_scale, max_scale: clamp of the resulting std-devs (metres; assumption).
        shrink: apply the depth-dependent shrink (GS-ICP); without it the std-devs are the neighbour spread.
        factor: multiplies the std-devs after the shrink.
    Returns:
        (rotations float32 [P, 3, 3] local-to-world, scales float32 [P, 3] metres).
    """
    P = points.shape[0]
    if P == 0:
        return np.zeros((0, 3, 3), np.float32), np.zeros((0, 3), np.float32)
    kk = min(k, P - 1) if P > 1 else 0
    if kk == 0:
        R = np.repeat(np.eye(3, dtype=np.float32)[None], P, 0)
        return R, np.full((P, 3), min_scale * 10, np.float32)
    tree = cKDTree(points)
    _, nn = tree.query(points, k=kk + 1)
    d = points[nn[:, 1:]] - points[:, None, :]  # [P, k, 3]
    C = np.einsum("pki,pkj->pij", d, d) / kk
    U, s, _ = np.linalg.svd(C)
    det = np.linalg.det(U)
    U[:, :, 2] *= np.where(det < 0, -1.0, 1.0)[:, None]
    scale = np.sqrt(np.maximum(s, 0.0))
    if shrink:
        scale = scale / np.maximum(2.0 * np.asarray(z, np.float64) ** 1.5, 1.0)[:, None]
    scale = np.clip(scale * factor, min_scale, max_scale)
    return U.astype(np.float32), scale.astype(np.float32)


def overlap_mask(
    new_points: np.ndarray, existing: np.ndarray, radius: float
) -> np.ndarray:
    """bool [P]: True where no existing Gaussian centre lies within ``radius`` (metres) of the new point.

    Non-finite existing centres (a diverged Gaussian awaiting pruning) are ignored.
    """
    existing = existing[np.isfinite(existing).all(axis=1)]
    if existing.shape[0] == 0 or new_points.shape[0] == 0:
        return np.ones(new_points.shape[0], bool)
    tree = cKDTree(existing)
    d, _ = tree.query(new_points, k=1, distance_upper_bound=radius)
    return ~np.isfinite(d)


def per_voxel_cap(voxel: np.ndarray, existing_counts: np.ndarray, cap: int) -> np.ndarray:
    """bool [P]: keep at most ``cap`` Gaussians per voxel, counting ``existing_counts`` [P] already there.

    Points are kept in input order within each voxel.
    """
    if voxel.size == 0:
        return np.zeros(0, bool)
    order = np.argsort(voxel, kind="stable")
    vs = voxel[order]
    starts = np.r_[True, vs[1:] != vs[:-1]]
    grp = np.cumsum(starts) - 1
    first_idx = np.flatnonzero(starts)
    rank = np.arange(vs.size) - first_idx[grp]
    keep_sorted = rank + existing_counts[order] < cap
    keep = np.empty_like(keep_sorted)
    keep[order] = keep_sorted
    return keep


def count_in(population: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """int64 [Q]: how many times each of ``queries`` occurs in ``population`` (both int64 ids)."""
    if population.size == 0:
        return np.zeros(queries.shape[0], np.int64)
    uniq, cnt = np.unique(population, return_counts=True)
    pos = np.minimum(np.searchsorted(uniq, queries), uniq.size - 1)
    return np.where(uniq[pos] == queries, cnt[pos], 0)
