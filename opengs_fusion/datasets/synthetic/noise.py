"""Sensor noise models: Kinect-like depth noise and small pose perturbations (deterministic per frame seed)."""

from __future__ import annotations

import math

import numpy as np

from .config import SyntheticConfig


def kinect_sigma(z: np.ndarray) -> np.ndarray:
    """Axial depth noise sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2 metres (Nguyen, Izadi, Lovell 2012)."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


def depth_edges(depth: np.ndarray, instance: np.ndarray | None = None) -> np.ndarray:
    """bool [H, W]: valid pixels on a depth edge, i.e. a 4-neighbour belongs to another instance (where
    ``instance``, int [H, W], is given) or differs by more than 5 cm + 5 % of the depth, or is a hole."""
    z = depth.astype(np.float32)
    thr = 0.05 + 0.05 * z
    jump_v = np.abs(z[1:, :] - z[:-1, :]) > np.minimum(thr[1:, :], thr[:-1, :])
    jump_h = np.abs(z[:, 1:] - z[:, :-1]) > np.minimum(thr[:, 1:], thr[:, :-1])
    if instance is not None:
        jump_v |= instance[1:, :] != instance[:-1, :]
        jump_h |= instance[:, 1:] != instance[:, :-1]
    edge = np.zeros(z.shape, dtype=bool)
    edge[1:, :] |= jump_v
    edge[:-1, :] |= jump_v
    edge[:, 1:] |= jump_h
    edge[:, :-1] |= jump_h
    return edge & (z > 0)


def apply_depth_noise(
    depth: np.ndarray, rng: np.random.Generator, config: SyntheticConfig, instance: np.ndarray | None = None
) -> np.ndarray:
    """Noisy copy of ``depth`` (float32 [H, W] metres, 0 invalid): edge dropout, flying pixels, Gaussian sigma(z),
    1 mm steps.

    Edges are found with :func:`depth_edges` (instance boundaries when ``instance`` is given). An edge pixel that is
    not dropped becomes a flying pixel with probability ``config.flying_pixel_prob``: its depth is a uniform random
    mix of the nearest and the farthest valid depth of its 3x3 neighbourhood (the mixed pixels of structured-light
    and time-of-flight sensors, which float in the free space between two surfaces).

    Values that leave (0, depth_max] after noise become 0.
    """
    from scipy import ndimage

    z = depth.astype(np.float64)
    valid = z > 0
    edge = depth_edges(depth, instance)
    drop = edge & (rng.random(z.shape) < config.edge_drop_prob)
    noisy = z + rng.standard_normal(z.shape) * kinect_sigma(z)
    fly = edge & ~drop & (rng.random(z.shape) < config.flying_pixel_prob)
    mix = rng.random(z.shape)
    if fly.any():
        near = ndimage.minimum_filter(np.where(valid, z, np.inf), size=3)
        far = ndimage.maximum_filter(np.where(valid, z, -np.inf), size=3)
        noisy = np.where(fly, near + mix * (far - near), noisy)
    noisy = np.round(noisy * 1000.0) / 1000.0
    ok = valid & ~drop & (noisy > 0) & (noisy <= config.depth_max)
    return np.where(ok, noisy, 0.0).astype(np.float32)


def perturb_pose(T_wc: np.ndarray, rng: np.random.Generator, config: SyntheticConfig) -> np.ndarray:
    """T_wc with Gaussian translation noise (sigma per axis) and a rotation of N(0, sigma) deg about a random axis.

    The rotation noise is applied in the camera frame (T_wc @ dT), the translation in the world frame.
    """
    axis = rng.standard_normal(3)
    axis /= max(float(np.linalg.norm(axis)), 1e-12)
    ang = math.radians(config.pose_noise_rot_deg) * float(rng.standard_normal())
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    dR = np.eye(3) + math.sin(ang) * Kx + (1 - math.cos(ang)) * (Kx @ Kx)
    out = T_wc.copy()
    out[:3, :3] = T_wc[:3, :3] @ dR
    out[:3, 3] = T_wc[:3, 3] + rng.standard_normal(3) * config.pose_noise_trans_m
    return out
