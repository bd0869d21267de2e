"""Camera trajectories: TUM text files and their evaluation against ground truth with ``evo``.

TUM format, one pose per line: ``timestamp tx ty tz qx qy qz qw`` -- the camera-to-world pose (camera centre in
world coordinates and the camera's orientation), metres and seconds, '#' starts a comment. The evaluation uses
``evo`` (Grupp, "evo: Python package for the evaluation of odometry and SLAM") rather than our own alignment code:
poses are associated by timestamp, the estimate is aligned to the ground truth by Umeyama (rotation and translation,
no scale: RGB-D is metric), and the absolute trajectory error (ATE) and the relative pose error between consecutive
matched poses (RPE) are reported.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


class TrajectoryError(ValueError):
    """A malformed trajectory file (the message names the file and line) or trajectories that cannot be compared."""


@dataclasses.dataclass
class Trajectory:
    """Timestamped camera-to-world poses.

    Attributes:
        timestamps: float64 [N] seconds, increasing.
        poses: float64 [N, 4, 4] camera-to-world (OpenCV camera axes, metres).
    """

    timestamps: np.ndarray
    poses: np.ndarray

    def __len__(self) -> int:
        return int(self.timestamps.shape[0])

    @staticmethod
    def from_lists(timestamps: Sequence[float], poses: Sequence[np.ndarray]) -> Trajectory:
        """Build from per-frame timestamps (seconds) and [4, 4] camera-to-world poses."""
        ts = np.asarray(timestamps, np.float64).reshape(-1)
        P = np.asarray(poses, np.float64).reshape(-1, 4, 4)
        if ts.shape[0] != P.shape[0]:
            raise TrajectoryError(f"{ts.shape[0]} timestamps but {P.shape[0]} poses")
        return Trajectory(ts, P)


def write_tum(path: Path | str, traj: Trajectory) -> Path:
    """Write ``traj`` as a TUM trajectory file (``timestamp tx ty tz qx qy qz qw``); returns the path."""
    path = Path(path)
    lines = ["# timestamp tx ty tz qx qy qz qw (camera-to-world, metres, seconds)"]
    if len(traj):
        q = Rotation.from_matrix(traj.poses[:, :3, :3]).as_quat()  # (x, y, z, w)
        for t, T, qi in zip(traj.timestamps, traj.poses, q, strict=True):
            x, y, z = T[:3, 3]
            lines.append(f"{t:.6f} {x:.6f} {y:.6f} {z:.6f} {qi[0]:.7f} {qi[1]:.7f} {qi[2]:.7f} {qi[3]:.7f}")
    path.write_text("\n".join(lines) + "\n")
    return path


def read_tum(path: Path | str) -> Trajectory:
    """Read a TUM trajectory file (sorted by timestamp).

    Raises:
        TrajectoryError: missing file, a line without 8 numbers, a zero or non-finite quaternion, or no poses (the
            message names the file and line).
    """
    path = Path(path)
    if not path.is_file():
        raise TrajectoryError(f"{path}: trajectory file not found")
    rows: list[list[float]] = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.replace(",", " ").split()
        try:
            vals = [float(v) for v in fields]
        except ValueError as e:
            raise TrajectoryError(f"{path}:{n}: not a line of numbers ({e})") from e
        if len(vals) != 8:
            raise TrajectoryError(f"{path}:{n}: expected 8 numbers (timestamp tx ty tz qx qy qz qw), found {len(vals)}")
        q = np.asarray(vals[4:8])
        if not np.all(np.isfinite(vals)) or np.linalg.norm(q) == 0:
            raise TrajectoryError(f"{path}:{n}: non-finite values or a zero quaternion")
        rows.append(vals)
    if not rows:
        raise TrajectoryError(f"{path}: no poses")
    a = np.asarray(rows, np.float64)
    a = a[np.argsort(a[:, 0], kind="stable")]
    poses = np.tile(np.eye(4), (a.shape[0], 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(a[:, 4:8]).as_matrix()
    poses[:, :3, 3] = a[:, 1:4]
    return Trajectory(a[:, 0].copy(), poses)


@dataclasses.dataclass
class TrajectoryErrors:
    """Errors of an estimated trajectory against ground truth.

    Attributes:
        ate_rmse_m: RMS of the position error after Umeyama alignment (SE(3), no scale), metres.
        rpe_trans_m: RMS translational error of the relative motion between consecutive matched poses, metres.
        rpe_rot_deg: RMS rotational error of that relative motion, degrees.
        matched: poses associated by timestamp (and used).
        estimated: poses in the estimate (0 = not known); far more than ``matched`` means the two files do not
            share a time base, and the figures describe only the few poses that happened to match.
    """

    ate_rmse_m: float
    rpe_trans_m: float
    rpe_rot_deg: float
    matched: int
    estimated: int = 0

    @property
    def matched_fraction(self) -> float:
        """Share of the estimate's poses that were matched (1.0 when ``estimated`` is not known)."""
        return self.matched / self.estimated if self.estimated else 1.0

    def as_dict(self) -> dict[str, float | int]:
        """Centimetre/degree figures for reports (rounded)."""
        return {
            "ate_rmse_cm": round(100 * self.ate_rmse_m, 2),
            "rpe_trans_cm": round(100 * self.rpe_trans_m, 2),
            "rpe_rot_deg": round(self.rpe_rot_deg, 3),
            "matched": self.matched,
            "estimated": self.estimated,
        }


