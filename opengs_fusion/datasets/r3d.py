"""Record3D ``.r3d`` recordings (iPhone / iPad LiDAR or TrueDepth, exported from the Record3D app).

An ``.r3d`` file is a zip archive (layout assumed here; docs/formats.md has the details)::

    metadata          JSON: "w", "h" colour size (px); "dw", "dh" depth size (absent in old exports: derived
                      from the blob size and the colour aspect); "K" 9 numbers, the colour camera's 3x3 K in
                      column-major order (fx, 0, 0, 0, fy, 0, cx, cy, 1) for the w x h image; "fps";
                      "poses" one [qx, qy, qz, qw, px, py, pz] per frame; optional "frameTimestamps" (s)
    rgbd/N.jpg        colour of frame N (w x h JPEG)
    rgbd/N.depth      LZFSE-compressed little-endian float32 [dh, dw] depth in metres (0 / NaN = none)
    rgbd/N.conf       optional LZFSE-compressed uint8 [dh, dw] ARKit confidence (0 low, 1 medium, 2 high)

Poses are camera-to-world in ARKit's frames: camera x right, y up, z backwards (the camera looks along -z); world
gravity-aligned with y up. The loader returns ``T_wc = W @ T_arkit @ F`` with ``F = diag(1, -1, -1)`` (ARKit camera
-> OpenCV camera: x right, y down, z forward) and ``W`` the +90 degree rotation about x that takes ARKit's y-up world
to the project's z-up world (x stays, y -> z, z -> -y), so gravity boxes and the viewer's up axis hold.

Depth is smaller than colour (256x192 against 1920x1440 on LiDAR iPhones). By default colour is resized to the
depth size (``match="depth"``; bilinear, antialiased) and K scaled to it; ``match="color"`` instead resizes depth to
the colour size (nearest, no invented depth values).
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from opengs_fusion.datasets import base
from opengs_fusion.datasets.base import DatasetError, Frame, SourceOptions
from opengs_fusion.datasets.tum import quat_to_pose

ARKIT_TO_OPENCV: np.ndarray = np.diag([1.0, -1.0, -1.0, 1.0])
"""Right-multiplied onto an ARKit camera-to-world: flips the camera's y and z axes (y up -> down, z back -> fwd)."""
Y_UP_TO_Z_UP: np.ndarray = np.array([[1.0, 0, 0, 0], [0, 0, -1.0, 0], [0, 1.0, 0, 0], [0, 0, 0, 1.0]])
"""Left-multiplied: ARKit's y-up world -> the project's z-up world (+90 degrees about x)."""
MIN_CONFIDENCE: int = 1
"""Default lowest ARKit depth confidence kept (assumption: 1 = medium; "low" pixels are mostly flying pixels at
depth edges and far surfaces; 0 keeps every pixel)."""


def arkit_to_opencv_pose(q_xyzw: np.ndarray, t: np.ndarray) -> np.ndarray:
    """float64 [4, 4] project camera-to-world (OpenCV camera axes, z-up world) from a Record3D pose.

    Args:
        q_xyzw: [4] rotation quaternion (x, y, z, w) of the ARKit camera in the ARKit world.
        t: [3] camera position in the ARKit world, metres.
    Returns:
        ``Y_UP_TO_Z_UP @ T_arkit @ ARKIT_TO_OPENCV`` (non-finite when the quaternion is zero or not finite).
    """
    return Y_UP_TO_Z_UP @ quat_to_pose(np.asarray(t, np.float64), np.asarray(q_xyzw, np.float64)) @ ARKIT_TO_OPENCV


def read_metadata(zf: zipfile.ZipFile, path: Path) -> dict:
    """The parsed ``metadata`` JSON of an open ``.r3d`` zip, with its required keys checked."""
    try:
        raw = zf.read("metadata")
    except KeyError:
        raise DatasetError(f"{path}: no 'metadata' entry in the archive (not a Record3D .r3d export?)") from None
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise DatasetError(f"{path}: cannot read the 'metadata' entry ({e})") from None
    try:
        meta = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: 'metadata' is not JSON ({e})") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{path}: 'metadata' is not a JSON object")
    missing = [k for k in ("w", "h", "K") if k not in meta]
    if missing:
        raise DatasetError(f"{path}: 'metadata' lacks {', '.join(missing)}")
    return meta


def _intrinsics(meta: dict, path: Path) -> np.ndarray:
    """float64 [3, 3] K of the w x h colour image (the metadata's column-major 9 numbers)."""
    try:
        K = np.asarray(meta["K"], dtype=np.float64).reshape(3, 3).T.copy()
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{path}: metadata 'K' must be 9 numbers ({e})") from None
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DatasetError(f"{path}: metadata 'K' must be finite with positive focal lengths")
    return K


