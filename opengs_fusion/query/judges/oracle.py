"""ORACLE judge, for benchmarks only: an UPPER BOUND on what any judge can achieve, because it reads ground truth.

It is constructed with a callable that returns the ground-truth instance mask of the target instance in the
keyframe of a given context (the caller decides which GT instance a cluster corresponds to, e.g. from
``context.cluster_centroid``), and picks the candidate whose rendered mask has the highest IoU with it (scores
within ``tie_tolerance`` of the best are tied, ties go to the lower threshold, as in the offline judge). Its
``agreement`` is the chosen mask's precision against the GT mask (0 without a GT mask), so the adaptive loop drops
clusters that are not the queried class. Never use it for reported "adaptive" results without naming it as the oracle.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from opengs_fusion.query.judges.base import (
    JudgeContext,
    JudgeDecision,
    all_tied,
    boundary_radius_px,
    middle_index,
    pick_best,
    precision,
    resample_nearest,
    tolerant_iou,
)

GtMaskFn = Callable[[JudgeContext], "np.ndarray | None"]


class OracleJudge:
    """Ground-truth upper-bound judge (benchmarks only).

    Args:
        gt_mask: context -> bool [H, W] GT instance mask in the keyframe (any resolution; resampled to the
            candidate masks' resolution), or None when the instance is not known there (-> middle candidate,
            fallback=True, agreement 0).
        tie_tolerance: IoU scores within this of the best are tied (see :func:`pick_best`; assumption: 0.02, as the
            offline judge).
        boundary_voxels: disagreement within this many voxel edges (projected) of the GT mask's border is not
            counted (see :func:`~opengs_fusion.query.judges.base.tolerant_iou`; assumption: 1.2, as the offline
            judge; 0 = plain IoU; measurements in docs/decisions.md, Query).
    """

    def __init__(self, gt_mask: GtMaskFn, tie_tolerance: float = 0.02, boundary_voxels: float = 1.2) -> None:
        self._gt_mask = gt_mask
        self.tie_tolerance = float(tie_tolerance)
        self.boundary_voxels = float(boundary_voxels)

    def __repr__(self) -> str:
        return "OracleJudge(<ground-truth mask callable>)"

    def pick(self, query: str, images: list[np.ndarray], context: JudgeContext) -> JudgeDecision:
        n = len(context.masks)
        gt = self._gt_mask(context)
        if gt is None or n == 0:
            return JudgeDecision(
                index=middle_index(max(n, len(images))), fallback=True, raw="no GT mask", agreement=0.0
            )
        gt = resample_nearest(np.asarray(gt).astype(bool), context.masks[0].shape)
        r = boundary_radius_px(context, self.boundary_voxels)
        scores = np.array([tolerant_iou(np.asarray(m, dtype=bool), gt, r) for m in context.masks])
        i = pick_best(scores, self.tie_tolerance)
        return JudgeDecision(index=i, fallback=False, raw=f"oracle IoU {np.round(scores, 3).tolist()}",
                             agreement=precision(np.asarray(context.masks[i], dtype=bool), gt),
                             abstain=all_tied(scores, self.tie_tolerance))
