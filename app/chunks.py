"""Spatial chunking of the Gaussian map for streaming (pure functions, no viser).

viser resends a splat node's whole buffer on any change, so the map is split into a regular grid of chunks
(``chunk_size`` metres, world frame) and only chunks whose content hash changed are resent.
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np

from opengs_fusion.map.snapshot import GaussianArrays


def quats_to_rotmats(quats: np.ndarray) -> np.ndarray:
    """float32 [N, 3, 3] rotation matrices of unit quaternions float [N, 4] in (w, x, y, z) order."""
    q = np.asarray(quats, dtype=np.float64).reshape(-1, 4)
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    R = np.empty((q.shape[0], 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - w * z)
    R[:, 0, 2] = 2 * (x * z + w * y)
    R[:, 1, 0] = 2 * (x * y + w * z)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - w * x)
    R[:, 2, 0] = 2 * (x * z - w * y)
    R[:, 2, 1] = 2 * (y * z + w * x)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R.astype(np.float32)


def covariances(quats: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """float32 [N, 3, 3] covariances R diag(s^2) R^T (metres^2) from quats (w, x, y, z) [N, 4], std-devs [N, 3]."""
    R = quats_to_rotmats(quats)
    s2 = np.asarray(scales, dtype=np.float32).reshape(-1, 3) ** 2
    return np.einsum("nij,nj,nkj->nik", R, s2, R).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class SplatData:
    """What one splat node shows (the arguments of ``add_gaussian_splats``).

    Attributes:
        centers: float32 [N, 3] in the node's frame, metres.
        covariances: float32 [N, 3, 3] in the node's frame, metres^2.
        rgbs: float32 [N, 3] in [0, 1].
        opacities: float32 [N, 1] in [0, 1].
        ids: int64 [N] stable Gaussian ids.
    """

    centers: np.ndarray
    covariances: np.ndarray
    rgbs: np.ndarray
    opacities: np.ndarray
    ids: np.ndarray

    def __len__(self) -> int:
        return int(self.centers.shape[0])

    def digest(self) -> str:
        """Content hash at display precision: equal digests mean the node needs no resend.

        Hashed as the viewer can show them: centres to 1 mm, covariances as float16 (their wire format), colour and
        opacity as uint8 (RGBA on the wire). Optimisation nudges every Gaussian a little at each iteration; changes
        below these steps are invisible, so they do not resend the chunk.
        """
        h = hashlib.blake2b(digest_size=16)
        h.update(np.ascontiguousarray(self.ids).tobytes())
        h.update(np.round(self.centers * 1000.0).astype(np.int32).tobytes())
        h.update(self.covariances.astype(np.float16).tobytes())
        h.update(np.round(self.rgbs * 255.0).astype(np.uint8).tobytes())
        h.update(np.round(self.opacities * 255.0).astype(np.uint8).tobytes())
        return h.hexdigest()


def splat_data(
    g: GaussianArrays, R_wl: np.ndarray | None = None, t_wl: np.ndarray | None = None
) -> SplatData:
    """Splat arrays of Gaussians, optionally in a local frame with pose (R_wl, t_wl) (local-to-world).

    Local centres are R_wl^T (x - t_wl), local covariances R_wl^T Sigma R_wl.
    """
    cov = covariances(g.quats, g.scales)
    centers = np.asarray(g.means, np.float32)
    if R_wl is not None:
        Rt = np.asarray(R_wl, np.float32).T
        t = np.zeros(3, np.float32) if t_wl is None else np.asarray(t_wl, np.float32)
        centers = (centers - t) @ Rt.T
        cov = np.einsum("ij,njk,lk->nil", Rt, cov, Rt).astype(np.float32)
    return SplatData(
        centers=np.ascontiguousarray(centers, np.float32),
        covariances=np.ascontiguousarray(cov, np.float32),
        rgbs=np.clip(np.asarray(g.colors, np.float32), 0.0, 1.0),
        opacities=np.clip(np.asarray(g.opacities, np.float32), 0.0, 1.0).reshape(-1, 1),
        ids=np.asarray(g.ids, np.int64),
    )


def chunk_keys(means: np.ndarray, chunk_size: float) -> np.ndarray:
    """int64 [N, 3] grid cell (i, j, k) = floor(x / chunk_size) of each centre (world metres)."""
    if chunk_size <= 0:
        raise ValueError(f"chunk_size must be > 0 metres, got {chunk_size}")
    return np.floor(np.asarray(means, np.float64).reshape(-1, 3) / chunk_size).astype(np.int64)


def chunk_name(key: tuple[int, int, int], prefix: str = "/map") -> str:
    """Scene node name of a chunk: ``/map/chunk_i_j_k`` with negative indices written ``n1`` for -1."""
    parts = [f"n{-v}" if v < 0 else str(v) for v in key]
    return f"{prefix}/chunk_{parts[0]}_{parts[1]}_{parts[2]}"


def split_chunks(g: GaussianArrays, chunk_size: float) -> dict[tuple[int, int, int], GaussianArrays]:
    """Group Gaussians by grid cell (world frame); every Gaussian lands in exactly one chunk."""
    if len(g) == 0:
        return {}
    keys = chunk_keys(g.means, chunk_size)
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    bounds = np.searchsorted(inv[order], np.arange(len(uniq) + 1))
    out: dict[tuple[int, int, int], GaussianArrays] = {}
    for c in range(len(uniq)):
        rows = order[bounds[c] : bounds[c + 1]]
        out[(int(uniq[c, 0]), int(uniq[c, 1]), int(uniq[c, 2]))] = g.select(rows)
    return out


@dataclasses.dataclass
class ChunkDiff:
    """Result of one :meth:`ChunkTracker.update`.

    Attributes:
        changed: node name -> splat data for chunks that are new or whose content changed.
        removed: node names of chunks that no longer hold any Gaussian.
        unchanged: number of chunks skipped because their digest is the same.
    """

    changed: dict[str, SplatData]
    removed: list[str]
    unchanged: int


class ChunkTracker:
    """Remembers the digest of every chunk last sent and reports only what changed.

    Args:
        chunk_size: grid cell edge in metres (assumption: 2 m; a room is a few dozen chunks).
        prefix: node-name prefix of the chunks.
    """

    def __init__(self, chunk_size: float = 2.0, prefix: str = "/map") -> None:
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0 metres, got {chunk_size}")
        self.chunk_size = float(chunk_size)
        self.prefix = prefix
        self.sent: dict[str, str] = {}

    def update(self, g: GaussianArrays, hidden_ids: np.ndarray | None = None) -> ChunkDiff:
        """Diff the map (minus ``hidden_ids``, int64, e.g. objects shown on their own) against what was sent.

        The tracker records the new digests: call it only when the caller will send ``changed`` and remove
        ``removed``.
        """
        if hidden_ids is not None and len(hidden_ids) and len(g):
            g = g.select(~np.isin(g.ids, np.asarray(hidden_ids, np.int64)))
        changed: dict[str, SplatData] = {}
        seen: dict[str, str] = {}
        unchanged = 0
        for key, part in split_chunks(g, self.chunk_size).items():
            name = chunk_name(key, self.prefix)
            data = splat_data(part)
            d = data.digest()
            seen[name] = d
            if self.sent.get(name) == d:
                unchanged += 1
            else:
                changed[name] = data
        removed = sorted(set(self.sent) - set(seen))
        self.sent = seen
        return ChunkDiff(changed=changed, removed=removed, unchanged=unchanged)

    def reset(self) -> None:
        """Forget everything sent (after the scene was cleared)."""
        self.sent = {}
