"""ScanNet scans exported with the official ``SensReader`` (plus the optional 2D label exports).

Layout (one scan folder, e.g. ``scans/scene0000_00``)::

    color/%d.jpg                       colour, 1296x968 (resized bilinear to the depth size by this loader)
    depth/%d.png                       uint16 millimetres, 0 = invalid (640x480)
    pose/%d.txt                        4x4 camera-to-world (metres, OpenCV axes); some are inf/NaN -> skipped
    intrinsic/intrinsic_depth.txt      4x4, the top-left 3x3 is the depth camera's K
    instance-filt/%d.png               optional instance ids (resized nearest to the depth size)
    label-filt/%d.png                  optional class ids (resized nearest to the depth size)

Frames are found by globbing ``color/*.jpg`` and sorted by number. The colour camera's own intrinsics are not
used: after resizing, colour is treated as registered to depth with the depth K (the usual ScanNet practice).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from opengs_fusion.datasets import base
from opengs_fusion.datasets.base import DatasetError, Frame, FrameRecord, SourceOptions


class ScanNetSource:
    """Frames of one ScanNet scan folder.

    Args:
        root: scan folder holding ``color/``, ``depth/``, ``pose/`` and ``intrinsic/intrinsic_depth.txt``.
        options: shared loader options; ``None`` = defaults.
        depth_scale: raw depth units per metre (default 1000: millimetres); must be finite and > 0.
        fps: frame rate for ``timestamp = index / fps`` (the export has no timestamps; ScanNet records at 30 Hz).
    Attributes:
        name: ``"scannet:<folder name>"``.
        skipped: frames dropped (non-finite pose), each with a warning; known after construction.
        K: float64 [3, 3] depth intrinsics.
        has_instances / has_classes: whether ``instance-filt/`` / ``label-filt/`` masks are loaded.
    """

    def __init__(
        self,
        root: Path | str,
        options: SourceOptions | None = None,
        *,
        depth_scale: float = 1000.0,
        fps: float = 30.0,
    ) -> None:
        self.root = base.require_dir(Path(root), "ScanNet scan")
        self.color_dir = base.require_dir(self.root / "color", "ScanNet colour")
        self.depth_dir = base.require_dir(self.root / "depth", "ScanNet depth")
        self.pose_dir = base.require_dir(self.root / "pose", "ScanNet pose")
        k_path = base.require_file(self.root / "intrinsic" / "intrinsic_depth.txt", "ScanNet depth intrinsics")
        self.K = base.read_intrinsics(k_path, (4, 4))
        self.options = options or SourceOptions()
        self.name = f"scannet:{self.root.name}"
        self.depth_scale = base.require_depth_scale(depth_scale, str(self.root))
        self.fps = float(fps)
        self.skipped = 0
        self.instance_dir = self.root / "instance-filt"
        self.class_dir = self.root / "label-filt"
        self.has_instances = self.instance_dir.is_dir()
        self.has_classes = self.class_dir.is_dir()

        found = sorted(int(p.stem) for p in self.color_dir.glob("*.jpg") if p.stem.isdigit())
        if not found:
            raise DatasetError(f"{self.color_dir}: no %d.jpg colour files found")
        self._records: list[FrameRecord] = []
        for i in base.select_indices(len(found), self.options):
            idx = found[i]
            depth = base.require_file(self.depth_dir / f"{idx}.png", "depth")
            T = base.read_pose_file(self.pose_dir / f"{idx}.txt", self.name, idx)
            if T is None:
                self.skipped += 1
                continue
            self._records.append(FrameRecord(idx, idx / self.fps, self.color_dir / f"{idx}.jpg", depth, T))

    def __len__(self) -> int:
        return len(self._records)

    def _mask(self, folder: Path, index: int, size: tuple[int, int]) -> np.ndarray:
        path = folder / f"{index}.png"
        if not path.is_file():
            raise DatasetError(f"{path}: label file not found ({folder.name}/ exists, so every frame needs one)")
        return base.resize_image(base.read_mask(path), size)

    def __iter__(self) -> Iterator[Frame]:
        for r in self._records:
            depth = base.read_depth_m(r.depth, self.depth_scale)
            size = (depth.shape[1], depth.shape[0])
            rgb = base.resize_image(base.read_image(r.color, mode="RGB"), size, bilinear=True)
            instances = self._mask(self.instance_dir, r.index, size) if self.has_instances else None
            classes = self._mask(self.class_dir, r.index, size) if self.has_classes else None
            yield base.record_frame(r, rgb, depth, self.K, self.options, instance_mask=instances, class_mask=classes)
