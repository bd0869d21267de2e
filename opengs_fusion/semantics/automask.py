"""SAM "segment everything" post-processing as in segment-anything's SamAutomaticMaskGenerator (pure functions).

Defaults (SAM's): 32x32 points per side there, 16x16 here (assumption: speed), predicted-IoU threshold 0.88,
stability-score threshold 0.95 with offset 1.0 on the mask logits (threshold 0.0), box NMS at IoU 0.7.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class AutoMaskConfig:
    """Automatic mask generation settings.

    Attributes:
        points_per_side: grid size n (n x n prompts). Default 16 (assumption; SAM uses 32).
        points_per_batch: prompts per decoder call when the decoder has a dynamic batch axis. Default 64 (SAM's).
        pred_iou_thresh: keep masks whose predicted IoU is >= this. Default 0.88 (SAM).
        stability_score_thresh: keep masks whose stability score is >= this. Default 0.95 (SAM).
        stability_score_offset: logit offset of the stability score. Default 1.0 (SAM).
        mask_threshold: logit threshold that binarises masks. Default 0.0 (SAM).
        nms_thresh: suppress a mask whose box IoU (or mask IoU) with a better one exceeds this. Default 0.7 (SAM).
        nms_by: "box" (SAM) or "mask".
        min_mask_area: drop masks with fewer pixels. Default 1 (assumption; SAM's min_mask_region_area=0).
    """

    points_per_side: int = 16
    points_per_batch: int = 64
    pred_iou_thresh: float = 0.88
    stability_score_thresh: float = 0.95
    stability_score_offset: float = 1.0
    mask_threshold: float = 0.0
    nms_thresh: float = 0.7
    nms_by: str = "box"
    min_mask_area: int = 1

    def __post_init__(self) -> None:
        if self.points_per_side < 1 or self.points_per_batch < 1:
            raise ValueError("AutoMaskConfig.points_per_side and points_per_batch must be >= 1")
        if self.nms_by not in ("box", "mask"):
            raise ValueError(f"AutoMaskConfig.nms_by must be 'box' or 'mask', got {self.nms_by!r}")


def point_grid(n: int, width: int, height: int) -> np.ndarray:
    """SAM's ``build_point_grid`` scaled to the image.

    Returns:
        float32 [n*n, 2] (x, y) pixel coordinates of the original image (cell centres, x fastest).
    """
    offset = 1.0 / (2 * n)
    side = np.linspace(offset, 1 - offset, n)
    xs = np.tile(side[None, :], (n, 1))
    ys = np.tile(side[:, None], (1, n))
    pts = np.stack([xs, ys], axis=-1).reshape(-1, 2)
    return (pts * np.array([width, height])).astype(np.float32)


def stability_score(logits: np.ndarray, mask_threshold: float = 0.0, offset: float = 1.0) -> np.ndarray:
    """SAM's stability score: |logits > t + o| / |logits > t - o| per mask.

    Args:
        logits: float [N, H, W] mask logits.
    Returns:
        float32 [N] in [0, 1] (1.0 for an empty union).
    """
    flat = logits.reshape(logits.shape[0], -1)
    inter = (flat > mask_threshold + offset).sum(axis=1).astype(np.float64)
    union = (flat > mask_threshold - offset).sum(axis=1).astype(np.float64)
    return np.where(union > 0, inter / np.maximum(union, 1), 1.0).astype(np.float32)


def mask_boxes(masks: np.ndarray) -> np.ndarray:
    """Tight boxes of bool masks [N, H, W] as float32 [N, 4] (x0, y0, x1, y1), end exclusive; zeros if empty."""
    n = masks.shape[0]
    boxes = np.zeros((n, 4), np.float32)
    rows = masks.any(axis=2)
    cols = masks.any(axis=1)
    for i in range(n):
        r, c = np.flatnonzero(rows[i]), np.flatnonzero(cols[i])
        if r.size:
            boxes[i] = (c[0], r[0], c[-1] + 1, r[-1] + 1)
    return boxes


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes a [N, 4] vs b [M, 4] (x0, y0, x1, y1) -> float32 [N, M]."""
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0).astype(np.float32)


def mask_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of bool masks a [N, H, W] vs b [M, H, W] -> float32 [N, M]."""
    fa = a.reshape(a.shape[0], -1).astype(np.float32)
    fb = b.reshape(b.shape[0], -1).astype(np.float32)
    inter = fa @ fb.T
    union = fa.sum(1)[:, None] + fb.sum(1)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0).astype(np.float32)


def nms(masks: np.ndarray, scores: np.ndarray, thresh: float, by: str = "box") -> np.ndarray:
    """Greedy non-maximum suppression, best score first.

    Args:
        masks: bool [N, H, W]; scores: float [N]; thresh: IoU above which the worse mask is dropped;
        by: "box" (IoU of tight boxes, SAM's choice) or "mask".
    Returns:
        int64 indices of kept masks, best first.
    """
    order = np.argsort(-scores, kind="stable")
    if order.size == 0:
        return order.astype(np.int64)
    iou = box_iou(mask_boxes(masks), mask_boxes(masks)) if by == "box" else mask_iou(masks, masks)
    keep: list[int] = []
    suppressed = np.zeros(len(scores), dtype=bool)
    for i in order:
        if suppressed[i]:
            continue
        keep.append(int(i))
        suppressed |= iou[i] > thresh
    return np.asarray(keep, dtype=np.int64)


def filter_masks(logits: np.ndarray, iou_pred: np.ndarray, cfg: AutoMaskConfig) -> tuple[np.ndarray, np.ndarray]:
    """Predicted-IoU and stability filtering, then NMS.

    Args:
        logits: float32 [N, H, W] mask logits at the original image size.
        iou_pred: float32 [N] predicted IoU.
        cfg: thresholds.
    Returns:
        (masks bool [M, H, W], scores float32 [M] = predicted IoU), best first.
    """
    keep = iou_pred >= cfg.pred_iou_thresh
    if keep.any():
        stab = stability_score(logits[keep], cfg.mask_threshold, cfg.stability_score_offset)
        idx = np.flatnonzero(keep)[stab >= cfg.stability_score_thresh]
    else:
        idx = np.zeros(0, np.int64)
    masks = logits[idx] > cfg.mask_threshold
    area = masks.reshape(len(idx), -1).sum(axis=1) if len(idx) else np.zeros(0, np.int64)
    ok = area >= max(cfg.min_mask_area, 1)
    masks, scores = masks[ok], iou_pred[idx][ok].astype(np.float32)
    kept = nms(masks, scores, cfg.nms_thresh, cfg.nms_by)
    return masks[kept], scores[kept]


def paint_largest_first(masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Paint masks into a label map, largest first so that small regions stay on top.

    Args:
        masks: bool [N, H, W].
    Returns:
        (label_map int32 [H, W] with 0 = none and k = kept[k-1], kept int64 [K] indices into ``masks`` of the
         regions that still own at least one pixel, in label order).
    """
    n = masks.shape[0]
    if n == 0:
        return np.zeros(masks.shape[1:], np.int32), np.zeros(0, np.int64)
    area = masks.reshape(n, -1).sum(axis=1)
    order = np.argsort(-area, kind="stable")
    owner = np.full(masks.shape[1:], -1, dtype=np.int64)
    for i in order:
        owner[masks[i]] = i
    kept = np.array([i for i in range(n) if np.any(owner == i)], dtype=np.int64)
    lut = np.zeros(n + 1, dtype=np.int32)
    lut[kept + 1] = np.arange(1, len(kept) + 1, dtype=np.int32)
    return lut[owner + 1], kept
