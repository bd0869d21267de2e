"""Microsoft 7-Scenes sequences (``seq-XX`` folders).

Layout (one sequence folder)::

    frame-%06d.color.png | frame-%06d.color.jpg   colour, 640x480
    frame-%06d.depth.png                            uint16 millimetres, 0 and 65535 = invalid
    frame-%06d.pose.txt                             4x4 row-major camera-to-world (metres, OpenCV axes)
    camera-intrinsics.txt                           optional 3x3 K (else fx=fy=585, cx=320, cy=240)

Frames are found by globbing the colour files and sorted by their number. Colour and depth come from two
unregistered Kinect cameras; the loader uses one K for both, as the dataset's own tools do.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from opengs_fusion.datasets.base import (
    DatasetError,
    Frame,
    SourceOptions,
    read_image,
    read_matrix,
    select_indices,
    warn_skip,
)
from opengs_fusion.datasets.registry import (
    check_pose,
    check_sizes,
    finish_frame,
    intrinsics_matrix,
    pose_is_finite,
    read_depth_m,
    require_dir,
)

DEFAULT_INTRINSICS: tuple[float, float, float, float] = (585.0, 585.0, 320.0, 240.0)
"""(fx, fy, cx, cy) of the 7-Scenes Kinect when ``camera-intrinsics.txt`` is absent (dataset documentation)."""

_COLOR_RE = re.compile(r"^frame-(\d{6})\.color\.(png|jpg)$")


@dataclasses.dataclass(frozen=True)
class _Record:
    index: int
    color: Path
    depth: Path
    T_wc: np.ndarray


class SevenScenesSource:
    """Frames of one 7-Scenes sequence folder.

    Args:
        root: sequence folder (holds ``frame-*.color.*``, ``frame-*.depth.png``, ``frame-*.pose.txt``).
        options: shared loader options; ``None`` = defaults.
        intrinsics: ``(fx, fy, cx, cy)`` in pixels overriding ``camera-intrinsics.txt`` / the default.
        depth_scale: raw depth units per metre (default 1000: millimetres).
        fps: frame rate for ``timestamp = index / fps`` (7-Scenes has no timestamps; 30 Hz Kinect).
    Attributes:
        name: ``"7scenes:<folder name>"``.
        skipped: frames dropped (non-finite pose), each with a warning; known after construction.
        K: float64 [3, 3] native-resolution intrinsics.
    """

    def __init__(
        self,
        root: Path | str,
        options: SourceOptions | None = None,
        *,
        intrinsics: tuple[float, float, float, float] | None = None,
        depth_scale: float = 1000.0,
        fps: float = 30.0,
    ) -> None:
        self.root = require_dir(Path(root), "7-Scenes sequence")
        self.options = options or SourceOptions()
        self.name = f"7scenes:{self.root.name}"
        self.depth_scale = float(depth_scale)
        self.fps = float(fps)
        self.skipped = 0
        k_path = self.root / "camera-intrinsics.txt"
        if intrinsics is not None:
            self.K = intrinsics_matrix(*intrinsics)
        elif k_path.is_file():
            self.K = read_matrix(k_path, (3, 3))
            if not np.all(np.isfinite(self.K)) or self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
                raise DatasetError(f"{k_path}: intrinsics must be finite with positive focal lengths")
        else:
            self.K = intrinsics_matrix(*DEFAULT_INTRINSICS)

        found: dict[int, Path] = {}
        for p in self.root.iterdir():
            m = _COLOR_RE.match(p.name)
            if m:
                idx = int(m.group(1))
                if idx in found:
                    raise DatasetError(f"{self.root}: frame {idx} has two colour files ({found[idx].name}, {p.name})")
                found[idx] = p
        if not found:
            raise DatasetError(f"{self.root}: no frame-%06d.color.png|jpg files found (not a 7-Scenes sequence)")
        ordered = sorted(found)
        self._records: list[_Record] = []
        for i in select_indices(len(ordered), self.options):
            idx = ordered[i]
            stem = self.root / f"frame-{idx:06d}"
            depth = Path(f"{stem}.depth.png")
            if not depth.is_file():
                raise DatasetError(f"{depth}: depth file not found")
            pose_path = Path(f"{stem}.pose.txt")
            T = read_matrix(pose_path, (4, 4))
            if not pose_is_finite(T):
                self.skipped += 1
                warn_skip(self.name, f"frame {idx}: non-finite pose in {pose_path}")
                continue
            self._records.append(_Record(idx, found[idx], depth, check_pose(T, str(pose_path))))

    def __len__(self) -> int:
        return len(self._records)

    def __iter__(self) -> Iterator[Frame]:
        for r in self._records:
            rgb = read_image(r.color, mode="RGB")
            depth = read_depth_m(r.depth, self.depth_scale, invalid=(0, 65535))
            check_sizes(rgb, depth, r.color, r.depth)
            frame = Frame(
                rgb=rgb,
                depth=depth,
                K=self.K.copy(),
                T_wc=r.T_wc.copy(),
                index=r.index,
                timestamp=r.index / self.fps,
            )
            yield finish_frame(frame, self.options, str(r.color))
