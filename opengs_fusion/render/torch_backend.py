"""Pure PyTorch rasteriser backend (fallback and test oracle), differentiable by autograd.

Same semantics as ``opengs_fusion.render.api``. The projection runs in float64 (cheap, per Gaussian); compositing
runs in float32 per tile: Gaussians are binned into ``tile_size`` tiles in depth order, tiles with similar list
lengths are batched into chunks of at most ``_CHUNK_ELEMS`` (tile, Gaussian, pixel) triples, and every chunk is
wrapped in ``torch.utils.checkpoint`` so the autograd graph keeps only the chunk inputs: peak memory is bounded by
one chunk's temporaries (~16 float32 arrays of ``_CHUNK_ELEMS``) plus per-entry inputs, not by the whole image.

Front-to-back compositing is expressed without a per-Gaussian loop: with T_incl = cumprod(1 - a) along the depth
list, the contributions kept are exactly those with T_incl > t_min (transmittance is monotone, so the first one that
would cross t_min and all later ones are dropped), and the weight of a kept one is a * T_excl.

``RasterSettings.depth_mode="planar"``: the blended depth of an entry is z + s . (p - mu2d) with the per-Gaussian
slope s computed in ``project`` (float64, differentiable) and applied per pixel in the chunk (float32).
"""

from __future__ import annotations

import dataclasses

import torch
from torch.utils.checkpoint import checkpoint

from opengs_fusion.map.gaussians import quat_to_rotmat as unit_quat_to_rotmat
from opengs_fusion.render.api import Camera, GaussianInputs, RasterSettings, RenderOutput

_CHUNK_ELEMS = 1 << 21  # assumption: ~2M (tile, gaussian, pixel) triples per chunk (~130 MB of temporaries)


@dataclasses.dataclass
class Projected:
    """Per-Gaussian projection, float64 (differentiable) unless noted.

    Attributes:
        u, v: [N] 2D mean, pixels (pixel (i, j) has centre (j + 0.5, i + 0.5)).
        conic: [N, 3] inverse 2D covariance (A, B, C) = [[A, B], [B, C]], px^-2.
        z: [N] camera-frame depth of the mean, metres.
        slope: [N, 2] planar-depth slope s = Sigma2D^-1 (J W) Sigma3D W[2, :]^T, metres / px (depth at pixel p is
            z + s . (p - (u, v)) in ``depth_mode="planar"``; see ``api.py``).
        kk: [N] squared extent in standard deviations (no grad).
        rect: [N, 4] int64 inclusive pixel box (x0, x1, y0, y1); rows of culled Gaussians are -1.
        visible: [N] bool.
    """

    u: torch.Tensor
    v: torch.Tensor
    conic: torch.Tensor
    z: torch.Tensor
    slope: torch.Tensor
    kk: torch.Tensor
    rect: torch.Tensor
    visible: torch.Tensor


def clamp_xy(xz: torch.Tensor, yz: torch.Tensor, fx, fy, cx, cy, W: int, H: int) -> tuple[torch.Tensor, torch.Tensor]:
    """x/z and y/z clamped to the frustum widened by 30 % of the half-FOV (3DGS / gsplat), for the Jacobian only."""
    tanx, tany = 0.5 * W / fx, 0.5 * H / fy
    return (
        torch.clamp(xz, min=-(cx / fx + 0.3 * tanx), max=(W - cx) / fx + 0.3 * tanx),
        torch.clamp(yz, min=-(cy / fy + 0.3 * tany), max=(H - cy) / fy + 0.3 * tany),
    )


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """[N, 4] quaternions (w, x, y, z), normalised here (differentiably) -> [N, 3, 3] rotations
    (``map.gaussians.quat_to_rotmat`` of the normalised quaternions)."""
    return unit_quat_to_rotmat(q / q.norm(dim=-1, keepdim=True).clamp_min(1e-30))


