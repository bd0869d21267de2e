"""The 3D segmentation benchmark protocol on a mapped scene (paper Table I / IV; :mod:`.segmentation` has the
metrics): one query per ground-truth class, scored by the methods the paper compares.

Methods (:data:`METHODS`):

* ``fixed``: the similarity threshold 0.6 (the paper's baseline), offline judge engine.
* ``adaptive_offline``: adaptive thresholds with the offline judge (no network).
* ``adaptive_oracle``: adaptive thresholds with the ORACLE judge (an upper bound): it reads the ground-truth
  instance mask rendered from the keyframe pose for the GT instance of the query's class nearest the cluster
  (:func:`oracle_mask_fn`). Only where the ground truth can render instance masks (the synthetic room).

:func:`score_methods` is what ``benchmarks/bench_segmentation.py`` and ``opengs-fusion batch`` both run, so a batch
figure and a benchmark figure are the same measurement. :func:`threshold_curve` gives the voxel-level mIoU of one
global threshold over a grid (the "similarity / threshold" curve of the batch report).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence

import numpy as np

from opengs_fusion.eval.segmentation import (
    PointLink,
    SegmentationScores,
    evaluate_predictions,
    link_points,
    threshold_sweep_iou,
    voxel_labels,
)
from opengs_fusion.map.snapshot import MapSnapshot
from opengs_fusion.map.voxels import voxel_centers
from opengs_fusion.query.judges.base import JudgeContext
from opengs_fusion.semantics.base import TextEncoder

METHODS: tuple[str, ...] = ("fixed", "adaptive_offline", "adaptive_oracle")
FIXED_THRESHOLD = 0.6  # the paper's fixed-threshold baseline
MIN_CLASS_POINTS = 50  # a class is queried when it has at least this many GT points (assumption: as bench_segmentation)

#: Renders the GT instance ids (int [H, W]) of a view: (K float64 [3, 3], T_wc camera-to-world [4, 4], width,
#: height) -> instance mask.
InstanceRenderer = Callable[[np.ndarray, np.ndarray, int, int], np.ndarray]


@dataclasses.dataclass(frozen=True)
class LabelledPoints:
    """3D segmentation ground truth: labelled surface points in the map's world frame.

    Attributes:
        points: float [P, 3] world metres.
        class_ids: int [P] class id per point (0 = none / unlabelled, never queried).
        class_names: index = class id; the query text of a class is its name.
        instance_ids: int [P] GT instance per point, or None (then no oracle judge).
        render_instances: renders GT instance masks for the oracle judge, or None.
    """

    points: np.ndarray
    class_ids: np.ndarray
    class_names: Sequence[str]
    instance_ids: np.ndarray | None = None
    render_instances: InstanceRenderer | None = None

    def methods(self) -> tuple[str, ...]:
        """The methods this ground truth can score (the oracle needs instance ids and a renderer)."""
        if self.instance_ids is None or self.render_instances is None:
            return tuple(m for m in METHODS if m != "adaptive_oracle")
        return METHODS


def oracle_mask_fn(render_instances: InstanceRenderer, class_ids: Sequence[int], gt_pts: np.ndarray,
                   gt_inst: np.ndarray, gt_cls: np.ndarray) -> Callable[[JudgeContext], np.ndarray | None]:
    """The OracleJudge callable: the GT instance of any of ``class_ids`` with most GT points within 0.3 m of the
    cluster centroid (else the nearest), rendered from the keyframe pose (bool [H, W]); None when the scene has no
    instance of those classes. Renders are cached per keyframe."""
    renders: dict[int, np.ndarray] = {}
    sel = np.isin(gt_cls, list(class_ids))
    pts, inst = gt_pts[sel], gt_inst[sel]

    def fn(ctx: JudgeContext) -> np.ndarray | None:
        if pts.shape[0] == 0:
            return None
        d = np.linalg.norm(pts - ctx.cluster_centroid[None], axis=1)
        near = d < 0.3
        target = int(np.bincount(inst[near]).argmax()) if near.any() else int(inst[int(d.argmin())])
        if ctx.keyframe_index not in renders:
            kf = ctx.keyframe
            renders[ctx.keyframe_index] = render_instances(kf.K, kf.T_wc, kf.width, kf.height)
        return renders[ctx.keyframe_index] == target

    return fn


@dataclasses.dataclass
class ProtocolResult:
    """What :func:`score_methods` measured.

    Attributes:
        scores: method -> per-class IoU / recall. link: the GT-to-Gaussian link. classes: the queried class ids.
        query_seconds: method -> mean wall seconds of one query.
    """

    scores: dict[str, SegmentationScores]
    link: PointLink
    classes: list[int]
    query_seconds: dict[str, float]


def queried_classes(link: PointLink, class_names: Sequence[str], names: Sequence[str] | None = None,
                    min_points: int = MIN_CLASS_POINTS) -> list[int]:
    """Class ids to query: those with at least ``min_points`` GT points (and, when ``names`` is given, only those
    whose name is listed)."""
    present = [int(c) for c in link.present_classes(min_points=min_points) if int(c) < len(class_names)]
    if names is None:
        return present
    wanted = {n.strip().lower() for n in names}
    return [c for c in present if class_names[c].strip().lower() in wanted]


def score_methods(snapshot: MapSnapshot, text_encoder: TextEncoder, gt: LabelledPoints,
                  methods: Sequence[str] | None = None, names: Sequence[str] | None = None) -> ProtocolResult:
    """Query every GT class (one query at a time, by its name) with each method and score it.

    Args:
        snapshot: the map (Gaussians, semantic voxels, keyframes).
        text_encoder: the query encoder of the map's embedding family.
        gt: the labelled points; the link radius is one TSDF voxel edge (``snapshot.voxel_size``).
        methods: subset of :data:`METHODS` (default: ``gt.methods()``).
        names: restrict the queried classes to these names (None: every class with enough GT points).
    """
    from opengs_fusion.query import QueryEngine
    from opengs_fusion.query.judges import OfflineJudge, OracleJudge

    methods = tuple(methods or gt.methods())
    link = link_points(gt.points, gt.class_ids, snapshot.gaussians.means, snapshot.voxel_size)
    classes = queried_classes(link, gt.class_names, names)
    preds: dict[str, dict[int, np.ndarray]] = {m: {} for m in methods}
    times: dict[str, list[float]] = {m: [] for m in methods}
    offline = QueryEngine(text_encoder, OfflineJudge())
    for c in classes:
        for m in methods:
            if m == "adaptive_oracle":
                assert gt.render_instances is not None and gt.instance_ids is not None
                fn = oracle_mask_fn(gt.render_instances, [c], gt.points, gt.instance_ids, gt.class_ids)
                eng, mode = QueryEngine(text_encoder, OracleJudge(fn)), "adaptive"
            else:
                eng, mode = offline, ("fixed" if m == "fixed" else "adaptive")
            t = time.perf_counter()
            res = eng.query(snapshot, gt.class_names[c], mode=mode,
                            threshold=FIXED_THRESHOLD if mode == "fixed" else None)
            times[m].append(time.perf_counter() - t)
            idx = [o.gaussian_index for o in res.objects]
            preds[m][c] = np.unique(np.concatenate(idx)) if idx else np.zeros(0, np.int64)
    scores = {m: evaluate_predictions(link, preds[m], np.array(classes, dtype=np.int64)) for m in methods}
    return ProtocolResult(scores, link, classes, {m: float(np.mean(v)) if v else 0.0 for m, v in times.items()})


def threshold_curve(snapshot: MapSnapshot, text_encoder: TextEncoder, gt: LabelledPoints, classes: Sequence[int],
                    thresholds: np.ndarray | None = None) -> dict[str, list[float]]:
    """Voxel-level mIoU of one global threshold on the normalised similarity, over a grid.

    Semantic voxels get the majority GT class within one voxel (:func:`voxel_labels`); each class's query is
    thresholded at every t and scored against the voxels of that class (:func:`threshold_sweep_iou`).

    Returns:
        ``{"thresholds": [T], "miou": [T]}`` (fractions; default grid 0..1 in steps of 0.05); empty lists without
        classes or semantic voxels.
    """
    from opengs_fusion.query import QueryEngine

    grid = np.linspace(0.0, 1.0, 21) if thresholds is None else np.asarray(thresholds, dtype=np.float64)
    if not len(classes) or len(snapshot.semantics) == 0:
        return {"thresholds": [], "miou": []}
    centers = voxel_centers(snapshot.semantics.voxel_ids, snapshot.voxel_size)
    labels = voxel_labels(centers, gt.points, gt.class_ids, snapshot.voxel_size)
    engine = QueryEngine(text_encoder)
    table = np.stack([threshold_sweep_iou(engine.similarity(snapshot, gt.class_names[c])[1], labels, c, grid)
                      for c in classes])
    return {"thresholds": [round(float(t), 4) for t in grid], "miou": [round(float(v), 4) for v in table.mean(0)]}


__all__ = ["METHODS", "FIXED_THRESHOLD", "MIN_CLASS_POINTS", "InstanceRenderer", "LabelledPoints", "oracle_mask_fn",
           "ProtocolResult", "queried_classes", "score_methods", "threshold_curve"]
