"""Float64 dense per-pixel reference of the rasteriser semantics in ``opengs_fusion/render/api.py``.

Deliberately simple: every pixel against every Gaussian (no tiles, no bounding boxes), a Python loop over the
Gaussians in depth order; differentiable by torch autograd in float64. Only for small scenes.
"""

from __future__ import annotations

import math

import torch

from opengs_fusion.render.api import Camera, RasterSettings


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """[N, 4] (w, x, y, z), normalised here -> [N, 3, 3]."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = [
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ]
    return torch.stack(rows, -2)


def render_reference(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    camera: Camera,
    settings: RasterSettings | None = None,
) -> dict[str, torch.Tensor]:
    """Render in float64 (``settings.depth_mode`` "center" or "planar", see ``api.py``).

    Returns color [H,W,3], depth [H,W], alpha [H,W] and diagnostics:
    ``n_clamped`` (blended contributions where the alpha clamp was active) and ``n_stopped`` (pixels that hit t_min).
    """
    s = settings or RasterSettings()
    d64 = torch.float64
    means, quats, scales = means.to(d64), quats.to(d64), scales.to(d64)
    opacities, colors = opacities.to(d64), colors.to(d64)
    K = camera.K.to(d64)
    T = camera.T_cw.to(d64)
    W, H = camera.width, camera.height
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    bg = torch.tensor(s.background, dtype=d64)

    pc = means @ T[:3, :3].T + T[:3, 3]
    x, y, z = pc.unbind(-1)
    zs = torch.where(z > s.near, z, torch.ones_like(z))  # avoid inf in culled rows
    R = quat_to_rotmat(quats)
    M = R * scales[:, None, :]
    Sigma = M @ M.transpose(1, 2)
    J = torch.zeros(means.shape[0], 2, 3, dtype=d64)
    J[:, 0, 0] = fx / zs
    # Jacobian at the clamped position: x/z, y/z limited to the frustum widened by 30 % of the half-FOV
    tanx, tany = 0.5 * W / fx, 0.5 * H / fy
    txz = torch.clamp(x / zs, min=-(cx / fx + 0.3 * tanx), max=(W - cx) / fx + 0.3 * tanx)
    tyz = torch.clamp(y / zs, min=-(cy / fy + 0.3 * tany), max=(H - cy) / fy + 0.3 * tany)
    J[:, 0, 2] = -fx * txz / zs
    J[:, 1, 1] = fy / zs
    J[:, 1, 2] = -fy * tyz / zs
    JW = J @ T[:3, :3]
    cov = JW @ Sigma @ JW.transpose(1, 2) + s.eps2d * torch.eye(2, dtype=d64)
    conic = torch.linalg.inv(cov)
    if s.depth_mode == "planar":
        # d_i(p) = z_i + s_i . (p - mu2d_i), s_i = Sigma2D^-1 (J W) Sigma3D W[2, :]^T  [m / px]
        bvec = JW @ Sigma @ T[2, :3]
        slope = (conic @ bvec[..., None])[..., 0]  # [N, 2]
    u = fx * x / zs + cx
    v = fy * y / zs + cy
    k = torch.clamp(
        torch.sqrt(torch.clamp(2 * torch.log(opacities.detach() / s.min_alpha), min=0.0)), max=s.extent_sigma
    )
    valid = (z > s.near) & (opacities >= s.min_alpha)

    py, px = torch.meshgrid(torch.arange(H, dtype=d64) + 0.5, torch.arange(W, dtype=d64) + 0.5, indexing="ij")
    dx = px.reshape(-1, 1) - u[None]  # [P, N]
    dy = py.reshape(-1, 1) - v[None]
    maha = conic[:, 0, 0] * dx * dx + 2 * conic[:, 0, 1] * dx * dy + conic[:, 1, 1] * dy * dy
    raw = opacities[None] * torch.exp(-0.5 * maha)
    alpha = torch.clamp(raw, max=s.alpha_clamp)
    inside = valid[None] & (maha <= k[None] ** 2) & (alpha >= s.min_alpha)

    order = torch.sort(z.detach(), stable=True).indices
    P = H * W
    Tr = torch.ones(P, dtype=d64)
    C = torch.zeros(P, 3, dtype=d64)
    D = torch.zeros(P, dtype=d64)
    done = torch.zeros(P, dtype=torch.bool)
    n_clamped = 0
    for i in order.tolist():
        a = torch.where(inside[:, i] & ~done, alpha[:, i], torch.zeros_like(alpha[:, i]))
        test = Tr * (1 - a)
        stop = (a > 0) & (test <= s.t_min)
        done = done | stop
        a = torch.where(stop, torch.zeros_like(a), a)
        n_clamped += int(((a > 0) & (raw[:, i] > s.alpha_clamp)).sum())
        w = a * Tr
        C = C + w[:, None] * colors[i][None]
        if s.depth_mode == "planar":
            D = D + w * (z[i] + slope[i, 0] * dx[:, i] + slope[i, 1] * dy[:, i])
        else:
            D = D + w * z[i]
        Tr = Tr * (1 - a)
    color = C + Tr[:, None] * bg[None]
    return {
        "color": color.reshape(H, W, 3),
        "depth": D.reshape(H, W),
        "alpha": (1 - Tr).reshape(H, W),
        "n_clamped": torch.tensor(n_clamped),
        "n_stopped": done.sum(),
    }


def assert_close_reference(got: torch.Tensor, ref: torch.Tensor, atol: float, name: str) -> None:
    """Raise AssertionError with the worst deviation when ``|got - ref| > atol`` anywhere."""
    err = (got.detach().double() - ref.detach().double()).abs()
    worst = float(err.max()) if err.numel() else 0.0
    assert worst <= atol, f"{name}: max abs error {worst:.3e} > {atol:.1e}"


def relative_error(got: torch.Tensor | None, ref: torch.Tensor | None) -> float:
    """||got - ref|| / ||ref|| (0 when both are zero / None)."""
    if ref is None:
        ref = torch.zeros_like(got) if got is not None else torch.zeros(1)
    if got is None:
        got = torch.zeros_like(ref)
    num = float((got.double() - ref.double()).norm())
    den = float(ref.double().norm())
    if den == 0.0:
        return 0.0 if num == 0.0 else math.inf
    return num / den
