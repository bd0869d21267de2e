"""TUM RGB-D sequences (e.g. ``rgbd_dataset_freiburg1_desk``).

Layout::

    rgb.txt            "timestamp path" per line ('#' comments), path relative to the folder (colour PNG);
                       absolute paths and '..' are refused, so every listed file is inside the folder
    depth.txt          "timestamp path" per line, depth PNG: uint16, depth / 5000 = metres, 0 = invalid
    groundtruth.txt    "timestamp tx ty tz qx qy qz qw": pose of the colour camera's optical centre in the world
                       (camera-to-world, OpenCV optical axes)

Each depth frame (in timestamp order; ``Frame.index`` is its position in depth.txt) is associated with the nearest
colour frame and the nearest ground-truth pose by timestamp; frames without a match within the limits are skipped,
counted in ``skipped`` and warned about. Images are not undistorted (freiburg1/2 have small radial distortion).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from opengs_fusion.datasets import base
from opengs_fusion.datasets.base import DatasetError, Frame, FrameRecord, SourceOptions

KNOWN_INTRINSICS: dict[str, tuple[float, float, float, float]] = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
"""(fx, fy, cx, cy) of the three TUM Kinects (TUM RGB-D "file formats" page, calibrated colour camera)."""
ROS_DEFAULT_INTRINSICS: tuple[float, float, float, float] = (525.0, 525.0, 319.5, 239.5)
"""(fx, fy, cx, cy) used when the folder name names no freiburg camera (the ROS OpenNI default)."""
DEPTH_SCALE: float = 5000.0
"""Raw depth units per metre in TUM depth PNGs."""

_CAMERA_RE = re.compile(r"(?:freiburg|fr)([123])", re.IGNORECASE)


def intrinsics_for_folder(name: str) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) for a TUM sequence folder name (``freiburgN``/``frN`` -> that camera, else ROS default)."""
    m = _CAMERA_RE.search(name)
    return KNOWN_INTRINSICS[f"freiburg{m.group(1)}"] if m else ROS_DEFAULT_INTRINSICS


def read_list(path: Path, columns: int, *, path_column: int | None = None) -> list[list[str]]:
    """Non-comment, non-empty lines of a TUM text file split on whitespace; each must have ``columns`` fields.

    Args:
        path: the list file (``rgb.txt``, ``depth.txt``, ``groundtruth.txt``).
        columns: fields per line.
        path_column: the field holding an image path relative to the list's folder, which must stay inside it
            (:func:`opengs_fusion.datasets.base.relative_path_inside`); ``None`` when there is none.
    Raises:
        DatasetError: naming the file and line, when a line has the wrong number of fields, a timestamp that is
            not a finite number (NaN/inf refused), or an absolute or ``..`` path; or the file has no entries.
    """
    rows: list[list[str]] = []
    for n, line in enumerate(base.require_file(path, "TUM list").read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) != columns:
            raise DatasetError(f"{path}:{n}: expected {columns} fields, found {len(fields)}")
        try:
            t = float(fields[0])
        except ValueError as e:
            raise DatasetError(f"{path}:{n}: timestamp {fields[0][:40]!r} is not a number") from e
        if not np.isfinite(t):
            raise DatasetError(f"{path}:{n}: timestamp {fields[0][:40]!r} is not a finite number")
        if path_column is not None:
            base.relative_path_inside(fields[path_column], f"{path}:{n}")
        rows.append(fields)
    if not rows:
        raise DatasetError(f"{path}: no entries")
    return rows


