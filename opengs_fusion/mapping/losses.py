"""Photometric and geometric losses (GS-ICP SLAM's mapping loss) and SSIM."""

from __future__ import annotations

import functools

import torch


@functools.lru_cache(maxsize=4)
def _gauss_1d(size: int, sigma: float, device: str) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float32, device=device) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


@functools.lru_cache(maxsize=16)
def _band(n: int, size: int, sigma: float, device: str) -> torch.Tensor:
    """[n, n] banded matrix applying the 1D Gaussian window with zero padding (symmetric)."""
    g = _gauss_1d(size, sigma, device)
    i = torch.arange(n, device=device)
    d = i[None, :] - i[:, None]
    m = torch.zeros(n, n, device=device)
    ok = d.abs() <= size // 2
    m[ok] = g[(d + size // 2)[ok]]
    return m


def _blur(x: torch.Tensor, size: int, sigma: float) -> torch.Tensor:
    """Separable Gaussian filter of x [C, H, W], zero padding, as two banded matrix products.

    On CPU this is several times faster than conv2d with a single channel, forward and backward.
    """
    dev = str(x.device)
    return _band(x.shape[1], size, sigma, dev) @ (x @ _band(x.shape[2], size, sigma, dev))


class _FusedSSIM(torch.autograd.Function):
    """SSIM with the C++ kernel (render/csrc/ssim.h); differentiable w.r.t. the first image only."""

    @staticmethod
    def forward(ctx, img1: torch.Tensor, img2: torch.Tensor, window: int, sigma: float) -> torch.Tensor:
        from opengs_fusion.render.cpp_backend import load_extension

        ext = load_extension()
        want = img1.requires_grad
        out = ext.ssim(img1.detach(), img2.detach(), window, sigma, want, 1.0)
        if want:
            ctx.save_for_backward(out[1])
        return out[0].to(img1.dtype).reshape(())

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):  # type: ignore[override]
        (g,) = ctx.saved_tensors
        return g * grad_out, None, None, None


def _fused_available(img1: torch.Tensor, img2: torch.Tensor) -> bool:
    if img1.device.type != "cpu" or img2.requires_grad or img1.dtype != torch.float32:
        return False
    try:
        from opengs_fusion.render.cpp_backend import load_extension

        return hasattr(load_extension(), "ssim")
    except RuntimeError:
        return False


def ssim(img1: torch.Tensor, img2: torch.Tensor, window: int = 11, sigma: float = 1.5,
         fused: bool | None = None) -> torch.Tensor:
    """Mean SSIM of two images float [H, W, 3] in [0, 1] (Gaussian window 11, sigma 1.5; Wang et al. 2004).

    On CPU the fused C++ kernel (analytic gradient w.r.t. ``img1``) is used when it builds; otherwise the window is
    applied as two 1D passes (banded matrix products) over the five stacked statistics, exactly the 2D window.
    ``fused`` forces one path (None = automatic).
    """
    if fused or (fused is None and _fused_available(img1, img2)):
        return _FusedSSIM.apply(img1, img2, window, sigma)
    a = img1.permute(2, 0, 1)  # [3, H, W]
    b = img2.permute(2, 0, 1)
    stats = _blur(torch.cat([a, b, a * a, b * b, a * b], 0), window, sigma)
    mu1, mu2, e11, e22, e12 = stats.split(3, 0)
    s11 = e11 - mu1 * mu1
    s22 = e22 - mu2 * mu2
    s12 = e12 - mu1 * mu2
    c1, c2 = 0.01**2, 0.03**2
    m = ((2 * mu1 * mu2 + c1) * (2 * s12 + c2)) / ((mu1 * mu1 + mu2 * mu2 + c1) * (s11 + s22 + c2))
    return m.mean()


class _FusedMappingLoss(torch.autograd.Function):
    """The whole GS-ICP loss in one C++ call (render/csrc/ssim.h); differentiable w.r.t. colour and depth."""

    @staticmethod
    def forward(ctx, color, depth, gt_color, gt_depth, w_l1, w_ssim, w_depth, depth_div):  # type: ignore[override]
        from opengs_fusion.render.cpp_backend import load_extension

        loss, _terms, g_color, g_depth = load_extension().mapping_loss(
            color.detach(), depth.detach(), gt_color, gt_depth, w_l1, w_ssim, w_depth, depth_div, 11, 1.5
        )
        ctx.save_for_backward(g_color, g_depth)
        return loss.to(color.dtype).reshape(())

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):  # type: ignore[override]
        g_color, g_depth = ctx.saved_tensors
        return g_color * grad_out, g_depth * grad_out, None, None, None, None, None, None


def _fused_loss_available(*tensors: torch.Tensor) -> bool:
    if any(t.device.type != "cpu" or t.dtype != torch.float32 for t in tensors) or tensors[2].requires_grad:
        return False
    try:
        from opengs_fusion.render.cpp_backend import load_extension

        return hasattr(load_extension(), "mapping_loss")
    except RuntimeError:
        return False


def mapping_loss(
    color: torch.Tensor,
    depth: torch.Tensor,
    gt_color: torch.Tensor,
    gt_depth: torch.Tensor,
    w_l1: float = 0.8,
    w_ssim: float = 0.2,
    w_depth: float = 0.1,
    depth_div: float = 10.0,
    fused: bool | None = None,
) -> torch.Tensor:
    """GS-ICP loss: w_l1 L1(rgb) + w_ssim (1 - SSIM) + w_depth L1(depth / depth_div), masked where gt depth = 0.

    L1 terms average over valid pixels (gt depth > 0); SSIM is taken over the whole image with invalid pixels
    zeroed in both images. On CPU the whole loss and its gradient are one fused C++ call when the extension builds
    (about 5x faster than the torch ops at 320x240); ``fused`` forces one path (None = automatic).

    Args:
        color, gt_color: float32 [H, W, 3] in [0, 1]. depth, gt_depth: float32 [H, W] metres (gt 0 = invalid).
    Returns:
        scalar loss tensor (differentiable w.r.t. ``color`` and ``depth``).
    """
    if fused or (fused is None and _fused_loss_available(color, depth, gt_color, gt_depth)):
        return _FusedMappingLoss.apply(color, depth, gt_color, gt_depth, float(w_l1), float(w_ssim), float(w_depth),
                                       float(depth_div))
    valid = (gt_depth > 0).to(color.dtype)
    n = valid.sum().clamp_min(1.0)
    l1 = ((color - gt_color).abs().mean(-1) * valid).sum() / n
    d = ((depth - gt_depth).abs() / depth_div * valid).sum() / n
    s = ssim(color * valid[..., None], gt_color * valid[..., None], fused=False)
    return w_l1 * l1 + w_ssim * (1.0 - s) + w_depth * d
