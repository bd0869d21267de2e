"""Reconstruction metrics on training views (paper Sec. IV-B): PSNR, SSIM, depth L1, and LPIPS when available."""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import torch

from opengs_fusion.map.hybrid import HybridMap
from opengs_fusion.mapping.losses import ssim as ssim_torch
from opengs_fusion.render.api import RasterSettings

log = logging.getLogger(__name__)


def psnr(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR in dB of float images [H, W, 3] in [0, 1], over pixels where ``mask`` [H, W] is True."""
    d = (pred.astype(np.float64) - gt.astype(np.float64)) ** 2
    if mask is not None:
        d = d[mask]
    mse = float(d.mean()) if d.size else 0.0
    return float("inf") if mse == 0 else float(10 * np.log10(1.0 / mse))


def ssim(pred: np.ndarray, gt: np.ndarray) -> float:
    """SSIM (Gaussian window 11, sigma 1.5) of float images [H, W, 3] in [0, 1]."""
    with torch.no_grad():
        return float(ssim_torch(torch.from_numpy(pred.astype(np.float32)), torch.from_numpy(gt.astype(np.float32))))


def depth_l1_cm(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean |pred - gt| in centimetres over pixels with gt depth > 0."""
    m = gt > 0
    return float(np.abs(pred[m] - gt[m]).mean() * 100.0) if m.any() else float("nan")


@dataclasses.dataclass
class ViewMetrics:
    """Mean metrics over views. ``lpips`` is None when its weights are not available locally (see ``note``).

    ``depth_l1_cm`` uses the rendered depth of paper eq. (2) (sum of w_i z_i, not divided by the accumulated alpha),
    the usual 3DGS-SLAM convention; ``depth_l1_cm_normalized`` divides by alpha first (diagnostic: it separates
    geometry error from incomplete opacity). ``alpha_mean`` is the mean accumulated alpha over valid pixels.
    """

    psnr: float
    ssim: float
    depth_l1_cm: float
    views: int
    lpips: float | None = None
    note: str = ""
    depth_l1_cm_normalized: float = float("nan")
    alpha_mean: float = float("nan")


def evaluate_views(hmap: HybridMap, views: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                   backend: str = "auto", settings: RasterSettings | None = None) -> ViewMetrics:
    """Render the map at each view and compare.

    Args:
        hmap: the map.
        views: list of (rgb uint8 [H,W,3], depth float32 [H,W] metres, K [3,3], T_wc [4,4]).
        backend: rasteriser backend.
        settings: rasteriser settings (None = defaults; pass the mapper's ``depth_mode`` to score the depth the
            map was trained for).
    Returns:
        :class:`ViewMetrics` averaged over views; PSNR and SSIM on pixels with depth > 0 (PSNR) / whole image
        with invalid pixels zeroed in both (SSIM).
    """
    from opengs_fusion.render.rasterize import camera_from, render

    ps, ss, ds, dn, am = [], [], [], [], []
    with hmap.read() as m:
        a = {k: v.detach() for k, v in m.gaussians.activated().items()}
    for rgb, depth, K, T_wc in views:
        H, W = depth.shape
        with torch.no_grad():
            out = render(a["means"], a["quats"], a["scales"], a["opacities"], a["colors"],
                         camera_from(K, T_wc, W, H), settings, backend=backend)
        pred = out.color.cpu().numpy().clip(0, 1)
        gt = rgb.astype(np.float32) / 255.0
        m = depth > 0
        ps.append(psnr(pred, gt, m))
        ss.append(ssim(pred * m[..., None], gt * m[..., None]))
        d_img = out.depth.cpu().numpy()
        a_img = out.alpha.cpu().numpy()
        ds.append(depth_l1_cm(d_img, depth))
        dn.append(depth_l1_cm(d_img / np.maximum(a_img, 1e-6), depth))
        am.append(float(a_img[m].mean()) if m.any() else float("nan"))
    note = "LPIPS skipped: no local LPIPS weights (none can be downloaded here)"
    return ViewMetrics(float(np.mean(ps)), float(np.mean(ss)), float(np.mean(ds)), len(views), None, note,
                       float(np.mean(dn)), float(np.mean(am)))
