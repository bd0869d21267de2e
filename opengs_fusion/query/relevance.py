"""Is the queried thing in this map at all? (issue 14: "nothing when nothing is there").

The min-max normalised similarity (``similarity.minmax``) always reaches 1.0 on some voxel, so without a test on the
*raw* similarity every query returns something. Two tests run on the raw cosine between the query embedding and the
fused voxel embeddings, before any clustering (an absent query then costs one matrix-vector product per phrase):

1. Absolute floor: the best voxel's raw cosine must reach the floor of the text encoder's family
   (``RelevanceConfig.floors``; raw cosines live on an encoder's own scale, so an encoder without a measured floor
   skips this test).
2. Canonical negatives (LERF, ConceptGraphs: "object", "things", "stuff", "texture"): at the query's best voxels the
   query must not lose to the best-matching negative phrase by more than ``negative_margin`` (the map would then
   only hold generic stuff that the query resembles no more than "things" does).

The third verdict, the judge's, comes from the adaptive loop: when the judge rejects every candidate cluster the
result is empty too (:data:`REASON_JUDGE`). A failed test gives an empty object list and a one-line reason
(``QueryResult.reason``), which the CLI and the viewer show ("no <query> found: ...").
"""

from __future__ import annotations

import dataclasses

import numpy as np

REASON_JUDGE = "the judge found none of the candidate regions to be it"
"""``QueryResult.reason`` when the adaptive judge rejected every candidate cluster."""

REASON_NONE = "no region of the map passed the similarity threshold as an object"
"""``QueryResult.reason`` when the query passed the relevance tests but no object survived selection."""


@dataclasses.dataclass(frozen=True)
class RelevanceConfig:
    """Relevance ("not in this map") settings.

    Attributes:
        floors: (text-encoder class name, minimum raw cosine of the best voxel) pairs; encoders not listed skip the
            floor test. Default: MiniLMTextEncoder 0.71 (assumption, the MiniLM sentence space of the label oracle,
            prompt "a photo of a {}"; a CLIP space needs its own value). Measured on 3 synthetic rooms
            (benchmarks/bench_objects.py): absent-class phrases reach 0.54-0.70 (refrigerator 0.70, toilet 0.69),
            class names 0.74-0.96; the everyday phrasings the encoder does not relate to their class ("trash can"
            0.55, "settee" 0.65, "television" 0.67-0.70) fall below it too.
        negatives: canonical negative phrases (LERF / ConceptGraphs).
        negative_margin: the query may trail the best negative by at most this raw cosine at its top voxels
            (assumption: 0.25; measured: absent phrases trail by 0.03-0.29, phrases of present classes by up to
            0.26, so on the synthetic rooms this test rejects nothing that the floor keeps). None disables it.
        top_voxels: how many of the query's most similar voxels the negative test averages over (assumption: 100,
            about one small object at 5 cm voxels).
    """

    floors: tuple[tuple[str, float], ...] = (("MiniLMTextEncoder", 0.71),)
    negatives: tuple[str, ...] = ("object", "things", "stuff", "texture")
    negative_margin: float | None = 0.25
    top_voxels: int = 100


def negative_gap(raw: np.ndarray, negatives_raw: np.ndarray, top_voxels: int) -> float:
    """Mean over the query's ``top_voxels`` best voxels of (query cosine - best negative cosine).

    Args:
        raw: float32 [V] raw cosine of the query with every voxel.
        negatives_raw: float32 [V, K] raw cosine of each negative phrase with every voxel.
        top_voxels: how many best voxels.
    """
    k = int(min(max(top_voxels, 1), raw.shape[0]))
    top = np.argpartition(-raw, k - 1)[:k]
    return float(np.mean(raw[top] - negatives_raw[top].max(axis=1)))


def floor_for(config: RelevanceConfig, encoder: object) -> float | None:
    """The raw-cosine floor for this text encoder (by class name), or None when it has none."""
    name = type(encoder).__name__
    return next((float(f) for n, f in config.floors if n == name), None)


def relevance_reason(raw: np.ndarray, negatives_raw: np.ndarray | None, config: RelevanceConfig,
                     floor: float | None) -> str:
    """"" when the query may be in the map, else why not (one line).

    Args:
        raw: float32 [V] raw cosine of the query with every voxel (V >= 1).
        negatives_raw: float32 [V, K] raw cosine of the negative phrases, or None (test skipped).
        config: the thresholds.
        floor: the encoder's raw-cosine floor (:func:`floor_for`), or None (test skipped).
    """
    best = float(raw.max())
    if floor is not None and best < floor:
        return f"best raw similarity {best:.2f} is below the relevance floor {floor:.2f}"
    if config.negative_margin is not None and negatives_raw is not None and negatives_raw.shape[1]:
        gap = negative_gap(raw, negatives_raw, config.top_voxels)
        if gap < -config.negative_margin:
            return (f"its best regions match the generic phrases ({', '.join(config.negatives)}) better, by "
                    f"{-gap:.2f}")
    return ""


__all__ = ["REASON_JUDGE", "REASON_NONE", "RelevanceConfig", "floor_for", "negative_gap", "relevance_reason"]
