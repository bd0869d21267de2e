"""Semantic voxel store: fused language embeddings for the voxels that received one (paper eq. 4).

Only voxels that received an embedding are stored ("semantic voxels"), so memory follows the surface area, not the
volume: per voxel ``2 D`` bytes of float16 embedding, 4 bytes of confidence, 8 bytes of id and 16 bytes of sorted
index. Capacity grows in steps of 1/8 of the current size (at least ``min_growth`` rows), so unused capacity stays
below 12.5 %.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from scipy import sparse

from opengs_fusion.map.snapshot import SemanticArrays


@dataclasses.dataclass
class SemanticPatch:
    """The state of some semantic voxels, captured so that an undo can put them back exactly.

    Attributes:
        voxel_ids: int64 [m] the voxels involved. found: bool [m] whether each had an embedding.
        embeddings: float16 [m, D] (zeros where not found). confidences: float32 [m].
    """

    voxel_ids: np.ndarray
    found: np.ndarray
    embeddings: np.ndarray
    confidences: np.ndarray


class SemanticVoxelStore:
    """Confidence-weighted running mean of embeddings per voxel id.

    Args:
        dim: embedding dimension D; ``None`` = taken from the first fused batch.
        min_growth: minimum rows added when the store grows.
    """

    def __init__(self, dim: int | None = None, min_growth: int = 4096) -> None:
        self.dim = dim
        self.min_growth = int(min_growth)
        self._n = 0
        self._ids = np.zeros(0, np.int64)  # row -> voxel id
        self._emb = np.zeros((0, dim or 0), np.float16)  # row -> embedding
        self._conf = np.zeros(0, np.float32)  # row -> confidence
        self._sorted_ids = np.zeros(0, np.int64)  # ids sorted ascending
        self._sorted_rows = np.zeros(0, np.int64)  # row of each sorted id

    def __len__(self) -> int:
        return self._n

    @property
    def nbytes(self) -> int:
        """Bytes held by the store's arrays (capacity included)."""
        return int(
            self._ids.nbytes + self._emb.nbytes + self._conf.nbytes + self._sorted_ids.nbytes + self._sorted_rows.nbytes
        )

    # ------------------------------------------------------------------------------------------------------------
    def rows_of(self, voxel_ids: np.ndarray) -> np.ndarray:
        """Row index of each voxel id, -1 where the voxel has no embedding. int64 [P]."""
        q = np.asarray(voxel_ids, dtype=np.int64)
        if self._n == 0 or q.size == 0:
            return np.full(q.shape, -1, np.int64)
        pos = np.searchsorted(self._sorted_ids, q)
        pos_c = np.minimum(pos, self._n - 1)
        hit = self._sorted_ids[pos_c] == q
        return np.where(hit, self._sorted_rows[pos_c], -1)

    def get(self, voxel_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(found bool [P], embeddings float16 [P, D] (zeros where not found), confidences float32 [P])."""
        rows = self.rows_of(voxel_ids)
        found = rows >= 0
        emb = np.zeros((rows.shape[0], self.dim or 0), np.float16)
        conf = np.zeros(rows.shape[0], np.float32)
        emb[found] = self._emb[rows[found]]
        conf[found] = self._conf[rows[found]]
        return found, emb, conf

    # ------------------------------------------------------------------------------------------------------------
    def fuse(self, voxel_ids: np.ndarray, embeddings: np.ndarray, confidences: np.ndarray) -> int:
        """Fuse many (voxel, embedding, confidence) triples with eq. (4), in one vectorised call.

        For each voxel j and the triples i that fall in it (applied in any order, the result is the same):
        ``f_j <- (c_j f_j + sum_i c_i e_i) / (c_j + sum_i c_i)``, ``c_j <- c_j + sum_i c_i``.

        Args:
            voxel_ids: int64 [P] stable voxel ids.
            embeddings: float [P, D] (float16 or float32) embeddings.
            confidences: float [P] confidences > 0 (non-positive ones are ignored).
        Returns:
            number of voxels that were new.
        """
        ids = np.asarray(voxel_ids, dtype=np.int64).reshape(-1)
        e = np.asarray(embeddings)
        c = np.asarray(confidences, dtype=np.float32).reshape(-1)
        if e.ndim != 2 or e.shape[0] != ids.shape[0] or c.shape[0] != ids.shape[0]:
            raise ValueError(
                f"fuse: voxel_ids [{ids.shape[0]}], embeddings {e.shape} and confidences [{c.shape[0]}] disagree"
            )
        if self.dim is None:
            self.dim = int(e.shape[1])
            self._emb = np.zeros((0, self.dim), np.float16)
        if e.shape[1] != self.dim:
            raise ValueError(f"fuse: embedding dimension {e.shape[1]} != store dimension {self.dim}")
        keep = c > 0
        if not np.all(keep):
            ids, e, c = ids[keep], e[keep], c[keep]
        if ids.size == 0:
            return 0
        # Group the batch by voxel: sum of c_i e_i and of c_i per unique id.
        order = np.argsort(ids, kind="stable")
        ids_s = ids[order]
        starts = np.flatnonzero(np.r_[True, ids_s[1:] != ids_s[:-1]])
        uniq = ids_s[starts]
        ce = _to_f32(np.take(e, order, axis=0))
        ce *= c[order, None]
        sum_ce = np.add.reduceat(ce, starts, axis=0)
        sum_c = np.add.reduceat(c[order], starts)
        return self._update(uniq, sum_ce, sum_c)

    def fuse_regions(
        self, voxel_ids: np.ndarray, regions: np.ndarray, confidences: np.ndarray, region_embeddings: np.ndarray
    ) -> int:
        """Eq. (4) for points that carry one of K region embeddings (the usual case: a keyframe's regions).

        Same result as ``fuse(voxel_ids, region_embeddings[regions], confidences)``, computed as a per-voxel
        [U, K] matrix of summed confidences times the [K, D] region embeddings, without the [P, D] gather.

        Args:
            voxel_ids: int64 [P]. regions: int [P] row of each point's region in ``region_embeddings``.
            confidences: float [P] > 0. region_embeddings: float [K, D].
        Returns:
            number of voxels that were new.
        """
        ids = np.asarray(voxel_ids, dtype=np.int64).reshape(-1)
        r = np.asarray(regions, dtype=np.int64).reshape(-1)
        c = np.asarray(confidences, dtype=np.float32).reshape(-1)
        E = np.asarray(region_embeddings, dtype=np.float32)
        if not (ids.shape == r.shape == c.shape) or E.ndim != 2:
            raise ValueError("fuse_regions: voxel_ids, regions and confidences must be [P]; region_embeddings [K, D]")
        if self.dim is None:
            self.dim = int(E.shape[1])
            self._emb = np.zeros((0, self.dim), np.float16)
        if E.shape[1] != self.dim:
            raise ValueError(f"fuse_regions: embedding dimension {E.shape[1]} != store dimension {self.dim}")
        keep = c > 0
        ids, r, c = ids[keep], r[keep], c[keep]
        if ids.size == 0:
            return 0
        uniq, inv = np.unique(ids, return_inverse=True)
        # Sparse [U, K] summed confidences (each voxel sees one or two regions). A sparse product also keeps this
        # off the BLAS thread pool, whose spinning threads would slow the next frames' TSDF integration on 2 cores.
        Wm = sparse.csr_matrix((c, (inv, r)), shape=(uniq.size, E.shape[0]), dtype=np.float32)
        return self._update(uniq, np.asarray(Wm @ E, dtype=np.float32), np.asarray(Wm.sum(1)).ravel())

    def _update(self, uniq: np.ndarray, sum_ce: np.ndarray, sum_c: np.ndarray) -> int:
        """Apply eq. (4) given, per unique voxel id (sorted), sum_i c_i e_i [U, D] and sum_i c_i [U]."""
        # Existing rows, new rows.
        rows = self.rows_of(uniq)
        new = rows < 0
        n_new = int(new.sum())
        if n_new:
            new_rows = self._append(uniq[new])
            rows[new] = new_rows
        old_c = self._conf[rows]
        tot = old_c + sum_c
        f = _to_f32(np.take(self._emb, rows, axis=0))  # a copy: update it in place
        f *= (old_c / tot)[:, None]
        f += sum_ce * (1.0 / tot)[:, None]
        self._emb[rows] = _to_f16(f)
        self._conf[rows] = tot
        return n_new

    def _append(self, new_ids: np.ndarray) -> np.ndarray:
        """Allocate rows for ``new_ids`` (not present yet) and index them; returns their rows."""
        k = new_ids.shape[0]
        need = self._n + k
        cap = self._ids.shape[0]
        if need > cap:
            new_cap = max(need, cap + max(self.min_growth, cap // 8))
            self._ids = _grow(self._ids, new_cap)
            self._emb = _grow(self._emb, new_cap)
            self._conf = _grow(self._conf, new_cap)
        rows = np.arange(self._n, need, dtype=np.int64)
        self._ids[rows] = new_ids
        self._emb[rows] = 0
        self._conf[rows] = 0
        self._n = need
        # Merge into the sorted index: new_ids arrive sorted and absent, so one insert keeps it sorted (O(V)).
        pos = np.searchsorted(self._sorted_ids, new_ids)
        self._sorted_ids = np.insert(self._sorted_ids, pos, new_ids)
        self._sorted_rows = np.insert(self._sorted_rows, pos, rows)
        return rows

    # ------------------------------------------------------------------------------------------------------------
    def remove(self, voxel_ids: np.ndarray) -> int:
        """Drop voxels (e.g. when an edit deletes an object). Returns how many were removed."""
        rows = self.rows_of(voxel_ids)
        rows = np.unique(rows[rows >= 0])
        if rows.size == 0:
            return 0
        keep = np.ones(self._n, bool)
        keep[rows] = False
        self._load(self._ids[: self._n][keep], self._emb[: self._n][keep], self._conf[: self._n][keep])
        return int(rows.size)

    def move(self, old_ids: np.ndarray, new_ids: np.ndarray) -> None:
        """Re-key voxels (an edit moved an object): the embedding of ``old_ids[i]`` is fused into ``new_ids[i]``.

        The moved voxels are removed first, then fused at their new ids with their accumulated confidence.
        """
        found, emb, conf = self.get(old_ids)
        self.remove(np.asarray(old_ids)[found])
        self.fuse(np.asarray(new_ids)[found], emb[found], conf[found])

    def capture(self, voxel_ids: np.ndarray) -> SemanticPatch:
        """Copy the state of these voxels (duplicates merged; absent ones recorded as absent)."""
        vox = np.unique(np.asarray(voxel_ids, np.int64))
        found, emb, conf = self.get(vox)
        return SemanticPatch(voxel_ids=vox, found=found, embeddings=emb, confidences=conf)

    def restore(self, patch: SemanticPatch) -> None:
        """Put captured voxels back exactly as they were (those absent then are removed)."""
        self.remove(patch.voxel_ids)
        if patch.found.any():
            self.fuse(patch.voxel_ids[patch.found], patch.embeddings[patch.found], patch.confidences[patch.found])

    def export_state(self) -> dict:
        """Everything needed to rebuild the store (checkpoints): ``arrays`` (a copy), ``dim``, ``min_growth``."""
        return {"arrays": self.arrays(), "dim": self.dim, "min_growth": self.min_growth}

    def import_state(self, state: dict) -> None:
        """Replace the contents with an :meth:`export_state` dict."""
        self.min_growth = int(state["min_growth"])
        self.dim = None if state["dim"] is None else int(state["dim"])
        self.load(state["arrays"])

    def arrays(self) -> SemanticArrays:
        """A copy of the store, rows ordered by ascending voxel id."""
        rows = self._sorted_rows
        return SemanticArrays(
            voxel_ids=self._sorted_ids.copy(), embeddings=self._emb[rows].copy(), confidences=self._conf[rows].copy()
        )

    def load(self, arrays: SemanticArrays) -> None:
        """Replace the contents (checkpoints)."""
        if len(arrays):
            self.dim = int(arrays.embeddings.shape[1])
        self._load(arrays.voxel_ids, arrays.embeddings, arrays.confidences)

    def _load(self, ids: np.ndarray, emb: np.ndarray, conf: np.ndarray) -> None:
        self._n = int(ids.shape[0])
        self._ids = np.array(ids, dtype=np.int64)
        self._emb = np.array(emb, dtype=np.float16).reshape(self._n, self.dim or 0)
        self._conf = np.array(conf, dtype=np.float32)
        o = np.argsort(self._ids, kind="stable")
        self._sorted_ids = self._ids[o]
        self._sorted_rows = o.astype(np.int64)


def _to_f32(a: np.ndarray) -> np.ndarray:
    """float16/float32 [N, D] -> new float32 [N, D] array.

    float16 goes through torch's vectorised (F16C) cast: numpy's float16 cast is 3-5x slower and was most of a
    keyframe's fusion time. Exact either way (every float16 is a float32).
    """
    if a.dtype == np.float16:
        return torch.from_numpy(np.ascontiguousarray(a)).float().numpy()
    return np.array(a, dtype=np.float32)


def _to_f16(a: np.ndarray) -> np.ndarray:
    """float32 [N, D] -> float16, round to nearest even (bit-identical to numpy's cast, 3x faster)."""
    return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).half().numpy()


def _grow(a: np.ndarray, cap: int) -> np.ndarray:
    """Grow the first axis to ``cap`` rows (new rows zero). In place (realloc) when nothing else views ``a``."""
    if a.flags.owndata and a.base is None and a.flags.c_contiguous:
        try:
            a.resize((cap, *a.shape[1:]), refcheck=True)  # realloc; numpy zero-fills the new tail
            return a
        except (ValueError, SystemError):
            pass  # referenced elsewhere: copy instead
    out = np.zeros((cap, *a.shape[1:]), dtype=a.dtype)
    out[: a.shape[0]] = a
    return out
