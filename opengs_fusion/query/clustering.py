"""Density clustering of selected Gaussians (paper Sec. III-D, Stage 1) and seed-guided cleaning."""

from __future__ import annotations

import numpy as np
from sklearn.cluster import DBSCAN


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
    return DBSCAN(eps=eps, min_samples=min_samples, algorithm="kd_tree").fit(pts).labels_.astype(np.int64)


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
