"""The ray-march kernel of the model view (:mod:`opengs_fusion.map.raycast`), compiled with numba.

One loop per ray over a dense TSDF copy: march from the near end of the search range until the trilinearly
interpolated TSDF changes sign from + to -, then a few secant steps onto the zero crossing. Empty space is crossed
in jumps: a block (``res`` voxels a side), or else a cell (``cell`` voxels a side), whose trilinear reads touch no
surface band is left in one step; inside a band the step is the TSDF value, at least half a voxel and at most the
truncation (the negative band behind a surface is a truncation thick, so none is stepped over). The Python API is
:func:`march_rays`, its arrays come from :func:`scatter_blocks`.

The rays are shared among numba's threads (``NUMBA_NUM_THREADS``, default: every core; its OpenMP layer, which may
be called from several Python threads at once). The first call in a process compiles the kernels (a few seconds);
``cache=True`` keeps the machine code next to this file (in ``__pycache__``) for later processes.
"""

from __future__ import annotations

import math
import os

import numba
import numpy as np

if "NUMBA_THREADING_LAYER" not in os.environ and "NUMBA_THREADING_LAYER_PRIORITY" not in os.environ:
    # OpenMP first: numba tries TBB first and warns when it finds an older TBB than it needs (one ships with other
    # packages in the same environment), then falls back to OpenMP anyway
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]


@numba.njit(cache=True, fastmath=True, nogil=True, error_model="numpy", inline="always")
def _phi(tsdf_obs: np.ndarray, obs: np.ndarray, X: int, Y: int, Z: int, ux: float, uy: float, uz: float,
         trunc: float) -> tuple[float, float]:
    """Trilinear TSDF (metres) at voxel coordinates (ux, uy, uz) (voxel centres at integers) and the observed
    share of its eight corners' weights (0: unobserved)."""
    x0, y0, z0 = int(math.floor(ux)), int(math.floor(uy)), int(math.floor(uz))
    if x0 < 0 or y0 < 0 or z0 < 0 or x0 >= X - 1 or y0 >= Y - 1 or z0 >= Z - 1:
        return trunc, 0.0
    fx, fy, fz = ux - x0, uy - y0, uz - z0
    gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
    b = (x0 * Y + y0) * Z + z0
    sy, sx = Z, Y * Z
    w000, w001, w010, w011 = gx * gy * gz, gx * gy * fz, gx * fy * gz, gx * fy * fz
    w100, w101, w110, w111 = fx * gy * gz, fx * gy * fz, fx * fy * gz, fx * fy * fz
    acc = (w000 * tsdf_obs[b] + w001 * tsdf_obs[b + 1] + w010 * tsdf_obs[b + sy] + w011 * tsdf_obs[b + sy + 1]
           + w100 * tsdf_obs[b + sx] + w101 * tsdf_obs[b + sx + 1] + w110 * tsdf_obs[b + sx + sy]
           + w111 * tsdf_obs[b + sx + sy + 1])
    den = (w000 * obs[b] + w001 * obs[b + 1] + w010 * obs[b + sy] + w011 * obs[b + sy + 1]
           + w100 * obs[b + sx] + w101 * obs[b + sx + 1] + w110 * obs[b + sx + sy] + w111 * obs[b + sx + sy + 1])
    if den <= 1e-3:
        return trunc, 0.0
    return acc / den * trunc, den


@numba.njit(cache=True, fastmath=True, nogil=True, error_model="numpy", inline="always")
def _color_at(color: np.ndarray, obs: np.ndarray, X: int, Y: int, Z: int, ux: float, uy: float, uz: float,
              out: np.ndarray) -> None:
    """Trilinear colour over the observed corners at voxel coordinates u into ``out`` [3] (0 if unobserved)."""
    x0, y0, z0 = int(math.floor(ux)), int(math.floor(uy)), int(math.floor(uz))
    out[0] = out[1] = out[2] = 0.0
    if x0 < 0 or y0 < 0 or z0 < 0 or x0 >= X - 1 or y0 >= Y - 1 or z0 >= Z - 1:
        return
    fx, fy, fz = ux - x0, uy - y0, uz - z0
    den = 0.0
    for i in range(2):
        wx = fx if i else 1.0 - fx
        for j in range(2):
            wxy = wx * (fy if j else 1.0 - fy)
            for k in range(2):
                idx = ((x0 + i) * Y + y0 + j) * Z + z0 + k
                w = wxy * (fz if k else 1.0 - fz) * obs[idx]
                den += w
                for ch in range(3):
                    out[ch] += w * color[ch, idx]
    if den > 1e-3:
        for ch in range(3):
            out[ch] /= den


