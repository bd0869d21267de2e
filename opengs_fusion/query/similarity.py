"""Text-to-map similarity (paper Sec. III-D, first paragraph).

The query embedding is compared with every semantic voxel's fused embedding by cosine similarity, and the
similarities are mapped to [0, 1] by min-max over the voxels for this query (assumption: the ConceptFusion
convention; the paper only says "assuming all the Sim values have been mapped to the range [0, 1]").
Gaussians inherit the similarity of the voxel they are linked to; a Gaussian whose voxel carries no embedding
gets 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from opengs_fusion.query.native import half_matvec
from opengs_fusion.semantics.base import l2_normalize

_NORM_BLOCK_ROWS = 8192
"""Rows whose norms :func:`normalized_embeddings` computes at a time (bounds the float64 temporary)."""


@dataclass(frozen=True, eq=False)
class UnitEmbeddings:
    """The per-snapshot query matrix: float16 voxel embeddings and their float32 inverse norms.

    Unit rows are ``rows * inv_norm[:, None]``; the product is scaled after the float32-accumulated dot, so the
    cosine is exact to ~1e-6 for the stored float16 data (rounding unit rows themselves to float16 would not be:
    a row rescaled by a near-power-of-two factor rounds coherently, up to 5e-4 off in the cosine). Half the
    memory of a float32 unit copy, and none at all when the input is already a C-contiguous float16 array
    (shared, see :func:`normalized_embeddings`); half the bytes read per query.

    Attributes:
        rows: float16 [V, D] C-contiguous voxel embeddings (any length; all-zero rows allowed).
        inv_norm: float32 [V] 1 / L2 norm of each row (0 for an all-zero row, whose cosine is then 0).
        use_native: use the C++ kernel (opengs_fusion/query/native.py) when it builds; False forces the fallback.
    """

    rows: np.ndarray
    inv_norm: np.ndarray
    use_native: bool = True

    def __post_init__(self) -> None:
        r, s = self.rows, self.inv_norm
        if not isinstance(r, np.ndarray) or r.dtype != np.float16 or r.ndim != 2 or not r.flags.c_contiguous:
            raise ValueError("UnitEmbeddings.rows must be a C-contiguous float16 [V, D] array")
        if not isinstance(s, np.ndarray) or s.dtype != np.float32 or s.shape != (r.shape[0],):
            raise ValueError(f"UnitEmbeddings.inv_norm must be float32 [{r.shape[0]}]")

    @property
    def shape(self) -> tuple[int, int]:
        """(V, D)."""
        return self.rows.shape  # type: ignore[return-value]

    @property
    def ndim(self) -> int:
        """Always 2."""
        return 2

    @property
    def nbytes(self) -> int:
        """Bytes referenced (V * D * 2 + V * 4)."""
        return int(self.rows.nbytes + self.inv_norm.nbytes)

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    def __array__(self, dtype: object = None, copy: object = None) -> np.ndarray:
        """float32 [V, D] unit rows for code that wants a plain array (a new array; not the query path)."""
        return (self.rows.astype(np.float32) * self.inv_norm[:, None]).astype(dtype or np.float32, copy=False)


def normalized_embeddings(embeddings: np.ndarray, use_native: bool = True, copy: bool = False) -> UnitEmbeddings:
    """Fused voxel embeddings (float16 [V, D], not re-normalised) -> :class:`UnitEmbeddings`.

    A C-contiguous float16 input is shared, not copied, unless ``copy`` (map snapshots hand out fresh arrays
    that nobody mutates, and QueryEngine keys its cache on the input's identity anyway); any other input is
    converted to float16 once. Inverse norms are computed in float64 from the float16 values, block by block.
    All-zero rows get inv_norm 0 (their cosine with any query is 0). ``use_native=False`` makes
    :func:`cosine_similarity` use the fallback path.
    """
    e = np.asarray(embeddings)
    if e.ndim != 2:
        raise ValueError(f"embeddings must be [V, D], got shape {e.shape}")
    rows = np.array(e, dtype=np.float16, order="C", copy=True if copy else None)
    inv = np.zeros(rows.shape[0], dtype=np.float32)
    for i in range(0, rows.shape[0], _NORM_BLOCK_ROWS):
        blk = rows[i : i + _NORM_BLOCK_ROWS].astype(np.float64)
        n = np.sqrt(np.einsum("ij,ij->i", blk, blk))
        inv[i : i + _NORM_BLOCK_ROWS] = np.where(n > 1e-12, 1.0 / np.maximum(n, 1e-12), 0.0)
    return UnitEmbeddings(rows, inv, use_native=use_native)


def cosine_similarity(unit_embeddings: UnitEmbeddings | np.ndarray, text_embedding: np.ndarray) -> np.ndarray:
    """Cosine similarity of each voxel with the query.

    Args:
        unit_embeddings: :class:`UnitEmbeddings` from :func:`normalized_embeddings` (float16 rows, native
            kernel), or a float [V, D] array of L2-normalised rows (float32 matrix-vector product, as before).
        text_embedding: float [D] query embedding (normalised here).
    Returns:
        float32 [V] in [-1, 1] (float32 accumulation).
    Raises:
        ValueError: when D differs between the voxels and the query.
    """
    t = l2_normalize(np.asarray(text_embedding, dtype=np.float32).reshape(-1))
    if isinstance(unit_embeddings, UnitEmbeddings):
        rows = unit_embeddings.rows
    else:
        rows = np.asarray(unit_embeddings)
    if rows.ndim != 2 or rows.shape[1] != t.shape[0]:
        raise ValueError(f"embedding dimension mismatch: voxels {rows.shape}, query has D={t.shape[0]}")
    if isinstance(unit_embeddings, UnitEmbeddings):
        return half_matvec(rows, unit_embeddings.inv_norm, t, use_native=unit_embeddings.use_native)
    return (rows.astype(np.float32, copy=False) @ t).astype(np.float32, copy=False)


def minmax(values: np.ndarray) -> np.ndarray:
    """float [V] -> float32 [V] in [0, 1] by (x - min) / (max - min).

    A constant vector (no contrast: nothing stands out) maps to all zeros; an empty vector stays empty.
    """
    x = np.asarray(values, dtype=np.float32)
    if x.size == 0:
        return x.copy()
    lo, hi = float(x.min()), float(x.max())
    if hi - lo <= 1e-12:
        return np.zeros_like(x)
    return ((x - lo) / (hi - lo)).astype(np.float32)


def voxel_lookup(sorted_voxel_ids: np.ndarray, query_ids: np.ndarray) -> np.ndarray:
    """Row of each query id in the sorted semantic voxel ids, -1 where absent.

    Args:
        sorted_voxel_ids: int64 [V] ascending (``SemanticArrays.voxel_ids``).
        query_ids: int64 [N] voxel ids (e.g. ``GaussianArrays.voxel_ids``).
    Returns:
        int64 [N] row indices into [0, V) or -1.
    """
    sv = np.asarray(sorted_voxel_ids, dtype=np.int64)
    q = np.asarray(query_ids, dtype=np.int64)
    if sv.size == 0:
        return np.full(q.shape[0], -1, dtype=np.int64)
    pos = np.searchsorted(sv, q)
    pos_c = np.minimum(pos, sv.size - 1)
    found = sv[pos_c] == q
    return np.where(found, pos_c, -1).astype(np.int64)


def gaussian_similarity(voxel_similarity: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Per-Gaussian similarity through its voxel.

    Args:
        voxel_similarity: float32 [V] (normalised to [0, 1]).
        rows: int64 [N] from :func:`voxel_lookup` (-1 = voxel without embedding).
    Returns:
        float32 [N]; 0 where the voxel has no embedding.
    """
    out = np.zeros(rows.shape[0], dtype=np.float32)
    ok = rows >= 0
    out[ok] = voxel_similarity[rows[ok]]
    return out