def _rigid(T: np.ndarray) -> np.ndarray:
    """float64 [4, 4]: the rotation of ``T`` projected onto SO(3) (SVD), its translation, last row 0 0 0 1."""
    U, _, Vt = np.linalg.svd(np.asarray(T[:3, :3], np.float64))
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
    out = np.eye(4)
    out[:3, :3] = U @ D @ Vt
    out[:3, 3] = T[:3, 3]
    return out


def evaluate(estimate: Trajectory, reference: Trajectory, max_dt: float = 0.01) -> TrajectoryErrors:
    """ATE and RPE of ``estimate`` against ``reference`` with evo.

    Args:
        estimate, reference: trajectories (camera-to-world); poses are associated by nearest timestamp.
        max_dt: largest timestamp difference of an association, seconds (assumption: 0.01, a third of a frame at
            30 Hz; evo's default).
    Raises:
        TrajectoryError: fewer than 3 associated poses (no alignment possible) or a degenerate alignment.
    """
    from evo.core import metrics, sync
    from evo.core.geometry import GeometryException
    from evo.core.trajectory import PoseTrajectory3D

    # evo rejects rotations that are not orthonormal to its tolerance; dataset poses printed with few digits
    # (7-Scenes) are not, so both sides are projected onto SE(3) first (a change far below a millimetre)
    est = PoseTrajectory3D(poses_se3=[_rigid(T) for T in estimate.poses], timestamps=estimate.timestamps.copy())
    ref = PoseTrajectory3D(poses_se3=[_rigid(T) for T in reference.poses], timestamps=reference.timestamps.copy())
    try:
        ref, est = sync.associate_trajectories(ref, est, max_diff=max_dt)
    except sync.SyncException as e:
        raise TrajectoryError(f"no poses of the estimate match the reference within {max_dt} s ({e})") from e
    if est.num_poses < 3:
        raise TrajectoryError(f"only {est.num_poses} poses match by timestamp; need at least 3")
    try:
        est.align(ref, correct_scale=False)
    except GeometryException as e:
        raise TrajectoryError(f"cannot align the trajectories ({e})") from e
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    rpe_t = metrics.RPE(metrics.PoseRelation.translation_part, delta=1, delta_unit=metrics.Unit.frames)
    rpe_t.process_data((ref, est))
    rpe_r = metrics.RPE(metrics.PoseRelation.rotation_angle_deg, delta=1, delta_unit=metrics.Unit.frames)
    rpe_r.process_data((ref, est))
    rmse = metrics.StatisticsType.rmse
    return TrajectoryErrors(
        ate_rmse_m=float(ape.get_statistic(rmse)),
        rpe_trans_m=float(rpe_t.get_statistic(rmse)),
        rpe_rot_deg=float(rpe_r.get_statistic(rmse)),
        matched=int(est.num_poses),
        estimated=len(estimate.timestamps),
    )


def evaluate_files(estimate: Path | str, reference: Path | str, max_dt: float = 0.01) -> TrajectoryErrors:
    """:func:`evaluate` on two TUM trajectory files."""
    return evaluate(read_tum(estimate), read_tum(reference), max_dt)
