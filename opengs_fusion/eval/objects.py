"""Object-level evaluation of query answers (issue 14; ScanNet instance benchmark style, beside eval.segmentation).

A query returns objects (oriented 3D boxes with a confidence). Its ground truth is the set of GT instances of the
queried class. Protocol:

1. Overlap: exact 3D IoU of oriented boxes (:func:`box_iou`; the boxes are convex polytopes, their intersection is
   computed as a half-space intersection), or, separately, the distance between box centres (metres). Extents below
   ``min_extent`` (default :data:`MIN_EXTENT`) are widened to it about the centre, on both boxes, before the IoU: a
   map resolves nothing thinner than its voxels, and without this a picture (4 cm deep) or a rug (1 cm) could never
   be matched, because a 1 cm offset across a slab halves its IoU.
2. Instance precision / recall / F1 of one query (:func:`match_scores`): a one-to-one matching between returned
   objects and GT instances that maximises the number of pairs with IoU >= ``iou_threshold`` (0.25, ScanNet's
   AP@25 level) and, among those, the total IoU (:func:`match_pairs`). A returned object that matches nothing is a
   false positive (a second box on an already matched instance included: "one instance -> one object"); a GT
   instance that no object matches is a false negative.
3. AP@0.25 of one query (:func:`average_precision`): objects ranked by confidence; going down the list, each object
   is a true positive when its best-IoU GT instance not yet taken has IoU >= the threshold (greedy by confidence, as
   VOC/COCO/ScanNet), else a false positive; AP is the area under the precision-recall curve with ScanNet's
   integration rule (evaluate_semantic_instance.py: an artificial point (recall 0, precision 1), precision at every
   distinct confidence, trapezoid-like step widths ``convolve(recall, [-0.5, 0, 0.5])``). A query with GT instances
   but no objects has AP 0; a query without GT instances has no AP (None).
4. Absent classes: a query for a class the room does not contain should return nothing; every object returned is a
   false positive (:func:`absent_false_positives`).

Box arguments are anything with ``center`` (float [3], world metres), ``size`` (float [3], full extents along the
box axes, metres) and ``rotation`` (float [3, 3] box-to-world rotation, columns = box axes), as an array or as a
method returning it: :class:`~opengs_fusion.query.objects.OrientedBox` and
:class:`~opengs_fusion.datasets.synthetic.InstanceBox` both qualify (see :func:`as_box`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment, linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection, QhullError

IOU_THRESHOLD = 0.25
"""ScanNet's AP@25 overlap level, used for matching throughout (issue 14)."""

MIN_EXTENT = 0.1
"""Box extents are widened to at least this many metres before an IoU (assumption: two 5 cm voxels, the map's
resolution; the Gaussians of a flat surface scatter about one voxel across it)."""

CENTRE_DISTANCE = 0.3
"""Centre-distance matching radius, metres (assumption: 0.3 m, about half the size of a chair)."""


@dataclasses.dataclass(frozen=True)
class Box:
    """An oriented box in the world frame.

    Attributes:
        center: float64 [3] centre, metres.
        size: float64 [3] full extents along the rotation's columns, metres (>= 0).
        rotation: float64 [3, 3] box-to-world rotation (columns = box axes).
    """

    center: np.ndarray
    size: np.ndarray
    rotation: np.ndarray

    @property
    def volume(self) -> float:
        """Cubic metres."""
        return float(np.prod(self.size))

    def corners(self) -> np.ndarray:
        """float64 [8, 3] world corners."""
        s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        return self.center + (s * (self.size / 2)) @ self.rotation.T

    def halfspaces(self) -> np.ndarray:
        """float64 [6, 4] rows (n, d) with n . x + d <= 0 inside (n = +-box axes, unit)."""
        axes = self.rotation.T  # [3, 3] rows = axes
        normals = np.concatenate([axes, -axes])
        half = np.concatenate([self.size, self.size]) / 2
        d = -(normals @ self.center) - half
        return np.concatenate([normals, d[:, None]], axis=1)


