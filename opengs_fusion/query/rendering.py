"""Candidate renders for the judge: the single place that calls the rasteriser.

Only the candidate Gaussians are rendered, on a plain background, into a crop window of the keyframe (the crop
is rendered directly by shifting the principal point, so pixels outside it cost nothing). The keyframe camera can
be scaled down first (``scale`` < 1) to bound the CPU cost.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from opengs_fusion.map.snapshot import GaussianArrays, KeyframeInfo
from opengs_fusion.query.views import project


@dataclasses.dataclass(frozen=True)
class CropWindow:
    """A pixel window of a (possibly scaled) keyframe image.

    Attributes:
        scale: image scale relative to the keyframe (width * scale pixels wide).
        width, height: size of the scaled full image, pixels.
        x0, y0, x1, y1: window [x0, x1) x [y0, y1) in scaled pixels.
    """

    scale: float
    width: int
    height: int
    x0: int
    y0: int
    x1: int
    y1: int

    @property
    def shape(self) -> tuple[int, int]:
        return (self.y1 - self.y0, self.x1 - self.x0)


def crop_window(
    points: np.ndarray, keyframe: KeyframeInfo, max_side: int, margin_frac: float, min_size: int = 32
) -> CropWindow | None:
    """Window around the projection of ``points`` (float [P, 3] world) in front of the camera, or None.

    The keyframe is scaled so that max(width, height) <= ``max_side``; the window is the points' 2D bounding
    box grown by ``margin_frac`` of its size on each side (at least 4 px), at least ``min_size`` px, clipped to
    the image.
    """
    scale = min(1.0, float(max_side) / max(keyframe.width, keyframe.height))
    W, H = max(1, int(round(keyframe.width * scale))), max(1, int(round(keyframe.height * scale)))
    uv, z = project(points, keyframe)
    front = z > 0.01
    if not front.any():
        return None
    uv = uv[front] * scale
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    if not inside.any():
        return None
    uv = uv[inside]
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    m = np.maximum((hi - lo) * margin_frac, 4.0)
    lo, hi = lo - m, hi + m
    c = (lo + hi) / 2
    half = np.maximum((hi - lo) / 2, min_size / 2)
    x0, y0 = np.floor(c - half).astype(int)
    x1, y1 = np.ceil(c + half).astype(int)
    x0, y0, x1, y1 = max(0, x0), max(0, y0), min(W, x1), min(H, y1)
    if x1 <= x0 or y1 <= y0:
        return None
    return CropWindow(scale=scale, width=W, height=H, x0=int(x0), y0=int(y0), x1=int(x1), y1=int(y1))


def render_candidate(
    gaussians: GaussianArrays,
    keyframe: KeyframeInfo,
    window: CropWindow,
    background: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Render a subset of Gaussians into a crop window of a keyframe.

    Args:
        gaussians: the candidate Gaussians only (world frame).
        keyframe: the view (T_wc camera-to-world, K at full resolution).
        window: from :func:`crop_window`.
        background: RGB in [0, 1].
    Returns:
        (rgb uint8 [h, w, 3], alpha float32 [h, w]) with (h, w) = ``window.shape``.
    """
    h, w = window.shape
    if len(gaussians) == 0:
        bg = np.asarray(background, dtype=np.float32)
        return np.broadcast_to((bg * 255 + 0.5).astype(np.uint8), (h, w, 3)).copy(), np.zeros((h, w), np.float32)
    import torch

    from opengs_fusion.render.api import RasterSettings
    from opengs_fusion.render.rasterize import camera_from, render

    K = np.asarray(keyframe.K, dtype=np.float64).copy()
    K[:2] *= window.scale
    K[0, 2] -= window.x0
    K[1, 2] -= window.y0
    cam = camera_from(K, np.asarray(keyframe.T_wc, dtype=np.float64), w, h)

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))

    with torch.no_grad():
        out = render(
            t(gaussians.means),
            t(gaussians.quats),
            t(gaussians.scales),
            t(gaussians.opacities),
            t(gaussians.colors),
            cam,
            settings=RasterSettings(background=tuple(float(b) for b in background)),
        )
    rgb = (out.color.detach().cpu().numpy().clip(0, 1) * 255 + 0.5).astype(np.uint8)
    return rgb, out.alpha.detach().cpu().numpy().astype(np.float32)


def paste_mask(mask: np.ndarray, window: CropWindow) -> np.ndarray:
    """Crop mask bool [h, w] -> bool [height, width] of the scaled full image (zeros outside the window)."""
    full = np.zeros((window.height, window.width), dtype=bool)
    full[window.y0 : window.y1, window.x0 : window.x1] = mask
    return full
