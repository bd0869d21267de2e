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
def _color_at(c_all: np.ndarray, block_row: np.ndarray, res_shift: int, color_scale: float, obs: np.ndarray,
              X: int, Y: int, Z: int, ux: float, uy: float, uz: float, out: np.ndarray) -> None:
    """Trilinear colour over the observed corners at voxel coordinates u into ``out`` [3] (0 if unobserved), read
    from the map's block buffer (``c_all`` [N, res^3, 3] times ``color_scale``; ``block_row`` [BX, BY, BZ] the
    buffer row of each dense block): only the hits need colour, so none is copied into the dense grid."""
    x0, y0, z0 = int(math.floor(ux)), int(math.floor(uy)), int(math.floor(uz))
    out[0] = out[1] = out[2] = 0.0
    if x0 < 0 or y0 < 0 or z0 < 0 or x0 >= X - 1 or y0 >= Y - 1 or z0 >= Z - 1:
        return
    fx, fy, fz = ux - x0, uy - y0, uz - z0
    res = 1 << res_shift
    m = res - 1
    den = 0.0
    for i in range(2):
        wx = fx if i else 1.0 - fx
        for j in range(2):
            wxy = wx * (fy if j else 1.0 - fy)
            for k in range(2):
                vx, vy, vz = x0 + i, y0 + j, z0 + k
                idx = (vx * Y + vy) * Z + vz
                if obs[idx] <= 0.0:
                    continue
                w = wxy * (fz if k else 1.0 - fz)
                row = block_row[vx >> res_shift, vy >> res_shift, vz >> res_shift]
                off = (vx & m) + res * ((vy & m) + res * (vz & m))  # Open3D's voxel order inside a block
                den += w
                for ch in range(3):
                    out[ch] += w * c_all[row, off, ch]
    if den > 1e-3:
        for ch in range(3):
            out[ch] *= color_scale / den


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
                  c_all: np.ndarray, block_row: np.ndarray, color_scale: float, out: np.ndarray,
                  out_color: np.ndarray) -> None:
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
            if kind > 0:  # no band within reach (no sign change here): jump to the exit of the cell (or block)
                step = _exit_t(ux, uy, uz, dx, dy, dz, n) + 1e-6
                prev_phi = trunc if kind == 1 else -1.0
                prev_t = t + step
                t += step
                continue
            phi, cov = _phi(tsdf_obs, obs, X, Y, Z, ux, uy, uz, trunc)
            ob = cov > 0.0
            if ob and phi < 0.0 and prev_phi > 0.0:
                hit = prev_t + prev_phi / (prev_phi - phi) * (t - prev_t)
                break
            step_m = min(max(phi, half), trunc) if ob else trunc
            prev_phi = phi if ob else -1.0
            prev_t = t
            t += step_m / L[r]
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
        if c_all.shape[0] > 0:
            _color_at(c_all, block_row, res_shift, color_scale, obs, X, Y, Z, ox + hit * dx, oy + hit * dy,
                      oz + hit * dz, out_color[r])


def march_rays(tsdf_obs: np.ndarray, obs: np.ndarray, dims: np.ndarray, cell_kind: np.ndarray,
               block_kind: np.ndarray, cell: int, res: int, origin: np.ndarray, voxel: float, trunc: float,
               o: np.ndarray, d: np.ndarray, L: np.ndarray, depth_min: float, depth_max: float, max_steps: int,
               refine_steps: int, max_residual: float, max_shift: float, min_coverage: float,
               color: np.ndarray | None = None, block_row: np.ndarray | None = None, color_scale: float = 1.0
               ) -> tuple[np.ndarray, np.ndarray | None]:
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
        color: float32 [N, res^3, 3] the map's colour buffer (rows as ``scatter_blocks``' ``active``), or None;
            ``color_scale`` times it is the colour in [0, 1] (Open3D fuses on a 0-255 scale: 1/255).
        block_row: int64 [X/res, Y/res, Z/res] buffer row of each dense block (-1: none), from ``scatter_blocks``.
    Returns:
        (float64 [P] z-depth in metres, 0 where no surface was found; float32 [P, 3] trilinear colour at the hits,
        0 elsewhere, or None without ``color``).
    """
    for name, n in (("res", res), ("cell", cell)):
        if n < 1 or n & (n - 1):
            raise ValueError(f"march_rays: {name} must be a power of two, got {n}")
    out = np.zeros(d.shape[0], np.float64)
    col = np.zeros((0, 1, 3), np.float32) if color is None else color
    rows = np.zeros((1, 1, 1), np.int64) if block_row is None else np.ascontiguousarray(block_row, np.int64)
    if color is not None and block_row is None:
        raise ValueError("march_rays: colour needs the block rows")
    out_color = np.zeros((d.shape[0] if color is not None else 0, 3), np.float32)
    _march_kernel(np.ascontiguousarray(tsdf_obs, np.float32), np.ascontiguousarray(obs, np.float32),
                  np.asarray(dims, np.int64), np.ascontiguousarray(cell_kind, np.int8),
                  np.ascontiguousarray(block_kind, np.int8), int(cell), int(res), np.asarray(origin, np.float64),
                  float(voxel), float(trunc), np.asarray(o, np.float64), np.ascontiguousarray(d, np.float64),
                  np.ascontiguousarray(L, np.float64), float(depth_min), float(depth_max), int(max_steps),
                  int(refine_steps), float(max_residual), float(max_shift), float(min_coverage), col, rows,
                  float(color_scale), out, out_color)
    return out, (out_color if color is not None else None)


@numba.njit(cache=True, nogil=True, parallel=True)
def _scatter_kernel(keys: np.ndarray, active: np.ndarray, t_all: np.ndarray, w_all: np.ndarray, res: int,
                    min_weight: float, Y: int, Z: int, tsdf_obs: np.ndarray, obs: np.ndarray, flag: np.ndarray,
                    block_row: np.ndarray) -> None:
    """Copy the observed voxels of the blocks into the dense arrays; ``flag`` per voxel: 0 unobserved, 1
    observed free space, 2 surface band (normalised TSDF below 0.999); ``block_row`` per dense block: its row in
    the map's buffers."""
    for b in numba.prange(keys.shape[0]):  # blocks cover disjoint voxels
        blk = active[b]
        block_row[keys[b, 0], keys[b, 1], keys[b, 2]] = blk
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
                    flag[idx] = 2 if tv < 0.999 else 1


