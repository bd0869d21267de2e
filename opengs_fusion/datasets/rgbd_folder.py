"""Unposed RGB-D folders: a user's own recording (colour + depth + intrinsics, no poses).

Layout (one folder)::

    rgb/<name>.png|jpg       colour images (any names; sorted by name, natural order of numbers)
    depth/<name>.png         16-bit depth images with the same stems, depth / depth_scale = metres, 0 = invalid
    intrinsics.txt           "fx fy cx cy" (one line) or a 3x3 K (pixels, for the native image size)
    timestamps.txt           optional: one time in seconds per line, in frame order (else: stems that are
                             decimal numbers, e.g. 1305031102.175304, are taken as times, else index / fps)

``color/`` is accepted for ``rgb/``. Frames carry no pose (``Frame.T_wc`` is None): the mapper estimates it with
the tracking stage (``--poses track``). Colour and depth must be registered (the same camera) and of the same
size; most RGB-D SDKs (RealSense ``align``, Azure Kinect ``transformed_depth``, ARKit) export them that way.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from opengs_fusion.datasets import base
from opengs_fusion.datasets.base import DatasetError, Frame, SourceOptions

DEPTH_SCALE: float = 1000.0
"""Default raw depth units per metre (millimetres: RealSense, Azure Kinect, most exporters)."""

_IMAGE_EXT = (".png", ".jpg", ".jpeg")
_NUM_RE = re.compile(r"(\d+)")


def natural_key(name: str) -> tuple:
    """Sort key that orders embedded numbers numerically ("frame2" before "frame10")."""
    return tuple(int(p) if p.isdigit() else p for p in _NUM_RE.split(name))


def read_intrinsics_txt(path: Path) -> np.ndarray:
    """float64 [3, 3] K from ``fx fy cx cy`` (4 numbers) or a 3x3 matrix (9 numbers) in a text file.

    Raises:
        DatasetError: missing file, another count of numbers, or K not finite with positive focal lengths.
    """
    text = base.require_file(path, "intrinsics").read_text()
    try:
        vals = np.array(text.replace(",", " ").split(), dtype=np.float64)
    except ValueError as e:
        raise DatasetError(f"{path}: not a list of numbers ({e})") from e
    if vals.size == 4:
        try:
            return base.intrinsics_matrix(*vals)
        except DatasetError as e:
            raise DatasetError(f"{path}: {e}") from e
    if vals.size == 9:
        return base.read_intrinsics(path, (3, 3))
    raise DatasetError(f"{path}: expected 'fx fy cx cy' (4 numbers) or a 3x3 matrix (9 numbers), found {vals.size}")


def _timestamps(root: Path, stems: list[str], fps: float) -> np.ndarray:
    """float64 [N] seconds per frame: timestamps.txt, else decimal-number stems (frame numbers such as "0001" are
    not times), else index / fps."""
    path = root / "timestamps.txt"
    if path.is_file():
        try:
            ts = np.array([float(x) for x in path.read_text().split()], dtype=np.float64)
        except ValueError as e:
            raise DatasetError(f"{path}: not a list of numbers ({e})") from e
        if ts.size != len(stems):
            raise DatasetError(f"{path}: {ts.size} timestamps for {len(stems)} frames")
        return ts
    if all("." in s for s in stems):
        try:
            ts = np.array([float(s) for s in stems], dtype=np.float64)
            if np.all(np.diff(ts) > 0):
                return ts
        except ValueError:
            pass
    return np.arange(len(stems), dtype=np.float64) / fps


class RGBDFolderSource:
    """Frames of an unposed RGB-D folder (see the module docstring).

    Args:
        root: the folder.
        options: shared loader options; ``None`` = defaults.
        intrinsics: ``(fx, fy, cx, cy)`` in pixels overriding ``intrinsics.txt``.
        depth_scale: raw depth units per metre (default 1000: millimetres).
        fps: frame rate for timestamps when the folder gives none (assumption: 30 Hz, the common RGB-D rate).
    Attributes:
        name: ``"folder:<folder name>"``.
        skipped: always 0 (a frame without depth is an error naming it).
        K: float64 [3, 3] native-resolution intrinsics.
        has_poses: False (the frames carry no pose).
    """

    has_poses = False

    def __init__(
        self,
        root: Path | str,
        options: SourceOptions | None = None,
        *,
        intrinsics: tuple[float, float, float, float] | None = None,
        depth_scale: float = DEPTH_SCALE,
        fps: float = 30.0,
    ) -> None:
        self.root = base.require_dir(Path(root), "RGB-D recording")
        self.options = options or SourceOptions()
        self.name = f"folder:{self.root.name}"
        self.depth_scale = base.require_depth_scale(depth_scale, str(self.root))
        self.skipped = 0
        color_dir = self.root / "rgb" if (self.root / "rgb").is_dir() else self.root / "color"
        base.require_dir(color_dir, "colour (rgb/ or color/)")
        depth_dir = base.require_dir(self.root / "depth", "depth")
        if intrinsics is not None:
            self.K = base.intrinsics_matrix(*intrinsics)
        else:
            self.K = read_intrinsics_txt(self.root / "intrinsics.txt")
        colors = sorted((p for p in color_dir.iterdir() if p.suffix.lower() in _IMAGE_EXT),
                        key=lambda p: natural_key(p.stem))
        if not colors:
            raise DatasetError(f"{color_dir}: no colour images (.png/.jpg) found")
        stems = [p.stem for p in colors]
        if len(set(stems)) != len(stems):
            raise DatasetError(f"{color_dir}: two colour images share a name stem")
        times = _timestamps(self.root, stems, float(fps))
        self._records: list[tuple[int, float, Path, Path]] = []
        for i in base.select_indices(len(colors), self.options):
            depth = base.require_file(depth_dir / f"{stems[i]}.png", "depth")
            self._records.append((i, float(times[i]), colors[i], depth))

    def __len__(self) -> int:
        return len(self._records)

    def __iter__(self) -> Iterator[Frame]:
        for index, timestamp, color, depth in self._records:
            rgb, depth_m = base.read_rgbd(color, depth, self.depth_scale)
            frame = Frame(rgb=rgb, depth=depth_m, K=self.K.copy(), T_wc=None, index=index,  # type: ignore[arg-type]
                          timestamp=timestamp)
            yield base.finish_frame(frame, self.options, str(color))
