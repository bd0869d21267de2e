"""SSIM (fused C++ and pure torch) against a float64 2D-window reference, and the mapping loss."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from opengs_fusion.mapping.losses import _fused_available, mapping_loss, ssim


def ssim_reference(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Wang et al. 2004 with an explicit 11x11 Gaussian window (sigma 1.5), zero padding, float64."""
    a = x.permute(2, 0, 1)[:, None].double()
    b = y.permute(2, 0, 1)[:, None].double()
    t = torch.arange(11, dtype=torch.float64) - 5
    g = torch.exp(-(t**2) / (2 * 1.5**2))
    g /= g.sum()
    w = (g[:, None] * g[None, :])[None, None]
    mu1, mu2 = F.conv2d(a, w, padding=5), F.conv2d(b, w, padding=5)
    s11 = F.conv2d(a * a, w, padding=5) - mu1**2
    s22 = F.conv2d(b * b, w, padding=5) - mu2**2
    s12 = F.conv2d(a * b, w, padding=5) - mu1 * mu2
    c1, c2 = 0.01**2, 0.03**2
    return (((2 * mu1 * mu2 + c1) * (2 * s12 + c2)) / ((mu1**2 + mu2**2 + c1) * (s11 + s22 + c2))).mean()


PATHS = [False] + ([True] if _fused_available(torch.zeros(1, 1, 3), torch.zeros(1, 1, 3)) else [])


@pytest.mark.parametrize("fused", PATHS)
@pytest.mark.parametrize("size", [(37, 53), (5, 4), (24, 32)])
def test_ssim_value_and_gradient_match_the_reference(fused: bool, size: tuple[int, int]) -> None:
    g = torch.Generator().manual_seed(1)
    x = torch.rand(*size, 3, generator=g)
    y = (0.6 * x + 0.4 * torch.rand(*size, 3, generator=g)).clamp(0, 1)
    xr = x.double().requires_grad_()
    ref = ssim_reference(xr, y)
    (gref,) = torch.autograd.grad(ref, xr)
    xg = x.clone().requires_grad_()
    got = ssim(xg, y, fused=fused)
    (ggot,) = torch.autograd.grad(got, xg)
    assert abs(float(got) - float(ref)) < 1e-5
    assert float((ggot.double() - gref).norm() / gref.norm()) < 1e-4


def test_ssim_of_identical_images_is_one_and_loss_ignores_invalid_depth() -> None:
    x = torch.rand(20, 30, 3)
    assert float(ssim(x, x)) == pytest.approx(1.0, abs=1e-6)
    depth = torch.rand(20, 30) + 1
    gt_depth = depth.clone()
    gt_depth[:, :15] = 0  # invalid half: whatever is rendered there must not count
    color = x.clone()
    color[:, :15] = 1 - color[:, :15]
    assert float(mapping_loss(color, depth, x, gt_depth)) < 0.2 * float(mapping_loss(1 - x, depth, x, gt_depth))
    assert float(mapping_loss(x, depth, x, depth)) == pytest.approx(0.0, abs=1e-6)


@pytest.mark.skipif(not _fused_available(torch.zeros(1, 1, 3), torch.zeros(1, 1, 3)), reason="C++ extension absent")
@pytest.mark.parametrize("size", [(37, 53), (1, 1), (24, 32)])
def test_fused_mapping_loss_matches_the_torch_loss_and_its_gradients(size: tuple[int, int]) -> None:
    g = torch.Generator().manual_seed(3)
    gt_c = torch.rand(*size, 3, generator=g)
    gt_d = torch.rand(*size, generator=g) + 0.5
    gt_d[torch.rand(*size, generator=g) < 0.3] = 0.0  # invalid pixels
    c0 = (gt_c + 0.2 * torch.randn(*size, 3, generator=g)).clamp(0, 1)
    d0 = gt_d + 0.1 * torch.randn(*size, generator=g)
    vals, grads = [], []
    for fused in (False, True):
        c = c0.clone().requires_grad_()
        d = d0.clone().requires_grad_()
        loss = mapping_loss(c, d, gt_c, gt_d, 0.8, 0.2, 0.1, 10.0, fused=fused)
        loss.backward()
        vals.append(float(loss))
        grads.append((c.grad, d.grad))
    assert vals[1] == pytest.approx(vals[0], abs=1e-6)
    for a, b in zip(grads[0], grads[1]):
        assert float((a - b).abs().max()) <= 1e-6 + 1e-4 * float(a.abs().max())
