"""Text-to-map similarity (paper Sec. III-D, first paragraph).

The query embedding is compared with every semantic voxel's fused embedding by cosine similarity, and the
similarities are mapped to [0, 1] by min-max over the voxels for this query (assumption: the ConceptFusion
convention; the paper only says "assuming all the Sim values have been mapped to the range [0, 1]").
Gaussians inherit the similarity of the voxel they are linked to; a Gaussian whose voxel carries no embedding
gets 0.
"""

from __future__ import annotations

import numpy as np

from opengs_fusion.semantics.base import l2_normalize


def normalized_embeddings(embeddings: np.ndarray) -> np.ndarray:
    """Fused voxel embeddings (float16 [V, D], not re-normalised) -> float32 [V, D] unit rows.

    All-zero rows stay zero (their cosine with any query is 0).
    """
    return l2_normalize(np.asarray(embeddings, dtype=np.float32), axis=1)


def cosine_similarity(unit_embeddings: np.ndarray, text_embedding: np.ndarray) -> np.ndarray:
    """Cosine similarity of each voxel with the query.

    Args:
        unit_embeddings: float32 [V, D] L2-normalised voxel embeddings (see :func:`normalized_embeddings`).
        text_embedding: float [D] query embedding (normalised here).
    Returns:
        float32 [V] in [-1, 1]; one vectorised float32 matrix-vector product.
    """
    t = l2_normalize(np.asarray(text_embedding, dtype=np.float32).reshape(-1))
    if unit_embeddings.ndim != 2 or unit_embeddings.shape[1] != t.shape[0]:
        raise ValueError(f"embedding dimension mismatch: voxels {unit_embeddings.shape}, query has D={t.shape[0]}")
    return (unit_embeddings @ t).astype(np.float32, copy=False)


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
