"""Stable voxel ids: integer voxel coordinates packed into one int64.

A point ``p`` (world, metres) belongs to the voxel whose centre ``v * voxel_size`` is nearest, i.e.
``v = floor(p / voxel_size + 0.5)`` (Open3D's VoxelBlockGrid puts voxel centres at integer multiples of the voxel
size). The id packs ``v`` with 21 bits per axis (offset 2^20), so ids are stable for the lifetime of a map and
independent of any hash-table layout; the representable range is +-2^20 voxels per axis (+-52 km at 5 cm).
"""

from __future__ import annotations

import numpy as np

_BITS = 21
_OFF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def voxel_coords(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Integer voxel coordinates of points.

    Args:
        points: float [P, 3] world coordinates in metres.
        voxel_size: voxel edge in metres.
    Returns:
        int64 [P, 3].
    """
    return np.floor(np.asarray(points, dtype=np.float64) / voxel_size + 0.5).astype(np.int64)


def pack_coords(coords: np.ndarray) -> np.ndarray:
    """int64 [P, 3] voxel coordinates -> int64 [P] ids."""
    c = np.asarray(coords, dtype=np.int64) + _OFF
    if c.size and (c.min() < 0 or c.max() > _MASK):
        raise ValueError("voxel coordinates out of the representable range (+-2^20 per axis)")
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


def unpack_ids(ids: np.ndarray) -> np.ndarray:
    """int64 [P] ids -> int64 [P, 3] voxel coordinates."""
    ids = np.asarray(ids, dtype=np.int64)
    out = np.empty((ids.shape[0], 3), dtype=np.int64)
    out[:, 0] = (ids >> (2 * _BITS)) & _MASK
    out[:, 1] = (ids >> _BITS) & _MASK
    out[:, 2] = ids & _MASK
    return out - _OFF


def voxel_ids(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """int64 [P] stable ids of the voxels containing ``points`` (float [P, 3], metres)."""
    return pack_coords(voxel_coords(points, voxel_size))


def voxel_centers(ids: np.ndarray, voxel_size: float) -> np.ndarray:
    """float64 [P, 3] world centres (metres) of voxel ids."""
    return unpack_ids(ids).astype(np.float64) * voxel_size


def transformed_voxel_ids(
    ids: np.ndarray, A: np.ndarray, t: np.ndarray, pivot: np.ndarray | None, voxel_size: float
) -> np.ndarray:
    """int64 [P]: the voxel of each voxel centre moved by x' = A (x - pivot) + pivot + t (how edits re-key voxels).

    Args:
        ids: int64 [P] voxel ids. A: [3, 3] linear part, world frame. t: [3] translation, metres.
        pivot: [3] point the linear part acts about, metres (origin if None). voxel_size: metres.
    """
    c = voxel_centers(ids, voxel_size)
    pv = np.zeros(3) if pivot is None else np.asarray(pivot, np.float64)
    return voxel_ids((c - pv) @ np.asarray(A, np.float64).T + pv + np.asarray(t, np.float64), voxel_size)
