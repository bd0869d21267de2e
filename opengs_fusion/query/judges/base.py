"""The judge interface: pick the best of n candidate renders of one cluster in one keyframe (paper Stage 4)."""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

import numpy as np

from opengs_fusion.map.snapshot import KeyframeInfo


class JudgeError(RuntimeError):
    """The judge could not answer at all (e.g. endpoint unreachable after retries); message is one line."""


@dataclasses.dataclass(frozen=True)
class JudgeContext:
    """What a judge may look at besides the images.

    Attributes:
        thresholds: float [n] candidate thresholds, ascending, same order as the images.
        keyframe: the keyframe the candidates were rendered from.
        keyframe_index: its index in ``MapSnapshot.keyframes``.
        masks: n bool [H', W'] candidate masks (rendered alpha > 0.5) in the *scaled full keyframe image*
            (H' = round(height * scale), W' likewise; zeros outside the crop window).
        seed_mask: bool [H', W'] rendered mask of the cluster's seed Gaussians (the Stage-1 cluster), or None.
        crop: (x0, y0, x1, y1) crop window of the images in scaled pixels.
        scale: scale of the masks relative to the keyframe resolution.
        query_embedding: float32 [D] L2-normalised text embedding of the query.
        cluster_index: index of the Stage-1 cluster.
        cluster_centroid: float64 [3] world centroid of the seed cluster, metres.
        iteration: refinement iteration (0-based).
        query_reference: the best cosine between ``query_embedding`` and any region embedding stored in any
            keyframe of the map (the query's own scale in this map), or None when the map stores no regions.
            Lets a judge tell "the best match in this view" from "a match for the query at all".
        voxel_size: the map's TSDF voxel edge, metres, or None (sets the scale of :func:`boundary_radius_px`).
    """

    thresholds: np.ndarray
    keyframe: KeyframeInfo
    keyframe_index: int
    masks: list[np.ndarray]
    seed_mask: np.ndarray | None
    crop: tuple[int, int, int, int]
    scale: float
    query_embedding: np.ndarray
    cluster_index: int = 0
    cluster_centroid: np.ndarray | None = None
    iteration: int = 0
    query_reference: float | None = None
    voxel_size: float | None = None


@dataclasses.dataclass(frozen=True)
class JudgeDecision:
    """A judge's answer.

    Attributes:
        index: chosen candidate, 0-based.
        fallback: True when the judge could not decide from evidence (unparseable answer, no regions, ...) and
            used its documented default.
        raw: the raw answer text (MLLM) or a short explanation, or None.
        agreement: how much of the chosen candidate the judge's evidence confirms, in [0, 1]: the precision
            |M & T| / |M| of its mask M against the target T (offline: the relevant 2D regions; oracle: the GT
            mask), so a partially reconstructed object still agrees fully; 0 = no evidence that the queried object
            is there at all; None when the judge cannot tell (an MLLM only ranks). The adaptive loop rejects
            clusters whose agreement stays below ``AdaptiveConfig.min_agreement``.
        abstain: True when the judge found every candidate equally good (all scores tied, e.g. a wall that fills
            the whole view: every candidate mask is the full image); the index is then only a default, and the
            adaptive loop does not count it as a vote (``AdaptiveConfig.ignore_abstentions``).
    """

    index: int
    fallback: bool = False
    raw: str | None = None
    agreement: float | None = None
    abstain: bool = False


@runtime_checkable
class Judge(Protocol):
    """Picks one candidate image per view."""

    def pick(self, query: str, images: list[np.ndarray], context: JudgeContext) -> JudgeDecision: ...