def as_box(obj: Any) -> Box:
    """A :class:`Box` from any object with ``center``, ``size`` and ``rotation`` (array or zero-argument method).

    Raises:
        ValueError: wrong shapes or non-finite values.
    """
    if isinstance(obj, Box):
        return obj
    rot = obj.rotation() if callable(obj.rotation) else obj.rotation
    c = np.asarray(obj.center, dtype=np.float64).reshape(-1)
    s = np.abs(np.asarray(obj.size, dtype=np.float64).reshape(-1))
    r = np.asarray(rot, dtype=np.float64)
    if c.shape != (3,) or s.shape != (3,) or r.shape != (3, 3):
        raise ValueError(f"a box needs center [3], size [3], rotation [3, 3]; got {c.shape}, {s.shape}, {r.shape}")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(s)) and np.all(np.isfinite(r))):
        raise ValueError("box values must be finite")
    return Box(c, s, r)


def intersection_volume(a: Box, b: Box) -> float:
    """Volume (m^3) of the intersection of two oriented boxes (exact up to floating point; 0 when disjoint,
    touching, or when either box is flat)."""
    if a.volume <= 0 or b.volume <= 0:
        return 0.0
    # quick reject: bounding spheres
    if np.linalg.norm(a.center - b.center) > (np.linalg.norm(a.size) + np.linalg.norm(b.size)) / 2:
        return 0.0
    hs = np.concatenate([a.halfspaces(), b.halfspaces()])  # [12, 4]
    # Chebyshev centre: maximise r subject to n . x + r <= -d (unit normals)
    res = linprog(c=[0, 0, 0, -1], A_ub=np.concatenate([hs[:, :3], np.ones((12, 1))], axis=1), b_ub=-hs[:, 3],
                  bounds=[(None, None)] * 3 + [(0, None)], method="highs")
    if not res.success or res.x[3] <= 1e-9:
        return 0.0
    try:
        verts = HalfspaceIntersection(hs, res.x[:3]).intersections
        return float(ConvexHull(verts).volume)
    except (QhullError, ValueError):
        return 0.0


def widened(box: Box, min_extent: float) -> Box:
    """The box with every extent below ``min_extent`` (metres) widened to it, centre and axes unchanged."""
    return Box(box.center, np.maximum(box.size, min_extent), box.rotation) if min_extent > 0 else box


def box_iou(a: Any, b: Any, min_extent: float = 0.0) -> float:
    """3D IoU of two oriented boxes (anything :func:`as_box` accepts), in [0, 1], after widening both boxes'
    extents to at least ``min_extent`` metres (0: none; then a flat box has IoU 0)."""
    ba, bb = widened(as_box(a), min_extent), widened(as_box(b), min_extent)
    inter = intersection_volume(ba, bb)
    union = ba.volume + bb.volume - inter
    return inter / union if union > 0 else 0.0


def iou_matrix(preds: Sequence[Any], gts: Sequence[Any], min_extent: float = MIN_EXTENT) -> np.ndarray:
    """float64 [P, G] 3D IoU of every returned box with every GT box (extents widened to ``min_extent`` m)."""
    pb, gb = [as_box(p) for p in preds], [as_box(g) for g in gts]
    out = np.zeros((len(pb), len(gb)), dtype=np.float64)
    for i, p in enumerate(pb):
        for j, g in enumerate(gb):
            out[i, j] = box_iou(p, g, min_extent)
    return out


def centre_distance_matrix(preds: Sequence[Any], gts: Sequence[Any]) -> np.ndarray:
    """float64 [P, G] Euclidean distance (metres) between box centres."""
    pc = np.array([as_box(p).center for p in preds], dtype=np.float64).reshape(-1, 3)
    gc = np.array([as_box(g).center for g in gts], dtype=np.float64).reshape(-1, 3)
    return np.linalg.norm(pc[:, None, :] - gc[None, :, :], axis=2)


