"""Frames and frame sources: the first stage of the flow frames -> map -> query -> edit -> viewer.

Conventions used everywhere in the project:

- ``rgb``: uint8 ``[H, W, 3]``, RGB order.
- ``depth``: float32 ``[H, W]`` in metres, ``0`` = invalid.
- ``K``: float64 ``[3, 3]`` pinhole intrinsics in pixels for this (possibly resized) image; pixel centres are at
  integer + 0.5 in the rasteriser's convention, i.e. pixel (u, v) covers [u, u+1) x [v, v+1).
- ``T_wc``: float64 ``[4, 4]`` camera-to-world, OpenCV camera axes (x right, y down, z forward), metres.
"""

from __future__ import annotations

import dataclasses
import logging
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

log = logging.getLogger(__name__)


class DatasetError(ValueError):
    """Bad input data. The message always names the offending file or field."""


@dataclasses.dataclass
class Frame:
    """One posed RGB-D frame.

    Attributes:
        rgb: uint8 [H, W, 3] colour image.
        depth: float32 [H, W] depth in metres, 0 = invalid.
        K: float64 [3, 3] intrinsics (pixels) matching ``rgb``/``depth``.
        T_wc: float64 [4, 4] camera-to-world pose (OpenCV axes, metres).
        index: frame index in the source sequence (before stride).
        timestamp: seconds (dataset time; index / fps when the dataset has none).
        instance_mask: optional int32 [H, W] instance ids (0 = none/background).
        class_mask: optional int32 [H, W] class ids (0 = none/background).
    """

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_wc: np.ndarray
    index: int = 0
    timestamp: float = 0.0
    instance_mask: np.ndarray | None = None
    class_mask: np.ndarray | None = None

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    @property
    def T_cw(self) -> np.ndarray:
        """World-to-camera 4x4 (inverse of ``T_wc``)."""
        return invert_pose(self.T_wc)

    def validate(self, where: str = "frame") -> None:
        """Check shapes, dtypes and finiteness; raise :class:`DatasetError` naming ``where``."""
        if self.rgb.dtype != np.uint8 or self.rgb.ndim != 3 or self.rgb.shape[2] != 3:
            raise DatasetError(f"{where}: rgb must be uint8 [H,W,3], got {self.rgb.dtype} {self.rgb.shape}")
        if self.depth.dtype != np.float32 or self.depth.ndim != 2:
            raise DatasetError(f"{where}: depth must be float32 [H,W], got {self.depth.dtype} {self.depth.shape}")
        if self.rgb.shape[:2] != self.depth.shape:
            raise DatasetError(
                f"{where}: colour size {self.rgb.shape[1]}x{self.rgb.shape[0]} does not match depth size "
                f"{self.depth.shape[1]}x{self.depth.shape[0]}"
            )
        if self.K.shape != (3, 3) or not np.all(np.isfinite(self.K)):
            raise DatasetError(f"{where}: K must be a finite 3x3 matrix")
        if self.T_wc.shape != (4, 4) or not np.all(np.isfinite(self.T_wc)):
            raise DatasetError(f"{where}: T_wc must be a finite 4x4 matrix")
        for name in ("instance_mask", "class_mask"):
            m = getattr(self, name)
            if m is not None and m.shape != self.depth.shape:
                raise DatasetError(f"{where}: {name} shape {m.shape} does not match depth {self.depth.shape}")


@dataclasses.dataclass
class SourceOptions:
    """Options shared by every loader.

    Attributes:
        stride: keep every ``stride``-th frame (1 = all).
        max_frames: stop after this many frames (after stride); ``None`` = all.
        resize: ``(width, height)`` to resize colour, depth (nearest) and masks (nearest) to; K is scaled.
            ``None`` keeps the native size.
        start: index of the first frame to read.
    """

    stride: int = 1
    max_frames: int | None = None
    resize: tuple[int, int] | None = None
    start: int = 0

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise DatasetError(f"stride must be >= 1, got {self.stride}")
        if self.max_frames is not None and self.max_frames < 1:
            raise DatasetError(f"max_frames must be >= 1, got {self.max_frames}")
        if self.resize is not None and (self.resize[0] < 1 or self.resize[1] < 1):
            raise DatasetError(f"resize must be positive (width, height), got {self.resize}")


