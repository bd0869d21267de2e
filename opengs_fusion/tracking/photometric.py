"""Photometric pose refinement against the Gaussians (SplaTAM / MonoGS style), after the geometric registration.

A small camera update is optimised through the rendered colour + depth loss: the Gaussians are moved into the
camera frame of the current estimate once (no gradient), then each iteration applies the update (rotation vector
and translation, world-to-camera side) to their means and rotations, renders with the identity camera, and steps
Adam on the update. The rasteriser's gradients with respect to means and rotations give the chain to the pose, so
every backend (the CPU kernel included) works. Only pixels the map covers (rendered alpha above ``min_alpha``) with
a valid depth count, as in SplaTAM's silhouette mask.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from opengs_fusion.render.api import Camera, RasterSettings
from opengs_fusion.render.pose_delta import apply_delta, quat_mul, quat_of_rotvec, rotmat_of_quat, to_camera


@dataclasses.dataclass
class PhotometricConfig:
    """Photometric refinement settings.

    Attributes:
        iterations: Adam steps per frame; 0 switches the refinement off (assumption: 0 by default: it did not lower
            ATE on either benchmark sequence, docs/decisions.md "Tracking").
        lr_rotation: Adam step of the rotation vector, radians (assumption: 3e-3, about 0.17 degrees; on the
            synthetic room 30 steps took a 1.4 cm / 0.45 degree error to 0.2 cm / 0.15 degrees, 1e-3 to 0.55 cm).
        lr_translation: Adam step of the translation, metres (assumption: 3e-3).
        scale: render at 1 / scale of the frame resolution (assumption: 2, the tracker's resolution).
        w_color: weight of the L1 colour term (assumption: 0.5, SplaTAM's tracking weight).
        w_depth: weight of the L1 depth term, per metre (assumption: 1.0, SplaTAM).
        min_alpha: a pixel counts when the rendered opacity reaches this (assumption: 0.99, SplaTAM's silhouette
            threshold).
        min_pixels: fewer usable pixels than this fraction of the image keeps the geometric pose (assumption: 0.2).
        depth_mode: rendered depth (``RasterSettings.depth_mode``; assumption: "planar", the mapper's default:
            the map's depth was trained in that mode, and "center" depth is biased on it by a few millimetres, which
            pulled the pose 2.8 cm off the truth on the synthetic room).
        backend: rasteriser backend ("auto": the CPU kernel on CPU).
    """

    iterations: int = 0
    lr_rotation: float = 3e-3
    lr_translation: float = 3e-3
    scale: int = 2
    w_color: float = 0.5
    w_depth: float = 1.0
    min_alpha: float = 0.99
    min_pixels: float = 0.2
    depth_mode: str = "planar"
    backend: str = "auto"


def refine_pose(gaussians: dict[str, torch.Tensor], rgb: np.ndarray, depth: np.ndarray, K: np.ndarray,
                T_wc: np.ndarray, config: PhotometricConfig) -> tuple[np.ndarray, float, float]:
    """Refine a camera pose by the rendered colour + depth loss against one frame.

    Args:
        gaussians: the map's activated Gaussians (``GaussianStore.activated()``, detached): means [N, 3] world
            metres, quats [N, 4] (w, x, y, z), scales [N, 3] metres, opacities [N], colors [N, 3].
        rgb: uint8 [H, W, 3] frame colour. depth: float32 [H, W] metres (0 = invalid). K: float64 [3, 3] pixels
            (pixel centres at +0.5, ``Frame.K``).
        T_wc: float64 [4, 4] camera-to-world estimate (from the geometric registration).
        config: settings (``iterations`` > 0).
    Returns:
        (T_wc float64 [4, 4] refined camera-to-world, first loss, last loss); the input pose and NaN losses when too
        few pixels are covered by the map.
    """
    from opengs_fusion.render.rasterize import render

    s = max(1, int(config.scale))
    H, W = depth.shape[0] // s, depth.shape[1] // s
    Ks = np.asarray(K, np.float64).copy()
    Ks[:2] /= s
    gt_c = torch.from_numpy(np.ascontiguousarray(rgb[s // 2::s, s // 2::s][:H, :W], np.float32) / 255.0)
    gt_d = torch.from_numpy(np.ascontiguousarray(depth[s // 2::s, s // 2::s][:H, :W], np.float32))
    T_cw0 = np.linalg.inv(np.asarray(T_wc, np.float64))
    with torch.no_grad():
        means0, quats0 = to_camera(gaussians["means"], gaussians["quats"], T_cw0)  # camera frame of the estimate
        keep = means0[:, 2] > 0.05  # in front of the camera: the rest never renders
        means0, quats0 = means0[keep], quats0[keep]
        scales, opac, colors = (gaussians[k][keep] for k in ("scales", "opacities", "colors"))
    cam = Camera(torch.from_numpy(Ks.astype(np.float32)), torch.eye(4), W, H)
    settings = RasterSettings(depth_mode=config.depth_mode)
    phi = torch.zeros(3, requires_grad=True)
    rho = torch.zeros(3, requires_grad=True)
    opt = torch.optim.Adam([{"params": [phi], "lr": config.lr_rotation},
                            {"params": [rho], "lr": config.lr_translation}])
    valid = gt_d > 0
    first = last = float("nan")
    for it in range(int(config.iterations)):
        q = quat_of_rotvec(phi)
        means = means0 @ rotmat_of_quat(q).T + rho
        out = render(means, quat_mul(q, quats0), scales, opac, colors, cam, settings, backend=config.backend)
        mask = valid & (out.alpha.detach() > config.min_alpha)
        if float(mask.float().mean()) < config.min_pixels:
            return np.asarray(T_wc, np.float64).copy(), float("nan"), float("nan")
        d = out.depth / out.alpha.clamp_min(1e-6)  # the rasteriser's depth is alpha-weighted (paper eq. 2)
        loss = (config.w_depth * (d - gt_d).abs()[mask].mean()
                + config.w_color * (out.color - gt_c).abs()[mask].mean())
        opt.zero_grad()
        loss.backward()
        opt.step()
        last = float(loss.detach())
        if it == 0:
            first = last
    return np.linalg.inv(apply_delta(T_cw0, phi, rho)), first, last