@numba.njit(cache=True, nogil=True, parallel=True)
def _cell_reach(flag: np.ndarray, n: int) -> np.ndarray:
    """uint8 [X/n, Y/n, Z/n]: per cell of ``n`` voxels a side, the largest flag of its voxels and of the one-voxel
    shell around it (a trilinear read reaches one voxel out), from ``flag`` uint8 [X, Y, Z]. Separable: the max
    over the reach along z, then y, then x, each pass in the arrays' own C order (no transposed copies)."""
    X, Y, Z = flag.shape
    CX, CY, CZ = X // n, Y // n, Z // n
    mz = np.empty((X, Y, CZ), np.uint8)
    for x in numba.prange(X):
        for y in range(Y):
            for c in range(CZ):
                b = c * n
                m = flag[x, y, b]
                for v in range(1, n):
                    m = max(m, flag[x, y, b + v])
                if b > 0:
                    m = max(m, flag[x, y, b - 1])
                if b + n < Z:
                    m = max(m, flag[x, y, b + n])
                mz[x, y, c] = m
    my = np.empty((X, CY, CZ), np.uint8)
    for x in numba.prange(X):
        for c in range(CY):
            for z in range(CZ):
                my[x, c, z] = 0
            for v in range(max(c * n - 1, 0), min(c * n + n + 1, Y)):
                for z in range(CZ):
                    if mz[x, v, z] > my[x, c, z]:
                        my[x, c, z] = mz[x, v, z]
    out = np.zeros((CX, CY, CZ), np.uint8)
    for c in numba.prange(CX):
        for v in range(max(c * n - 1, 0), min(c * n + n + 1, X)):
            for y in range(CY):
                for z in range(CZ):
                    if my[v, y, z] > out[c, y, z]:
                        out[c, y, z] = my[v, y, z]
    return out


def _kinds(flag: np.ndarray, cell: int, res: int) -> tuple[np.ndarray, np.ndarray]:
    """Cell and block kinds from voxel flags uint8 [X, Y, Z] (0 unobserved, 1 observed, 2 band): int8
    [X/cell, Y/cell, Z/cell] and [X/res, Y/res, Z/res], 0 a surface band within reach of a trilinear read, 1
    observed free space only, 2 nothing observed. The one-voxel reach is a separable dilation
    (:func:`_cell_reach`); a block's reach is the union of its cells' reaches, so its kind is the best of its
    cells'."""
    m = _cell_reach(np.ascontiguousarray(flag), cell)
    k = res // cell
    b = m.reshape(m.shape[0] // k, k, m.shape[1] // k, k, m.shape[2] // k, k).max(axis=(1, 3, 5))
    return (2 - m).astype(np.int8), (2 - b).astype(np.int8)


def scatter_blocks(keys: np.ndarray, active: np.ndarray, t_all: np.ndarray, w_all: np.ndarray, nb: np.ndarray,
                   res: int, min_weight: float, cell: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Scatter voxel blocks into a dense grid and classify its cells for :func:`march_rays`.

    Args:
        keys: int64 [B, 3] block coordinates relative to the grid's first block (all within ``nb``).
        active: int64 [B] the blocks' rows in ``t_all`` / ``w_all`` (and the colour buffer).
        t_all, w_all: float32 [N, res^3] normalised TSDF and weight per block (Open3D's voxel order x + res y +
            res^2 z).
        nb: int64 [3] blocks per axis. min_weight: a voxel is observed with at least this weight.
        cell: cell edge in voxels (divides ``res``).
    Returns:
        tsdf_obs, obs: float32 [X*Y*Z] (C order over x, y, z; 0 where unobserved); block_row int64 [X/res, Y/res,
        Z/res] (the buffer row of each block, -1 where none); cell_kind int8 [X/cell, Y/cell, Z/cell] and
        block_kind int8 [X/res, Y/res, Z/res]: 0 a surface band within reach of a trilinear read, 1 observed free
        space only, 2 nothing observed.
    """
    X, Y, Z = (int(n) * res for n in nb)
    tsdf_obs = np.zeros(X * Y * Z, np.float32)
    obs = np.zeros(X * Y * Z, np.float32)
    flag = np.zeros(X * Y * Z, np.uint8)
    block_row = np.full((X // res, Y // res, Z // res), -1, np.int64)
    _scatter_kernel(np.ascontiguousarray(keys, np.int64), np.ascontiguousarray(active, np.int64), t_all, w_all,
                    int(res), float(min_weight), Y, Z, tsdf_obs, obs, flag, block_row)
    cell_kind, block_kind = _kinds(flag.reshape(X, Y, Z), cell, res)
    return tsdf_obs, obs, block_row, cell_kind, block_kind
