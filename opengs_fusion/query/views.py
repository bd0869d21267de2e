"""Keyframe selection for a cluster (paper Sec. III-D, Stage 2: E = Cov(w) / (d(B_l, w) + eps)).

Conventions: ``T_wc`` is camera-to-world, OpenCV axes (x right, y down, z forward); pixel (u, v) has its
centre at (u + 0.5, v + 0.5), so a point projects to pixel column ``floor(u)`` where ``u = fx x/z + cx``.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from opengs_fusion.map.snapshot import KeyframeInfo


@dataclasses.dataclass(frozen=True)
class ViewScore:
    """Score of one keyframe for one cluster.

    Attributes:
        keyframe_index: index into ``MapSnapshot.keyframes``.
        score: E = coverage / (distance + eps).
        coverage: fraction in [0, 1] of the cluster's points inside the image, in front of the camera and not
            occluded.
        distance: metres from the cluster centroid to the camera centre.
    """

    keyframe_index: int
    score: float
    coverage: float
    distance: float


def project(points: np.ndarray, keyframe: KeyframeInfo) -> tuple[np.ndarray, np.ndarray]:
    """Project world points into a keyframe.

    Args:
        points: float [P, 3] world, metres.
        keyframe: the keyframe (T_wc float64 [4, 4], K float64 [3, 3]).
    Returns:
        (uv float64 [P, 2] continuous pixel coordinates, z float64 [P] camera depth in metres).
    """
    T_cw = np.linalg.inv(np.asarray(keyframe.T_wc, dtype=np.float64))
    p = np.asarray(points, dtype=np.float64)
    pc = p @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = pc[:, 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    K = np.asarray(keyframe.K, dtype=np.float64)
    u = K[0, 0] * pc[:, 0] / zs + K[0, 2]
    v = K[1, 1] * pc[:, 1] / zs + K[1, 2]
    return np.stack([u, v], axis=1), z


def visible_mask(points: np.ndarray, keyframe: KeyframeInfo, depth_tolerance: float, near: float = 0.01) -> np.ndarray:
    """Which points are seen by the keyframe.

    A point is visible when it is in front of the camera (z > near), projects inside the image, and is not
    occluded: its depth is at most ``measured + depth_tolerance`` where the keyframe's stored measured depth is
    valid (> 0). Pixels with invalid depth, or a keyframe without depth, give no occlusion evidence (visible).

    Returns:
        bool [P].
    """
    uv, z = project(points, keyframe)
    col = np.floor(uv[:, 0]).astype(np.int64)
    row = np.floor(uv[:, 1]).astype(np.int64)
    ok = (z > near) & (col >= 0) & (col < keyframe.width) & (row >= 0) & (row < keyframe.height)
    if keyframe.depth is not None and ok.any():
        d = np.asarray(keyframe.depth)
        if d.shape != (keyframe.height, keyframe.width):
            raise ValueError(
                f"keyframe {keyframe.frame_index}: depth shape {d.shape} != (height, width) "
                f"({keyframe.height}, {keyframe.width})"
            )
        idx = np.flatnonzero(ok)
        meas = d[row[idx], col[idx]].astype(np.float64)
        occluded = (meas > 0) & (z[idx] > meas + depth_tolerance)
        ok[idx[occluded]] = False
    return ok


def score_keyframes(
    points: np.ndarray,
    keyframes: tuple[KeyframeInfo, ...] | list[KeyframeInfo],
    depth_tolerance: float,
    eps: float = 1e-6,
    max_points: int = 4096,
) -> list[ViewScore]:
    """Score every keyframe for one cluster, best first (ties: lower keyframe index first).

    Args:
        points: float [P, 3] cluster Gaussian centres, world metres.
        keyframes: candidate keyframes.
        depth_tolerance: occlusion tolerance, metres.
        eps: the denominator's epsilon, metres.
        max_points: deterministic subsample (every k-th point) bounding the cost for big clusters.
    Returns:
        one :class:`ViewScore` per keyframe, sorted by decreasing score.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.shape[0] == 0:
        return []
    if pts.shape[0] > max_points:
        pts = pts[:: int(np.ceil(pts.shape[0] / max_points))]
    centroid = pts.mean(axis=0)
    out = []
    for i, kf in enumerate(keyframes):
        cov = float(visible_mask(pts, kf, depth_tolerance).mean())
        dist = float(np.linalg.norm(centroid - np.asarray(kf.T_wc, dtype=np.float64)[:3, 3]))
        out.append(ViewScore(keyframe_index=i, score=cov / (dist + eps), coverage=cov, distance=dist))
    out.sort(key=lambda s: (-s.score, s.keyframe_index))
    return out


def select_views(scores: list[ViewScore], u: int, min_coverage: float) -> list[ViewScore]:
    """The ``u`` best-scoring keyframes whose coverage is at least ``min_coverage`` (may return fewer)."""
    return [s for s in scores if s.coverage >= min_coverage and s.coverage > 0][: max(0, u)]
