"""Format registry (``open_source``).

The per-frame checks shared by the real-dataset loaders (``require_dir``, ``read_depth_m``, ``read_mask``,
``check_pose``, ``check_sizes``, ``finish_frame``, ...) live in :mod:`opengs_fusion.datasets.base`.
"""

from __future__ import annotations

from pathlib import Path

from opengs_fusion.datasets.base import DatasetError, FrameSource, SourceOptions

__all__ = ["FORMATS", "FILE_FORMATS", "LIVE_FORMATS", "open_source"]

FORMATS: tuple[str, ...] = ("synthetic", "replica", "scannet", "tum", "7scenes", "folder", "rosbag", "r3d",
                             "realsense")
"""Dataset formats :func:`open_source` understands (docs/formats.md describes the recordings)."""
FILE_FORMATS: tuple[str, ...] = ("rosbag", "r3d")
"""Formats whose ``root`` may be a file (a ``.bag`` / ``.mcap`` / ``.db3`` bag, an ``.r3d`` recording)."""
LIVE_FORMATS: tuple[str, ...] = ("realsense",)
"""Formats read from a device, not a path: ``root`` names the device (a serial number, or "any")."""


def open_source(root: Path | str, fmt: str, options: SourceOptions | None = None, **kwargs: object) -> FrameSource:
    """Open a dataset folder as a :class:`FrameSource`.

    Args:
        root: dataset folder; a file for :data:`FILE_FORMATS`; a device for :data:`LIVE_FORMATS`.
        fmt: one of :data:`FORMATS` (case-insensitive).
        options: shared loader options (start, stride, max_frames, resize); ``None`` = defaults.
        **kwargs: format-specific constructor arguments (e.g. ``intrinsics`` for Replica/TUM/7-Scenes).
    Raises:
        DatasetError: unknown format (the message lists the valid ones) or missing root (the message names it).
    """
    key = fmt.strip().lower()
    if key not in FORMATS:
        raise DatasetError(f"unknown dataset format {fmt!r}; valid formats: {', '.join(FORMATS)}")
    if key in LIVE_FORMATS:
        from opengs_fusion.datasets.realsense import RealSenseSource

        return RealSenseSource(str(root), options, **kwargs)  # type: ignore[arg-type]
    root = Path(root)
    if key in FILE_FORMATS:
        if not root.exists():
            raise DatasetError(f"{root}: recording not found")
    elif not root.is_dir():
        raise DatasetError(f"{root}: dataset root folder not found")
    if key == "synthetic":
        from opengs_fusion.datasets.synthetic import SyntheticDirSource

        if kwargs:
            raise DatasetError(f"synthetic format takes no extra arguments, got {sorted(kwargs)}")
        return SyntheticDirSource(root, options)
    if key == "replica":
        from opengs_fusion.datasets.replica import ReplicaSource

        return ReplicaSource(root, options, **kwargs)  # type: ignore[arg-type]
    if key == "scannet":
        from opengs_fusion.datasets.scannet import ScanNetSource

        return ScanNetSource(root, options, **kwargs)  # type: ignore[arg-type]
    if key == "tum":
        from opengs_fusion.datasets.tum import TUMSource

        return TUMSource(root, options, **kwargs)  # type: ignore[arg-type]
    if key == "rosbag":
        from opengs_fusion.datasets.rosbag import RosbagSource

        return RosbagSource(root, options, **kwargs)  # type: ignore[arg-type]
    if key == "r3d":
        from opengs_fusion.datasets.r3d import R3DSource

        return R3DSource(root, options, **kwargs)  # type: ignore[arg-type]
    if key == "folder":
        from opengs_fusion.datasets.rgbd_folder import RGBDFolderSource

        return RGBDFolderSource(root, options, **kwargs)  # type: ignore[arg-type]
    from opengs_fusion.datasets.sevenscenes import SevenScenesSource

    return SevenScenesSource(root, options, **kwargs)  # type: ignore[arg-type]