def quat_to_pose(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """float64 [4, 4] camera-to-world from translation ``t`` [3] (m) and unit quaternion ``(qx, qy, qz, qw)``.

    The quaternion is normalised first; a zero or non-finite quaternion gives a non-finite pose.
    """
    n = float(np.linalg.norm(q_xyzw))
    T = np.eye(4, dtype=np.float64)
    if not np.isfinite(n) or n == 0.0 or not np.all(np.isfinite(t)):
        T[:3, :] = np.nan
        return T
    x, y, z, w = q_xyzw / n
    T[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    T[:3, 3] = t
    return T


def nearest(sorted_times: np.ndarray, t: float) -> tuple[int, float]:
    """Index of the entry of ``sorted_times`` [N] nearest to ``t`` and its absolute difference (seconds)."""
    j = int(np.searchsorted(sorted_times, t))
    cands = [k for k in (j - 1, j) if 0 <= k < sorted_times.size]
    best = min(cands, key=lambda k: abs(sorted_times[k] - t))
    return best, float(abs(sorted_times[best] - t))


class TUMSource:
    """Frames of one TUM RGB-D sequence folder.

    Args:
        root: sequence folder holding ``rgb.txt``, ``depth.txt`` and ``groundtruth.txt``.
        options: shared loader options (applied to the depth frames before association); ``None`` = defaults.
        intrinsics: ``(fx, fy, cx, cy)`` override; default from the folder name (freiburg1/2/3) else ROS default.
        max_dt_rgb: max |depth time - colour time| in seconds for a match (default 0.02).
        max_dt_pose: max |depth time - ground-truth time| in seconds for a match (default 0.08).
        depth_scale: raw depth units per metre (default 5000); must be finite and > 0.
    Attributes:
        name: ``"tum:<folder name>"``.
        skipped: frames dropped (no colour/pose match, or non-finite pose), each with a warning.
        has_poses: ``options.poses``; False: groundtruth.txt is not read (it may be absent), frames carry no pose.
        K: float64 [3, 3] intrinsics.
    """

    def __init__(
        self,
        root: Path | str,
        options: SourceOptions | None = None,
        *,
        intrinsics: tuple[float, float, float, float] | None = None,
        max_dt_rgb: float = 0.02,
        max_dt_pose: float = 0.08,
        depth_scale: float = DEPTH_SCALE,
    ) -> None:
        self.root = base.require_dir(Path(root), "TUM RGB-D sequence")
        rgb_rows = read_list(self.root / "rgb.txt", 2, path_column=1)
        depth_rows = read_list(self.root / "depth.txt", 2, path_column=1)
        gt_path = self.root / "groundtruth.txt"
        self.options = options or SourceOptions()
        self.has_poses = self.options.poses
        gt_rows = read_list(gt_path, 8) if self.has_poses else [["0", "0", "0", "0", "0", "0", "0", "1"]]
        self.name = f"tum:{self.root.name}"
        self.K = base.intrinsics_matrix(*(intrinsics or intrinsics_for_folder(self.root.resolve().name)))
        self.depth_scale = base.require_depth_scale(depth_scale, str(self.root))
        self.max_dt_rgb = float(max_dt_rgb)
        self.max_dt_pose = float(max_dt_pose)
        self.skipped = 0

        rgb_rows.sort(key=lambda r: float(r[0]))
        rgb_t = np.array([float(r[0]) for r in rgb_rows])
        depth_rows.sort(key=lambda r: float(r[0]))
        gt = np.array([[float(v) for v in r] for r in gt_rows], dtype=np.float64)
        gt = gt[np.argsort(gt[:, 0], kind="stable")]

        self._records: list[FrameRecord] = []
        for i in base.select_indices(len(depth_rows), self.options):
            td = float(depth_rows[i][0])
            j, dt_rgb = nearest(rgb_t, td)
            if dt_rgb > self.max_dt_rgb:
                self._skip(
                    i, f"no colour frame within {self.max_dt_rgb:g} s of depth time {td:.6f} (nearest {dt_rgb:.3f} s)"
                )
                continue
            if not self.has_poses:
                color = base.require_file(self.root / rgb_rows[j][1], "colour")
                depth = base.require_file(self.root / depth_rows[i][1], "depth")
                self._records.append(FrameRecord(i, td, color, depth, None))
                continue
            k, dt_pose = nearest(gt[:, 0], td)
            if dt_pose > self.max_dt_pose:
                self._skip(
                    i,
                    f"no ground-truth pose within {self.max_dt_pose:g} s of depth time {td:.6f} "
                    f"(nearest {dt_pose:.3f} s)",
                )
                continue
            skip_what = f"depth frame {i}: non-finite pose at time {gt[k, 0]:.6f} in {gt_path}"
            where = f"{gt_path}: pose at time {gt[k, 0]:.6f}"
            T = base.accept_pose(quat_to_pose(gt[k, 1:4], gt[k, 4:8]), self.name, skip_what, where, stacklevel=1)
            if T is None:
                self.skipped += 1
                continue
            color = base.require_file(self.root / rgb_rows[j][1], "colour")
            depth = base.require_file(self.root / depth_rows[i][1], "depth")
            self._records.append(FrameRecord(i, td, color, depth, T))

    def _skip(self, index: int, why: str) -> None:
        self.skipped += 1
        base.warn_skip(self.name, f"depth frame {index}: {why}")

    def __len__(self) -> int:
        return len(self._records)

    def __iter__(self) -> Iterator[Frame]:
        for r in self._records:
            rgb, depth = base.read_rgbd(r.color, r.depth, self.depth_scale)
            yield base.record_frame(r, rgb, depth, self.K, self.options)
