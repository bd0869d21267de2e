"""An offline judge: no network, no ground truth; it picks from image evidence the map already stores.

Criterion ("agreement with the keyframe's own 2D segmentation"):

1. Relevant regions. The keyframe stores the extractor's region label map and one embedding per region. A region
   is *relevant* to the query when the cosine of its embedding with the query embedding is within ``margin`` of the
   best region in that view (the view's own best match defines the scale, so the rule works for CLIP-like and
   sentence-encoder spaces alike) and within ``reference_margin`` of the best region of the whole map
   (``context.query_reference``; without it this second test is skipped), so that the best match of a view that
   does not show the queried object at all (a floor for "chair") is not taken for it.
2. Target. Of the relevant regions, those that overlap the cluster's footprint (the rendered seed cluster, or the
   union of the candidate masks when there is no seed mask) with overlap coefficient
   |R & S| / min(|R|, |S|) >= ``min_overlap`` form the target T (their union). If none qualifies, the single
   region that passes the reference test with the largest overlap coefficient times cosine is the target, if it
   overlaps at all.
3. Score. score(q) = IoU(M_q, T), where M_q is candidate q's rendered mask. A threshold that is too low spills
   into neighbouring surfaces (the union grows, IoU drops); one that is too high leaves holes (the intersection
   shrinks). Scores within ``tie_tolerance`` of the best count as tied and the tie goes to the lower threshold
   (the more inclusive selection: rendered masks saturate, so equal 2D agreement hides more 3D surface at the
   lower threshold; see :func:`pick_best`).
4. Agreement (``JudgeDecision.agreement``): the chosen candidate's precision |M & T| / |M|; 0 when the view has
   regions but none relevant to the query overlaps the footprint (the cluster is probably not the queried object),
   None when the keyframe stores no regions (no evidence either way), and None when the region on the footprint is
   the view's own best match for the query and misses the map-wide reference by less than ``weak_margin`` (this
   view sees the candidate weakly, the extractor's per-frame noise, which is no evidence against it; a view whose
   best match is far below the map's, a floor for "chair", still counts against the cluster).

Fallback (``fallback=True``): when the keyframe has no regions, or no relevant region overlaps the footprint, the
score is coverage x solidity, coverage = |M_q & S| / |S| (how much of the confident seed footprint the candidate
shows) and solidity = |M_q| / area of M_q's bounding box (scattered spill lowers it); S = seed mask (or union of
masks).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from opengs_fusion.query.judges.base import (
    JudgeContext,
    JudgeDecision,
    all_tied,
    boundary_radius_px,
    pick_best,
    precision,
    resample_nearest,
    tolerant_iou,
)


@dataclasses.dataclass(frozen=True)
class OfflineJudgeConfig:
    """Attributes:
    margin: cosine margin below the view's best region for a region to count as relevant (assumption: 0.05).
    min_overlap: overlap coefficient with the cluster footprint for a relevant region to join the target
        (assumption: 0.3).
    reference_margin: cosine margin below the best region of the whole map (``JudgeContext.query_reference``)
        for a region to count as relevant at all (assumption: 0.12, measured on the synthetic rooms: atypical
        instances of the queried class stay within it, unrelated surfaces fall outside; docs/decisions.md).
    tie_tolerance: IoU scores within this of the best are tied; ties go to the lowest threshold (assumption: 0.02;
        a negative value restores exact ties to the highest threshold).
    boundary_voxels: assumption: 1.2. Disagreement within this many voxel edges (projected at the cluster's
        depth, :func:`~opengs_fusion.query.judges.base.boundary_radius_px`) of the target's border is not counted
        in the score (:func:`~opengs_fusion.query.judges.base.tolerant_iou`; 0 = plain IoU). Best of the values
        tried on the segmentation benchmark (docs/decisions.md "Query"); with plain IoU the judge kept choosing
        the tightest candidate because it overhangs the 2D region least.
    weak_margin: a view whose region on the cluster's footprint is that view's best match for the query, fails
        the reference test but lies within this cosine of the map's best, reports no agreement (None) instead of
        0: it neither confirms nor rejects the cluster (assumption: 0.2; None = such views count against it, as
        before). Measured in docs/objects.md: the vase of room 0 was rejected by two of its three views, where its
        region reached 0.74-0.79 against the map's best 0.92.
    """

    margin: float = 0.05
    min_overlap: float = 0.3
    reference_margin: float = 0.12
    tie_tolerance: float = 0.02
    boundary_voxels: float = 1.2
    weak_margin: float | None = 0.2


def _bbox_solidity(mask: np.ndarray) -> float:
    ys, xs = np.nonzero(mask)
    if ys.size == 0:
        return 0.0
    area = (ys.max() - ys.min() + 1) * (xs.max() - xs.min() + 1)
    return float(ys.size) / float(area)


class OfflineJudge:
    """Picks the candidate whose rendered mask best agrees with the stored 2D regions relevant to the query."""

    def __init__(self, config: OfflineJudgeConfig | None = None) -> None:
        self.config = config or OfflineJudgeConfig()

    def __repr__(self) -> str:
        return f"OfflineJudge({self.config})"

    def target_mask(self, context: JudgeContext, footprint: np.ndarray) -> np.ndarray | None:
        """Union of the relevant regions overlapping ``footprint`` (bool, mask resolution), or None."""
        return self._target(context, footprint)[0]

    def _target(self, context: JudgeContext, footprint: np.ndarray) -> tuple[np.ndarray | None, bool]:
        """(:meth:`target_mask`, whether the view is *weak*: a region overlapping the footprint (overlap coefficient
        >= ``min_overlap``) is the view's best match for the query, below the map-wide reference test but within
        ``weak_margin`` of the reference)."""
        kf = context.keyframe
        if kf.region_labels is None or kf.region_embeddings is None or len(kf.region_embeddings) == 0:
            return None, False
        labels = resample_nearest(np.asarray(kf.region_labels), footprint.shape)
        emb = np.asarray(kf.region_embeddings, dtype=np.float32)
        emb = emb / np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
        q = np.asarray(context.query_embedding, dtype=np.float32).reshape(-1)
        q = q / max(float(np.linalg.norm(q)), 1e-12)
        if emb.shape[1] != q.shape[0]:
            raise ValueError(f"region embeddings have D={emb.shape[1]}, query embedding has D={q.shape[0]}")
        cos = emb @ q
        present = np.unique(labels[labels > 0]) - 1
        if present.size == 0:
            return None, False
        best_cos = float(cos[present].max())
        ref = context.query_reference
        floor = -np.inf if ref is None else float(ref) - self.config.reference_margin
        wm = self.config.weak_margin
        weak_floor = np.inf if ref is None or wm is None else float(ref) - wm
        fp_area = max(1, int(np.count_nonzero(footprint)))
        target = np.zeros_like(footprint)
        weak = False
        fallback_region, fallback_score = -1, 0.0
        for r in present:
            region = labels == (r + 1)
            inter = int(np.count_nonzero(region & footprint))
            if inter == 0:
                continue
            coeff = inter / min(int(np.count_nonzero(region)), fp_area)
            if cos[r] < floor:
                weak = weak or (cos[r] >= best_cos and coeff >= self.config.min_overlap and weak_floor <= cos[r])
                continue
            if cos[r] >= best_cos - self.config.margin and coeff >= self.config.min_overlap:
                target |= region
            elif coeff * float(cos[r]) > fallback_score:
                fallback_region, fallback_score = int(r), coeff * float(cos[r])
        if target.any():
            return target, weak
        if fallback_region >= 0:
            return labels == (fallback_region + 1), weak
        return None, weak

    def pick(self, query: str, images: list[np.ndarray], context: JudgeContext) -> JudgeDecision:
        masks = [np.asarray(m, dtype=bool) for m in context.masks]
        if not masks:
            raise ValueError("OfflineJudge.pick needs the candidate masks in the context")
        footprint = context.seed_mask if context.seed_mask is not None and context.seed_mask.any() else None
        if footprint is None:
            footprint = np.logical_or.reduce(masks)
        target, weak = self._target(context, footprint) if footprint.any() else (None, False)
        tol = self.config.tie_tolerance
        if target is not None:
            r = boundary_radius_px(context, self.config.boundary_voxels)
            scores = np.array([tolerant_iou(m, target, r) for m in masks])
            if scores.max() > 0:
                i = pick_best(scores, tol)
                return JudgeDecision(index=i, fallback=False, raw=f"region IoU {np.round(scores, 3).tolist()}",
                                     agreement=precision(masks[i], target), abstain=all_tied(scores, tol))
        kf = context.keyframe
        has_regions = kf.region_labels is not None and kf.region_embeddings is not None and len(kf.region_embeddings)
        fp = max(1, int(np.count_nonzero(footprint)))
        scores = np.array([np.count_nonzero(m & footprint) / fp * _bbox_solidity(m) for m in masks])
        i = pick_best(scores, tol)
        return JudgeDecision(
            index=i, fallback=True, raw=f"no matching regions; coverage*solidity {np.round(scores, 3).tolist()}",
            agreement=0.0 if has_regions and not weak else None,
            abstain=all_tied(scores, tol),
        )
