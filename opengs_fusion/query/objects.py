"""Query objects and their 9-DoF oriented boxes.

Box conventions (world frame, metres, radians):
- ``rotation`` R is a 3x3 rotation whose columns are the box axes in world coordinates; a point in box-local
  coordinates ``x_l`` maps to the world as ``center + R @ x_l``. ``size`` = (l, w, h) is the full extent along
  R's columns 0, 1, 2.
- ``rotation_rpy`` = (roll, pitch, yaw) with R = Rz(yaw) @ Ry(pitch) @ Rx(roll) (intrinsic Z-Y'-X'', i.e. ZYX).
- ``mode="gravity"`` (default; assumption: maps are z-up, as Replica/ScanNet are after their world alignment):
  the yaw of the minimum-area rectangle enclosing the horizontal (x, y) coordinates (exact for box-like objects,
  and well defined for square footprints where horizontal PCA is not); roll = pitch = 0; l >= w are the
  horizontal extents (l along the box x axis), h the vertical extent; yaw in (-pi/2, pi/2].
- ``mode="pca"``: full 3D PCA; axes in decreasing variance, det(R) = +1; l, w, h are the extents along them.
The extents are the min/max of the points in the box frame (tight), the centre is the middle of those extents.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np


@dataclasses.dataclass(frozen=True)
class OrientedBox:
    """A 9-DoF box.

    Attributes:
        center: float64 [3] world centre, metres.
        size: float64 [3] (l, w, h) full extents along the rotation's columns, metres.
        rotation: float64 [3, 3] box-to-world rotation (columns = box axes).
        rotation_rpy: float64 [3] (roll, pitch, yaw), radians, R = Rz(yaw) Ry(pitch) Rx(roll).
    """

    center: np.ndarray
    size: np.ndarray
    rotation: np.ndarray
    rotation_rpy: np.ndarray

    def corners(self) -> np.ndarray:
        """float64 [8, 3] world corners."""
        s = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        return self.center + (s * (self.size / 2)) @ self.rotation.T

    def contains(self, points: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        """bool [P]: which world points (float [P, 3]) lie inside the box."""
        local = (np.asarray(points, dtype=np.float64) - self.center) @ self.rotation
        return np.all(np.abs(local) <= self.size / 2 + tol, axis=1)


def rotation_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) @ Ry(pitch) @ Rx(roll), float64 [3, 3]."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


def rpy_from_rotation(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rotation_from_rpy`: float64 [3] (roll, pitch, yaw), pitch in [-pi/2, pi/2]."""
    R = np.asarray(R, dtype=np.float64)
    pitch = -math.asin(max(-1.0, min(1.0, R[2, 0])))
    if abs(R[2, 0]) < 1 - 1e-9:
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: put everything into yaw
        roll = 0.0
        yaw = math.atan2(-R[0, 1], R[1, 1])
    return np.array([roll, pitch, yaw], dtype=np.float64)


def _wrap_half_pi(yaw: float) -> float:
    """Wrap an axis direction angle to (-pi/2, pi/2] (a box axis and its negation are the same box)."""
    y = math.fmod(yaw, math.pi)
    if y <= -math.pi / 2:
        y += math.pi
    elif y > math.pi / 2:
        y -= math.pi
    return y


