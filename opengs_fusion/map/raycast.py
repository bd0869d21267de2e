"""Model views: the TSDF's surface ray-cast from a camera (depth, colour, normals), for the tracking stage.

The tracker never reaches into the map: it calls ``HybridMap.raycast(K, T_wc, width, height) -> ModelView``
(the map's single owner reads under its lock), which runs :func:`raycast_tsdf` on the map's
:class:`~opengs_fusion.map.tsdf.TSDFVolume`.

Open3D's ``VoxelBlockGrid.ray_cast`` marches each ray with nearest-voxel TSDF reads (the voxel index is truncated,
not rounded) and steps of at least one voxel. That is accurate at the millimetre voxels of Open3D's own SLAM
pipeline, but at the paper's 5 cm voxels its depth is off by up to a voxel: measured on the synthetic room
(ten fused frames, 320x240), the ray-cast minus the true depth had quartiles -4.3 / +3.4 cm and 5 / 95 % of
-10 / +6 cm, and frame-to-model ICP against it diverged within two frames. :func:`raycast_tsdf` therefore keeps
Open3D's hit as the starting point and moves it onto the zero crossing of the *trilinearly interpolated* TSDF (the
same interpolation as :meth:`TSDFVolume.lookup` with ``interpolate=True``) by three secant steps along the ray:
afterwards the quartiles were -0.3 / +0.7 cm.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d
import open3d.core as o3c

from opengs_fusion.map.tsdf import TSDFVolume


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
        weight_threshold: a voxel counts as a surface only with at least this fusion weight (assumption: 1.0, i.e.
            seen once; capped at the frames integrated so far so the first frame's surface is usable).
        refine_steps: secant steps onto the trilinear TSDF zero crossing after Open3D's hit (assumption: 3; see
            the module docstring; 0 keeps Open3D's depth).
        max_residual: after refinement, a pixel whose |TSDF| is still above this (metres) is dropped as "no
            surface" (assumption: 0.01, a fifth of a voxel; such pixels sit on silhouettes where the secant
            jumped to another surface).
        max_shift: largest move of a hit by the refinement along the ray, metres (assumption: 0.1, two voxels:
            Open3D's hit is off by at most about a voxel diagonal).
        retry_below: cast once more when fewer pixels than this fraction hit (assumption: 0.5; Open3D's first
            ray-cast in a process, and any that needs a larger range-map buffer than the one before, returns a
            partial image and logs "Could not generate full range map"; a view of a mapped room hits 70-95 %).
    """

    depth_min: float = 0.1
    depth_max: float = 8.0
    weight_threshold: float = 1.0
    refine_steps: int = 3
    max_residual: float = 0.01
    max_shift: float = 0.1
    retry_below: float = 0.5