def match_pairs(quality: np.ndarray, ok: np.ndarray) -> list[tuple[int, int]]:
    """One-to-one matching with the most admissible pairs, then the highest total quality.

    Args:
        quality: float [P, G] in [0, 1], higher is better (IoU, or 1 - distance / radius).
        ok: bool [P, G] admissible pairs (e.g. IoU >= 0.25).
    Returns:
        (pred, gt) index pairs, sorted by pred index.
    """
    q = np.asarray(quality, dtype=np.float64)
    ok = np.asarray(ok, dtype=bool)
    if q.size == 0 or not ok.any():
        return []
    big = float(min(q.shape) + 1)  # any extra pair outweighs every quality difference
    w = np.where(ok, big + np.clip(q, 0.0, 1.0), 0.0)
    rows, cols = linear_sum_assignment(w, maximize=True)
    return sorted((int(r), int(c)) for r, c in zip(rows, cols) if ok[r, c])


@dataclasses.dataclass(frozen=True)
class MatchScores:
    """Instance precision / recall / F1 of one query.

    Attributes:
        tp: matched objects. num_pred: returned objects. num_gt: GT instances of the queried class.
        pairs: the (object index, GT index) matches.
    """

    tp: int
    num_pred: int
    num_gt: int
    pairs: tuple[tuple[int, int], ...] = ()

    @property
    def precision(self) -> float:
        """tp / num_pred; 1.0 when nothing was returned and nothing was there, 0.0 when nothing was returned."""
        if self.num_pred == 0:
            return 1.0 if self.num_gt == 0 else 0.0
        return self.tp / self.num_pred

    @property
    def recall(self) -> float:
        """tp / num_gt; 1.0 when there is no GT instance."""
        return self.tp / self.num_gt if self.num_gt else 1.0

    @property
    def f1(self) -> float:
        """Harmonic mean of precision and recall (0 when both are 0)."""
        p, r = self.precision, self.recall
        return 2 * p * r / (p + r) if p + r > 0 else 0.0


def match_scores(preds: Sequence[Any], gts: Sequence[Any], iou_threshold: float = IOU_THRESHOLD,
                 min_extent: float = MIN_EXTENT) -> MatchScores:
    """Precision / recall / F1 of returned boxes against GT boxes at a 3D IoU level (see module docstring)."""
    iou = iou_matrix(preds, gts, min_extent)
    pairs = match_pairs(iou, iou >= iou_threshold) if iou.size else []
    return MatchScores(len(pairs), len(preds), len(gts), tuple(pairs))


def match_scores_centre(preds: Sequence[Any], gts: Sequence[Any], max_distance: float = CENTRE_DISTANCE
                        ) -> MatchScores:
    """Precision / recall / F1 with "centre within ``max_distance`` metres" as the match criterion."""
    if max_distance <= 0:
        raise ValueError(f"max_distance must be > 0, got {max_distance}")
    d = centre_distance_matrix(preds, gts)
    pairs = match_pairs(1.0 - d / max_distance, d <= max_distance) if d.size else []
    return MatchScores(len(pairs), len(preds), len(gts), tuple(pairs))


