"""Microsoft 7-Scenes sequences (``seq-XX`` folders).

Layout (one sequence folder)::

    frame-%06d.color.png | frame-%06d.color.jpg   colour, 640x480
    frame-%06d.depth.png                            uint16 millimetres, 0 and 65535 = invalid
    frame-%06d.pose.txt                             4x4 row-major camera-to-world (metres, OpenCV axes)
    camera-intrinsics.txt                           optional 3x3 K (else fx=fy=585, cx=320, cy=240)

Frames are found by globbing the colour files and sorted by their number. Colour and depth come from two
unregistered Kinect cameras. By default the loader registers colour to depth (:class:`ColorRegistration`):
every depth pixel is back-projected with the depth K, shifted by the colour camera's baseline and projected with
the colour camera's own focal length, and the colour is sampled there (bilinear). Using one K for both, as the
dataset's tools do, leaves the colour 10 % too wide and shifted by the parallax, up to about 30 px at the image
border at 640x480 (measured on RedKitchen by depth-edge / colour-edge alignment).
"""

from __future__ import annotations

import dataclasses
import re
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from scipy import ndimage

from opengs_fusion.datasets import base
from opengs_fusion.datasets.base import DatasetError, Frame, FrameRecord, SourceOptions

DEFAULT_INTRINSICS: tuple[float, float, float, float] = (585.0, 585.0, 320.0, 240.0)
"""(fx, fy, cx, cy) of the 7-Scenes Kinect when ``camera-intrinsics.txt`` is absent (dataset documentation)."""



@dataclasses.dataclass(frozen=True)
class ColorRegistration:
    """Colour-camera model relative to the depth camera, for depth intrinsics (fx, fy, cx, cy) of any resolution.

    u_c = r fx (X + baseline_x) / Z + cx,  v_c = r fy Y / Z + cy + dy fy  for the depth-camera point (X, Y, Z),
    with r = ``focal_ratio``.

    Attributes:
        focal_ratio: colour focal length over depth focal length (assumption: 527 / 585, fitted on RedKitchen
            frames 0-290 by maximising the alignment of colour edges with depth edges; Kinect v1 nominal 525 / 585).
        baseline_x: colour-camera centre minus depth-camera centre along the depth camera's x axis, metres
            (assumption: -0.022, fitted as above; the Kinect v1 cameras are about 2.5 cm apart).
        dy: vertical principal-point offset of the colour camera in units of the depth focal length (assumption:
            -1 / 585, i.e. -1 px at 640x480, fitted as above).
    """

    focal_ratio: float = 527.0 / 585.0
    baseline_x: float = -0.022
    dy: float = -1.0 / 585.0


def register_color(rgb: np.ndarray, depth: np.ndarray, K_depth: np.ndarray, reg: ColorRegistration) -> np.ndarray:
    """Resample a colour image onto the depth camera's pixel grid.

    Args:
        rgb: uint8 [H, W, 3] colour image. depth: float32 [H, W] metres (0 = invalid; those pixels use the frame's
            median depth for the parallax). K_depth: [3, 3] depth intrinsics. reg: colour-camera model.
    Returns:
        uint8 [H, W, 3] colour registered to the depth pixels (bilinear; outside the colour image: edge pixels).
    """
    H, W = depth.shape
    valid = depth > 0
    z = np.where(valid, depth, np.median(depth[valid]) if valid.any() else 2.0).astype(np.float64)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    fx, fy, cx, cy = K_depth[0, 0], K_depth[1, 1], K_depth[0, 2], K_depth[1, 2]
    X = (u - cx) / fx * z
    Y = (v - cy) / fy * z
    uc = reg.focal_ratio * fx * (X + reg.baseline_x) / z + cx
    vc = reg.focal_ratio * fy * Y / z + cy + reg.dy * fy
    out = np.empty_like(rgb)
    for c in range(3):
        out[..., c] = np.clip(ndimage.map_coordinates(rgb[..., c].astype(np.float32), [vc, uc], order=1,
                                                      mode="nearest") + 0.5, 0, 255).astype(np.uint8)
    return out


_COLOR_RE = re.compile(r"^frame-(\d{6})\.color\.(png|jpg)$")


class SevenScenesSource:
    """Frames of one 7-Scenes sequence folder.

    Args:
        root: sequence folder (holds ``frame-*.color.*``, ``frame-*.depth.png``, ``frame-*.pose.txt``).
        options: shared loader options; ``None`` = defaults.
        intrinsics: ``(fx, fy, cx, cy)`` in pixels overriding ``camera-intrinsics.txt`` / the default.
        depth_scale: raw depth units per metre (default 1000: millimetres); must be finite and > 0.
        fps: frame rate for ``timestamp = index / fps`` (7-Scenes has no timestamps; 30 Hz Kinect).
        color_registration: colour-camera model used to register colour to depth (see :func:`register_color`);
            None = use the colour image as it is (one K for both). Applied at the native resolution.
    Attributes:
        name: ``"7scenes:<folder name>"``.
        skipped: frames dropped (non-finite pose), each with a warning; known after construction.
        has_poses: the folder's pose files are read (``options.poses``); False: frames carry no pose and the
            ``frame-*.pose.txt`` files may be absent.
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
        color_registration: ColorRegistration | None = ColorRegistration(),  # noqa: B008 - frozen dataclass
    ) -> None:
        self.color_registration = color_registration
        self.root = base.require_dir(Path(root), "7-Scenes sequence")
        self.options = options or SourceOptions()
        self.name = f"7scenes:{self.root.name}"
        self.depth_scale = base.require_depth_scale(depth_scale, str(self.root))
        self.fps = float(fps)
        self.skipped = 0
        self.has_poses = self.options.poses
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
        if intrinsics is None and not k_path.is_file():
            warnings.warn(f"{self.root}: no camera-intrinsics.txt: using the 7-Scenes Kinect's fx=fy=585, cx=320, "
                          "cy=240 at 640x480 (give --intrinsics for another camera)", stacklevel=2)
        ordered = sorted(found)
        selected = base.select_indices(len(ordered), self.options)
        if self.options.poses:
            missing = [ordered[i] for i in selected if not (self.root / f"frame-{ordered[i]:06d}.pose.txt").is_file()]
            if missing:
                first = self.root / f"frame-{missing[0]:06d}.pose.txt"
                raise DatasetError(f"{first}: pose file not found ({len(missing)} of the {len(selected)} frames have "
                                   "none): map with --poses track to estimate the poses")
        self._records: list[FrameRecord] = []
        for i in selected:
            idx = ordered[i]
            stem = self.root / f"frame-{idx:06d}"
            depth = base.require_file(Path(f"{stem}.depth.png"), "depth")
            T = base.read_pose_file(Path(f"{stem}.pose.txt"), self.name, idx) if self.options.poses else None
            if self.options.poses and T is None:
                self.skipped += 1
                continue
            self._records.append(FrameRecord(idx, idx / self.fps, found[idx], depth, T))

    def __len__(self) -> int:
        return len(self._records)

    def __iter__(self) -> Iterator[Frame]:
        for r in self._records:
            rgb, depth = base.read_rgbd(r.color, r.depth, self.depth_scale, invalid=(0, 65535))
            if self.color_registration is not None and rgb.shape[:2] == depth.shape:
                rgb = register_color(rgb, depth, self.K, self.color_registration)
            yield base.record_frame(r, rgb, depth, self.K, self.options)
