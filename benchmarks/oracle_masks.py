"""The oracle judge's ground-truth mask, shared by bench_segmentation and bench_objects."""

from __future__ import annotations

import numpy as np

from opengs_fusion.datasets.synthetic import SyntheticSource
from opengs_fusion.query.judges.base import JudgeContext


def gt_mask_fn(source: SyntheticSource, class_ids: list[int], gt_pts: np.ndarray, gt_inst: np.ndarray,
               gt_cls: np.ndarray):
    """OracleJudge callable : the GT instance of any of ``class_ids``
    with most GT points within 0.3 m of the cluster centroid (else the nearest), rendered from the keyframe pose;
    None when the room has no instance of those classes."""
    renders: dict[int, np.ndarray] = {}
    sel = np.isin(gt_cls, class_ids)
    pts, inst = gt_pts[sel], gt_inst[sel]

    def fn(ctx: JudgeContext) -> np.ndarray | None:
        if pts.shape[0] == 0:
            return None
        d = np.linalg.norm(pts - ctx.cluster_centroid[None], axis=1)
        near = d < 0.3
        target = int(np.bincount(inst[near]).argmax()) if near.any() else int(inst[int(d.argmin())])
        if ctx.keyframe_index not in renders:
            kf = ctx.keyframe
            renders[ctx.keyframe_index] = source.render_view(kf.K, kf.T_wc, kf.width, kf.height).instance
        return renders[ctx.keyframe_index] == target

    return fn