def _box_from_axes(pts: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    local = pts @ R
    lo, hi = local.min(axis=0), local.max(axis=0)
    return R @ ((lo + hi) / 2), hi - lo


def _min_area_yaw(xy: np.ndarray) -> float:
    """Yaw of the minimum-area rectangle enclosing 2D points (rotating calipers over the convex hull edges);
    PCA direction when the hull is degenerate (fewer than 3 non-collinear points)."""
    try:
        from scipy.spatial import ConvexHull

        hull = xy[ConvexHull(xy).vertices]
    except Exception:  # collinear / too few points: principal direction
        cov = xy.T @ xy / max(1, xy.shape[0])
        w, v = np.linalg.eigh(cov)
        e = v[:, int(np.argmax(w))]
        return _wrap_half_pi(math.atan2(e[1], e[0]))
    edges = np.roll(hull, -1, axis=0) - hull
    angles = np.unique(np.round(np.mod(np.arctan2(edges[:, 1], edges[:, 0]), math.pi / 2), 12))
    best, best_area = 0.0, np.inf
    for a in angles:
        ca, sa = math.cos(a), math.sin(a)
        u = hull @ np.array([ca, sa])
        v = hull @ np.array([-sa, ca])
        area = (u.max() - u.min()) * (v.max() - v.min())
        if area < best_area - 1e-12:
            best, best_area = float(a), area
    return _wrap_half_pi(best)


def fit_oriented_box(points: np.ndarray, mode: str = "gravity") -> OrientedBox:
    """Fit a box to points (float [P, 3] world, metres); see the module docstring for conventions.

    Raises:
        ValueError: no points, or an unknown mode.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if pts.shape[0] == 0:
        raise ValueError("cannot fit a box to zero points")
    mean = pts.mean(axis=0)
    c = pts - mean
    if mode == "gravity":
        yaw = _min_area_yaw(c[:, :2])
        R = rotation_from_rpy(0.0, 0.0, yaw)
        center, size = _box_from_axes(c, R)
        if size[1] > size[0]:  # keep l >= w: turn the box by 90 degrees
            yaw = _wrap_half_pi(yaw + math.pi / 2)
            R = rotation_from_rpy(0.0, 0.0, yaw)
            center, size = _box_from_axes(c, R)
        rpy = np.array([0.0, 0.0, yaw])
    elif mode == "pca":
        cov = c.T @ c / max(1, pts.shape[0])
        w, v = np.linalg.eigh(cov)
        R = v[:, np.argsort(-w)]
        for j in range(2):  # deterministic signs: largest-magnitude component positive
            if R[np.argmax(np.abs(R[:, j])), j] < 0:
                R[:, j] = -R[:, j]
        R[:, 2] = np.cross(R[:, 0], R[:, 1])
        center, size = _box_from_axes(c, R)
        rpy = rpy_from_rotation(R)
    else:
        raise ValueError(f"unknown box mode {mode!r} (expected 'gravity' or 'pca')")
    return OrientedBox(center=mean + center, size=size, rotation=R, rotation_rpy=rpy)


@dataclasses.dataclass
class QueryObject:
    """One object found by a query.

    Attributes:
        id: object index within its query result (0-based).
        query: the query text.
        gaussian_ids: int64 [n] stable Gaussian ids (``GaussianArrays.ids``).
        voxel_ids: int64 [m] unique stable voxel ids of those Gaussians.
        box: the 9-DoF oriented box of the Gaussian centres.
        score: mean normalised similarity of the object's Gaussians, in [0, 1].
        threshold: the similarity threshold that selected it.
        threshold_source: "fixed", "topk", "adaptive" or "adaptive-fallback" (no usable view / every judge
            decision was a fallback, so ``AdaptiveConfig.fallback_threshold`` was used).
        gaussian_index: int64 [n] row indices into the snapshot's GaussianArrays (valid for that snapshot only).
        confidence: how sure the query is that this is the queried object, in [0, 1] (what AP ranks and the viewer
            sorts by): the score by default; optionally times the judge's agreement in adaptive mode
            (``InstanceConfig.agreement_weight``, ``query.instances.confidence``).
    """

    id: int
    query: str
    gaussian_ids: np.ndarray
    voxel_ids: np.ndarray
    box: OrientedBox
    score: float
    threshold: float
    threshold_source: str
    gaussian_index: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
    confidence: float = 0.0

    def to_json(self) -> dict:
        """JSON-ready dict: id, query, center, size, rotation_rpy, num_gaussians, threshold, score, confidence."""
        return {
            "id": int(self.id),
            "query": self.query,
            "center": [float(x) for x in self.box.center],
            "size": [float(x) for x in self.box.size],
            "rotation_rpy": [float(x) for x in self.box.rotation_rpy],
            "num_gaussians": int(self.gaussian_ids.shape[0]),
            "threshold": float(self.threshold),
            "score": float(self.score),
            "confidence": float(self.confidence),
        }
