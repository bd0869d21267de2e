"""Gaussian densification from a keyframe's depth (paper Sec. III-C.2, docs/design.md step 4).

Pure functions: back-projection of a downsampled depth image (denser along depth discontinuities), G-ICP-style
covariances from the k nearest neighbours, and the TSDF / overlap gates.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from opengs_fusion.map.tsdf import VoxelLookup


@dataclasses.dataclass
class SampledPoints:
    """Downsampled, back-projected pixels of one frame.

    Attributes:
        points: float64 [P, 3] world coordinates, metres.
        z: float32 [P] camera depth, metres.
        v, u: int64 [P] pixel row / column.
        colors: float32 [P, 3] RGB in [0, 1].
        stride: float32 [P] sampling stride of each point in pixels (the regular ``step``, or the finer
            ``edge_step`` near depth discontinuities).
    """

    points: np.ndarray
    z: np.ndarray
    v: np.ndarray
    u: np.ndarray
    colors: np.ndarray
    stride: np.ndarray

    def select(self, m: np.ndarray) -> SampledPoints:
        return SampledPoints(self.points[m], self.z[m], self.v[m], self.u[m], self.colors[m], self.stride[m])

    def footprint(self, fx: float) -> np.ndarray:
        """float64 [P]: the world-space size (metres) of one sampling cell at each point, z * stride / fx."""
        return self.z.astype(np.float64) * self.stride / float(fx)

    def __len__(self) -> int:
        return int(self.z.shape[0])


def depth_edges(depth: np.ndarray, threshold: float) -> np.ndarray:
    """bool [H, W]: pixels on either side of a depth discontinuity.

    Args:
        depth: float32 [H, W] metres (0 invalid). threshold: a jump between 4-neighbouring valid pixels larger
            than this (metres) is a discontinuity. Borders with invalid pixels are not edges (they are not scored).
    """
    d = np.asarray(depth, np.float32)
    v = np.isfinite(d) & (d > 0)
    dx = v[:, 1:] & v[:, :-1] & (np.abs(d[:, 1:] - d[:, :-1]) > threshold)
    dy = v[1:] & v[:-1] & (np.abs(d[1:] - d[:-1]) > threshold)
    e = np.zeros(d.shape, bool)
    e[:, 1:] |= dx
    e[:, :-1] |= dx
    e[1:] |= dy
    e[:-1] |= dy
    return e


def backproject(
    depth: np.ndarray, rgb: np.ndarray, K: np.ndarray, T_wc: np.ndarray, step: int, offset: int | None = None,
    edge_step: int | None = None, edge_threshold: float = 0.05, edge_band: int | None = None,
) -> SampledPoints:
    """Back-project every ``step``-th pixel with valid depth, and every ``edge_step``-th near depth edges.

    Args:
        depth: float32 [H, W] metres (0 invalid). rgb: uint8 [H, W, 3]. K: [3, 3]. T_wc: [4, 4] camera-to-world.
        step: sampling stride in pixels. offset: first sampled row/column (default step // 2).
        edge_step: a finer stride used within ``edge_band`` pixels of a depth discontinuity (``depth_edges`` with
            ``edge_threshold`` metres); None = regular sampling only. The finer samples give the silhouettes
            smaller Gaussians, which blend foreground and background over fewer pixels.
        edge_band: half-width of the band in pixels (None = step // 2 + 1, so the band reaches the nearest
            regular samples).
    Returns:
        :class:`SampledPoints` for the pixel centres (u + 0.5, v + 0.5): the regular samples first (in row-major
        order), then the extra edge samples; points inside the band carry ``stride = edge_step``.
    """
    if edge_step is not None and int(edge_step) < 1:
        raise ValueError(f"backproject: edge_step must be a stride >= 1 pixel or None, got {edge_step}")
    off = step // 2 if offset is None else offset
    H, W = depth.shape
    grid = np.zeros((H, W), bool)
    grid[off::step, off::step] = True
    stride = np.full((H, W), float(step), np.float32)
    extra = np.zeros((H, W), bool)
    if edge_step is not None and edge_step < step:
        from scipy import ndimage

        band_px = step // 2 + 1 if edge_band is None else int(edge_band)
        band = depth_edges(depth, edge_threshold)
        if band_px > 0:  # (scipy dilates until nothing changes for iterations=0)
            band = ndimage.binary_dilation(band, iterations=band_px)
        fine = np.zeros((H, W), bool)
        fine[edge_step // 2::edge_step, edge_step // 2::edge_step] = True
        extra = fine & band & ~grid
        stride[band] = float(edge_step)
    vv, uu = np.nonzero(grid)
    ev, eu = np.nonzero(extra)
    v = np.concatenate([vv, ev])
    u = np.concatenate([uu, eu])
    z = depth[v, u]
    ok = np.isfinite(z) & (z > 0)
    v, u, z = v[ok], u[ok], z[ok].astype(np.float32)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    xc = np.stack([(u + 0.5 - cx) / fx * z, (v + 0.5 - cy) / fy * z, z], 1).astype(np.float64)
    pw = xc @ T_wc[:3, :3].T + T_wc[:3, 3]
    cols = rgb[v, u].astype(np.float32) / 255.0
    return SampledPoints(points=pw, z=z, v=v.astype(np.int64), u=u.astype(np.int64), colors=cols,
                         stride=stride[v, u])


def gicp_covariances(
    points: np.ndarray, z: np.ndarray, k: int = 10, min_scale: float = 1e-3, max_scale: float = 0.25,
    shrink: bool = True,
    factor: float = 1.0,
    footprint: np.ndarray | None = None,
    radius: float = 2.5,
    camera_center: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """G-ICP-style Gaussian shapes from the k nearest neighbours (GS-ICP SLAM's initialisation).

    C = sum_j d_j d_j^T / k over the k neighbours (d_j = neighbour - point); SVD C = U diag(s) U^T; scale = sqrt(s)
    divided by max(2 z^1.5, 1) (GS-ICP's depth-dependent shrink); rotation = U with det fixed to +1.

    With ``footprint``, only neighbours within ``radius`` x footprint of the point count (C is averaged over those):
    at a silhouette the nearest samples may lie on the surface behind, and a plain kNN then stretches the
    foreground Gaussian across the depth gap. A point left with fewer than 3 such neighbours becomes a disc facing
    the camera (``camera_center``) with std-dev footprint / 2 in the image plane.

    Args:
        points: float [P, 3] world metres. z: float [P] camera depth (metres).
        k: neighbours (10). min_scale, max_scale: clamp of the resulting std-devs (metres; assumption).
        shrink: apply the depth-dependent shrink (GS-ICP); without it the std-devs are the neighbour spread.
        factor: multiplies the std-devs after the shrink.
        footprint: float [P] metres, the size of each point's sampling cell (``SampledPoints.footprint``); None =
            plain kNN.
        radius: neighbour radius in footprints (used with ``footprint``).
        camera_center: [3] camera centre, world metres; required with ``footprint``.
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
    dist, nn = tree.query(points, k=kk + 1)
    d = points[nn[:, 1:]] - points[:, None, :]  # [P, k, 3]
    if footprint is None:
        C = np.einsum("pki,pkj->pij", d, d) / kk
        few = np.zeros(P, bool)
    else:
        if camera_center is None:
            raise ValueError("gicp_covariances: camera_center is required with footprint")
        if not radius > 0:
            raise ValueError(f"gicp_covariances: radius (MapperConfig.knn_radius) must be > 0, got {radius}")
        valid = dist[:, 1:] <= radius * np.asarray(footprint, np.float64)[:, None]
        d = d * valid[..., None]
        cnt = valid.sum(1)
        C = np.einsum("pki,pkj->pij", d, d) / np.maximum(cnt, 1)[:, None, None]
        few = cnt < 3
    U, s, _ = np.linalg.svd(C)
    det = np.linalg.det(U)
    U[:, :, 2] *= np.where(det < 0, -1.0, 1.0)[:, None]
    scale = np.sqrt(np.maximum(s, 0.0))
    if few.any():
        U[few] = _facing_frames(points[few] - np.asarray(camera_center, np.float64)[None])
        f = 0.5 * np.asarray(footprint, np.float64)[few]
        scale[few] = np.stack([f, f, np.zeros_like(f)], 1)
    if shrink:
        scale = scale / np.maximum(2.0 * np.asarray(z, np.float64) ** 1.5, 1.0)[:, None]
    scale = np.clip(scale * factor, min_scale, max_scale)
    return U.astype(np.float32), scale.astype(np.float32)


def _facing_frames(n: np.ndarray) -> np.ndarray:
    """float64 [P, 3, 3] rotations whose third column is the direction of n [P, 3] (det +1)."""
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    a = np.cross(n, helper)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(n, a)
    return np.stack([a, b, n], axis=2)


def snap_to_surface(
    lookup: Callable[[np.ndarray], VoxelLookup], points: np.ndarray, origin: np.ndarray, half_range: float,
    step: float, w_min: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Move points along their camera rays onto the TSDF zero crossing nearest to them.

    Each ray is sampled every ``step`` metres within ``half_range`` of the point; a crossing is a sign change from
    free space (phi > 0) to behind the surface (phi <= 0) between two samples observed with weight >= ``w_min``,
    located by linear interpolation.

    Args:
        lookup: TSDF lookup, points float64 [N, 3] world metres -> :class:`VoxelLookup` (tsdf metres, weight).
        points: float64 [P, 3] world metres. origin: [3] camera centre (world metres).
        half_range, step: search range either side of each point, sample spacing (metres).
        w_min: smallest TSDF weight a sample needs to count.
    Returns:
        (float64 [P, 3] snapped points (the input where none was found), bool [P] whether a crossing was found).
    """
    P = points.shape[0]
    if P == 0:
        return points.copy(), np.zeros(0, bool)
    d = points - np.asarray(origin, np.float64)[None]
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    t = np.arange(-half_range, half_range + 0.5 * step, step)
    S = t.size
    look = lookup((points[:, None, :] + t[None, :, None] * d[:, None, :]).reshape(-1, 3))
    phi = np.asarray(look.tsdf, np.float64).reshape(P, S)
    seen = np.asarray(look.weight).reshape(P, S) >= w_min
    a, b = phi[:, :-1], phi[:, 1:]
    cross = seen[:, :-1] & seen[:, 1:] & (a > 0) & (b <= 0)
    tc = t[None, :-1] + step * a / np.maximum(a - b, 1e-12)
    dist = np.where(cross, np.abs(tc), np.inf)
    j = dist.argmin(1)
    rows = np.arange(P)
    ok = np.isfinite(dist[rows, j])
    return points + np.where(ok, tc[rows, j], 0.0)[:, None] * d, ok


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
