"""Live Intel RealSense RGB-D cameras (D400 / L500 series) through ``pyrealsense2``, an optional extra:
``pip install opengs-fusion[realsense]``. The package is imported only when this source is opened.

Colour (rgb8) and depth (z16) streams are started at the same size and rate; every depth frame is aligned to the
colour camera (``rs.align``), so the frames are registered with the colour stream's intrinsics (from its stream
profile, for the distortion-free model librealsense reports) and the device's depth scale. Frames carry no pose:
the mapper tracks (``has_poses`` False). The stream does not end by itself: ``SourceOptions.max_frames`` bounds it,
else Ctrl-C stops ``map`` (which saves what was mapped).
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from typing import Any

import numpy as np

from opengs_fusion.datasets import base
from opengs_fusion.datasets.base import DatasetError, Frame, SourceOptions

INSTALL_HINT = "pip install 'opengs-fusion[realsense]'"


def import_realsense() -> Any:
    """The ``pyrealsense2`` module, or a one-line :class:`DatasetError` saying how to install it."""
    try:
        import pyrealsense2 as rs  # type: ignore[import-not-found]
    except ImportError:
        raise DatasetError(f"realsense: the pyrealsense2 package is not installed ({INSTALL_HINT})") from None
    return rs


def find_device(rs: Any, device: str) -> str:
    """The serial number of the camera to open: ``device`` ("any" = the first connected) checked against the
    connected cameras; a one-line :class:`DatasetError` when none (or not that one) is connected."""
    try:
        serials = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
    except RuntimeError as e:
        raise DatasetError(f"realsense: cannot list cameras ({base_text(e)})") from None
    if not serials:
        raise DatasetError("realsense: no RealSense camera connected")
    if device in ("", "any"):
        return str(serials[0])
    if device not in serials:
        raise DatasetError(f"realsense: no camera with serial {device} (connected: {', '.join(serials)})")
    return device


def base_text(e: BaseException) -> str:
    lines = str(e).strip().splitlines()
    return lines[0] if lines else type(e).__name__


class RealSenseSource:
    """Aligned RGB-D frames from a connected RealSense camera (see the module docstring).

    Args:
        device: camera serial number, or "any" (the first one connected); the ``--data`` argument of ``map``.
        options: shared loader options: ``start`` frames are dropped (auto-exposure settling), ``stride``,
            ``max_frames`` (None: until stopped), ``resize``.
        width, height, fps: stream mode (default 640x480 at 30 Hz: every D400 camera has it for colour and depth).
        timeout_s: seconds to wait for a frame before failing (assumption: 5 s, several times the USB start-up).
    Attributes:
        name: ``"realsense:<serial>"``; K: float64 [3, 3] colour intrinsics; depth_scale: metres per z16 unit.
        has_poses: False. skipped: 0.
    """

    has_poses = False

    def __init__(self, device: str = "any", options: SourceOptions | None = None, *, width: int = 640,
                 height: int = 480, fps: int = 30, timeout_s: float = 5.0) -> None:
        self.rs = import_realsense()
        self.options = options or SourceOptions()
        self.serial = find_device(self.rs, str(device))
        self.name = f"realsense:{self.serial}"
        self.skipped = 0
        self.mode = (int(width), int(height), int(fps))
        self.timeout_ms = int(timeout_s * 1000)

    def __len__(self) -> int:
        """``options.max_frames``, else ``sys.maxsize`` (a live stream has no known length)."""
        return self.options.max_frames if self.options.max_frames is not None else sys.maxsize

    def _start(self) -> tuple[Any, Any]:
        """Start the pipeline; returns (pipeline, align) and sets K and depth_scale."""
        rs = self.rs
        w, h, fps = self.mode
        cfg = rs.config()
        cfg.enable_device(self.serial)
        cfg.enable_stream(rs.stream.depth, w, h, rs.format.z16, fps)
        cfg.enable_stream(rs.stream.color, w, h, rs.format.rgb8, fps)
        pipe = rs.pipeline()
        try:
            profile = pipe.start(cfg)
        except RuntimeError as e:
            raise DatasetError(f"{self.name}: cannot start {w}x{h} at {fps} Hz ({base_text(e)})") from None
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self.K = base.intrinsics_matrix(intr.fx, intr.fy, intr.ppx, intr.ppy)
        self.depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        return pipe, rs.align(rs.stream.color)

    def __iter__(self) -> Iterator[Frame]:
        pipe, align = self._start()
        count, n = 0, 0
        try:
            while self.options.max_frames is None or count < self.options.max_frames:
                try:
                    frames = align.process(pipe.wait_for_frames(self.timeout_ms))
                except RuntimeError as e:
                    raise DatasetError(f"{self.name}: no frame within {self.timeout_ms} ms ({base_text(e)})") from None
                index, n = n, n + 1
                if index < self.options.start or (index - self.options.start) % self.options.stride:
                    continue
                frame = self._frame(frames, index)
                if frame is not None:
                    count += 1
                    yield base.finish_frame(frame, self.options, f"{self.name} frame {index}")
        finally:
            pipe.stop()

    def _frame(self, frames: Any, index: int) -> Frame | None:
        """The aligned frame, or None when the set lacks a colour or depth frame (a counted, warned skip)."""
        depth, color = frames.get_depth_frame(), frames.get_color_frame()
        if not depth or not color:
            self.skipped += 1
            base.warn_skip(self.name, f"frame {index}: incomplete frame set", stacklevel=4)
            return None
        d = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(self.depth_scale)
        rgb = np.ascontiguousarray(np.asanyarray(color.get_data())[:, :, :3], dtype=np.uint8)
        return Frame(rgb=rgb, depth=d, K=self.K.copy(), T_wc=None, index=index,
                     timestamp=float(color.get_timestamp()) / 1000.0)


__all__ = ["RealSenseSource", "import_realsense", "find_device", "INSTALL_HINT"]
