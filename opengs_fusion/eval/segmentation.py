"""3D open-vocabulary segmentation metrics (paper IV-A, following OpenGaussian; DESIGN "Evaluation protocol").

Protocol (identical for every method that outputs a set of selected Gaussians per query):

1. Ground truth: labelled surface points (world metres) with a class id per point (e.g.
   ``SyntheticSource.gt_points()``).
2. Label transfer by nearest neighbour within one voxel: every GT point is linked to its nearest map Gaussian
   (centre) if that lies within ``radius`` (default: one TSDF voxel edge). A query's prediction marks a GT point
   positive when its linked Gaussian is selected; GT points with no Gaussian within the radius (surfaces the map
   never reconstructed) are never predicted, but still count as ground truth (so incompleteness costs IoU equally
   for every method). This is "NN from GT points to the map within one voxel"; it does not inflate a selection
   (a selected Gaussian only claims the GT points for which it is the nearest Gaussian).
3. Per class c (one query per class present): IoU_c = |pred AND gt| / |pred OR gt| over GT points,
   recall_c = |pred AND gt| / |gt|; mIoU and mAcc are the means over present classes (classes with at least one GT
   point among the evaluated points, class 0 = "none" excluded).

For threshold studies on the map itself (no queries through the engine), :func:`voxel_labels` transfers GT labels
to semantic voxels (majority class of the GT points within one voxel of the voxel centre) and
:func:`threshold_sweep_iou` gives the voxel-level IoU of ``similarity >= t`` per class over a grid of thresholds,
from which :func:`headroom` reports the best single global threshold vs each class's own best threshold.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np
from scipy.spatial import cKDTree


@dataclasses.dataclass(frozen=True)
class PointLink:
    """GT points linked to map Gaussians.

    Attributes:
        gaussian_row: int64 [P] row (into the map's Gaussian arrays) of each GT point's nearest Gaussian, -1 when
            none lies within the radius.
        class_ids: int64 [P] GT class per point.
        radius: link radius, metres.
    """

    gaussian_row: np.ndarray
    class_ids: np.ndarray
    radius: float

    @property
    def coverage(self) -> float:
        """Fraction of GT points with a Gaussian within the radius."""
        return float(np.mean(self.gaussian_row >= 0)) if self.gaussian_row.size else 0.0

    def present_classes(self, min_points: int = 1) -> np.ndarray:
        """int64 sorted class ids (> 0) with at least ``min_points`` GT points."""
        counts = np.bincount(self.class_ids[self.class_ids > 0], minlength=1)
        return np.flatnonzero(counts >= max(min_points, 1)).astype(np.int64)


def link_points(gt_points: np.ndarray, gt_class_ids: np.ndarray, gaussian_means: np.ndarray,
                radius: float) -> PointLink:
    """Nearest map Gaussian of every GT point within ``radius``.

    Args:
        gt_points: float [P, 3] world metres.
        gt_class_ids: int [P] class ids (0 = none).
        gaussian_means: float [N, 3] Gaussian centres, world metres.
        radius: metres (protocol: one voxel edge).
    """
    pts = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
    cls = np.asarray(gt_class_ids, dtype=np.int64).reshape(-1)
    if cls.shape[0] != pts.shape[0]:
        raise ValueError(f"gt_class_ids has {cls.shape[0]} entries for {pts.shape[0]} points")
    if radius <= 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    means = np.asarray(gaussian_means, dtype=np.float64).reshape(-1, 3)
    row = np.full(pts.shape[0], -1, dtype=np.int64)
    if means.shape[0] and pts.shape[0]:
        dist, idx = cKDTree(means).query(pts, k=1, distance_upper_bound=radius)
        ok = np.isfinite(dist)
        row[ok] = idx[ok]
    return PointLink(row, cls, float(radius))


def predicted_points(link: PointLink, selected_rows: np.ndarray, num_gaussians: int | None = None) -> np.ndarray:
    """bool [P]: GT points whose linked Gaussian is among ``selected_rows`` (int rows or bool [N] mask)."""
    sel = np.asarray(selected_rows)
    n = int(max(link.gaussian_row.max(initial=-1) + 1, num_gaussians or 0))
    if sel.dtype == bool:
        mask = np.zeros(max(n, sel.shape[0]), dtype=bool)
        mask[: sel.shape[0]] = sel
    else:
        sel = sel.astype(np.int64).reshape(-1)
        mask = np.zeros(max(n, int(sel.max(initial=-1)) + 1), dtype=bool)
        mask[sel] = True
    ok = link.gaussian_row >= 0
    out = np.zeros(link.gaussian_row.shape[0], dtype=bool)
    out[ok] = mask[link.gaussian_row[ok]]
    return out


def iou_recall(pred: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """(IoU, recall) of two bool masks of equal shape; IoU of two empty masks is 0 (the class is absent anyway)."""
    p, g = np.asarray(pred, dtype=bool), np.asarray(gt, dtype=bool)
    inter = int(np.count_nonzero(p & g))
    union = int(np.count_nonzero(p | g))
    ng = int(np.count_nonzero(g))
    return (inter / union if union else 0.0), (inter / ng if ng else 0.0)


@dataclasses.dataclass
class SegmentationScores:
    """Per-class IoU / recall and their means (fractions in [0, 1]).

    Attributes:
        iou: class id -> IoU. recall: class id -> recall. miou, macc: means over the evaluated classes.
    """

    iou: dict[int, float]
    recall: dict[int, float]

    @property
    def miou(self) -> float:
        return float(np.mean(list(self.iou.values()))) if self.iou else 0.0

    @property
    def macc(self) -> float:
        return float(np.mean(list(self.recall.values()))) if self.recall else 0.0

    def to_json(self, class_names: list[str] | None = None, percent: bool = True) -> dict:
        f = 100.0 if percent else 1.0
        name = (lambda c: class_names[c]) if class_names else str  # noqa: E731
        return {
            "miou": round(self.miou * f, 2),
            "macc": round(self.macc * f, 2),
            "per_class_iou": {name(c): round(v * f, 2) for c, v in sorted(self.iou.items())},
            "per_class_recall": {name(c): round(v * f, 2) for c, v in sorted(self.recall.items())},
        }


def evaluate_predictions(link: PointLink, predictions: Mapping[int, np.ndarray],
                         classes: np.ndarray | None = None) -> SegmentationScores:
    """Scores of one method.

    Args:
        link: from :func:`link_points`.
        predictions: class id -> selected Gaussian rows of that class's query (int array or bool [N] mask).
        classes: classes to evaluate (default: :meth:`PointLink.present_classes`); a class without a prediction
            counts as an empty selection.
    """
    cls = link.present_classes() if classes is None else np.asarray(classes, dtype=np.int64)
    iou: dict[int, float] = {}
    rec: dict[int, float] = {}
    for c in cls:
        sel = predictions.get(int(c), np.zeros(0, np.int64))
        pred = predicted_points(link, sel)
        iou[int(c)], rec[int(c)] = iou_recall(pred, link.class_ids == c)
    return SegmentationScores(iou, rec)


# ----------------------------------------------------------------------------------------------------------------
# voxel-level threshold studies


def voxel_labels(voxel_centers: np.ndarray, gt_points: np.ndarray, gt_class_ids: np.ndarray,
                 radius: float) -> np.ndarray:
    """GT class of every semantic voxel: majority class of the GT points within ``radius`` of the voxel centre.

    Args:
        voxel_centers: float [V, 3] world metres (``map.voxels.voxel_centers``).
        gt_points: float [P, 3]; gt_class_ids: int [P].
        radius: metres (protocol: one voxel edge).
    Returns:
        int64 [V] class id, -1 where no GT point lies within the radius (the voxel is ignored).
    """
    centers = np.asarray(voxel_centers, dtype=np.float64).reshape(-1, 3)
    cls = np.asarray(gt_class_ids, dtype=np.int64).reshape(-1)
    out = np.full(centers.shape[0], -1, dtype=np.int64)
    if centers.shape[0] == 0 or cls.shape[0] == 0:
        return out
    tree = cKDTree(np.asarray(gt_points, dtype=np.float64).reshape(-1, 3))
    neigh = tree.query_ball_point(centers, r=radius)
    ncls = int(cls.max()) + 1
    for i, idx in enumerate(neigh):
        if idx:
            out[i] = int(np.bincount(cls[idx], minlength=ncls).argmax())
    return out


def threshold_sweep_iou(similarity: np.ndarray, labels: np.ndarray, class_id: int,
                        thresholds: np.ndarray) -> np.ndarray:
    """Voxel-level IoU of ``similarity >= t`` against ``labels == class_id`` for every t.

    Args:
        similarity: float [V] normalised similarity of the class's query per voxel.
        labels: int [V] from :func:`voxel_labels` (-1 = ignored).
        class_id: the queried class.
        thresholds: float [T].
    Returns:
        float64 [T] IoU (0 where both sets are empty).
    """
    ok = np.asarray(labels) >= 0
    s = np.asarray(similarity, dtype=np.float64)[ok]
    g = np.asarray(labels)[ok] == class_id
    t = np.asarray(thresholds, dtype=np.float64)
    order = np.argsort(s)
    s_sorted, g_sorted = s[order], g[order]
    # number of voxels (and GT voxels) with s >= t, by counting from the top
    first = np.searchsorted(s_sorted, t, side="left")
    g_suffix = np.concatenate([np.cumsum(g_sorted[::-1])[::-1], [0]])
    n_pred = s_sorted.size - first
    inter = g_suffix[first]
    union = n_pred + int(g.sum()) - inter
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


@dataclasses.dataclass
class Headroom:
    """Best single global threshold vs per-class best thresholds (fractions).

    Attributes:
        miou_global_best: mIoU at the best threshold shared by all classes.
        global_threshold: that threshold.
        miou_per_class_best: mIoU when each class uses its own best threshold.
        per_class_threshold: class id -> its best threshold.
        miou_at: mIoU at selected fixed thresholds (e.g. 0.6).
    """

    miou_global_best: float
    global_threshold: float
    miou_per_class_best: float
    per_class_threshold: dict[int, float]
    miou_at: dict[float, float]

    @property
    def gap(self) -> float:
        return self.miou_per_class_best - self.miou_global_best


def headroom(similarities: Mapping[int, np.ndarray], labels: np.ndarray, thresholds: np.ndarray | None = None,
             report_at: tuple[float, ...] = (0.6,)) -> Headroom:
    """Threshold headroom of a set of per-class queries on labelled voxels.

    Args:
        similarities: class id -> float [V] normalised similarity of that class's query (one query per class).
        labels: int [V] voxel labels (:func:`voxel_labels`).
        thresholds: grid (default 0..1 in steps of 0.01).
        report_at: thresholds whose mIoU is also reported.
    """
    grid = np.linspace(0.0, 1.0, 101) if thresholds is None else np.asarray(thresholds, dtype=np.float64)
    grid = np.unique(np.concatenate([grid, np.asarray(report_at, dtype=np.float64)]))
    classes = sorted(similarities)
    if not classes:
        raise ValueError("headroom needs at least one class query")
    table = np.stack([threshold_sweep_iou(similarities[c], labels, c, grid) for c in classes])  # [C, T]
    mean = table.mean(axis=0)
    gi = int(np.argmax(mean))
    best = table.argmax(axis=1)
    at = {float(t): float(mean[int(np.argmin(np.abs(grid - t)))]) for t in report_at}
    return Headroom(
        miou_global_best=float(mean[gi]),
        global_threshold=float(grid[gi]),
        miou_per_class_best=float(table.max(axis=1).mean()),
        per_class_threshold={c: float(grid[b]) for c, b in zip(classes, best)},
        miou_at=at,
    )


__all__ = [
    "PointLink",
    "link_points",
    "predicted_points",
    "iou_recall",
    "SegmentationScores",
    "evaluate_predictions",
    "voxel_labels",
    "threshold_sweep_iou",
    "Headroom",
    "headroom",
]