@runtime_checkable
class FrameSource(Protocol):
    """A sequence of posed RGB-D frames.

    ``len(source)`` is the number of frames it will yield (after stride/max_frames, before frames skipped for
    bad poses are known it is an upper bound); iterating yields :class:`Frame` objects in order.
    ``skipped`` counts frames dropped with a warning (e.g. non-finite ScanNet poses).
    """

    name: str
    skipped: int

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[Frame]: ...


# ----------------------------------------------------------------------------------------------------------------
# Helpers shared by loaders


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Invert a rigid 4x4 transform (float64)."""
    R = T[:3, :3]
    t = T[:3, 3]
    out = np.eye(4, dtype=np.float64)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def select_indices(n: int, options: SourceOptions) -> list[int]:
    """Indices into a list of ``n`` frames after start, stride and max_frames."""
    idx = list(range(options.start, n, options.stride))
    if options.max_frames is not None:
        idx = idx[: options.max_frames]
    return idx


def check_depth_scale(depth_m: np.ndarray, path: Path | str, scale: float) -> None:
    """Raise :class:`DatasetError` when the median valid depth is outside 0.1-20 m.

    Args:
        depth_m: float32 [H, W] depth after dividing by ``scale`` (metres).
        path: file the depth came from (named in the message).
        scale: the raw-units-per-metre factor that was applied (named in the message).
    """
    valid = depth_m[depth_m > 0]
    if valid.size == 0:
        return
    med = float(np.median(valid))
    if not (0.1 <= med <= 20.0):
        raise DatasetError(
            f"{path}: median depth {med:.3g} m is outside 0.1-20 m with depth scale {scale:g} raw units per metre; "
            f"the depth scale is probably wrong"
        )


def read_image(path: Path, *, mode: str | None = None) -> np.ndarray:
    """Read an image file with Pillow; raise :class:`DatasetError` naming the file if missing or unreadable.

    Args:
        path: image path.
        mode: Pillow mode to convert to ("RGB"), or None to keep (e.g. 16-bit depth PNGs stay uint16).
    Returns:
        numpy array (uint8 [H, W, 3] for RGB, uint16/int32 [H, W] for 16-bit depth).
    """
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    try:
        with Image.open(path) as im:
            if mode is not None:
                im = im.convert(mode)
            arr = np.array(im)
    except (UnidentifiedImageError, OSError, SyntaxError) as e:
        raise DatasetError(f"{path}: unreadable image ({e})") from e
    if mode is None and arr.dtype == np.int32:
        arr = arr.astype(np.uint16)  # Pillow reads 16-bit PNG as I;16 or I
    return arr


def read_matrix(path: Path, shape: tuple[int, int] = (4, 4)) -> np.ndarray:
    """Read a whitespace-separated matrix text file; raise :class:`DatasetError` naming the file on failure.

    Non-finite values are returned as-is (callers decide whether to skip the frame).
    """
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    try:
        vals = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError as e:
        raise DatasetError(f"{path}: not a matrix of numbers ({e})") from e
    if vals.size != shape[0] * shape[1]:
        raise DatasetError(f"{path}: expected {shape[0]}x{shape[1]} numbers, found {vals.size}")
    return vals.reshape(shape)


def resize_frame(frame: Frame, size: tuple[int, int] | None) -> Frame:
    """Resize a frame to ``size = (width, height)``: colour bilinear, depth and masks nearest; K scaled."""
    if size is None or (frame.width, frame.height) == tuple(size):
        return frame
    from PIL import Image

    w, h = size
    sx, sy = w / frame.width, h / frame.height
    rgb = np.array(Image.fromarray(frame.rgb).resize((w, h), Image.BILINEAR))
    depth = np.array(Image.fromarray(frame.depth).resize((w, h), Image.NEAREST), dtype=np.float32)

    def _nn(m: np.ndarray | None) -> np.ndarray | None:
        if m is None:
            return None
        return np.array(Image.fromarray(m.astype(np.int32)).resize((w, h), Image.NEAREST), dtype=np.int32)

    K = frame.K.copy()
    K[0, :] *= sx
    K[1, :] *= sy
    return dataclasses.replace(
        frame, rgb=rgb, depth=depth, K=K, instance_mask=_nn(frame.instance_mask), class_mask=_nn(frame.class_mask)
    )


def warn_skip(source: str, what: str) -> None:
    """Log and warn once per skipped item (counted by the caller)."""
    msg = f"{source}: skipping {what}"
    log.warning(msg)
    warnings.warn(msg, stacklevel=3)
