"""Replica scenes in the NICE-SLAM layout.

Layout (one scene folder, e.g. ``Replica/room0``)::

    results/frame%06d.jpg        colour (default 1200x680)
    results/depth%06d.png        uint16, depth / 6553.5 = metres, 0 = invalid
    results/instance%06d.png     optional uint16 instance ids (0 = none)
    results/class%06d.png        optional uint16 class ids (0 = none)
    traj.txt                     line i = 16 numbers, row-major 4x4 camera-to-world of frame i (OpenCV axes)

Frames are found by globbing ``results/frame*.jpg`` and sorted by number; frame number i uses line i of traj.txt.
Label images are loaded when the first selected frame has one; after that every selected frame must have it.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from opengs_fusion.datasets import base
from opengs_fusion.datasets.base import DatasetError, Frame, FrameRecord, SourceOptions

DEFAULT_INTRINSICS: tuple[float, float, float, float] = (600.0, 600.0, 599.5, 339.5)
"""(fx, fy, cx, cy) of the NICE-SLAM Replica renders (their configs/Replica/replica.yaml)."""
DEFAULT_SIZE: tuple[int, int] = (1200, 680)
"""(width, height) the default intrinsics belong to."""
DEPTH_SCALE: float = 6553.5
"""Raw depth units per metre in the NICE-SLAM Replica PNGs."""

_FRAME_RE = re.compile(r"^frame(\d+)\.jpg$")


def read_trajectory(path: Path) -> list[np.ndarray]:
    """Parse traj.txt: one float64 [4, 4] camera-to-world per non-empty line (16 numbers, row-major).

    Non-finite poses are returned as-is (the loader skips those frames). Raises :class:`DatasetError` naming the
    file and line on a malformed line.
    """
    poses: list[np.ndarray] = []
    for n, line in enumerate(base.require_file(path, "trajectory").read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            vals = np.array(line.split(), dtype=np.float64)
        except ValueError as e:
            raise DatasetError(f"{path}:{n}: not a line of numbers ({e})") from e
        if vals.size != 16:
            raise DatasetError(f"{path}:{n}: expected 16 numbers (a 4x4 pose), found {vals.size}")
        poses.append(vals.reshape(4, 4))
    return poses


class ReplicaSource:
    """Frames of one Replica scene (NICE-SLAM layout).

    Args:
        root: scene folder holding ``results/`` and ``traj.txt``.
        options: shared loader options; ``None`` = defaults.
        intrinsics: ``(fx, fy, cx, cy)`` in pixels (default: NICE-SLAM's 600, 600, 599.5, 339.5).
        image_size: ``(width, height)`` the intrinsics belong to (default 1200x680); a frame of another size is a
            :class:`DatasetError` rather than silently wrong intrinsics.
        depth_scale: raw depth units per metre (default 6553.5); must be finite and > 0.
        fps: frame rate for ``timestamp = index / fps`` (Replica renders have no timestamps; assumption: 30).
    Attributes:
        name: ``"replica:<folder name>"``.
        skipped: frames dropped (non-finite pose), each with a warning; known after construction.
        K: float64 [3, 3] native-resolution intrinsics.
        has_instances / has_classes: whether instance / class label images are loaded.
    """

    def __init__(
        self,
        root: Path | str,
        options: SourceOptions | None = None,
        *,
        intrinsics: tuple[float, float, float, float] = DEFAULT_INTRINSICS,
        image_size: tuple[int, int] = DEFAULT_SIZE,
        depth_scale: float = DEPTH_SCALE,
        fps: float = 30.0,
    ) -> None:
        self.root = base.require_dir(Path(root), "Replica scene")
        self.results = base.require_dir(self.root / "results", "Replica results (frame/depth images)")
        traj_path = self.root / "traj.txt"
        poses = read_trajectory(traj_path)
        self.options = options or SourceOptions()
        self.name = f"replica:{self.root.name}"
        self.K = base.intrinsics_matrix(*intrinsics)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.depth_scale = base.require_depth_scale(depth_scale, str(self.root))
        self.fps = float(fps)
        self.skipped = 0

        found = sorted(int(m.group(1)) for p in self.results.iterdir() if (m := _FRAME_RE.match(p.name)))
        if not found:
            raise DatasetError(f"{self.results}: no frame%06d.jpg colour files found")
        if found[-1] >= len(poses):
            raise DatasetError(f"{traj_path}: has {len(poses)} poses but {self.results} has frame{found[-1]:06d}.jpg")
        self._records: list[FrameRecord] = []
        for i in base.select_indices(len(found), self.options):
            idx = found[i]
            depth = base.require_file(self.results / f"depth{idx:06d}.png", "depth")
            skip_what = f"frame {idx}: non-finite pose on line {idx + 1} of {traj_path}"
            T = base.accept_pose(poses[idx], self.name, skip_what, f"{traj_path}: pose of frame {idx}")
            if T is None:
                self.skipped += 1
                continue
            self._records.append(FrameRecord(idx, idx / self.fps, self.results / f"frame{idx:06d}.jpg", depth, T))
        first = self._records[0].index if self._records else 0
        self.has_instances = (self.results / f"instance{first:06d}.png").is_file()
        self.has_classes = (self.results / f"class{first:06d}.png").is_file()

    def __len__(self) -> int:
        return len(self._records)

    def _mask(self, kind: str, index: int, depth: np.ndarray, depth_path: Path) -> np.ndarray:
        path = self.results / f"{kind}{index:06d}.png"
        if not path.is_file():
            raise DatasetError(f"{path}: {kind} label file not found (other frames of this scene have one)")
        mask = base.read_mask(path)
        base.check_mask_size(mask, depth, path, depth_path)
        return mask

    def __iter__(self) -> Iterator[Frame]:
        for r in self._records:
            rgb, depth = base.read_rgbd(r.color, r.depth, self.depth_scale)
            if (rgb.shape[1], rgb.shape[0]) != self.image_size:
                raise DatasetError(
                    f"{r.color}: image is {rgb.shape[1]}x{rgb.shape[0]} but the intrinsics are for "
                    f"{self.image_size[0]}x{self.image_size[1]}; pass intrinsics= and image_size="
                )
            instances = self._mask("instance", r.index, depth, r.depth) if self.has_instances else None
            classes = self._mask("class", r.index, depth, r.depth) if self.has_classes else None
            yield base.record_frame(r, rgb, depth, self.K, self.options, instance_mask=instances, class_mask=classes)
