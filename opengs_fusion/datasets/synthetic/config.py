"""Configuration of the procedural synthetic room (one dataclass, documented defaults)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np


@dataclasses.dataclass
class SyntheticConfig:
    """Everything that defines one synthetic sequence; two equal configs give bit-identical frames.

    Attributes:
        seed: seed of the room layout, materials, trajectory phase and noise (any int >= 0).
        num_frames: number of frames in the trajectory (the trajectory is re-parameterised to this count, so fewer
            frames mean larger steps between frames).
        width, height: image size in pixels (default 320x240).
        hfov_deg: horizontal field of view in degrees (assumption: 70 deg, like a Kinect v2 (70) or a RealSense
            D435 colour camera (69)); fy = fx (square pixels), principal point at the image centre.
        depth_noise: add Kinect-like depth noise: Gaussian with sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2 m
            (Nguyen et al. 2012 axial model), pixels on depth edges dropped with probability
            ``edge_drop_prob``, flying pixels on the remaining edge pixels with probability ``flying_pixel_prob``,
            1 mm quantisation. Off by default (exact float32 z-depth).
        pose_noise: perturb the returned T_wc with Gaussian noise (``pose_noise_trans_m`` per axis,
            ``pose_noise_rot_deg`` about a random axis); rendering always uses the true pose.
        depth_max: depth beyond this (metres) is reported as 0 (invalid); masks and colour still show the hit.
        room_x_range, room_y_range: ranges (metres) the room's floor extent along world x and y is drawn from
            (assumption: 5-7 m by 4.5-6 m, a living room / studio).
        room_height_range: range of the ceiling height in metres.
        camera_height: mean camera height above the floor, metres (varies +-0.12 m along the trajectory).
        fps: frame rate used for timestamps (index / fps), assumption: 30 Hz like Kinect-class sensors.
        pose_noise_trans_m: per-axis sigma of the translation noise (5 mm).
        pose_noise_rot_deg: sigma of the rotation noise angle (0.3 deg).
        edge_drop_prob: probability that a pixel on a depth edge is dropped when ``depth_noise`` is on.
        flying_pixel_prob: probability that an edge pixel that is not dropped reports a depth mixed between the
            surfaces on either side (assumption: 0.5; Kinect-class sensors show such mixed pixels along most
            silhouettes). These are the outliers that TSDF gating of new Gaussians exists to reject.
    """

    seed: int = 0
    num_frames: int = 300
    width: int = 320
    height: int = 240
    hfov_deg: float = 70.0
    depth_noise: bool = False
    pose_noise: bool = False
    depth_max: float = 8.0
    room_x_range: tuple[float, float] = (5.0, 7.0)
    room_y_range: tuple[float, float] = (4.5, 6.0)
    room_height_range: tuple[float, float] = (2.6, 3.0)
    camera_height: float = 1.4
    fps: float = 30.0
    pose_noise_trans_m: float = 0.005
    pose_noise_rot_deg: float = 0.3
    edge_drop_prob: float = 0.5
    flying_pixel_prob: float = 0.5

    def __post_init__(self) -> None:
        self.room_x_range = tuple(float(v) for v in self.room_x_range)  # type: ignore[assignment]
        self.room_y_range = tuple(float(v) for v in self.room_y_range)  # type: ignore[assignment]
        self.room_height_range = tuple(float(v) for v in self.room_height_range)  # type: ignore[assignment]
        if int(self.seed) != self.seed or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed}")
        if self.num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {self.num_frames}")
        if self.width < 8 or self.height < 8:
            raise ValueError(f"image size must be at least 8x8 pixels, got {self.width}x{self.height}")
        if not (20.0 <= self.hfov_deg <= 120.0):
            raise ValueError(f"hfov_deg must be within 20-120 degrees, got {self.hfov_deg}")
        if not (self.depth_max > 0 and math.isfinite(self.depth_max)):
            raise ValueError(f"depth_max must be a positive number of metres, got {self.depth_max}")
        for name, lo_min in (("room_x_range", 4.5), ("room_y_range", 4.0), ("room_height_range", 2.3)):
            lo, hi = getattr(self, name)
            if len(getattr(self, name)) != 2 or lo > hi or lo < lo_min or hi > 20.0:
                raise ValueError(f"{name} must be (min, max) with {lo_min} <= min <= max <= 20 m, got ({lo}, {hi})")
        if not (0.8 <= self.camera_height <= self.room_height_range[0] - 0.5):
            raise ValueError(
                f"camera_height must be within 0.8 m and 0.5 m below the lowest ceiling, got {self.camera_height}"
            )
        if self.fps <= 0:
            raise ValueError(f"fps must be > 0, got {self.fps}")
        if self.pose_noise_trans_m < 0 or self.pose_noise_rot_deg < 0:
            raise ValueError("pose noise sigmas must be >= 0")
        if not (0.0 <= self.edge_drop_prob <= 1.0):
            raise ValueError(f"edge_drop_prob must be within [0, 1], got {self.edge_drop_prob}")
        if not (0.0 <= self.flying_pixel_prob <= 1.0):
            raise ValueError(f"flying_pixel_prob must be within [0, 1], got {self.flying_pixel_prob}")

    @property
    def fx(self) -> float:
        """Focal length in pixels (fx = fy) from ``hfov_deg`` and ``width``."""
        return self.width / (2.0 * math.tan(math.radians(self.hfov_deg) / 2.0))

    def intrinsics(self) -> np.ndarray:
        """float64 [3, 3] K: fx = fy, cx = width / 2, cy = height / 2 (pixel centres at +0.5)."""
        f = self.fx
        return np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]], dtype=np.float64)
