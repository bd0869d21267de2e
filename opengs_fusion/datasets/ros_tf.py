"""Time-stamped rigid transforms as ROS records them: a ``/tf`` + ``/tf_static`` tree, or one pose topic.

A :class:`TransformTrack` holds the samples of one transform over time and answers "what was it at time t" by
interpolating between the two samples around t (linear translation, spherical-linear rotation, as ``tf2`` does)
or, just outside the recorded span, by the nearest sample within a tolerance. A :class:`TransformTree` holds one
track per ``parent -> child`` edge of the tf tree (static edges hold for every time) and chains them from a fixed
frame to a camera frame. Transforms are float64 [4, 4] ``T_parent_child``: they map points in the child frame to
the parent frame (the pose of the child in the parent, metres), the convention of ``geometry_msgs/Transform``.
"""

from __future__ import annotations

import bisect
import dataclasses

import numpy as np

from opengs_fusion.datasets.base import invert_pose
from opengs_fusion.datasets.tum import quat_to_pose


def transform_matrix(translation: object, rotation: object) -> np.ndarray:
    """float64 [4, 4] from ROS ``Vector3``/``Point`` (x, y, z, metres) and ``Quaternion`` (x, y, z, w) objects.

    A zero or non-finite quaternion gives a non-finite matrix (callers skip it).
    """
    t = np.array([translation.x, translation.y, translation.z], dtype=np.float64)  # type: ignore[attr-defined]
    q = np.array([rotation.x, rotation.y, rotation.z, rotation.w], dtype=np.float64)  # type: ignore[attr-defined]
    return quat_to_pose(t, q)


def _quat_of(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a 3x3 rotation (Shepperd's method, numerically safe for every angle)."""
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q)


def interpolate(A: np.ndarray, B: np.ndarray, w: float) -> np.ndarray:
    """The rigid transform ``w`` of the way from ``A`` to ``B`` (both float64 [4, 4]): lerp + slerp, w in [0, 1]."""
    qa, qb = _quat_of(A[:3, :3]), _quat_of(B[:3, :3])
    dot = float(qa @ qb)
    if dot < 0:  # the shorter way round
        qb, dot = -qb, -dot
    if dot > 0.9995:
        q = qa + w * (qb - qa)
    else:
        theta = np.arccos(min(dot, 1.0))
        q = (np.sin((1 - w) * theta) * qa + np.sin(w * theta) * qb) / np.sin(theta)
    t = (1 - w) * A[:3, 3] + w * B[:3, 3]
    return quat_to_pose(t, q)


@dataclasses.dataclass
class TransformTrack:
    """The samples of one transform over time.

    Attributes:
        times: seconds, sorted (kept sorted by :meth:`add`).
        poses: float64 [4, 4] each, matching ``times``.
    """

    times: list[float] = dataclasses.field(default_factory=list)
    poses: list[np.ndarray] = dataclasses.field(default_factory=list)

    def add(self, t: float, T: np.ndarray) -> None:
        """Insert a sample (messages arrive nearly sorted: appending is the usual case)."""
        if not self.times or t >= self.times[-1]:
            self.times.append(t)
            self.poses.append(T)
            return
        i = bisect.bisect_right(self.times, t)
        self.times.insert(i, t)
        self.poses.insert(i, T)

    def at(self, t: float, tolerance: float) -> np.ndarray | None:
        """The transform at time ``t`` (seconds), or None.

        Between two samples: interpolated, when the gap between them is at most ``max(2 * tolerance, 1 s)`` (a
        longer gap is a dropout, not motion to interpolate). Before the first or after the last sample: that
        sample when it is within ``tolerance`` seconds. Else None.
        """
        if not self.times:
            return None
        j = bisect.bisect_left(self.times, t)
        if j < len(self.times) and self.times[j] == t:
            return self.poses[j]
        if 0 < j < len(self.times):
            t0, t1 = self.times[j - 1], self.times[j]
            if t1 - t0 <= max(2.0 * tolerance, 1.0):
                return interpolate(self.poses[j - 1], self.poses[j], (t - t0) / (t1 - t0))
        k = min((i for i in (j - 1, j) if 0 <= i < len(self.times)), key=lambda i: abs(self.times[i] - t))
        return self.poses[k] if abs(self.times[k] - t) <= tolerance else None


class TransformTree:
    """The tf tree of a recording: ``parent -> child`` edges, each static or a :class:`TransformTrack`.

    Frame names are stored without a leading '/' (ROS 1 bags often write "/map").
    """

    def __init__(self) -> None:
        self.parent: dict[str, str] = {}
        self.static: dict[str, np.ndarray] = {}  # child -> T_parent_child
        self.tracks: dict[str, TransformTrack] = {}  # child -> samples of T_parent_child

    @staticmethod
    def frame_name(name: str) -> str:
        return name.strip().lstrip("/")

    def add(self, parent: str, child: str, t: float, T: np.ndarray, *, static: bool) -> None:
        """Record one ``TransformStamped`` (``T``: T_parent_child, non-finite ones are ignored)."""
        if not np.all(np.isfinite(T)):
            return
        parent, child = self.frame_name(parent), self.frame_name(child)
        self.parent[child] = parent
        if static:
            self.static[child] = T
        else:
            self.tracks.setdefault(child, TransformTrack()).add(t, T)

    def ancestors(self, frame: str) -> list[str]:
        """``frame`` and its parents up to the root of its tree (a cycle stops the walk)."""
        out = [self.frame_name(frame)]
        while out[-1] in self.parent and self.parent[out[-1]] not in out:
            out.append(self.parent[out[-1]])
        return out

    def root_of(self, frame: str) -> str:
        """The root of the tree that holds ``frame`` (the usual fixed frame: ``map``, else ``odom``, ...)."""
        return self.ancestors(frame)[-1]

    def connected(self, fixed: str, frame: str) -> bool:
        """Whether ``fixed`` and ``frame`` are in the same tree (so a transform between them can exist)."""
        return self.frame_name(fixed) in self.ancestors(frame) or self.root_of(fixed) == self.root_of(frame)

    def _to_root(self, frame: str, t: float, tolerance: float) -> np.ndarray | None:
        """T_root_frame at time ``t``, or None when an edge on the way has no sample near ``t``."""
        T = np.eye(4)
        chain = self.ancestors(frame)
        for child in chain[:-1]:
            edge = self.static.get(child)
            if edge is None:
                edge = self.tracks[child].at(t, tolerance)
            if edge is None:
                return None
            T = edge @ T
        return T

    def lookup(self, fixed: str, frame: str, t: float, tolerance: float) -> np.ndarray | None:
        """float64 [4, 4] T_fixed_frame (the pose of ``frame`` in ``fixed``) at time ``t`` (seconds), or None.

        None when the two frames are in different trees or an edge between them has no sample within
        ``tolerance`` seconds of ``t`` (see :meth:`TransformTrack.at`).
        """
        if not self.connected(fixed, frame):
            return None
        T_root_frame = self._to_root(frame, t, tolerance)
        T_root_fixed = self._to_root(fixed, t, tolerance)
        if T_root_frame is None or T_root_fixed is None:
            return None
        return invert_pose(T_root_fixed) @ T_root_frame


__all__ = ["TransformTrack", "TransformTree", "interpolate", "transform_matrix"]
