"""Model views: the TSDF's surface ray-cast from a camera (depth, colour, normals), for the tracking stage.

The tracker never reaches into the map: it calls ``HybridMap.raycast(K, T_wc, width, height) -> ModelView``
(the map's single owner reads under its lock), which runs :func:`raycast_tsdf` on the map's
:class:`~opengs_fusion.map.tsdf.TSDFVolume`.

The ray-cast is our own, in numpy, over a dense copy of the blocks around the camera (:class:`_DenseTSDF`):
each ray marches from ``depth_min`` (:func:`_march`), jumping over unallocated blocks to their exit (no surface can
lie inside one: Open3D allocates every block within the truncation band of an observed point) and stepping by the
TSDF value inside allocated ones, until the trilinearly interpolated TSDF changes sign from + to -; then three
secant steps move the hit onto the zero crossing (:func:`_refine_depth`). Open3D's ``VoxelBlockGrid.ray_cast`` is
not used: in Open3D 0.20 it can spin without end on a growing map, and at 5 cm voxels its nearest-voxel reads put
the surface up to a voxel off (docs/decisions.md, "Tracking").
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d
import open3d.core as o3c

from opengs_fusion.map.raymarch import march_rays, scatter_blocks
from opengs_fusion.map.tsdf import TSDFVolume

COLOR_SCALE = 1.0 / 255.0
"""Open3D fuses colour on a 0-255 scale (it scales a float image in [0, 1] up); this brings it back to [0, 1]."""


@dataclasses.dataclass
class ModelView:
    """The model seen from one camera.

    Attributes:
        depth: float32 [H, W] z-depth in metres along the camera's optical axis, 0 = no surface.
        color: float32 [H, W, 3] fused RGB in [0, 1] (0 where no surface).
        normal: float32 [H, W, 3] unit surface normals in the *camera* frame (pointing away from the camera, as
            Open3D returns them), 0 where no surface or no gradient; None when the caller did not ask for normals.
    """

    depth: np.ndarray
    color: np.ndarray
    normal: np.ndarray | None = None

    @property
    def valid_fraction(self) -> float:
        """Fraction of pixels with a model surface."""
        return float((self.depth > 0).mean()) if self.depth.size else 0.0


@dataclasses.dataclass
class RaycastConfig:
    """Ray-cast settings.

    Attributes:
        depth_min: nearest surface returned, metres (assumption: 0.1, the Open3D default; below any RGB-D sensor's
            range).
        depth_max: farthest surface, metres (assumption: 8.0, as ``TSDFConfig.depth_max``).
        weight_threshold: a voxel counts as observed only with at least this fusion weight (assumption: 1.0, i.e.
            seen once; capped at the frames integrated so far so the first frame's surface is usable).
        max_steps: most march steps per ray (assumption: 400; a ray crossing an 8 m room through allocated blocks
            at the smallest step, half a voxel, needs 320).
        refine_steps: secant steps onto the trilinear TSDF zero crossing after the march's hit (assumption: 3; 0
            keeps the march's linear interpolation between the last two samples).
        cell: edge of the empty-space cells, voxels, a power of two (assumption: 4, two per block edge; a cell whose
            trilinear reads touch no surface band is crossed in one step).
        max_residual: after refinement, a pixel whose |TSDF| is still above this (metres) is dropped as "no
            surface" (assumption: 0.01, a fifth of a voxel; such pixels sit on silhouettes where the secant
            jumped to another surface).
        max_shift: largest move of a hit by the refinement along the ray, metres (assumption: 0.1, two voxels).
        min_coverage: a hit needs this share of its trilinear weight on observed voxels (assumption: 0.9: a zero
            crossing renormalised over few observed corners sits on the edge of what was seen and is noisy; 0.9
            tracked best of 0.75 / 0.9 / 0.999, docs/decisions.md "Tracking").
    """

    depth_min: float = 0.1
    depth_max: float = 8.0
    weight_threshold: float = 1.0
    max_steps: int = 400
    refine_steps: int = 3
    max_residual: float = 0.01
    max_shift: float = 0.1
    min_coverage: float = 0.9
    cell: int = 4


def _in_view(keys: np.ndarray, block_m: float, K: np.ndarray, T_wc: np.ndarray, width: int, height: int
             ) -> np.ndarray:
    """bool [B]: blocks (int64 [B, 3] block coordinates, ``block_m`` metres a side) that may touch the view of a
    camera (K float64 [3, 3] pixels, T_wc float64 [4, 4] camera-to-world): in front of it, or around it, and
    inside the image widened by the block's radius at its depth."""
    r = 0.5 * np.sqrt(3.0) * block_m
    pc = ((keys + 0.5) * block_m - T_wc[:3, 3]) @ T_wc[:3, :3]  # block centres, camera frame
    z = pc[:, 2]
    zc = np.maximum(z, 1e-6)
    xn, yn = pc[:, 0] / zc, pc[:, 1] / zc
    u, v = K[0, 0] * xn + K[0, 2], K[1, 1] * yn + K[1, 2]
    # a point of the block (within r of its centre, depth >= z - r) projects within this of the centre's projection
    near_z = np.maximum(z - r, 1e-6)
    mu, mv = K[0, 0] * r * (1 + np.abs(xn)) / near_z, K[1, 1] * r * (1 + np.abs(yn)) / near_z
    inside = (u > -mu) & (u < width + mu) & (v > -mv) & (v < height + mv)
    return (z > -r) & (inside | (z < 2 * r))  # a block at the camera can cover any pixel


