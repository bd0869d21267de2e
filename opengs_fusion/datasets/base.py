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
import re
import warnings
from collections.abc import Iterator
from pathlib import Path, PurePosixPath
from typing import Protocol, runtime_checkable

import numpy as np

log = logging.getLogger(__name__)


class DatasetError(ValueError):
    """Bad input data. The message always names the offending file or field."""


@dataclasses.dataclass
class Frame:
    """One RGB-D frame, posed or not.

    Attributes:
        rgb: uint8 [H, W, 3] colour image.
        depth: float32 [H, W] depth in metres, 0 = invalid.
        K: float64 [3, 3] intrinsics (pixels) matching ``rgb``/``depth``.
        T_wc: float64 [4, 4] camera-to-world pose (OpenCV axes, metres), or None when the source has no poses (or
            was opened with ``SourceOptions.poses`` False); the mapper then estimates it (tracking stage).
        index: frame index in the source sequence (before stride).
        timestamp: seconds (dataset time; index / fps when the dataset has none).
        instance_mask: optional int32 [H, W] instance ids (0 = none/background).
        class_mask: optional int32 [H, W] class ids (0 = none/background).
    """

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_wc: np.ndarray | None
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
        """World-to-camera 4x4 (inverse of ``T_wc``). Raises ValueError for an unposed frame."""
        if self.T_wc is None:
            raise ValueError(f"frame {self.index} has no pose")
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
        if self.T_wc is not None and (self.T_wc.shape != (4, 4) or not np.all(np.isfinite(self.T_wc))):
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
        poses: read the dataset's poses (True); False = ignore them (``Frame.T_wc`` None; the mapper tracks), e.g.
            for a 7-Scenes or TUM folder without pose files.
    """

    stride: int = 1
    max_frames: int | None = None
    resize: tuple[int, int] | None = None
    start: int = 0
    poses: bool = True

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


def require_depth_scale(scale: object, where: str) -> float:
    """``scale`` (raw depth units per metre) as a float, or :class:`DatasetError` naming ``where`` unless finite > 0.

    Every loader and option taking a depth scale goes through this: a zero scale would turn every depth into
    infinity and a negative one into negative depth.
    """
    try:
        value = float(scale)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: depth scale must be a number of raw units per metre, got {scale!r}") from None
    if not np.isfinite(value) or value <= 0:
        raise DatasetError(f"{where}: depth scale must be a finite number > 0 (raw units per metre), got {scale!r}")
    return value


MAX_IMAGE_PIXELS: int = 40_000_000
"""Largest colour, depth or label image read, in pixels (width * height).

