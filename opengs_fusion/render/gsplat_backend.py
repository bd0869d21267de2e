"""gsplat (CUDA) rasteriser backend.

Maps ``render`` onto ``gsplat.rasterization(..., render_mode="RGB+D", packed=False)`` ("RGB" with 6 feature
channels for ``depth_mode="planar"``). Semantic differences from
``opengs_fusion.render.api`` that gsplat does not let us switch off (the others are mapped exactly):

- Extent: gsplat bins a Gaussian into the tiles of a square of radius ``extent_sigma * sqrt(lambda_max)`` (newer
  versions shrink it with opacity) and then blends every pixel of those tiles whose alpha >= 1/255; there is no
  per-pixel Mahalanobis <= k^2 test. Pixels outside our ellipse but inside gsplat's box can receive alpha in
  [1/255, opacity * exp(-k^2/2)) -- for extent_sigma = 3 that is < 1.1% of the opacity; with the opacity-aware
  extent (k^2 = 2 ln(o / min_alpha)) it is exactly the alpha < min_alpha that both skip, so they agree.
- The Jacobian clamp (x/z, y/z limited to the frustum widened by 30 % of the half-FOV) is gsplat's own rule, which
  ``api.py`` adopted, so it is mapped exactly.
- ``min_alpha``, ``t_min`` and ``alpha_clamp`` are gsplat's compile-time constants (1/255, 1e-4, 0.99): other
  values in ``RasterSettings`` are refused with ValueError rather than silently ignored.
- ``depth_mode="center"``: gsplat's "D" channel is the alpha-blended camera z (paper eq. 2, not normalised): same
  as ours. ``depth_mode="planar"`` (exact, through extra feature channels): the pixel position p is constant within
  a pixel, so sum_i w_i (z_i + s_i . (p - mu_i)) = A(p) + Gx(p) (px - ox) + Gy(p) (py - oy) where A, Gx, Gy blend
  the per-Gaussian channels a_i = z_i - s_i . (mu_i - o), s_x, s_y (o = image centre, to keep the float32 sums well
  conditioned); s_i, mu_i and z_i come from ``torch_backend.project`` (float64, same clamped J and dilated conic),
  so autograd carries their gradients back to means, quats and scales. gsplat's pixel centres are (j + 0.5, i + 0.5)
  with mu = (fx x / z + cx, fy y / z + cy), the convention of ``api.py``.
- ``near`` maps to ``near_plane``; ``far_plane`` is set to 1e10 (no far culling); ``eps2d`` and ``tile_size``
  map directly; the background is applied by gsplat with the final transmittance, as ours.
- Gradients: by gsplat's CUDA backward (float32); quaternions are normalised inside gsplat.
"""

from __future__ import annotations

import importlib.util

import torch

from opengs_fusion.render.api import Camera, GaussianInputs, RasterSettings, RenderOutput
from opengs_fusion.render.torch_backend import project

_GSPLAT_CONSTANTS = {"min_alpha": 1.0 / 255.0, "t_min": 1e-4, "alpha_clamp": 0.99}


def is_available() -> bool:
    """True when CUDA is usable and ``gsplat`` is importable."""
    return torch.cuda.is_available() and importlib.util.find_spec("gsplat") is not None


def _check_settings(settings: RasterSettings) -> None:
    for name, value in _GSPLAT_CONSTANTS.items():
        if abs(getattr(settings, name) - value) > 1e-12:
            raise ValueError(
                f"RasterSettings.{name}={getattr(settings, name)!r} is not supported by the gsplat backend "
                f"(fixed at {value!r}); use backend='cpp' or 'torch'"
            )


def planar_depth_features(g: GaussianInputs, camera: Camera, settings: RasterSettings) -> torch.Tensor:
    """Per-Gaussian channels (a, s_x, s_y) whose blend gives planar depth (see the module docstring).

    Inputs as for ``render`` (``g.colors`` unused). Returns float32 [N, 3] (differentiable):
    a_i = z_i - s_i . (mu_i - o) in metres, s_i in metres / px, with o the image centre (width / 2, height / 2) px;
    computed by ``torch_backend.project`` (float64; the same clamped Jacobian and eps2d-dilated conic as every
    backend).
    """
    proj = project(g, camera, settings)
    sx, sy = proj.slope[:, 0], proj.slope[:, 1]
    a = proj.z - sx * (proj.u - 0.5 * camera.width) - sy * (proj.v - 0.5 * camera.height)
    return torch.stack([a, sx, sy], -1).float()


def planar_depth_from_channels(channels: torch.Tensor, camera: Camera) -> torch.Tensor:
    """Planar depth image from the blended ``planar_depth_features``: [H, W, 3] (A, Gx, Gy) -> [H, W] metres,
    D(p) = A + Gx (px - width / 2) + Gy (py - height / 2) with pixel centres (j + 0.5, i + 0.5)."""
    dev, dt = channels.device, channels.dtype
    px = torch.arange(camera.width, device=dev, dtype=dt) + 0.5 - 0.5 * camera.width
    py = torch.arange(camera.height, device=dev, dtype=dt) + 0.5 - 0.5 * camera.height
    return channels[..., 0] + channels[..., 1] * px[None, :] + channels[..., 2] * py[:, None]


def render_gsplat(g: GaussianInputs, camera: Camera, settings: RasterSettings) -> RenderOutput:
    """Render with gsplat on CUDA (inputs already validated and on one CUDA device). Differences: module docstring."""
    if not is_available():
        raise RuntimeError("gsplat backend needs CUDA and the 'gsplat' package (pip install gsplat)")
    if not g.means.is_cuda:
        raise ValueError(f"gsplat backend needs CUDA tensors (means is on {g.means.device})")
    means, quats, scales, opacities, colors = g
    _check_settings(settings)
    import gsplat  # noqa: PLC0415 - optional dependency

    dev = means.device
    planar = settings.depth_mode == "planar"
    feats = colors.float()
    bg = list(settings.background)
    if planar:
        feats = torch.cat([feats, planar_depth_features(g, camera, settings)], -1)
        bg = bg + [0.0, 0.0, 0.0]  # [N, 6] features, background 0 for the depth channels
    viewmats = camera.T_cw.detach().to(dev, torch.float32).reshape(1, 4, 4)
    Ks = camera.K.detach().to(dev, torch.float32).reshape(1, 3, 3)
    # [C=1, 3] (or 6 in planar mode): in RGB+D mode gsplat appends the zero background of the depth channel itself.
    backgrounds = torch.tensor([bg], dtype=torch.float32, device=dev)
    renders, alphas, _meta = gsplat.rasterization(
        means.float(),
        quats.float(),
        scales.float(),
        opacities.float(),
        feats,
        viewmats,
        Ks,
        camera.width,
        camera.height,
        near_plane=settings.near,
        far_plane=1e10,
        radius_clip=0.0,
        eps2d=settings.eps2d,
        tile_size=settings.tile_size,
        backgrounds=backgrounds,
        render_mode="RGB" if planar else "RGB+D",
        packed=False,
        rasterize_mode="classic",
    )
    depth = planar_depth_from_channels(renders[0, ..., 3:6], camera) if planar else renders[0, ..., 3]
    return RenderOutput(color=renders[0, ..., :3], depth=depth, alpha=alphas[0, ..., 0])
