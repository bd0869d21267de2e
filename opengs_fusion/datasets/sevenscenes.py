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

import re
from collections.abc import Iterator
from pathlib import Path

from opengs_fusion.datasets import base
from opengs_fusion.datasets.base import DatasetError, Frame, FrameRecord, SourceOptions

DEFAULT_INTRINSICS: tuple[float, float, float, float] = (585.0, 585.0, 320.0, 240.0)
"""(fx, fy, cx, cy) of the 7-Scenes Kinect when ``camera-intrinsics.txt`` is absent (dataset documentation)."""

_COLOR_RE = re.compile(r"^frame-(\d{6})\.color\.(png|jpg)$")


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
        self.root = base.require_dir(Path(root), "7-Scenes sequence")
        self.options = options or SourceOptions()
        self.name = f"7scenes:{self.root.name}"
        self.depth_scale = float(depth_scale)
        self.fps = float(fps)
        self.skipped = 0
        k_path = self.root / "camera-intrinsics.txt"
        if intrinsics is not None:
            self.K = base.intrinsics_matrix(*intrinsics)
        elif k_path.is_file():
            self.K = base.read_intrinsics(k_path, (3, 3))
        else:
            self.K = base.intrinsics_matrix(*DEFAULT_INTRINSICS)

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
        self._records: list[FrameRecord] = []
        for i in base.select_indices(len(ordered), self.options):
            idx = ordered[i]
            stem = self.root / f"frame-{idx:06d}"
            depth = base.require_file(Path(f"{stem}.depth.png"), "depth")
            T = base.read_pose_file(Path(f"{stem}.pose.txt"), self.name, idx)
            if T is None:
                self.skipped += 1
                continue
            self._records.append(FrameRecord(idx, idx / self.fps, found[idx], depth, T))

    def __len__(self) -> int:
        return len(self._records)

    def __iter__(self) -> Iterator[Frame]:
        for r in self._records:
            rgb, depth = base.read_rgbd(r.color, r.depth, self.depth_scale, invalid=(0, 65535))
            yield base.record_frame(r, rgb, depth, self.K, self.options)
