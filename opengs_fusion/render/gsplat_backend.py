"""gsplat (CUDA) rasteriser backend.

Maps ``render`` onto ``gsplat.rasterization(..., render_mode="RGB+D", packed=False)``. Semantic differences from
``opengs_fusion.render.api`` that gsplat does not let us switch off (the others are mapped exactly):

- Extent: gsplat bins a Gaussian into the tiles of a square of radius ``extent_sigma * sqrt(lambda_max)`` (newer
  versions shrink it with opacity) and then blends every pixel of those tiles whose alpha >= 1/255; there is no
  per-pixel Mahalanobis <= k^2 test. Pixels outside our ellipse but inside gsplat's box can receive alpha in
  [1/255, opacity * exp(-k^2/2)) -- for extent_sigma = 3 that is < 1.1% of the opacity; with the opacity-aware
  extent (k^2 = 2 ln(o / min_alpha)) it is exactly the alpha < min_alpha that both skip, so they agree.
- gsplat clamps the projected x/z, y/z to 1.3x the field of view before forming J (3DGS); we do not clamp.
  Only Gaussians far outside the image differ.
- ``min_alpha``, ``t_min`` and ``alpha_clamp`` are gsplat's compile-time constants (1/255, 1e-4, 0.99): other
  values in ``RasterSettings`` are refused with ValueError rather than silently ignored.
- gsplat's "D" channel is the alpha-blended camera z (paper eq. 2, not normalised): same as ours.
- ``near`` maps to ``near_plane``; ``far_plane`` is set to 1e10 (no far culling); ``eps2d`` and ``tile_size``
  map directly; the background is applied by gsplat with the final transmittance, as ours.
- Gradients: by gsplat's CUDA backward (float32); quaternions are normalised inside gsplat.
"""

from __future__ import annotations

import importlib.util

import torch

from opengs_fusion.render.api import Camera, RasterSettings, RenderOutput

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


def render_gsplat(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    camera: Camera,
    settings: RasterSettings,
) -> RenderOutput:
    """Render with gsplat on CUDA (inputs already validated and on one CUDA device). Differences: module docstring."""
    if not is_available():
        raise RuntimeError("gsplat backend needs CUDA and the 'gsplat' package (pip install gsplat)")
    if not means.is_cuda:
        raise ValueError(f"gsplat backend needs CUDA tensors (means is on {means.device})")
    _check_settings(settings)
    import gsplat  # noqa: PLC0415 - optional dependency

    dev = means.device
    viewmats = camera.T_cw.detach().to(dev, torch.float32).reshape(1, 4, 4)
    Ks = camera.K.detach().to(dev, torch.float32).reshape(1, 3, 3)
    # [C=1, 3]: in RGB+D mode gsplat appends the zero background of the depth channel itself.
    backgrounds = torch.tensor([list(settings.background)], dtype=torch.float32, device=dev)
    renders, alphas, _meta = gsplat.rasterization(
        means.float(),
        quats.float(),
        scales.float(),
        opacities.float(),
        colors.float(),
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
        render_mode="RGB+D",
        packed=False,
        rasterize_mode="classic",
    )
    return RenderOutput(color=renders[0, ..., :3], depth=renders[0, ..., 3], alpha=alphas[0, ..., 0])