Assumption: 40 MP, four times a 4K UHD frame and far above every RGB-D sensor the loaders know (ScanNet colour
1296x968, Replica 1200x680, 7-Scenes/TUM 640x480), so only forged "decompression bomb" files hit it; decoding one
RGB image at the limit allocates 120 MB. It is below Pillow's own limit (``PIL.Image.MAX_IMAGE_PIXELS``, 89 MP by
default), so the size is refused before Pillow warns or decodes anything.
"""


def read_image(path: Path, *, mode: str | None = None, max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """Read an image file with Pillow; raise :class:`DatasetError` naming the file if missing or unreadable.

    The size in the file's header is checked against ``max_pixels`` before any pixel is decoded. Pillow's
    ``DecompressionBombWarning`` is raised as an error inside this call (``warnings.catch_warnings``, which swaps the
    process-wide filter list for the duration of the call; only that one category is affected).

    Args:
        path: image path.
        mode: Pillow mode to convert to ("RGB"), or None to keep (e.g. 16-bit depth PNGs stay uint16).
        max_pixels: refuse images with more pixels than this (default :data:`MAX_IMAGE_PIXELS`).
    Returns:
        numpy array (uint8 [H, W, 3] for RGB, uint16/int32 [H, W] for 16-bit depth).
    Raises:
        DatasetError: missing file, unreadable or truncated image, or an image over the pixel limit (Pillow's own
            ``DecompressionBombError``/``DecompressionBombWarning`` included, which are not ``OSError``).
    """
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    try:
        with warnings.catch_warnings():
            # Pillow warns (and goes on decoding) between its limit and twice it: make that an error here too
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                w, h = im.size
                if w * h > max_pixels:
                    raise DatasetError(
                        f"{path}: image is {w}x{h} = {w * h} pixels, over the limit of {max_pixels} "
                        f"(a decompression bomb or not an RGB-D frame)"
                    )
                if mode is not None:
                    im = im.convert(mode)
                arr = np.array(im)
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as e:
        raise DatasetError(f"{path}: image is over the pixel limit of {max_pixels} ({e})") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        if isinstance(e, DatasetError):
            raise
        raise DatasetError(f"{path}: unreadable image ({e})") from e
    if mode is None and arr.dtype == np.int32:
        arr = arr.astype(np.uint16)  # Pillow reads 16-bit PNG as I;16 or I
    return arr


def decode_image_bytes(data: bytes, where: str, *, mode: str | None = None,
                       max_pixels: int = MAX_IMAGE_PIXELS) -> np.ndarray:
    """Decode an encoded image (JPEG, PNG, ...) held in memory, e.g. a zip member or a ROS ``CompressedImage``.

    The same checks as :func:`read_image` (size in the header against ``max_pixels`` before decoding, Pillow's
    decompression-bomb warning as an error).

    Args:
        data: the encoded bytes.
        where: what the bytes are (file and member, topic and message), named in errors.
        mode: Pillow mode to convert to ("RGB"), or None to keep (16-bit PNG stays uint16).
    Raises:
        DatasetError: undecodable or truncated data, or an image over the pixel limit.
    """
    import io

    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as im:
                w, h = im.size
                if w * h > max_pixels:
                    raise DatasetError(f"{where}: image is {w}x{h} = {w * h} pixels, over the limit of {max_pixels}")
                arr = np.array(im.convert(mode) if mode is not None else im)
    except DatasetError:
        raise
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as e:
        raise DatasetError(f"{where}: image is over the pixel limit of {max_pixels} ({e})") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise DatasetError(f"{where}: unreadable image ({e})") from None
    if mode is None and arr.dtype == np.int32:
        arr = arr.astype(np.uint16)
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


def warn_skip(source: str, what: str, stacklevel: int = 3) -> None:
    """Log and warn once per skipped item (counted by the caller).

    Args:
        source: loader name (``FrameSource.name``), the message's prefix.
        what: the skipped item and why.
        stacklevel: passed to :func:`warnings.warn` (default 3: the code that called the caller).
    """
    msg = f"{source}: skipping {what}"
    log.warning(msg)
    warnings.warn(msg, stacklevel=stacklevel)


# ----------------------------------------------------------------------------------------------------------------
# Per-frame helpers shared by the real-dataset loaders (replica.py, scannet.py, tum.py, sevenscenes.py), so every
# loader validates frames the same way.


@dataclasses.dataclass(frozen=True)
class FrameRecord:
    """One selected frame of a real-dataset loader: found and pose-checked at construction, read when iterating.

    Attributes:
        index: frame index in the source sequence (``Frame.index``).
        timestamp: seconds (``Frame.timestamp``).
        color: colour image path.
        depth: depth image path.
        T_wc: float64 [4, 4] checked camera-to-world pose (OpenCV axes, metres); None when poses are ignored.
    """

    index: int
    timestamp: float
    color: Path
    depth: Path
    T_wc: np.ndarray | None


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


def relative_path_inside(rel: str, where: str) -> PurePosixPath:
    """A path read from a dataset file (e.g. a TUM list), refused unless it stays inside the dataset folder.

    The check is on the text: an absolute path (``/x``, ``\\x``, ``C:x``) or any ``..`` component is refused, so
    the joined path cannot leave the folder whatever the current directory; symbolic links inside the folder are
    followed as usual (datasets are often linked in from elsewhere).

    Args:
        rel: the path as written in the file ('/'-separated; a backslash also counts as a separator).
        where: file and line named in the error.
    Raises:
        DatasetError: empty, absolute or ``..`` path.
    """
    p = PurePosixPath(rel.replace("\\", "/"))
    if not rel or p.is_absolute() or re.match(r"^[A-Za-z]:", rel) or ".." in p.parts:
        raise DatasetError(f"{where}: path {rel[:80]!r} must be relative and inside the dataset folder (no '..')")
    return p


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """float64 [3, 3] pinhole K from focal lengths and principal point (pixels)."""
    vals = (fx, fy, cx, cy)
    if not all(np.isfinite(v) for v in vals) or fx <= 0 or fy <= 0:
        raise DatasetError(f"intrinsics (fx, fy, cx, cy) must be finite with fx, fy > 0, got "
                           f"({', '.join(f'{float(v):g}' for v in vals)})")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def read_intrinsics(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """float64 [3, 3] K: the top-left 3x3 of a matrix text file of ``shape`` (3x3 or 4x4), in pixels.

    Raises:
        DatasetError: missing/malformed file, or K not finite with positive focal lengths (the message names the
            file).
    """
    K = read_matrix(path, shape)[:3, :3].copy()
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DatasetError(f"{path}: intrinsics must be finite with positive focal lengths")
    return K


def read_depth_m(path: Path, scale: float, invalid: tuple[int, ...] = (0,)) -> np.ndarray:
    """Read a 16-bit depth PNG and convert to metres.

    Args:
        path: depth image (single-channel 16-bit PNG).
        scale: raw units per metre (e.g. 1000 for millimetres).
        invalid: raw values that mean "no measurement" (set to 0).
    Returns:
        float32 [H, W] depth in metres, 0 = invalid.
    Raises:
        DatasetError: a scale that is not finite and > 0, a missing/unreadable file, not single-channel 16-bit,
            or a median depth outside 0.1-20 m (the message names the file and the scale).
    """
    scale = require_depth_scale(scale, str(path))
    raw = read_image(path)
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise DatasetError(f"{path}: expected a single-channel 16-bit depth image, got {raw.dtype} {raw.shape}")
    depth = raw.astype(np.float32) / np.float32(scale)
    for v in invalid:
        depth[raw == v] = 0.0
    check_depth_scale(depth, path, scale)
    return depth


def read_rgbd(color: Path, depth: Path, scale: float, invalid: tuple[int, ...] = (0,)) -> tuple[np.ndarray, np.ndarray]:
    """Read a colour image and its registered depth image of the same size.

    Args:
        color: colour image path.
        depth: 16-bit depth PNG path.
        scale, invalid: as for :func:`read_depth_m`.
    Returns:
        ``(rgb, depth)``: uint8 [H, W, 3] RGB and float32 [H, W] metres (0 = invalid).
    Raises:
        DatasetError: as :func:`read_image` / :func:`read_depth_m`, or sizes differ (:func:`check_sizes`).
    """
    rgb = read_image(color, mode="RGB")
    depth_m = read_depth_m(depth, scale, invalid)
    check_sizes(rgb, depth_m, color, depth)
    return rgb, depth_m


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


def accept_pose(T: np.ndarray, source: str, skip_what: str, where: str, stacklevel: int = 2) -> np.ndarray | None:
    """The checked pose of a frame, or ``None`` (after a warning) when it is not finite.

    Args:
        T: float64 [4, 4] camera-to-world pose as read.
        source: loader name, for the warning (``"<source>: skipping <skip_what>"``).
        skip_what: the skipped frame and why, for the warning.
        where: file/line named in the error of :func:`check_pose`.
        stacklevel: as for :func:`warnings.warn`, counted from the caller of this function (default 2: the code
            that constructed the loader).
    Returns:
        ``check_pose(T, where)`` for a finite pose; ``None`` for a non-finite one (the caller counts the skip).
    Raises:
        DatasetError: finite but not rigid.
    """
    if not pose_is_finite(T):
        warn_skip(source, skip_what, stacklevel=stacklevel + 2)
        return None
    return check_pose(T, where)


def read_pose_file(path: Path, source: str, index: int, stacklevel: int = 2) -> np.ndarray | None:
    """Read one frame's 4x4 camera-to-world text file (ScanNet / 7-Scenes) through :func:`accept_pose`.

    Args:
        path: pose file (16 numbers, row-major).
        source: loader name, for the warning.
        index: frame index, for the warning (``"frame <index>: non-finite pose in <path>"``).
        stacklevel: as for :func:`accept_pose`.
    Returns:
        float64 [4, 4] checked pose, or ``None`` (after a warning) when it is not finite.
    """
    T = read_matrix(path, (4, 4))
    return accept_pose(T, source, f"frame {index}: non-finite pose in {path}", str(path), stacklevel=stacklevel + 1)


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


def record_frame(
    r: FrameRecord,
    rgb: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    options: SourceOptions,
    *,
    instance_mask: np.ndarray | None = None,
    class_mask: np.ndarray | None = None,
) -> Frame:
    """The validated (and resized, per ``options``) :class:`Frame` of a record.

    Args:
        r: the record (index, timestamp, pose; its colour path names the frame in errors).
        rgb: uint8 [H, W, 3]; depth: float32 [H, W] metres; K: float64 [3, 3] pixels (copied).
        options: loader options (``resize``).
        instance_mask / class_mask: optional int32 [H, W] labels.
    """
    frame = Frame(
        rgb=rgb,
        depth=depth,
        K=K.copy(),
        T_wc=None if r.T_wc is None else r.T_wc.copy(),
        index=r.index,
        timestamp=r.timestamp,
        instance_mask=instance_mask,
        class_mask=class_mask,
    )
    return finish_frame(frame, options, str(r.color))


def resize_image(arr: np.ndarray, size: tuple[int, int], *, bilinear: bool = False) -> np.ndarray:
    """Resize to ``size = (width, height)``: bilinear for uint8 colour, else nearest (labels, returned as int32)."""
    from PIL import Image

    if (arr.shape[1], arr.shape[0]) == tuple(size):
        return arr
    if bilinear:
        return np.array(Image.fromarray(arr).resize(size, Image.BILINEAR))
    return np.array(Image.fromarray(arr.astype(np.int32)).resize(size, Image.NEAREST), dtype=np.int32)