def middle_index(n: int) -> int:
    """The documented fallback candidate: the middle one (index n // 2)."""
    return max(0, n // 2)


def resample_nearest(labels: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resample of a 2D array to ``shape`` (pixel-centre aligned)."""
    h, w = labels.shape[:2]
    H, W = shape
    if (h, w) == (H, W):
        return labels
    rows = np.minimum(((np.arange(H) + 0.5) * h / H).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(W) + 0.5) * w / W).astype(np.int64), w - 1)
    return labels[rows[:, None], cols[None, :]]


def pick_best(scores: np.ndarray, tolerance: float = 0.0) -> int:
    """Index of the best score; candidates within ``tolerance`` of the best count as tied and the tie goes to the
    lowest index (= the lowest, most inclusive threshold: thresholds are ascending).

    Why inclusive: a rendered mask saturates (dropping interior Gaussians hardly changes alpha > 0.5), so among
    candidates that agree equally well in 2D the most inclusive one keeps most of the object's 3D surface.
    ``tolerance`` < 0 selects the old rule (exact ties to the highest index, the least inclusive).
    """
    s = np.asarray(scores, dtype=np.float64)
    best = float(s.max())
    if tolerance < 0:
        return int(np.flatnonzero(s >= best - 1e-12)[-1])
    return int(np.flatnonzero(s >= best - tolerance - 1e-12)[0])


def boundary_radius_px(context: JudgeContext, voxels: float) -> int:
    """``voxels`` voxel edges at the cluster centroid's depth, in pixels of the candidate masks (rounded; 0 when
    the context lacks the voxel size or the centroid, or the centroid is behind the camera).

    That is how far a rendered candidate overhangs the object's silhouette (Gaussians are about a voxel wide).
    """
    if voxels <= 0 or context.voxel_size is None or context.cluster_centroid is None:
        return 0
    T_cw = np.linalg.inv(np.asarray(context.keyframe.T_wc, dtype=np.float64))
    z = float(T_cw[2, :3] @ np.asarray(context.cluster_centroid, dtype=np.float64) + T_cw[2, 3])
    if z <= 1e-3:
        return 0
    f = float(np.asarray(context.keyframe.K, dtype=np.float64)[0, 0]) * float(context.scale)
    return int(round(voxels * float(context.voxel_size) * f / z))


def all_tied(scores: np.ndarray, tolerance: float) -> bool:
    """True when every score lies within ``max(tolerance, 0)`` of the best (the candidates are indistinguishable)."""
    s = np.asarray(scores, dtype=np.float64)
    return bool(s.size > 1 and float(s.max() - s.min()) <= max(tolerance, 0.0) + 1e-12)


def precision(mask: np.ndarray, target: np.ndarray) -> float:
    """|mask & target| / |mask| of two bool masks of equal shape (0 when ``mask`` is empty)."""
    n = np.count_nonzero(mask)
    return float(np.count_nonzero(mask & target)) / n if n else 0.0


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two bool masks of equal shape (0 when both are empty)."""
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b)) / union if union else 0.0


def tolerant_iou(mask: np.ndarray, target: np.ndarray, tolerance_px: int) -> float:
    """IoU of two bool masks of equal shape that forgives disagreement within ``tolerance_px`` of the target's
    border: |M & T| / (|M & T| + |erode(T) \\ M| + |M \\ dilate(T)|) (square structuring element of radius
    ``tolerance_px``; 0 -> the plain IoU). Rendered Gaussians overhang an object's silhouette by a pixel or two and
    2D region borders bleed into their neighbours, so near-border pixels say nothing about the threshold; counting
    them makes the tightest (highest-threshold) candidate win only because it overhangs least.
    """
    m, t = np.asarray(mask, dtype=bool), np.asarray(target, dtype=bool)
    r = int(tolerance_px)
    if r <= 0:
        return iou(m, t)
    from scipy import ndimage

    k = 2 * r + 1  # square element: separable min/max filters, O(pixels) whatever the radius
    t8 = t.view(np.uint8)
    core = ndimage.minimum_filter(t8, size=k, mode="constant", cval=0).astype(bool)
    grown = ndimage.maximum_filter(t8, size=k, mode="constant", cval=0).astype(bool)
    inter = int(np.count_nonzero(m & t))
    miss = int(np.count_nonzero(core & ~m))
    spill = int(np.count_nonzero(m & ~grown))
    den = inter + miss + spill
    return inter / den if den else 0.0
