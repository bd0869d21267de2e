"""2D language embeddings: the extractor and text-encoder contracts (paper Sec. III-A).

An extractor turns a :class:`~opengs_fusion.datasets.base.Frame` into a :class:`RegionSet`: a label map whose
pixels name a region, one L2-normalised embedding per region and one confidence per region. A text encoder of the
same model family embeds queries into the same space.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

import numpy as np

from opengs_fusion.datasets.base import Frame


class ModelError(ValueError):
    """A malformed model folder or model file; the message names the file."""


@dataclasses.dataclass
class RegionSet:
    """Regions of one frame.

    Attributes:
        label_map: int32 [H, W]; 0 = no region, k in 1..K = region k-1 (row k-1 of ``embeddings``).
        embeddings: float16 [K, D], rows L2-normalised.
        confidences: float32 [K] in (0, 1] (segmenter's predicted IoU, 1.0 if none).
    """

    label_map: np.ndarray
    embeddings: np.ndarray
    confidences: np.ndarray

    @property
    def num_regions(self) -> int:
        return int(self.embeddings.shape[0])

    @property
    def dim(self) -> int:
        return int(self.embeddings.shape[1])

    def validate(self) -> None:
        if self.label_map.dtype != np.int32 or self.label_map.ndim != 2:
            raise ValueError(f"label_map must be int32 [H,W], got {self.label_map.dtype} {self.label_map.shape}")
        if self.embeddings.dtype != np.float16 or self.embeddings.ndim != 2:
            raise ValueError(f"embeddings must be float16 [K,D], got {self.embeddings.dtype} {self.embeddings.shape}")
        if self.confidences.shape != (self.num_regions,):
            raise ValueError(f"confidences must be [K]={self.num_regions}, got {self.confidences.shape}")
        if self.label_map.size and int(self.label_map.max()) > self.num_regions:
            raise ValueError("label_map refers to a region index beyond embeddings")

    def pixel_regions(self, v: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(valid bool [P], region rows int64 [P_valid]) of pixels (v=row, u=col)."""
        lab = self.label_map[v, u]
        valid = lab > 0
        return valid, lab[valid].astype(np.int64) - 1

    def pixel_embeddings(self, v: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Embeddings and confidences at pixels (v=row, u=col).

        Returns:
            (valid bool [P], embeddings float16 [P_valid, D], confidences float32 [P_valid]).
        """
        lab = self.label_map[v, u]
        valid = lab > 0
        rows = lab[valid] - 1
        return valid, self.embeddings[rows], self.confidences[rows]


@runtime_checkable
class TextEncoder(Protocol):
    """texts -> float32 [M, D] L2-normalised embeddings in the same space as the regions."""

    dim: int

    def encode_text(self, texts: list[str]) -> np.ndarray: ...


@runtime_checkable
class RegionExtractor(Protocol):
    """frame -> RegionSet; ``text_encoder`` is the matching query-side encoder."""

    dim: int

    def extract(self, frame: Frame) -> RegionSet: ...

    @property
    def text_encoder(self) -> TextEncoder: ...


def l2_normalize(x: np.ndarray, axis: int = -1, eps: float = 1e-12) -> np.ndarray:
    """Row-wise L2 normalisation in float32."""
    x = np.asarray(x, dtype=np.float32)
    n = np.linalg.norm(x, axis=axis, keepdims=True)
    return x / np.maximum(n, eps)
