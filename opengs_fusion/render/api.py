"""The rasteriser's public contract: one ``render`` call, three backends with the same semantics.

Backends: ``"cpp"`` (C++ CPU kernel, default on CPU), ``"torch"`` (pure PyTorch; fallback and test oracle),
``"gsplat"`` (CUDA, when gsplat is installed). ``"auto"`` picks gsplat for CUDA tensors, else cpp if it builds,
else torch.

Semantics shared by all backends (and checked by the tests against a float64 dense reference):
- Pixel (u, v) has its centre at (u + 0.5, v + 0.5).
- 2D covariance = J W Sigma W^T J^T + eps2d * I (low-pass dilation, ``eps2d`` = 0.3 px^2), with the Jacobian J
  evaluated at x/z, y/z clamped to the frustum widened by 30 % of the half-FOV on each side (3DGS / gsplat), so that
  Gaussians far off-screen close to the camera plane do not get huge footprints; gradients through the clamp are 0.
- Gaussians with camera z <= ``near`` are culled.
- Extent: a Gaussian covers the pixels within ``min(extent_sigma, sqrt(2 ln(opacity / min_alpha)))`` standard
  deviations of its 2D mean (opacity-aware 3-sigma extent); a Gaussian whose opacity < min_alpha covers nothing.
- alpha_i(p) = min(alpha_clamp, opacity_i * exp(-0.5 d^T Sigma'^-1 d)); contributions with alpha < ``min_alpha``
  are skipped; front-to-back compositing in increasing camera z; a pixel stops when the transmittance before the
  next Gaussian would fall to <= ``t_min`` (the Gaussian that crosses it is not blended).
- colour(p) = sum c_i a_i T_i + T_final * background; depth(p) = sum d_i(p) a_i T_i (paper eq. 2, not normalised);
  alpha(p) = 1 - T_final.
- Per-Gaussian depth d_i(p) (``RasterSettings.depth_mode``): ``"center"`` (default) d_i = z_i, the camera z of the
  mean; ``"planar"`` d_i(p) = z_i + s_i . (p - mu2d_i), the Gaussian's depth at the pixel (conditional mean of z
  given the pixel, linearised like the 2D covariance, RaDe-GS style), with p the pixel centre, mu2d_i the 2D mean and
  s_i = Sigma2D_i^-1 b_i [metres / px], Sigma2D_i the dilated 2D covariance above (its inverse is the conic),
  b_i = (J W) Sigma3D_i W[2, :]^T the covariance of the projected pixel coordinates with camera z (same clamped J,
  W = T_cw[:3, :3]). Alpha, weights, stopping and colour do not depend on the mode.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import torch

DEPTH_MODES = ("center", "planar")


@dataclasses.dataclass(frozen=True)
class Camera:
    """A pinhole camera.

    Attributes:
        K: [3, 3] intrinsics in pixels (fx, fy, cx, cy), pixel centres at +0.5.
        T_cw: [4, 4] world-to-camera transform (OpenCV axes: x right, y down, z forward), metres.
        width, height: image size in pixels.
    """

    K: torch.Tensor
    T_cw: torch.Tensor
    width: int
    height: int


class GaussianInputs(NamedTuple):
    """The per-Gaussian inputs of one render, as the backends take them (validated by ``rasterize.render``).

    Attributes:
        means: float32 [N, 3] centres, world frame, metres.
        quats: [N, 4] rotations (w, x, y, z), world frame; normalised by the backends (differentiably).
        scales: [N, 3] linear standard deviations along the rotated axes, metres (> 0).
        opacities: [N] in (0, 1).
        colors: [N, 3] per-Gaussian colour (RGB, usually [0, 1]; any 3 features blended like colour).
    """

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    colors: torch.Tensor


@dataclasses.dataclass(frozen=True)
class RasterSettings:
    """Rasteriser parameters (defaults follow the 3DGS reference implementation).

    Attributes:
        eps2d: low-pass dilation added to the 2D covariance diagonal, px^2.
        alpha_clamp: maximum alpha of one Gaussian at one pixel.
        min_alpha: contributions below this alpha are skipped (1/255).
        t_min: stop compositing when transmittance would drop to this or below.
        extent_sigma: maximum extent in standard deviations (3.0).
        near: cull Gaussians whose camera z <= near (metres).
        background: RGB in [0, 1] added with the final transmittance.
        tile_size: tile edge in pixels for tiled backends (16).
        depth_mode: per-Gaussian depth d_i blended into the depth image: ``"center"`` (camera z of the mean, the
            paper's eq. 2 as written; default) or ``"planar"`` (z_i + s_i . (p - mu2d_i), see the module docstring;
            assumption: not in the paper, unbiased on slanted surfaces). Any other value raises ValueError.
    """

    eps2d: float = 0.3
    alpha_clamp: float = 0.99
    min_alpha: float = 1.0 / 255.0
    t_min: float = 1e-4
    extent_sigma: float = 3.0
    near: float = 0.01
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tile_size: int = 16
    depth_mode: str = "center"

    def __post_init__(self) -> None:
        if self.depth_mode not in DEPTH_MODES:
            raise ValueError(f"RasterSettings.depth_mode must be one of {DEPTH_MODES}, got {self.depth_mode!r}")


@dataclasses.dataclass
class RenderOutput:
    """Rendered images.

    Attributes:
        color: float32 [H, W, 3].
        depth: float32 [H, W], metres, alpha-blended (paper eq. 2), not divided by alpha.
        alpha: float32 [H, W] accumulated opacity 1 - T_final.
    """

    color: torch.Tensor
    depth: torch.Tensor
    alpha: torch.Tensor
