"""A smooth camera trajectory through the synthetic room (poses T_wc, OpenCV camera axes, world z up).

Shape (s = i / N in [0, 1)): the camera circles an ellipse inset 1.2 m from the walls at ~camera_height +-0.12 m.
For s < 0.55 (one full loop) it looks outwards, 34 deg ahead of the radial direction, at the walls and the
furniture along them with +-20 deg yaw sweeps; over 0.55-0.7 it turns
(against the loop direction, so the turn stays slow) until it looks at the room centre, and the remaining
half loop views the middle of the room across the table. Pitch is 15-29 deg down, with a +-1.7 deg roll wobble.
At 300 frames consecutive poses differ by 4-7 cm and at most ~5 deg.
"""

from __future__ import annotations

import math

import numpy as np

INNER_SHRINK = 0.2  # the second (inward-looking) loop runs on the ellipse scaled by 1 - INNER_SHRINK


def ellipse_axes(lx: float, ly: float) -> tuple[float, float]:
    """Semi-axes (a along x, b along y) in metres of the outer loop: half-way between the centre and the walls."""
    return lx / 4.0, ly / 4.0


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def look_rotation(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Camera-to-world rotations float64 [N, 3, 3] (columns = camera x right, y down, z forward, world frame).

    Args:
        yaw: [N] heading of the optical axis about world z (rad, 0 = +x); pitch: [N] elevation (rad, < 0 looks
        down); roll: [N] rotation about the optical axis (rad).
    """
    f = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], axis=1)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(f, up)
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(f, right)
    cr, sr = np.cos(roll)[:, None], np.sin(roll)[:, None]
    x = cr * right + sr * down
    y = -sr * right + cr * down
    return np.stack([x, y, f], axis=2)


def make_trajectory(
    num_frames: int, room_size: tuple[float, float, float], camera_height: float, seed: int
) -> np.ndarray:
    """Poses of the default trajectory.

    Args:
        num_frames: N >= 1.
        room_size: (lx, ly, h) metres.
        camera_height: mean camera height (m).
        seed: picks the loop's start angle.
    Returns:
        float64 [N, 4, 4] T_wc (camera-to-world, OpenCV axes).
    """
    lx, ly, _ = room_size
    a, b = ellipse_axes(lx, ly)
    phi0 = float(np.random.default_rng([int(seed), 0x7247]).uniform(0, 2 * math.pi))
    s = np.arange(num_frames, dtype=np.float64) / max(num_frames, 1)
    phi = phi0 + 2 * math.pi * s / 0.5  # two loops
    w = _smoothstep((s - 0.42) / 0.25)  # 0: look outwards, 1: look at the centre
    scale = 1.0 - INNER_SHRINK * w
    pos = np.stack(
        [scale * a * np.cos(phi), scale * b * np.sin(phi), camera_height + 0.12 * np.sin(2 * math.pi * 3 * s)], axis=1
    )
    psi = np.unwrap(np.arctan2(pos[:, 1], pos[:, 0]))  # outward direction
    sweep = (1.0 - w) * 0.3 * np.sin(2 * math.pi * 7 * s) + w * 0.45 * np.sin(2 * math.pi * 4 * s + 1.0)
    yaw = psi + 0.6 - (math.pi + 0.6) * w + sweep  # outwards = 34 deg ahead of the radial direction
    pitch = -(0.28 + 0.2 * w) + (0.18 - 0.06 * w) * np.sin(2 * math.pi * 5 * s + 0.5)
    roll = 0.03 * np.sin(2 * math.pi * 2 * s)
    T = np.tile(np.eye(4), (num_frames, 1, 1))
    T[:, :3, :3] = look_rotation(yaw, pitch, roll)
    T[:, :3, 3] = pos
    return T