class _DenseTSDF:
    """Trilinear TSDF reads (metres) from a dense copy of the blocks around the camera.

    The active blocks within ``radius`` of the camera centre are scattered into a dense voxel array over their
    bounding box once per ray-cast; a read is then eight gathers with computed indices and no hashing (trilinear,
    renormalised over the observed corners like :meth:`TSDFVolume.lookup` with ``interpolate=True``). Voxel centres
    are at integer multiples of the voxel size. Assumption: room-scale scenes (a 6 x 5 x 2.5 m room at 5 cm voxels
    is 0.3 M voxels, 2.4 MB). Plain numpy: on two shared cores, torch's threaded kernels on these [P]-sized arrays
    were 50-100x slower than single-threaded numpy.
    """

    def __init__(self, tsdf: TSDFVolume, center: np.ndarray, radius: float) -> None:
        c = tsdf.config
        res = c.block_resolution
        hm = tsdf.grid.hashmap()
        active = hm.active_buf_indices().to(o3c.int64).cpu().numpy()
        keys = hm.key_tensor()[o3c.Tensor(active)].cpu().numpy().astype(np.int64)
        block_m = res * c.voxel_size
        near = np.abs((keys + 0.5) * block_m - center).max(1) <= radius + block_m
        keys, active = keys[near], active[near]
        self.voxel = c.voxel_size
        self.trunc = c.truncation
        self.empty = keys.shape[0] == 0
        if self.empty:
            return
        lo = keys.min(0)
        nb = keys.max(0) - lo + 1
        k = keys - lo
        flat = (k[:, 0] * nb[1] + k[:, 1]) * nb[2] + k[:, 2]
        t_all = tsdf.grid.attribute("tsdf").cpu().numpy().reshape(-1, res**3)
        w_all = tsdf.grid.attribute("weight").cpu().numpy().reshape(-1, res**3)
        both = np.zeros((int(nb.prod()), 2, res**3), np.float32)
        obs = (w_all[active] > 0).astype(np.float32)
        both[flat, 0] = t_all[active] * obs
        both[flat, 1] = obs
        # [bx, by, bz, ch, z, y, x] (Open3D's voxel index is x + res y + res^2 z) -> [ch, X, Y, Z]
        v = both.reshape(int(nb[0]), int(nb[1]), int(nb[2]), 2, res, res, res).transpose(3, 0, 6, 1, 5, 2, 4)
        self.dims = (nb * res).astype(np.int64)
        v = np.ascontiguousarray(v).reshape(2, -1)
        self.tsdf_obs, self.obs = v[0], v[1]
        self.origin = lo * res  # voxel index of dense [0, 0, 0]

    def __call__(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TSDF at points ``p`` float64 [P, 3] (world, metres): (float64 [P] metres, bool [P] observed)."""
        P = p.shape[0]
        if self.empty or P == 0:
            return np.full(P, self.trunc), np.zeros(P, bool)
        u = p / self.voxel - self.origin
        v0 = np.floor(u)
        fr = (u - v0).astype(np.float32)
        v0 = v0.astype(np.int64)
        X, Y, Z = (int(d) for d in self.dims)
        inside = np.all((v0 >= 0) & (v0 < self.dims - 1), axis=1)
        v0 = np.where(inside[:, None], v0, 0)
        base = (v0[:, 0] * Y + v0[:, 1]) * Z + v0[:, 2]
        acc = np.zeros(P, np.float32)
        den = np.zeros(P, np.float32)
        for i in (0, 1):
            fx = fr[:, 0] if i else 1 - fr[:, 0]
            for j in (0, 1):
                fxy = fx * (fr[:, 1] if j else 1 - fr[:, 1])
                for k in (0, 1):
                    f = fxy * (fr[:, 2] if k else 1 - fr[:, 2])
                    idx = base + (i * Y + j) * Z + k
                    acc += f * self.tsdf_obs[idx]
                    den += f * self.obs[idx]
        observed = inside & (den > 1e-3)
        val = acc / np.maximum(den, 1e-6)
        return np.where(observed, val.astype(np.float64) * self.trunc, self.trunc), observed


def _refine_depth(tsdf: TSDFVolume, depth: np.ndarray, K: np.ndarray, T_wc: np.ndarray,
                  config: RaycastConfig) -> np.ndarray:
    """Move Open3D's hits onto the trilinear TSDF zero crossing along each ray (secant method).

    Args:
        depth: float32 [H, W] Open3D ray-cast z-depth (0 = no hit). K: the ray-cast intrinsics in Open3D's
            convention (pixel (u, v) is the ray through (u, v)). T_wc: the camera.
    Returns:
        float32 [H, W] refined z-depth, 0 where there was no hit or the refinement did not converge.
    """
    H, W = depth.shape
    flat = depth.reshape(-1)
    hit = np.flatnonzero(flat > 0)
    out = np.zeros(H * W, np.float32)
    if hit.size == 0:
        return out.reshape(H, W)
    v, u = np.divmod(hit, W)
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.size)], 1)  # z = 1
    d = d_cam @ T_wc[:3, :3].T  # world direction per metre of z-depth
    o = T_wc[:3, 3]
    L = np.linalg.norm(d, axis=1)  # metres along the ray per metre of z
    phi_of = _DenseTSDF(tsdf, o, config.depth_max)
    t0 = flat[hit].astype(np.float64)
    t_a = t0
    p_a, _ = phi_of(o + t0[:, None] * d)
    t_b = t0 + p_a / L  # first step as if the ray met the surface head-on
    p_b, ob = phi_of(o + t_b[:, None] * d)
    for _ in range(max(0, config.refine_steps - 1)):
        dt = t_b - t_a
        moved = np.abs(dt) > 1e-6
        slope = np.where(moved, (p_b - p_a) / np.where(moved, dt, 1.0), -L)
        slope = np.minimum(slope, -0.2 * L)  # the TSDF falls along a ray entering a surface
        t_a, p_a = t_b, p_b
        t_b = np.clip(t_b - p_b / slope, t0 - config.max_shift, t0 + config.max_shift)
        p_b, ob = phi_of(o + t_b[:, None] * d)
    good = ob & (np.abs(p_b) < config.max_residual)
    out[hit[good]] = t_b[good]
    return out.reshape(H, W)


def raycast_tsdf(tsdf: TSDFVolume, K: np.ndarray, T_wc: np.ndarray, width: int, height: int,
                 config: RaycastConfig | None = None, *, normals: bool = False) -> ModelView:
    """The TSDF's surface seen from a camera (see the module docstring for the refinement).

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
    g = tsdf.grid
    hm = g.hashmap()
    keys = hm.key_tensor()[hm.active_buf_indices().to(o3c.int64)]
    attrs = ["depth", "color"] + (["normal"] if normals else [])
    trunc_mult = tsdf.config.truncation / tsdf.config.voxel_size
    wt = min(c.weight_threshold, float(tsdf.frames_integrated))
    # Open3D's ray-cast shoots through integer pixel positions, its integration reads pixel floor(u): the ray
    # through our pixel centre u + 0.5 needs cx - 0.5 (else every view is off by half a pixel, a 2 mrad rotation
    # at 160x120 that the tracker then adds to every frame)
    K_o3d = np.asarray(K, np.float64).copy()
    K_o3d[0, 2] -= 0.5
    K_o3d[1, 2] -= 0.5
    intr = o3c.Tensor(K_o3d)
    extr = o3c.Tensor(np.linalg.inv(np.asarray(T_wc, np.float64)))
    r = g.ray_cast(keys, intr, extr, W, H, attrs, 1.0, c.depth_min, c.depth_max, wt, trunc_mult, 8)
    depth = np.ascontiguousarray(r["depth"].cpu().numpy().reshape(H, W), dtype=np.float32)
    if float((depth > 0).mean()) < c.retry_below:
        # Open3D sizes its range-map buffer from the previous call: a call that needs more leaves parts of the
        # image without a range (no hits there) and grows the buffer for the next one, so cast again
        r = g.ray_cast(keys, intr, extr, W, H, attrs, 1.0, c.depth_min, c.depth_max, wt, trunc_mult, 8)
        depth = np.ascontiguousarray(r["depth"].cpu().numpy().reshape(H, W), dtype=np.float32)
    if c.refine_steps > 0:
        depth = _refine_depth(tsdf, depth, K_o3d, np.asarray(T_wc, np.float64), c)
    valid = depth > 0
    color = np.where(valid[..., None], r["color"].cpu().numpy().reshape(H, W, 3), 0.0).astype(np.float32)
    normal = None
    if normals:
        n = r["normal"].cpu().numpy().reshape(H, W, 3)
        ok = valid[..., None] & np.all(np.isfinite(n), axis=-1, keepdims=True)
        normal = np.where(ok, n, 0.0).astype(np.float32)
    return ModelView(depth=depth, color=np.clip(color, 0.0, 1.0), normal=normal)


def quiet_open3d() -> None:
    """Silence Open3D's info/warning chatter (the ray-cast logs each range-map reallocation)."""
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
