"""Density clustering of selected Gaussians (paper Sec. III-D, Stage 1) and seed-guided cleaning.

DBSCAN on a SciPy k-d tree and connected components, labelled as scikit-learn's ``DBSCAN`` labels them (its
import took 1.4 s of every query process): clusters are numbered in the order of their lowest-index core point,
and a border point within reach of several clusters joins the lowest-numbered one (the first to reach it when
scikit-learn expands clusters in index order). tests/test_query_adaptive.py checks the labels against
scikit-learn's.
"""

from __future__ import annotations

import numpy as np


def dbscan_labels(points: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """DBSCAN labels of points.

    Args:
        points: float [P, 3] world coordinates, metres.
        eps: neighbourhood radius, metres.
        min_samples: core-point neighbourhood size (including the point).
    Returns:
        int64 [P]; -1 = noise, else cluster index.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    if eps <= 0 or min_samples < 1:
        raise ValueError(f"DBSCAN needs eps > 0 and min_samples >= 1, got eps={eps}, min_samples={min_samples}")
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n = pts.shape[0]
    pairs = cKDTree(pts).query_pairs(eps, output_type="ndarray")  # [E, 2], i < j, distance <= eps
    i, j = pairs[:, 0], pairs[:, 1]
    core = np.bincount(np.concatenate([i, j]), minlength=n) + 1 >= min_samples  # the point counts itself
    both = core[i] & core[j]
    graph = coo_matrix((np.ones(int(both.sum()), np.int8), (i[both], j[both])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    labels = np.full(n, -1, np.int64)
    core_idx = np.flatnonzero(core)
    # number the clusters by their lowest-index core point
    _, first = np.unique(comp[core_idx], return_index=True)
    order = np.empty(comp.max() + 1, np.int64)
    order[comp[core_idx[np.sort(first)]]] = np.arange(first.size)
    labels[core_idx] = order[comp[core_idx]]
    # border points: the lowest cluster number among their core neighbours
    src = np.concatenate([i, j])
    dst = np.concatenate([j, i])
    edge = core[src] & ~core[dst]
    if edge.any():
        border = np.full(n, np.iinfo(np.int64).max, np.int64)
        np.minimum.at(border, dst[edge], labels[src[edge]])
        hit = border != np.iinfo(np.int64).max
        labels[hit] = border[hit]
    return labels


def dbscan_clusters(points: np.ndarray, eps: float, min_samples: int) -> list[np.ndarray]:
    """Clusters as index arrays into ``points`` (int64), largest first; noise points are dropped.

    Every cluster is returned (several instances of a query are expected), not just the best one.
    """
    labels = dbscan_labels(points, eps, min_samples)
    clusters = [np.flatnonzero(labels == c) for c in np.unique(labels) if c >= 0]
    clusters.sort(key=lambda c: (-c.size, int(c[0])))
    return clusters


def keep_seed_components(points: np.ndarray, seed: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """Clean a selection: keep the DBSCAN component(s) that contain at least one seed point.

    Args:
        points: float [P, 3] selected Gaussian centres, metres.
        seed: bool [P], True for points of the seed cluster.
        eps, min_samples: DBSCAN parameters.
    Returns:
        bool [P] mask of kept points (noise and components without a seed point are dropped).
    """
    labels = dbscan_labels(points, eps, min_samples)
    seed = np.asarray(seed, dtype=bool)
    keep_labels = np.unique(labels[seed & (labels >= 0)])
    return np.isin(labels, keep_labels) & (labels >= 0)
