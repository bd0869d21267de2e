"""Format registry (``open_source``) and the per-frame checks shared by the real-dataset loaders.

The helpers below (``read_depth_m``, ``read_mask``, ``check_pose``, ``check_sizes``, ``finish_frame``) are used by
replica.py, scannet.py, tum.py and sevenscenes.py so every loader validates frames the same way. They build on the
contract helpers in :mod:`opengs_fusion.datasets.base`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from opengs_fusion.datasets.base import (
    DatasetError,
    Frame,
    FrameSource,
    SourceOptions,
    check_depth_scale,
    read_image,
    resize_frame,
)

FORMATS: tuple[str, ...] = ("synthetic", "replica", "scannet", "tum", "7scenes")
"""Dataset formats :func:`open_source` understands."""


def open_source(root: Path | str, fmt: str, options: SourceOptions | None = None, **kwargs: object) -> FrameSource:
    """Open a dataset folder as a :class:`FrameSource`.

    Args:
        root: dataset folder.
        fmt: one of :data:`FORMATS` (case-insensitive).
        options: shared loader options (start, stride, max_frames, resize); ``None`` = defaults.
        **kwargs: format-specific constructor arguments (e.g. ``intrinsics`` for Replica/TUM/7-Scenes).
    Raises:
        DatasetError: unknown format (the message lists the valid ones) or missing root (the message names it).
    """
    key = fmt.strip().lower()
    if key not in FORMATS:
        raise DatasetError(f"unknown dataset format {fmt!r}; valid formats: {', '.join(FORMATS)}")
    root = Path(root)
    if not root.is_dir():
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
    from opengs_fusion.datasets.sevenscenes import SevenScenesSource

    return SevenScenesSource(root, options, **kwargs)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------------------------
# Per-frame helpers shared by the real-dataset loaders


def require_dir(path: Path, what: str) -> Path:
    """Return ``path`` if it is a folder, else raise :class:`DatasetError` naming it and ``what`` it should hold."""
    if not path.is_dir():
        raise DatasetError(f"{path}: {what} folder not found")
    return path


def require_file(path: Path, what: str) -> Path:
    """Return ``path`` if it is a file, else raise :class:`DatasetError` naming it and ``what`` it should hold."""
    if not path.is_file():
        raise DatasetError(f"{path}: {what} file not found")
    return path


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """float64 [3, 3] pinhole K from focal lengths and principal point (pixels)."""
    vals = (fx, fy, cx, cy)
    if not all(np.isfinite(v) for v in vals) or fx <= 0 or fy <= 0:
        raise DatasetError(f"intrinsics (fx, fy, cx, cy) must be finite with fx, fy > 0, got {vals}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def read_depth_m(path: Path, scale: float, invalid: tuple[int, ...] = (0,)) -> np.ndarray:
    """Read a 16-bit depth PNG and convert to metres.

    Args:
        path: depth image (single-channel 16-bit PNG).
        scale: raw units per metre (e.g. 1000 for millimetres).
        invalid: raw values that mean "no measurement" (set to 0).
    Returns:
        float32 [H, W] depth in metres, 0 = invalid.
    Raises:
        DatasetError: missing/unreadable file, not single-channel 16-bit, or a median depth outside 0.1-20 m
            (the message names the file and the scale).
    """
    raw = read_image(path)
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise DatasetError(f"{path}: expected a single-channel 16-bit depth image, got {raw.dtype} {raw.shape}")
    depth = raw.astype(np.float32) / np.float32(scale)
    for v in invalid:
        depth[raw == v] = 0.0
    check_depth_scale(depth, path, scale)
    return depth


def read_mask(path: Path) -> np.ndarray:
    """Read a single-channel integer label image (instance or class ids) as int32 [H, W] (0 = none)."""
    raw = read_image(path)
    if raw.ndim != 2 or not np.issubdtype(raw.dtype, np.integer):
        raise DatasetError(f"{path}: expected a single-channel integer label image, got {raw.dtype} {raw.shape}")
    return raw.astype(np.int32)


def pose_is_finite(T: np.ndarray) -> bool:
    """True when every entry of the 4x4 pose is finite."""
    return bool(np.all(np.isfinite(T)))


def check_pose(T: np.ndarray, where: str, tol: float = 1e-2) -> np.ndarray:
    """Check a finite camera-to-world 4x4 is rigid (orthonormal rotation, det +1, last row 0 0 0 1).

    Args:
        T: float64 [4, 4] pose (non-finite poses are filtered by the caller before this).
        where: file/line named in the error.
        tol: max abs deviation of ``R^T R`` from identity and of the last row (assumption: 1e-2, loose enough for
            poses printed with few digits).
    Returns:
        ``T`` as float64.
    """
    T = np.asarray(T, dtype=np.float64)
    R = T[:3, :3]
    if (
        np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > tol
        or np.abs(R.T @ R - np.eye(3)).max() > tol
        or np.linalg.det(R) < 0
    ):
        raise DatasetError(f"{where}: pose is not a rigid camera-to-world transform")
    return T


def check_sizes(rgb: np.ndarray, depth: np.ndarray, rgb_path: Path, depth_path: Path) -> None:
    """Raise :class:`DatasetError` naming both files and sizes (WxH) when colour and depth sizes differ."""
    if rgb.shape[:2] != depth.shape:
        raise DatasetError(
            f"colour {rgb_path} is {rgb.shape[1]}x{rgb.shape[0]} but depth {depth_path} is "
            f"{depth.shape[1]}x{depth.shape[0]}"
        )


def check_mask_size(mask: np.ndarray, depth: np.ndarray, mask_path: Path, depth_path: Path) -> None:
    """Raise :class:`DatasetError` naming both files when a label image's size differs from the depth's."""
    if mask.shape != depth.shape:
        raise DatasetError(
            f"label image {mask_path} is {mask.shape[1]}x{mask.shape[0]} but depth {depth_path} is "
            f"{depth.shape[1]}x{depth.shape[0]}"
        )


def finish_frame(frame: Frame, options: SourceOptions, where: str) -> Frame:
    """Validate a native-size frame, apply ``options.resize`` and validate again."""
    frame.validate(where)
    out = resize_frame(frame, options.resize)
    if out is not frame:
        out.validate(where)
    return out


def resize_image(arr: np.ndarray, size: tuple[int, int], *, bilinear: bool = False) -> np.ndarray:
    """Resize to ``size = (width, height)``: bilinear for uint8 colour, else nearest (labels, returned as int32)."""
    from PIL import Image

    if (arr.shape[1], arr.shape[0]) == tuple(size):
        return arr
    if bilinear:
        return np.array(Image.fromarray(arr).resize(size, Image.BILINEAR))
    return np.array(Image.fromarray(arr.astype(np.int32)).resize(size, Image.NEAREST), dtype=np.int32)