@numba.njit(cache=True, fastmath=True, nogil=True, error_model="numpy", inline="always")
def _exit_t(ux: float, uy: float, uz: float, dx: float, dy: float, dz: float, n: int) -> float:
    """Ray-parameter distance from voxel-space point u (cells of n voxels cover [k n - 0.5, (k + 1) n - 0.5)) to
    the exit of its cell along the voxel-space direction d."""
    best = 1e30
    for u, du in ((ux, dx), (uy, dy), (uz, dz)):
        c = (u + 0.5) / n
        b = math.floor(c)
        if du > 1e-12:
            t = ((b + 1) - c) * n / du
        elif du < -1e-12:
            t = (b - c) * n / du
        else:
            continue
        if t < best:
            best = t
    return best


@numba.njit(cache=True, nogil=True, inline="always")
def _log2(n: int) -> int:
    k = 0
    while (1 << k) < n:
        k += 1
    return k


@numba.njit(cache=True, fastmath=True, nogil=True, error_model="numpy", parallel=True)
def _march_kernel(tsdf_obs: np.ndarray, obs: np.ndarray, dims: np.ndarray, cell_kind: np.ndarray,
                  block_kind: np.ndarray, cell: int, res: int, origin: np.ndarray, voxel: float, trunc: float,
                  o: np.ndarray, d: np.ndarray, L: np.ndarray, t_start: float, t_stop: float, max_steps: int,
                  refine_steps: int, max_residual: float, max_shift: float, min_coverage: float,
                  color: np.ndarray, out: np.ndarray, out_color: np.ndarray) -> None:
    X, Y, Z = dims[0], dims[1], dims[2]
    res_shift, cell_shift = _log2(res), _log2(cell)
    CX, CY, CZ = cell_kind.shape
    BX, BY, BZ = block_kind.shape
    half = 0.5 * voxel
    for r in numba.prange(d.shape[0]):  # rays are independent: one per thread at a time
        out[r] = 0.0
        # voxel-space origin and direction (per metre of z-depth)
        ox, oy, oz = o[0] / voxel - origin[0], o[1] / voxel - origin[1], o[2] / voxel - origin[2]
        dx, dy, dz = d[r, 0] / voxel, d[r, 1] / voxel, d[r, 2] / voxel
        # enter the box [-0.5, dims - 0.5)
        t0, t1 = t_start, t_stop
        ok = True
        for a in range(3):
            oa = (ox, oy, oz)[a]
            da = (dx, dy, dz)[a]
            hi = (X, Y, Z)[a] - 0.5
            if abs(da) < 1e-12:
                if oa < -0.5 or oa >= hi:
                    ok = False
                continue
            ta, tb = (-0.5 - oa) / da, (hi - oa) / da
            if ta > tb:
                ta, tb = tb, ta
            t0 = max(t0, ta + 1e-6)
            t1 = min(t1, tb)
        if not ok or t0 >= t1:
            continue
        t = t0
        prev_phi = -1.0  # no positive sample yet
        prev_t = t
        hit = 0.0
        for _ in range(max_steps):
            if t >= t1:
                break
            ux, uy, uz = ox + t * dx, oy + t * dy, oz + t * dz
            vx, vy, vz = int(math.floor(ux + 0.5)), int(math.floor(uy + 0.5)), int(math.floor(uz + 0.5))
            kind = 2
            n = cell
            if 0 <= vx < X and 0 <= vy < Y and 0 <= vz < Z:  # non-negative: shifts, not divisions
                bx, by, bz = vx >> res_shift, vy >> res_shift, vz >> res_shift
                if bx < BX and by < BY and bz < BZ and block_kind[bx, by, bz] > 0:
                    n = res
                    kind = block_kind[bx, by, bz]
                else:
                    cx, cy, cz = vx >> cell_shift, vy >> cell_shift, vz >> cell_shift
                    if cx < CX and cy < CY and cz < CZ:
                        kind = cell_kind[cx, cy, cz]
            phi, cov = _phi(tsdf_obs, obs, X, Y, Z, ux, uy, uz, trunc)
            ob = cov > 0.0
            if ob and phi < 0.0 and prev_phi > 0.0:
                hit = prev_t + prev_phi / (prev_phi - phi) * (t - prev_t)
                break
            if kind > 0:  # jump to the exit of the cell (or block)
                step = _exit_t(ux, uy, uz, dx, dy, dz, n) + 1e-6
                prev_phi = trunc if kind == 1 else -1.0
                prev_t = t + step
            else:
                step_m = min(max(phi, half), trunc) if ob else trunc
                step = step_m / L[r]
                prev_phi = phi if ob else -1.0
                prev_t = t
            t += step
        if hit <= 0.0:
            continue
        # secant steps onto the zero crossing of the trilinear TSDF
        if refine_steps > 0:
            ta = hit
            pa, _ = _phi(tsdf_obs, obs, X, Y, Z, ox + ta * dx, oy + ta * dy, oz + ta * dz, trunc)
            tb = hit + pa / L[r]  # as if the ray met the surface head-on
            pb, cov = _phi(tsdf_obs, obs, X, Y, Z, ox + tb * dx, oy + tb * dy, oz + tb * dz, trunc)
            for _ in range(refine_steps - 1):
                dt = tb - ta
                slope = (pb - pa) / dt if abs(dt) > 1e-6 else -L[r]
                slope = min(slope, -0.2 * L[r])  # the TSDF falls along a ray entering a surface
                ta, pa = tb, pb
                tb = min(max(tb - pb / slope, hit - max_shift), hit + max_shift)
                pb, cov = _phi(tsdf_obs, obs, X, Y, Z, ox + tb * dx, oy + tb * dy, oz + tb * dz, trunc)
            if cov < min_coverage or abs(pb) >= max_residual:
                continue
            hit = tb
        out[r] = hit
        if color.shape[1] > 0:
            _color_at(color, obs, X, Y, Z, ox + hit * dx, oy + hit * dy, oz + hit * dz, out_color[r])