def _poses(meta: dict, path: Path) -> np.ndarray | None:
    """float64 [N, 7] poses (qx, qy, qz, qw, px, py, pz), or None when the metadata has none."""
    poses = meta.get("poses")
    if not poses:
        return None
    try:
        arr = np.asarray(poses, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{path}: metadata 'poses' must be lists of 7 numbers ({e})") from None
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise DatasetError(f"{path}: metadata 'poses' must be lists of 7 numbers (qx qy qz qw px py pz), "
                           f"got shape {arr.shape}")
    return arr


def _frame_numbers(zf: zipfile.ZipFile) -> list[int]:
    """Sorted N of every ``rgbd/N.depth`` member."""
    out = []
    for name in zf.namelist():
        stem, _, ext = name.rpartition(".")
        if ext == "depth" and stem.startswith("rgbd/") and stem[5:].isdigit():
            out.append(int(stem[5:]))
    return sorted(out)


class R3DSource:
    """Frames of a Record3D ``.r3d`` file (see the module docstring).

    Args:
        path: the ``.r3d`` file.
        options: shared loader options (``resize`` applies after ``match``); ``None`` = defaults.
        match: "depth" (colour resized to the depth size, default: keeps the measured depth as it is) or "color"
            (depth resized to the colour size, nearest).
        min_confidence: lowest ARKit confidence (0-2) kept where ``rgbd/N.conf`` exists (default
            :data:`MIN_CONFIDENCE`).
    Attributes:
        name: ``"r3d:<file name>"``.
        K: float64 [3, 3] intrinsics of the frames (at the matched size, before ``options.resize``).
        size: ``(width, height)`` of the frames before ``options.resize``.
        has_poses: ``options.poses`` and the metadata has poses.
        skipped: frames dropped with a warning (corrupt depth blob or JPEG, non-finite pose).
    """

    def __init__(self, path: Path | str, options: SourceOptions | None = None, *, match: str = "depth",
                 min_confidence: int = MIN_CONFIDENCE) -> None:
        self.path = base.require_file(Path(path), "Record3D .r3d")
        self.options = options or SourceOptions()
        self.name = f"r3d:{self.path.name}"
        self.skipped = 0
        if match not in ("depth", "color"):
            raise DatasetError(f"{self.path}: match must be 'depth' or 'color', got {match!r}")
        self.match, self.min_confidence = match, int(min_confidence)
        try:
            with zipfile.ZipFile(self.path) as zf:
                meta = read_metadata(zf, self.path)
                numbers = _frame_numbers(zf)
        except zipfile.BadZipFile as e:
            raise DatasetError(f"{self.path}: not a Record3D .r3d file, or truncated ({e})") from None
        if not numbers:
            raise DatasetError(f"{self.path}: no rgbd/N.depth frames in the archive")
        self.color_size = (int(meta["w"]), int(meta["h"]))
        self.depth_size = (int(meta["dw"]), int(meta["dh"])) if "dw" in meta and "dh" in meta else None
        self._K_color = _intrinsics(meta, self.path)
        self.size, self.K = self._target()
        poses = _poses(meta, self.path) if self.options.poses else None
        self.has_poses = poses is not None
        fps = float(meta.get("fps") or 30.0)
        stamps = meta.get("frameTimestamps")
        self._records: list[tuple[int, float, np.ndarray | None]] = []
        for k in base.select_indices(len(numbers), self.options):
            n = numbers[k]
            t = float(stamps[n]) if isinstance(stamps, list) and n < len(stamps) else n / fps
            T = self._pose(poses, n) if poses is not None else None
            if poses is None or T is not None:
                self._records.append((n, t, T))

    def _pose(self, poses: np.ndarray, n: int) -> np.ndarray | None:
        """The converted pose of frame ``n``, or None (after a counted warning) when missing or not finite."""
        if n >= len(poses):
            self._skip(f"frame {n}: metadata has only {len(poses)} poses")
            return None
        T = base.accept_pose(arkit_to_opencv_pose(poses[n, :4], poses[n, 4:]), self.name,
                             f"frame {n}: non-finite pose in {self.path} metadata", f"{self.path}: pose {n}",
                             stacklevel=3)
        if T is None:
            self.skipped += 1
        return T

    def _skip(self, what: str) -> None:
        self.skipped += 1
        base.warn_skip(self.name, what, stacklevel=4)

    def __len__(self) -> int:
        return len(self._records)

    def __iter__(self) -> Iterator[Frame]:
        with zipfile.ZipFile(self.path) as zf:
            for n, t, T in self._records:
                frame = self._read(zf, n, t, T)
                if frame is not None:
                    yield base.finish_frame(frame, self.options, f"{self.path} rgbd/{n}")

    def _read(self, zf: zipfile.ZipFile, n: int, t: float, T: np.ndarray | None) -> Frame | None:
        """Frame ``n`` at the matched size, or None (a counted skip with a warning) when a member is corrupt."""
        try:
            depth = self._depth(zf, n)
            rgb = base.decode_image_bytes(self._member(zf, f"rgbd/{n}.jpg"), f"{self.path} rgbd/{n}.jpg",
                                          mode="RGB")
        except DatasetError as e:
            self._skip(f"frame {n}: {e}")
            return None
        self._check_aspect(rgb, depth)
        size, K = self._target()
        rgb = base.resize_image(rgb, size, bilinear=True)
        if (depth.shape[1], depth.shape[0]) != size:
            from PIL import Image

            depth = np.array(Image.fromarray(depth).resize(size, Image.NEAREST), dtype=np.float32)
        self.size, self.K = size, K
        return Frame(rgb=rgb, depth=depth, K=K.copy(), T_wc=None if T is None else T.copy(), index=n, timestamp=t)

    def _target(self) -> tuple[tuple[int, int], np.ndarray]:
        """``(width, height)`` of the frames (depth or colour size, per ``match``) and K scaled to it (the colour
        size until an old export's depth size is known from its first blob)."""
        size = self.depth_size if self.match == "depth" and self.depth_size is not None else self.color_size
        K = self._K_color.copy()
        K[0, :] *= size[0] / self.color_size[0]
        K[1, :] *= size[1] / self.color_size[1]
        return size, K

    def _check_aspect(self, rgb: np.ndarray, depth: np.ndarray) -> None:
        """Colour and depth must show the same field of view: equal aspect ratios within 2 %."""
        if (rgb.shape[1], rgb.shape[0]) != self.color_size:
            raise DatasetError(f"{self.path}: colour JPEG is {rgb.shape[1]}x{rgb.shape[0]} but metadata says "
                               f"{self.color_size[0]}x{self.color_size[1]}")
        a_rgb, a_depth = rgb.shape[1] / rgb.shape[0], depth.shape[1] / depth.shape[0]
        if abs(a_rgb / a_depth - 1.0) > 0.02:
            raise DatasetError(f"{self.path}: colour {rgb.shape[1]}x{rgb.shape[0]} and depth "
                               f"{depth.shape[1]}x{depth.shape[0]} have different aspect ratios")

    def _member(self, zf: zipfile.ZipFile, name: str) -> bytes:
        try:
            return zf.read(name)
        except KeyError:
            raise DatasetError(f"{self.path}: member {name} missing") from None
        except (zipfile.BadZipFile, OSError, EOFError) as e:  # CRC error, truncated member
            raise DatasetError(f"{self.path}: member {name} unreadable ({e})") from None

    def _lzfse(self, zf: zipfile.ZipFile, name: str, dtype: type, shape: tuple[int, int] | None) -> np.ndarray:
        """An LZFSE-compressed array member, checked against ``shape`` ([H, W]) when known."""
        import lzfse

        try:
            raw = lzfse.decompress(self._member(zf, name))
        except lzfse.error as e:
            raise DatasetError(f"{self.path}: {name} is not a valid LZFSE blob ({e})") from None
        arr = np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder("<"))
        if shape is None:
            shape = self._infer_shape(arr.size, name)
        if arr.size != shape[0] * shape[1]:
            raise DatasetError(f"{self.path}: {name} holds {arr.size} values, not {shape[1]}x{shape[0]}")
        return arr.reshape(shape)

    def _infer_shape(self, count: int, name: str) -> tuple[int, int]:
        """[H, W] of a depth blob of ``count`` values with the colour's aspect (old exports lack dw/dh)."""
        w, h = self.color_size
        dh = int(round(np.sqrt(count * h / w)))
        dw = count // max(dh, 1)
        if dh * dw != count:
            raise DatasetError(f"{self.path}: {name} holds {count} values, no {w}:{h} size (metadata lacks dw, dh)")
        self.depth_size = (dw, dh)
        return dh, dw

    def _depth(self, zf: zipfile.ZipFile, n: int) -> np.ndarray:
        """float32 [dh, dw] metres of frame ``n`` (0 = invalid; low-confidence pixels cleared)."""
        shape = None if self.depth_size is None else (self.depth_size[1], self.depth_size[0])
        depth = self._lzfse(zf, f"rgbd/{n}.depth", np.float32, shape).astype(np.float32)
        depth[~np.isfinite(depth) | (depth < 0)] = 0.0
        conf_name = f"rgbd/{n}.conf"
        if self.min_confidence > 0 and conf_name in zf.NameToInfo:
            conf = self._lzfse(zf, conf_name, np.uint8, depth.shape)
            depth[conf < self.min_confidence] = 0.0
        return depth


__all__ = ["R3DSource", "arkit_to_opencv_pose", "read_metadata", "ARKIT_TO_OPENCV", "Y_UP_TO_Z_UP",
           "MIN_CONFIDENCE"]
