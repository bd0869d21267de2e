"""Segmenter regions + CLIP region embeddings -> RegionSet (paper Sec. III-A).

Region masks come from a segmenter (:class:`~opengs_fusion.semantics.sam_onnx.SamOnnx`), are painted largest
first (small regions stay on top), and each region that still owns pixels gets the CLIP embedding of its masked,
square-padded crop (the full segmenter mask is cropped, as the authors do) and the segmenter's predicted IoU as
confidence.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from opengs_fusion.datasets.base import Frame
from opengs_fusion.semantics.automask import paint_largest_first
from opengs_fusion.semantics.base import RegionSet, TextEncoder
from opengs_fusion.semantics.crops import region_pixel_values


@runtime_checkable
class ImageTextModel(Protocol):
    """A CLIP-like model: ClipOnnx or OpenClipModel."""

    dim: int
    image_size: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    def encode_images(self, pixel_values: np.ndarray) -> np.ndarray: ...

    def encode_text(self, texts: list[str]) -> np.ndarray: ...


@runtime_checkable
class Segmenter(Protocol):
    """rgb uint8 [H, W, 3] -> (masks bool [M, H, W], scores float32 [M] in (0, 1])."""

    def segment(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


class SegmentClipExtractor:
    """Frame -> SAM-style regions with CLIP embeddings.

    Args:
        segmenter: region proposals.
        clip: image/text model; its text side is :attr:`text_encoder`.
        min_confidence: lower clip of confidences (RegionSet needs (0, 1]).
    """

    def __init__(self, segmenter: Segmenter, clip: ImageTextModel, min_confidence: float = 1e-3) -> None:
        self.segmenter = segmenter
        self.clip = clip
        self.dim = int(clip.dim)
        self.min_confidence = float(min_confidence)

    @property
    def text_encoder(self) -> TextEncoder:
        return self.clip

    def extract(self, frame: Frame) -> RegionSet:
        """Regions of one frame: label_map int32 [H, W], embeddings float16 [K, D], confidences float32 [K]."""
        masks, scores = self.segmenter.segment(frame.rgb)
        label_map, kept = paint_largest_first(masks)
        pv = region_pixel_values(frame.rgb, masks[kept], self.clip.image_size, self.clip.mean, self.clip.std)
        emb = self.clip.encode_images(pv) if len(kept) else np.zeros((0, self.dim), np.float32)
        conf = np.clip(np.asarray(scores, np.float32)[kept], self.min_confidence, 1.0).astype(np.float32)
        rs = RegionSet(label_map, emb.astype(np.float16), conf)
        rs.validate()
        return rs
