"""Per-pixel loops of the tracker, compiled with numba: the point-to-plane information of a depth view and the fit
of a registered frame to the model view. The Python API is in :mod:`opengs_fusion.tracking.tracker`
(:func:`~opengs_fusion.tracking.tracker.point_to_plane_information`, :func:`~opengs_fusion.tracking.tracker.model_fit`);
the numpy versions they replaced built a dozen temporaries of the image's size per call (about 3 ms each at 160x120).
The first call in a process compiles them (``cache=True`` keeps the machine code in ``__pycache__``).
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def information_kernel(z: np.ndarray, fx: float, fy: float, cx: float, cy: float, scale_m: float,
                       max_jump: float) -> np.ndarray:
    """Sum of J^T J over the pixels of ``z`` (float64 [h, w] metres) that have a normal, and their count in
    ``out[6, 0]``: float64 [7, 6] (see ``point_to_plane_information``)."""
    h, w = z.shape
    out = np.zeros((7, 6))
    J = np.zeros(6)
    for v in range(1, h - 1):
        for u in range(1, w - 1):
            zc, zr, zl, zd, zu = z[v, u], z[v, u + 1], z[v, u - 1], z[v + 1, u], z[v - 1, u]
            if zc <= 0 or zr <= 0 or zl <= 0 or zd <= 0 or zu <= 0:
                continue
            dxz, dyz = zr - zl, zd - zu
            if abs(dxz) >= max_jump or abs(dyz) >= max_jump:
                continue
            xn, yn = (u - cx) / fx, (v - cy) / fy
            dxx = (u + 1 - cx) / fx * zr - (u - 1 - cx) / fx * zl
            dxy = yn * dxz
            dyx = xn * dyz
            dyy = (v + 1 - cy) / fy * zd - (v - 1 - cy) / fy * zu
            nx = dxy * dyz - dxz * dyy
            ny = dxz * dyx - dxx * dyz
            nz = dxx * dyy - dxy * dyx
            norm = math.sqrt(nx * nx + ny * ny + nz * nz)
            if norm <= 1e-12:
                continue
            nx, ny, nz = nx / norm, ny / norm, nz / norm
            px, py, pz = xn * zc, yn * zc, zc
            J[0], J[1], J[2] = py * nz - pz * ny, pz * nx - px * nz, px * ny - py * nx
            J[3], J[4], J[5] = nx * scale_m, ny * scale_m, nz * scale_m
            for i in range(6):
                for j in range(i, 6):
                    out[i, j] += J[i] * J[j]
            out[6, 0] += 1.0
    for i in range(6):
        for j in range(i):
            out[i, j] = out[j, i]
    return out


@numba.njit(cache=True, nogil=True)
def fit_kernel(depth: np.ndarray, color: np.ndarray, model_depth: np.ndarray, model_color: np.ndarray,
               K: np.ndarray, T: np.ndarray, inlier_distance: float, depth_max: float) -> np.ndarray:
    """Sums of the model fit (see ``model_fit``): float64 [9] = valid pixels, inliers, sum of the inliers' squared
    depth differences, pixels that see the model, and over those the sums of the frame's intensity a, the
    model's b, a^2, b^2 and a b (intensity = mean of the colour channels)."""
    h, w = depth.shape
    out = np.zeros(9)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    for v in range(h):
        for u in range(w):
            z = depth[v, u]
            if not (z > 0 and z < depth_max):
                continue
            out[0] += 1.0
            px, py = (u - cx) / fx * z, (v - cy) / fy * z
            qx = T[0, 0] * px + T[0, 1] * py + T[0, 2] * z + T[0, 3]
            qy = T[1, 0] * px + T[1, 1] * py + T[1, 2] * z + T[1, 3]
            qz = T[2, 0] * px + T[2, 1] * py + T[2, 2] * z + T[2, 3]
            if qz <= 1e-3:
                continue
            uq = int(np.rint(fx * qx / qz + cx))
            vq = int(np.rint(fy * qy / qz + cy))
            if uq < 0 or uq >= w or vq < 0 or vq >= h:
                continue
            zm = model_depth[vq, uq]
            if zm <= 0:
                continue
            diff = abs(zm - qz)
            if diff < inlier_distance:
                out[1] += 1.0
                out[2] += diff * diff
            a = (float(color[v, u, 0]) + float(color[v, u, 1]) + float(color[v, u, 2])) / 3.0
            b = (float(model_color[vq, uq, 0]) + float(model_color[vq, uq, 1]) + float(model_color[vq, uq, 2])) / 3.0
            out[3] += 1.0
            out[4] += a
            out[5] += b
            out[6] += a * a
            out[7] += b * b
            out[8] += a * b
    return out