def march_rays(tsdf_obs: np.ndarray, obs: np.ndarray, dims: np.ndarray, cell_kind: np.ndarray,
               block_kind: np.ndarray, cell: int, res: int, origin: np.ndarray, voxel: float, trunc: float,
               o: np.ndarray, d: np.ndarray, L: np.ndarray, depth_min: float, depth_max: float, max_steps: int,
               refine_steps: int, max_residual: float, max_shift: float, min_coverage: float,
               color: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """z-depth (and fused colour) of the first surface along each ray ``o + t d``.

    Args:
        tsdf_obs: float32 [X*Y*Z] normalised TSDF times the observed flag, C order over (x, y, z).
        obs: float32 [X*Y*Z] 1 where the voxel is observed. dims: int64 [3] (X, Y, Z).
        cell_kind: int8 [X/cell, Y/cell, Z/cell] 0 march, 1 jump (free space), 2 jump (unobserved).
        block_kind: int8 [X/res, Y/res, Z/res] the same for blocks (a block of kind 1 or 2 is left whole).
        origin: float64 [3] voxel index of dense voxel (0, 0, 0); voxel centres at integer multiples of ``voxel``.
        voxel, trunc: metres. o: float64 [3] camera centre, world. d: float64 [P, 3] world direction per metre
            of z-depth. L: float64 [P] ``|d|``. depth_min, depth_max: search range, z-depth metres.
        max_steps, refine_steps, max_residual, max_shift, min_coverage: as ``RaycastConfig``.
        color: float32 [3, X*Y*Z] fused colour times the observed flag, or None.
    Returns:
        (float64 [P] z-depth in metres, 0 where no surface was found; float32 [P, 3] trilinear colour at the hits,
        0 elsewhere, or None without ``color``).
    """
    for name, n in (("res", res), ("cell", cell)):
        if n < 1 or n & (n - 1):
            raise ValueError(f"march_rays: {name} must be a power of two, got {n}")
    out = np.zeros(d.shape[0], np.float64)
    col = np.zeros((3, 0), np.float32) if color is None else np.ascontiguousarray(color, np.float32)
    out_color = np.zeros((d.shape[0] if color is not None else 0, 3), np.float32)
    _march_kernel(np.ascontiguousarray(tsdf_obs, np.float32), np.ascontiguousarray(obs, np.float32),
                  np.asarray(dims, np.int64), np.ascontiguousarray(cell_kind, np.int8),
                  np.ascontiguousarray(block_kind, np.int8), int(cell), int(res), np.asarray(origin, np.float64),
                  float(voxel), float(trunc), np.asarray(o, np.float64), np.ascontiguousarray(d, np.float64),
                  np.ascontiguousarray(L, np.float64), float(depth_min), float(depth_max), int(max_steps),
                  int(refine_steps), float(max_residual), float(max_shift), float(min_coverage), col, out,
                  out_color)
    return out, (out_color if color is not None else None)


@numba.njit(cache=True, nogil=True, inline="always")
def _mark(vx: int, vy: int, vz: int, n: int, X: int, Y: int, Z: int, band: bool, seen: np.ndarray,
          banded: np.ndarray) -> None:
    """Flag the cells of ``n`` voxels a side that hold voxel (vx, vy, vz) or one of its neighbours."""
    for ax in range(max(vx - 1, 0) // n, min(vx + 1, X - 1) // n + 1):
        for ay in range(max(vy - 1, 0) // n, min(vy + 1, Y - 1) // n + 1):
            for az in range(max(vz - 1, 0) // n, min(vz + 1, Z - 1) // n + 1):
                seen[ax, ay, az] = True
                if band:
                    banded[ax, ay, az] = True


@numba.njit(cache=True, nogil=True)
def _scatter_kernel(keys: np.ndarray, active: np.ndarray, t_all: np.ndarray, w_all: np.ndarray,
                    c_all: np.ndarray, res: int, min_weight: float, cell: int, tsdf_obs: np.ndarray,
                    obs: np.ndarray, color: np.ndarray, cell_band: np.ndarray, cell_obs: np.ndarray,
                    block_band: np.ndarray, block_obs: np.ndarray) -> None:
    X, Y, Z = cell_band.shape[0] * cell, cell_band.shape[1] * cell, cell_band.shape[2] * cell
    has_color = c_all.shape[0] > 0
    for b in range(keys.shape[0]):
        blk = active[b]
        for z in range(res):
            for y in range(res):
                for x in range(res):
                    i = x + res * (y + res * z)  # Open3D's voxel order inside a block
                    if w_all[blk, i] < min_weight:
                        continue
                    vx, vy, vz = keys[b, 0] * res + x, keys[b, 1] * res + y, keys[b, 2] * res + z
                    idx = (vx * Y + vy) * Z + vz
                    tv = t_all[blk, i]
                    tsdf_obs[idx] = tv
                    obs[idx] = 1.0
                    if has_color:
                        for ch in range(3):
                            color[ch, idx] = c_all[blk, i, ch]
                    band = tv < 0.999
                    # a trilinear read reaches one voxel out: mark the cells and blocks of the neighbours
                    _mark(vx, vy, vz, cell, X, Y, Z, band, cell_obs, cell_band)
                    _mark(vx, vy, vz, res, X, Y, Z, band, block_obs, block_band)


def scatter_blocks(keys: np.ndarray, active: np.ndarray, t_all: np.ndarray, w_all: np.ndarray,
                   c_all: np.ndarray | None, nb: np.ndarray, res: int, min_weight: float, cell: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]:
    """Scatter voxel blocks into a dense grid and classify its cells for :func:`march_rays`.

    Args:
        keys: int64 [B, 3] block coordinates relative to the grid's first block (all within ``nb``).
        active: int64 [B] the blocks' rows in ``t_all`` / ``w_all`` / ``c_all``.
        t_all, w_all: float32 [N, res^3] normalised TSDF and weight per block (Open3D's voxel order x + res y +
            res^2 z). c_all: float32 [N, res^3, 3] colour in [0, 1], or None.
        nb: int64 [3] blocks per axis. min_weight: a voxel is observed with at least this weight.
        cell: cell edge in voxels (divides ``res``).
    Returns:
        tsdf_obs, obs: float32 [X*Y*Z] (C order over x, y, z; 0 where unobserved); color: float32 [3, X*Y*Z] or
        None; cell_kind int8 [X/cell, Y/cell, Z/cell] and block_kind int8 [X/res, Y/res, Z/res]: 0 a surface band
        within reach of a trilinear read, 1 observed free space only, 2 nothing observed.
    """
    X, Y, Z = (int(n) * res for n in nb)
    tsdf_obs = np.zeros(X * Y * Z, np.float32)
    obs = np.zeros(X * Y * Z, np.float32)
    color = np.zeros((3, X * Y * Z) if c_all is not None else (3, 0), np.float32)
    cell_band = np.zeros((X // cell, Y // cell, Z // cell), np.bool_)
    cell_obs = np.zeros_like(cell_band)
    block_obs = np.zeros((X // res, Y // res, Z // res), np.bool_)
    block_band = np.zeros_like(block_obs)
    _scatter_kernel(np.ascontiguousarray(keys, np.int64), np.ascontiguousarray(active, np.int64),
                    t_all, w_all, c_all if c_all is not None else np.zeros((0, 1, 3), np.float32), int(res),
                    float(min_weight), int(cell), tsdf_obs, obs, color, cell_band, cell_obs, block_band, block_obs)
    cell_kind = np.where(cell_band, 0, np.where(cell_obs, 1, 2)).astype(np.int8)
    block_kind = np.where(block_band, 0, np.where(block_obs, 1, 2)).astype(np.int8)
    return tsdf_obs, obs, (color if c_all is not None else None), cell_kind, block_kind