def ranked_true_positives(confidences: np.ndarray, iou: np.ndarray, iou_threshold: float = IOU_THRESHOLD
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Greedy matching by confidence.

    Args:
        confidences: float [P] object confidences.
        iou: float [P, G] IoU with the GT instances.
        iou_threshold: overlap level.
    Returns:
        (order int64 [P] indices by descending confidence (stable), tp bool [P] in that order).
    """
    conf = np.asarray(confidences, dtype=np.float64).reshape(-1)
    if conf.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, bool)
    iou = np.asarray(iou, dtype=np.float64).reshape(conf.shape[0], -1)
    order = np.argsort(-conf, kind="stable")
    taken = np.zeros(iou.shape[1], dtype=bool)
    tp = np.zeros(conf.shape[0], dtype=bool)
    for k, i in enumerate(order):
        if iou.shape[1] == 0:
            break
        cand = np.where(taken, -1.0, iou[i])
        j = int(np.argmax(cand))
        if cand[j] >= iou_threshold:
            taken[j] = True
            tp[k] = True
    return order, tp


def ap_from_ranking(confidences_sorted: np.ndarray, tp_sorted: np.ndarray, num_gt: int) -> float | None:
    """ScanNet's AP from a ranked list (descending confidence) of true/false positives and the GT count.

    Returns None when ``num_gt`` is 0 (no AP is defined), 0.0 when there are GT instances but no predictions.
    """
    if num_gt <= 0:
        return None
    conf = np.asarray(confidences_sorted, dtype=np.float64).reshape(-1)
    tp = np.asarray(tp_sorted, dtype=bool).reshape(-1)
    if conf.size == 0:
        return 0.0
    # ScanNet evaluates at every distinct confidence c: predictions with confidence >= c are kept
    asc = conf[::-1]
    tp_asc = tp[::-1]
    thresholds, first = np.unique(asc, return_index=True)
    cum = np.concatenate([[0], np.cumsum(tp_asc)])  # cum[k] = TPs among the k lowest
    total_tp = int(tp.sum())
    n = conf.size
    precision = np.zeros(len(first) + 1)
    recall = np.zeros(len(first) + 1)
    for r, k in enumerate(first):
        tpk = total_tp - cum[k]
        fpk = (n - k) - tpk
        precision[r] = tpk / (tpk + fpk)
        recall[r] = tpk / num_gt
    precision[-1], recall[-1] = 1.0, 0.0
    rc = np.concatenate([[recall[0]], recall, [0.0]])
    widths = np.convolve(rc, [-0.5, 0, 0.5], "valid")
    return float(np.dot(precision, widths))


def average_precision(confidences: np.ndarray, preds: Sequence[Any], gts: Sequence[Any],
                      iou_threshold: float = IOU_THRESHOLD, min_extent: float = MIN_EXTENT) -> float | None:
    """AP of one query's objects (boxes ``preds`` with ``confidences`` float [P]) against GT boxes ``gts``.

    None when ``gts`` is empty; see the module docstring for the rule.
    """
    conf = np.asarray(confidences, dtype=np.float64).reshape(-1)
    if conf.shape[0] != len(preds):
        raise ValueError(f"{conf.shape[0]} confidences for {len(preds)} boxes")
    iou = iou_matrix(preds, gts, min_extent)
    order, tp = ranked_true_positives(conf, iou, iou_threshold)
    return ap_from_ranking(conf[order], tp, len(gts))


def absent_false_positives(num_objects: Sequence[int]) -> tuple[float, float]:
    """(mean objects returned per absent-class query, fraction of absent-class queries returning any object).

    Args:
        num_objects: objects returned by each query for a class absent from its room.
    """
    n = np.asarray(num_objects, dtype=np.float64).reshape(-1)
    if n.size == 0:
        return 0.0, 0.0
    return float(n.mean()), float(np.mean(n > 0))


def best_overlap_labels(preds: Sequence[Any], gts: Sequence[Any], labels: Sequence[str],
                        iou_threshold: float = IOU_THRESHOLD, min_extent: float = MIN_EXTENT) -> list[str | None]:
    """What each returned box lies on: the label of its highest-IoU GT box (any class) if >= the threshold, else None.

    For diagnosis (a "chair" box on the stool: "stool"; a box between things: None).
    """
    iou = iou_matrix(preds, gts, min_extent)
    out: list[str | None] = []
    for i in range(len(preds)):
        j = int(np.argmax(iou[i])) if iou.shape[1] else -1
        out.append(labels[j] if j >= 0 and iou[i, j] >= iou_threshold else None)
    return out


__all__ = [
    "Box",
    "CENTRE_DISTANCE",
    "IOU_THRESHOLD",
    "MIN_EXTENT",
    "MatchScores",
    "absent_false_positives",
    "ap_from_ranking",
    "as_box",
    "average_precision",
    "best_overlap_labels",
    "box_iou",
    "centre_distance_matrix",
    "intersection_volume",
    "iou_matrix",
    "match_pairs",
    "match_scores",
    "match_scores_centre",
    "ranked_true_positives",
    "widened",
]