class _DenseTSDF:
    """A dense copy of the blocks in view (TSDF, observed flags; colour stays in the map's buffer and is read at the
    hits through ``block_row``) and trilinear TSDF reads from it.

    The active blocks within ``radius`` of the camera centre are scattered into a dense voxel array over their
    bounding box once per ray-cast; a read is then eight gathers with computed indices and no hashing (trilinear,
    renormalised over the observed corners like :meth:`TSDFVolume.lookup` with ``interpolate=True``; a corner is
    observed with weight >= ``min_weight``). Voxel centres are at integer multiples of the voxel size.
    Assumption: room-scale scenes (a 6 x 5 x 2.5 m room at 5 cm voxels is 0.3 M voxels, 1.2 MB a channel). The
    scatter and the march (with the colour at the hits) are numba kernels (:mod:`~opengs_fusion.map.raymarch`);
    the reads here (for normals at the hits) are plain numpy.
    """

    def __init__(self, tsdf: TSDFVolume, center: np.ndarray, radius: float, min_weight: float = 1e-6,
                 color: bool = False, cell: int = 4,
                 view: tuple[np.ndarray, np.ndarray, int, int] | None = None) -> None:
        c = tsdf.config
        res = c.block_resolution
        hm = tsdf.grid.hashmap()
        active = hm.active_buf_indices().to(o3c.int64).cpu().numpy()
        keys = hm.key_tensor()[o3c.Tensor(active)].cpu().numpy().astype(np.int64).reshape(-1, 3)
        block_m = res * c.voxel_size
        near = np.abs((keys + 0.5) * block_m - center).max(1) <= radius + block_m
        if view is not None:
            near &= _in_view(keys, block_m, *view)
        keys, active = keys[near], active[near]
        self.voxel = c.voxel_size
        self.trunc = c.truncation
        self.res = res
        self.empty = keys.shape[0] == 0
        self.has_color = False
        self.color_all: np.ndarray | None = None
        if self.empty:
            return
        lo = keys.min(0)
        self.nb = keys.max(0) - lo + 1
        self.dims = (self.nb * res).astype(np.int64)
        self.cell = cell if cell > 0 and res % cell == 0 else res
        self.has_color = color and c.integrate_color
        t_all = tsdf.grid.attribute("tsdf").cpu().numpy().reshape(-1, res**3)
        w_all = tsdf.grid.attribute("weight").cpu().numpy().reshape(-1, res**3)
        # the colour stays in the map's buffer (a view, read at the hits only)
        self.color_all = tsdf.grid.attribute("color").cpu().numpy().reshape(-1, res**3, 3) if self.has_color else None
        self.tsdf_obs, self.obs, self.block_row, self.cell_kind, self.block_kind = scatter_blocks(
            keys - lo, active, t_all, w_all, self.nb, res, min_weight, self.cell)
        self.origin = lo * res  # voxel index of dense [0, 0, 0]

    def _corners(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Base index int64 [P], fractions float32 [P, 3] and inside-mask bool [P] of the trilinear cell of ``p``."""
        u = p / self.voxel - self.origin
        v0 = np.floor(u)
        fr = (u - v0).astype(np.float32)
        v0 = v0.astype(np.int64)
        X, Y, Z = (int(d) for d in self.dims)
        inside = np.all((v0 >= 0) & (v0 < self.dims - 1), axis=1)
        v0 = np.where(inside[:, None], v0, 0)
        return (v0[:, 0] * Y + v0[:, 1]) * Z + v0[:, 2], fr, inside

    def _gather(self, base: np.ndarray, fr: np.ndarray, arrays: list[np.ndarray]) -> list[np.ndarray]:
        _, Y, Z = (int(d) for d in self.dims)
        acc = [np.zeros(base.shape[0], np.float32) for _ in arrays]
        for i in (0, 1):
            fx = fr[:, 0] if i else 1 - fr[:, 0]
            for j in (0, 1):
                fxy = fx * (fr[:, 1] if j else 1 - fr[:, 1])
                for k in (0, 1):
                    f = fxy * (fr[:, 2] if k else 1 - fr[:, 2])
                    idx = base + (i * Y + j) * Z + k
                    for a, arr in zip(acc, arrays):
                        a += f * arr[idx]
        return acc

    def __call__(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TSDF at points ``p`` float64 [P, 3] (world, metres): (float64 [P] metres, bool [P] observed)."""
        P = p.shape[0]
        if self.empty or P == 0:
            return np.full(P, self.trunc), np.zeros(P, bool)
        base, fr, inside = self._corners(p)
        acc, den = self._gather(base, fr, [self.tsdf_obs, self.obs])
        observed = inside & (den > 1e-3)
        val = acc / np.maximum(den, 1e-6)
        return np.where(observed, val.astype(np.float64) * self.trunc, self.trunc), observed



def _normals(dense: _DenseTSDF, p: np.ndarray, R_wc: np.ndarray) -> np.ndarray:
    """Unit TSDF gradients at ``p`` float64 [P, 3] by central differences (half a voxel), in the camera frame,
    pointing away from the camera (Open3D's convention): float32 [P, 3], 0 where the gradient is unobserved."""
    h = 0.5 * dense.voxel
    g = np.zeros_like(p)
    ok = np.ones(p.shape[0], bool)
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        fp, op = dense(p + e)
        fm, om = dense(p - e)
        g[:, a] = fp - fm
        ok &= op & om
    n = np.linalg.norm(g, axis=1)
    ok &= n > 1e-9
    g = np.where(ok[:, None], -g / np.maximum(n, 1e-12)[:, None], 0.0)  # the TSDF grows towards the camera
    return (g @ R_wc).astype(np.float32)  # world -> camera: R_wc^T g, written for row vectors


def raycast_tsdf(tsdf: TSDFVolume, K: np.ndarray, T_wc: np.ndarray, width: int, height: int,
                 config: RaycastConfig | None = None, *, normals: bool = False) -> ModelView:
    """The TSDF's surface seen from a camera (:func:`~opengs_fusion.map.raymarch.march_rays` on a dense copy).

    Args:
        tsdf: the volume (not modified; the caller holds the map's lock).
        K: float64 [3, 3] intrinsics for ``width`` x ``height`` in the project's convention (pixel (u, v) covers
            [u, u+1) x [v, v+1), as ``Frame.K``; the view's pixel (u, v) is the ray through its centre).
        T_wc: float64 [4, 4] camera-to-world.
        config: ray-cast settings (None = defaults).
        normals: also return camera-frame normals.
    Returns:
        :class:`ModelView`; all-zero when the volume is empty.
    """
    c = config or RaycastConfig()
    H, W = int(height), int(width)
    empty = ModelView(np.zeros((H, W), np.float32), np.zeros((H, W, 3), np.float32),
                      np.zeros((H, W, 3), np.float32) if normals else None)
    if tsdf.num_blocks() == 0 or tsdf.frames_integrated == 0:
        return empty
    K = np.asarray(K, np.float64)
    T_wc = np.asarray(T_wc, np.float64)
    o = T_wc[:3, 3]
    wt = min(c.weight_threshold, float(tsdf.frames_integrated))
    dense = _DenseTSDF(tsdf, o, c.depth_max, min_weight=wt, color=True, cell=c.cell, view=(K, T_wc, W, H))
    if dense.empty:
        return empty
    v, u = np.divmod(np.arange(H * W), W)
    d_cam = np.stack([(u + 0.5 - K[0, 2]) / K[0, 0], (v + 0.5 - K[1, 2]) / K[1, 1], np.ones(u.size)], 1)
    d = d_cam @ T_wc[:3, :3].T  # world direction per metre of z-depth
    L = np.linalg.norm(d, axis=1)
    t, rgb = march_rays(dense.tsdf_obs, dense.obs, dense.dims, dense.cell_kind, dense.block_kind, dense.cell,
                        dense.res, dense.origin, dense.voxel, dense.trunc, o, d, L, c.depth_min, c.depth_max,
                        c.max_steps, c.refine_steps, c.max_residual, c.max_shift, c.min_coverage, dense.color_all,
                        dense.block_row, COLOR_SCALE)
    hit = np.flatnonzero(t > 0)
    depth = np.zeros(H * W, np.float32)
    depth[hit] = t[hit]
    color = rgb if rgb is not None else np.zeros((H * W, 3), np.float32)
    p = o + t[hit, None] * d[hit]
    normal = None
    if normals:
        normal = np.zeros((H * W, 3), np.float32)
        normal[hit] = _normals(dense, p, T_wc[:3, :3])
        normal = normal.reshape(H, W, 3)
    return ModelView(depth=depth.reshape(H, W), color=np.clip(color.reshape(H, W, 3), 0.0, 1.0), normal=normal)


def quiet_open3d() -> None:
    """Silence Open3D's info/warning chatter."""
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