def project(g: GaussianInputs, camera: Camera, settings: RasterSettings) -> Projected:
    """EWA projection of N Gaussians (float64; ``g.colors`` unused). See ``Projected`` for the outputs."""
    means, quats, scales, opacities = g.means, g.quats, g.scales, g.opacities
    d64 = torch.float64
    dev = means.device
    K = camera.K.detach().to(dev, d64)
    T = camera.T_cw.detach().to(dev, d64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    W, H = camera.width, camera.height
    m = means.to(d64)
    pc = m @ T[:3, :3].T + T[:3, 3]
    x, y, z = pc.unbind(-1)
    o = opacities.detach().to(d64)
    in_front = z > settings.near
    zs = torch.where(in_front, z, torch.ones_like(z))
    Rm = quat_to_rotmat(quats.to(d64))
    M = Rm * scales.to(d64)[:, None, :]
    Sigma = M @ M.transpose(1, 2)
    zero = torch.zeros_like(zs)
    txz, tyz = clamp_xy(x / zs, y / zs, fx, fy, cx, cy, W, H)
    J = torch.stack([fx / zs, zero, -fx * txz / zs, zero, fy / zs, -fy * tyz / zs], -1).reshape(-1, 2, 3)
    JW = J @ T[:3, :3]
    cov = JW @ Sigma @ JW.transpose(1, 2)
    a = cov[:, 0, 0] + settings.eps2d
    b = cov[:, 0, 1]
    c = cov[:, 1, 1] + settings.eps2d
    det = a * c - b * b
    ok = in_front & (o >= settings.min_alpha) & (det > 0) & (a > 0) & (c > 0)
    dets = torch.where(ok, det, torch.ones_like(det))
    conic = torch.stack([c / dets, -b / dets, a / dets], -1)
    bz = JW @ Sigma @ T[2, :3]  # [N, 2] covariance of the projected pixel coordinates with camera z
    slope = torch.stack(
        [conic[:, 0] * bz[:, 0] + conic[:, 1] * bz[:, 1], conic[:, 1] * bz[:, 0] + conic[:, 2] * bz[:, 1]], -1
    )
    u = fx * x / zs + cx
    v = fy * y / zs + cy
    with torch.no_grad():
        k = torch.sqrt(torch.clamp(2 * torch.log(o.clamp_min(1e-300) / settings.min_alpha), min=0.0))
        k = torch.clamp(k, max=settings.extent_sigma)
        kk = k * k
        ad, cd = a.detach().clamp_min(0), c.detach().clamp_min(0)
        rx, ry = k * torch.sqrt(ad), k * torch.sqrt(cd)
        ud, vd = u.detach(), v.detach()
        mx = 1e-3 + 1e-6 * ud.abs() + 1e-6 * rx
        my = 1e-3 + 1e-6 * vd.abs() + 1e-6 * ry
        fx0, fx1 = torch.ceil(ud - rx - 0.5 - mx), torch.floor(ud + rx - 0.5 + mx)
        fy0, fy1 = torch.ceil(vd - ry - 0.5 - my), torch.floor(vd + ry - 0.5 + my)
        ok = ok & torch.isfinite(ud) & torch.isfinite(vd)
        ok = ok & (fx0 <= W - 1) & (fx1 >= 0) & (fy0 <= H - 1) & (fy1 >= 0)
        ok = ok & torch.isfinite(conic.detach()).all(-1)
        fin = torch.where(ok[:, None], torch.stack([fx0, fx1, fy0, fy1], -1), torch.zeros(1, 4, dtype=d64, device=dev))
        lim = torch.tensor([W - 1, W - 1, H - 1, H - 1], dtype=d64, device=dev)
        rect = torch.minimum(fin.clamp_min(0), lim).long()
        rect = torch.where(ok[:, None], rect, torch.full_like(rect, -1))
    return Projected(u=u, v=v, conic=conic, z=z, slope=slope, kk=kk, rect=rect, visible=ok)


def bin_tiles(proj: Projected, width: int, height: int, tile: int) -> tuple[torch.Tensor, torch.Tensor, int, int]:
    """Per-tile Gaussian lists in depth order.

    Returns:
        entries: [E] int64 Gaussian index of each (tile, Gaussian) pair, grouped by tile, depth-sorted within a tile.
        offsets: [ntiles + 1] int64 start of each tile's list in ``entries``.
        ntx, nty: tile grid size.
    """
    dev = proj.z.device
    ntx, nty = (width + tile - 1) // tile, (height + tile - 1) // tile
    vis = torch.nonzero(proj.visible).squeeze(1)
    zv = proj.z.detach()[vis]
    vis = vis[torch.sort(zv, stable=True).indices]  # depth order, ties by index
    r = proj.rect[vis]
    tx0, tx1, ty0, ty1 = r[:, 0] // tile, r[:, 1] // tile, r[:, 2] // tile, r[:, 3] // tile
    nx = tx1 - tx0 + 1
    cnt = nx * (ty1 - ty0 + 1)
    g = torch.repeat_interleave(vis, cnt)
    start = torch.repeat_interleave(torch.cumsum(cnt, 0) - cnt, cnt)
    k = torch.arange(g.shape[0], device=dev) - start
    nxr = torch.repeat_interleave(nx, cnt)
    tid = (torch.repeat_interleave(ty0, cnt) + k // nxr) * ntx + torch.repeat_interleave(tx0, cnt) + k % nxr
    order = torch.sort(tid, stable=True).indices
    entries = g[order]
    counts = torch.bincount(tid, minlength=ntx * nty)
    offsets = torch.zeros(ntx * nty + 1, dtype=torch.long, device=dev)
    offsets[1:] = torch.cumsum(counts, 0)
    return entries, offsets, ntx, nty


def _composite_chunk(
    ul: torch.Tensor,
    vl: torch.Tensor,
    conic: torch.Tensor,
    opac: torch.Tensor,
    col: torch.Tensor,
    z: torch.Tensor,
    kk: torch.Tensor,
    valid: torch.Tensor,
    pix: torch.Tensor,
    alpha_clamp: float,
    min_alpha: float,
    t_min: float,
    slope: torch.Tensor | None = None,
) -> torch.Tensor:
    """Composite B tiles of L padded entries over P pixels.

    Args: ul, vl [B, L] tile-local 2D means (px); conic [B, L, 3]; opac, z, kk [B, L]; col [B, L, 3];
        valid [B, L] bool (padding False); pix [P, 2] tile-local pixel centres (x, y); slope [B, L, 2] planar-depth
        slopes (m / px) or None for centre depth. All float32.
    Returns: [B, P, 5] = colour sum without background (3), depth sum, T_final.
    """
    dx = pix[None, None, :, 0] - ul[..., None]  # [B, L, P]
    dy = pix[None, None, :, 1] - vl[..., None]
    A, Bc, C = conic[..., 0:1], conic[..., 1:2], conic[..., 2:3]
    power = 0.5 * (A * dx * dx + C * dy * dy) + Bc * dx * dy
    alpha = torch.clamp(opac[..., None] * torch.exp(-power), max=alpha_clamp)
    mask = valid[..., None] & (2 * power <= kk[..., None]) & (alpha >= min_alpha)
    alpha = torch.where(mask, alpha, torch.zeros_like(alpha))
    t_incl = torch.cumprod(1 - alpha, dim=1)
    t_excl = torch.cat([torch.ones_like(t_incl[:, :1]), t_incl[:, :-1]], dim=1)
    alpha = torch.where(t_incl > t_min, alpha, torch.zeros_like(alpha))
    w = alpha * t_excl
    csum = torch.einsum("blp,blc->bpc", w, col)
    if slope is None:
        dsum = (w * z[..., None]).sum(1)
    else:
        dsum = (w * (z[..., None] + slope[..., 0:1] * dx + slope[..., 1:2] * dy)).sum(1)
    t_final = torch.prod(1 - alpha, dim=1)
    return torch.cat([csum, dsum[..., None], t_final[..., None]], -1)


def render_torch(g: GaussianInputs, camera: Camera, settings: RasterSettings) -> RenderOutput:
    """Render with pure PyTorch (inputs already validated). See ``opengs_fusion.render.api``."""
    W, H, ts = camera.width, camera.height, settings.tile_size
    dev = g.means.device
    f32 = torch.float32
    proj = project(g, camera, settings)
    entries, offsets, ntx, nty = bin_tiles(proj, W, H, ts)
    ntiles, P = ntx * nty, ts * ts
    jj, ii = torch.meshgrid(torch.arange(ts, device=dev), torch.arange(ts, device=dev), indexing="xy")
    pix = torch.stack([jj.reshape(-1), ii.reshape(-1)], -1).to(f32) + 0.5  # [P, 2] (x, y), row-major

    counts = offsets[1:] - offsets[:-1]
    tiles = torch.nonzero(counts).squeeze(1)
    tiles = tiles[torch.sort(counts[tiles], stable=True).indices]
    out = torch.zeros(ntiles, P, 5, dtype=f32, device=dev)
    out[:, :, 4] = 1.0
    tile_x0 = ((torch.arange(ntiles, device=dev) % ntx) * ts).to(torch.float64)
    tile_y0 = ((torch.arange(ntiles, device=dev) // ntx) * ts).to(torch.float64)
    cnt_list = counts[tiles].tolist()
    tiles_list = tiles.tolist()
    conic32, opac32, col32, z32 = proj.conic.to(f32), g.opacities.to(f32), g.colors.to(f32), proj.z.to(f32)
    kk32 = proj.kk.to(f32)
    slope32 = proj.slope.to(f32) if settings.depth_mode == "planar" else None
    results: list[torch.Tensor] = []
    idx_done: list[torch.Tensor] = []
    i = 0
    while i < len(tiles_list):
        j = i + 1
        while j < len(tiles_list) and (j - i + 1) * cnt_list[j] * P <= _CHUNK_ELEMS:
            j += 1
        L = cnt_list[j - 1]
        tb = torch.tensor(tiles_list[i:j], device=dev)
        ar = torch.arange(L, device=dev)
        valid = ar[None] < counts[tb][:, None]
        gi = entries[(offsets[tb][:, None] + ar[None]).clamp(max=max(entries.shape[0] - 1, 0))]
        gi = torch.where(valid, gi, torch.zeros_like(gi))
        ul = (proj.u[gi] - tile_x0[tb][:, None]).to(f32)
        vl = (proj.v[gi] - tile_y0[tb][:, None]).to(f32)
        args = (ul, vl, conic32[gi], opac32[gi], col32[gi], z32[gi], kk32[gi], valid, pix)
        consts = (settings.alpha_clamp, settings.min_alpha, settings.t_min)
        slope_gi = None if slope32 is None else slope32[gi]
        if torch.is_grad_enabled():
            res = checkpoint(_composite_chunk, *args, *consts, slope_gi, use_reentrant=False)
        else:
            res = _composite_chunk(*args, *consts, slope_gi)
        results.append(res)
        idx_done.append(tb)
        i = j
    if results:
        out = out.index_copy(0, torch.cat(idx_done), torch.cat(results))
    img = out.reshape(nty, ntx, ts, ts, 5).permute(0, 2, 1, 3, 4).reshape(nty * ts, ntx * ts, 5)[:H, :W]
    bg = torch.tensor(settings.background, dtype=f32, device=dev)
    t_final = img[..., 4]
    color = img[..., :3] + t_final[..., None] * bg
    return RenderOutput(color=color, depth=img[..., 3], alpha=1 - t_final)
