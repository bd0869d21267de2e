"""Region crops for CLIP, as the authors prepare them (ConceptFusion / LangSplat / OpenGaussian style).

For each region mask: zero the pixels outside the mask, crop to the mask's bounding box, zero-pad to a square
(crop centred), resize to the CLIP input size ``S`` (bicubic, CLIP's interpolation), then CLIP normalisation
``(x / 255 - mean) / std`` per channel.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from PIL import Image


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    """Tight bounding box of a non-empty bool mask [H, W] as ``(v0, v1, u0, u1)`` (end exclusive, pixels)."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        raise ValueError("mask_bbox: empty mask")
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def masked_square_crop(rgb: np.ndarray, mask: np.ndarray, size: int) -> np.ndarray:
    """One region crop.

    Args:
        rgb: uint8 [H, W, 3] image.
        mask: bool [H, W] region mask (non-empty).
        size: output side S (pixels).
    Returns:
        uint8 [S, S, 3]: masked bounding-box crop, zero-padded to a centred square, resized bicubically to S.
    """
    v0, v1, u0, u1 = mask_bbox(mask)
    crop = rgb[v0:v1, u0:u1] * mask[v0:v1, u0:u1, None].astype(np.uint8)
    h, w = crop.shape[:2]
    side = max(h, w)
    square = np.zeros((side, side, 3), dtype=np.uint8)
    dv, du = (side - h) // 2, (side - w) // 2
    square[dv : dv + h, du : du + w] = crop
    if side == size:
        return square
    return np.asarray(Image.fromarray(square).resize((size, size), Image.BICUBIC), dtype=np.uint8)


def normalize_crops(crops: np.ndarray, mean: Sequence[float], std: Sequence[float]) -> np.ndarray:
    """CLIP normalisation.

    Args:
        crops: uint8 [B, S, S, 3].
        mean, std: 3 per-channel values in [0, 1] units (e.g. OpenAI CLIP mean 0.4815, 0.4578, 0.4082).
    Returns:
        float32 [B, 3, S, S] ``(crops / 255 - mean) / std``, channels first ("pixel_values").
    """
    x = crops.astype(np.float32) / 255.0
    x = (x - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


def region_pixel_values(rgb: np.ndarray, masks: np.ndarray, size: int, mean: Sequence[float],
                        std: Sequence[float]) -> np.ndarray:
    """All region crops of one image, normalised.

    Args:
        rgb: uint8 [H, W, 3].
        masks: bool [N, H, W] non-empty region masks.
        size, mean, std: CLIP input side and normalisation (see :func:`normalize_crops`).
    Returns:
        float32 [N, 3, S, S].
    """
    if len(masks) == 0:
        return np.zeros((0, 3, size, size), dtype=np.float32)
    crops = np.stack([masked_square_crop(rgb, m, size) for m in masks])
    return normalize_crops(crops, mean, std)
