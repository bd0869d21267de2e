"""Spatial chunking of the Gaussian map for streaming (pure functions, no viser).

viser resends a splat node's whole buffer on any change, so the map is split into a regular grid of chunks
(``chunk_size`` metres, world frame) and only chunks that changed since they were last sent are resent
(:class:`ChunkTolerance`): at once when the map grew there or many of its Gaussians changed visibly, and within a
few seconds for the small differences that online optimisation and pruning make at every iteration (a few faded
Gaussians removed, colours and shapes nudged). Differences are measured against what was *sent*, not against the
previous update, so slow drift adds up and is sent.
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from collections.abc import Callable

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
    """float32 [N, 3, 3] covariances R diag(s^2) R^T (metres^2) from quats (w, x, y, z) [N, 4], std-devs [N, 3].

    Computed as M M^T with M = R diag(s) (one batched matmul).
    """
    R = quats_to_rotmats(quats)
    M = R * np.asarray(scales, dtype=np.float32).reshape(-1, 1, 3)
    return np.matmul(M, M.transpose(0, 2, 1)).astype(np.float32, copy=False)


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

    def take(self, rows: np.ndarray) -> SplatData:
        """The subset at ``rows`` (int index or bool mask [N])."""
        return SplatData(self.centers[rows], self.covariances[rows], self.rgbs[rows], self.opacities[rows],
                         self.ids[rows])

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


def chunk_rows(means: np.ndarray, chunk_size: float) -> list[tuple[tuple[int, int, int], np.ndarray]]:
    """(grid cell, int64 rows in input order) of every non-empty cell of the centres float [N, 3] (world metres).

    One sort of the cells packed into one int64 (21 bits per axis, +-1 million cells).
    """
    keys = chunk_keys(means, chunk_size)
    if keys.shape[0] == 0:
        return []
    off = keys + (1 << 20)
    packed = (off[:, 0] << 42) | (off[:, 1] << 21) | off[:, 2]
    order = np.argsort(packed, kind="stable")
    sp = packed[order]
    starts = np.flatnonzero(np.r_[True, sp[1:] != sp[:-1]])
    ends = np.r_[starts[1:], sp.size]
    return [((int(keys[order[a], 0]), int(keys[order[a], 1]), int(keys[order[a], 2])), order[a:b])
            for a, b in zip(starts, ends)]


def split_chunks(g: GaussianArrays, chunk_size: float) -> dict[tuple[int, int, int], GaussianArrays]:
    """Group Gaussians by grid cell (world frame); every Gaussian lands in exactly one chunk."""
    return {key: g.select(rows) for key, rows in chunk_rows(g.means, chunk_size)}


@dataclasses.dataclass(frozen=True)
class ChunkTolerance:
    """When a chunk that the viewer shows is resent.

    A Gaussian has *changed* when it moved, reshaped, recoloured or faded beyond the per-Gaussian tolerances. A
    chunk is resent at once when it holds a Gaussian it did not show (the map grew there: what the user watches),
    when a Gaussian it shows opaquer than ``faded_opacity`` is gone (an edit deleted it, or it is now shown with
    its object), or when more than ``changed_fraction`` of its Gaussians changed or were pruned; smaller
    differences are sent at the latest ``max_stale_s`` after the chunk was last sent.

    Attributes:
        centre_m: metres (assumption: 0.005, a tenth of a 5 cm voxel).
        covariance_rel: Frobenius norm of the covariance change over that of the shown covariance (assumption:
            0.1, about 5 % of a standard deviation).
        colour: change of an RGB channel in [0, 1] (assumption: 4 / 255).
        opacity: change in [0, 1] (assumption: 4 / 255).
        faded_opacity: assumption: 0.2 (pruning takes opacity < 0.1, ``MapperConfig.prune_min_opacity``; what the
            viewer shows may be a few seconds older).
        changed_fraction: assumption: 0.02. 0 resends on any change (the content-hash behaviour).
        max_stale_s: assumption: 5 s.
    """

    centre_m: float = 0.005
    covariance_rel: float = 0.1
    colour: float = 4.0 / 255.0
    opacity: float = 4.0 / 255.0
    faded_opacity: float = 0.2
    changed_fraction: float = 0.02
    max_stale_s: float = 5.0


def changed_gaussians(shown: SplatData, new: SplatData, tol: ChunkTolerance) -> int:
    """How many Gaussians of ``new`` differ from the same ids in ``shown`` beyond ``tol`` (same ids, same order)."""
    if len(new) == 0:
        return 0
    n = len(new)
    bad = np.any(np.abs(new.centers - shown.centers) > tol.centre_m, axis=1)
    bad |= np.any(np.abs(new.rgbs - shown.rgbs) > tol.colour, axis=1)
    bad |= np.abs(new.opacities - shown.opacities).reshape(n) > tol.opacity
    d = np.linalg.norm((new.covariances - shown.covariances).reshape(n, 9), axis=1)
    bad |= d > tol.covariance_rel * np.linalg.norm(shown.covariances.reshape(n, 9), axis=1) + 1e-12
    return int(bad.sum())


def needs_resend(shown: SplatData, new: SplatData, tol: ChunkTolerance, age_s: float) -> bool:
    """Whether a chunk that shows ``shown`` (sent ``age_s`` seconds ago) must be resent as ``new`` (see
    :class:`ChunkTolerance`)."""
    if len(shown) == len(new) and np.array_equal(shown.ids, new.ids):
        kept, removed = shown, 0
    else:
        keep = np.isin(shown.ids, new.ids)
        if np.any(shown.opacities[~keep] >= tol.faded_opacity):
            return True  # a visible Gaussian is gone
        kept, removed = shown.take(keep), int(len(shown) - keep.sum())
        if len(kept) != len(new) or not np.array_equal(kept.ids, new.ids):
            return True  # new Gaussians (or the same ones in another order)
    differ = removed + changed_gaussians(kept, new, tol)
    if differ > tol.changed_fraction * max(1, len(shown)):
        return True
    return differ > 0 and age_s >= tol.max_stale_s


@dataclasses.dataclass
class ChunkDiff:
    """Result of one :meth:`ChunkTracker.update`.

    Attributes:
        changed: node name -> splat data for chunks that are new or whose content changed.
        removed: node names of chunks that no longer hold any Gaussian.
        unchanged: number of chunks skipped because they did not change visibly.
    """

    changed: dict[str, SplatData]
    removed: list[str]
    unchanged: int


class ChunkTracker:
    """Remembers what every chunk showed when it was last sent and reports the chunks to resend
    (:class:`ChunkTolerance`).

    Args:
        chunk_size: grid cell edge in metres (assumption: 2 m; a room is a few dozen chunks).
        prefix: node-name prefix of the chunks.
        tolerance: when a chunk is resent (default :class:`ChunkTolerance`).
        clock: seconds, monotonic (for the staleness bound; replaceable in tests).
    """

    def __init__(self, chunk_size: float = 2.0, prefix: str = "/map", tolerance: ChunkTolerance | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0 metres, got {chunk_size}")
        self.chunk_size = float(chunk_size)
        self.prefix = prefix
        self.tolerance = tolerance if tolerance is not None else ChunkTolerance()
        self.clock = clock
        self.sent: dict[str, SplatData] = {}
        self._sent_at: dict[str, float] = {}

    def update(self, g: GaussianArrays, hidden_ids: np.ndarray | None = None) -> ChunkDiff:
        """Diff the map (minus ``hidden_ids``, int64, e.g. objects shown on their own) against what was sent.

        The tracker records the changed chunks as sent: call it only when the caller will send ``changed`` and
        remove ``removed``.
        """
        if hidden_ids is not None and len(hidden_ids) and len(g):
            g = g.select(~np.isin(g.ids, np.asarray(hidden_ids, np.int64)))
        now = self.clock()
        whole = splat_data(g)
        changed: dict[str, SplatData] = {}
        seen: dict[str, SplatData] = {}
        unchanged = 0
        for key, rows in chunk_rows(g.means, self.chunk_size):
            name = chunk_name(key, self.prefix)
            data = whole.take(rows)
            shown = self.sent.get(name)
            if shown is not None and not needs_resend(shown, data, self.tolerance, now - self._sent_at[name]):
                seen[name] = shown
                unchanged += 1
            else:
                seen[name] = changed[name] = data
                self._sent_at[name] = now
        removed = sorted(set(self.sent) - set(seen))
        for name in removed:
            self._sent_at.pop(name, None)
        self.sent = seen
        return ChunkDiff(changed=changed, removed=removed, unchanged=unchanged)

    def reset(self) -> None:
        """Forget everything sent (after the scene was cleared)."""
        self.sent = {}
        self._sent_at = {}
