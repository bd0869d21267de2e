"""From adaptive clusters to instances: one object per instance (issue 14), after the four adaptive stages.

The adaptive loop returns one candidate per Stage-1 cluster. Two failures remain (measured in
docs/objects.md): an instance whose thin parts the map does not resolve (a plant's stem, a lamp's pole)
comes back as several stacked pieces, each with its own cluster and threshold; and clusters seeded on surfaces that
context made similar to the query (the floor around chairs, the wall behind a plant) come back as weak objects
whose threshold drifted down. This stage, in order:

1. drops candidates with fewer than ``min_gaussians`` Gaussians or whose normalised score (mean similarity of their
   Gaussians) is more than ``score_margin`` below the query's best candidate (:func:`weak_candidates`);
2. merges the survivors that are parts of one instance (:func:`stacked_groups`): their core embeddings agree
   (cosine >= ``merge_cosine``; the core = the object's voxels at or above its median raw cosine with the query),
   they are stacked (vertical gap between their boxes <= ``merge_vertical_gap`` metres) and one lies over the
   other (at least ``merge_footprint`` of its Gaussians fall inside the other's horizontal footprint, grown by a
   voxel). Two instances side by side, touching or not, do not lie over one another and stay two.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from opengs_fusion.query.objects import OrientedBox, fit_oriented_box
from opengs_fusion.query.similarity import UnitEmbeddings


@dataclasses.dataclass(frozen=True)
class InstanceConfig:
    """Instance-stage settings (adaptive mode; docs/objects.md has the measurements).

    Attributes:
        enabled: run the stage (assumption: True; False returns the adaptive clusters as they are).
        min_gaussians: assumption: 30. Smaller candidates are dropped (the wall patches behind a plant had 33-43
            Gaussians, a chair-leg cluster 18; the smallest whole object in the synthetic rooms, a vase, has 150+).
        score_margin: assumption: 0.15. Candidates whose normalised score is more than this below the best
            candidate's are dropped (floor patches near chairs scored 0.63-0.64, the chairs 0.86-0.95).
        merge_cosine: assumption: 0.85. Core embeddings of two parts of one instance agree to 0.97-1.0 in the
            synthetic rooms (one instance, one embedding).
        merge_vertical_gap: assumption: 0.8 m; the gaps a plant's stem or a lamp's pole leave are 0.15-0.5 m.
        merge_footprint: assumption: 0.3; a pot under its foliage: 0.92-0.94.
        agreement_weight: confidence = score x judge agreement (True) or the score alone (False; default,
            measured: AP@0.25 0.614 vs 0.599 with the weight, bench_objects, 3 rooms, offline judge).
    """

    enabled: bool = True
    min_gaussians: int = 30
    score_margin: float = 0.15
    merge_cosine: float = 0.85
    merge_vertical_gap: float = 0.8
    merge_footprint: float = 0.3
    agreement_weight: bool = False


@dataclasses.dataclass
class Candidate:
    """One object candidate.

    Attributes:
        indices: int64 [n] rows into the snapshot's Gaussians.
        threshold: the similarity threshold that selected it.
        source: its threshold source ("adaptive", "adaptive-fallback", ...).
        agreement: the judge's agreement in [0, 1], or None when the judge reported none.
        score: mean normalised similarity of its Gaussians, in [0, 1].
        extra: a low-seed cluster (``AdaptiveConfig.seed_floor``): below delta1 by construction and kept on the
            judge's word, so the score margin does not apply to it.
    """

    indices: np.ndarray
    threshold: float
    source: str
    agreement: float | None
    score: float
    extra: bool = False


def weak_candidates(cands: list[Candidate], config: InstanceConfig) -> list[bool]:
    """Which candidates step 1 drops (see the module docstring; low-seed candidates only by size)."""
    if not cands:
        return []
    best = max(c.score for c in cands)
    return [c.indices.size < config.min_gaussians or (not c.extra and c.score < best - config.score_margin)
            for c in cands]


def core_embedding(indices: np.ndarray, rows: np.ndarray, unit: UnitEmbeddings, query: np.ndarray) -> np.ndarray:
    """float32 [D] unit mean embedding of the object's voxels whose raw cosine with the query is at or above the
    median over its voxels (zeros when none of its Gaussians has a semantic voxel).

    Args:
        indices: int64 [n] Gaussian rows. rows: int64 [N] Gaussian -> semantic voxel row (-1 = none).
        unit: the snapshot's unit voxel embeddings. query: float32 [D] unit query embedding.
    """
    r = rows[indices]
    r = np.unique(r[r >= 0])
    if r.size == 0:
        return np.zeros(unit.shape[1], np.float32)
    e = unit.rows[r].astype(np.float32) * unit.inv_norm[r, None]
    cos = e @ np.asarray(query, np.float32)
    m = e[cos >= np.median(cos)].mean(axis=0)
    return (m / max(float(np.linalg.norm(m)), 1e-12)).astype(np.float32)


def footprint_fraction(points: np.ndarray, box: OrientedBox, grow: float) -> float:
    """Fraction of ``points`` (float [P, 3] world metres) inside the box's horizontal footprint grown by ``grow``."""
    local = (np.asarray(points, np.float64) - box.center) @ box.rotation
    return float(np.mean(np.all(np.abs(local[:, :2]) <= box.size[:2] / 2 + grow, axis=1))) if len(points) else 0.0


def vertical_gap(a: OrientedBox, b: OrientedBox) -> float:
    """Metres between the z-extents of two gravity boxes (0 when they overlap in z)."""
    lo = max(a.center[2] - a.size[2] / 2, b.center[2] - b.size[2] / 2)
    hi = min(a.center[2] + a.size[2] / 2, b.center[2] + b.size[2] / 2)
    return max(0.0, float(lo - hi))


def _find(parent: list[int], i: int) -> int:
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


def _stacked(means: np.ndarray, a: np.ndarray, b: np.ndarray, boxes: tuple[OrientedBox, OrientedBox],
             config: InstanceConfig, grow: float) -> bool:
    if vertical_gap(*boxes) > config.merge_vertical_gap:
        return False
    over = max(footprint_fraction(means[a], boxes[1], grow), footprint_fraction(means[b], boxes[0], grow))
    return over >= config.merge_footprint


def stacked_groups(means: np.ndarray, cands: list[Candidate], embeddings: list[np.ndarray], config: InstanceConfig,
                   voxel_size: float) -> list[list[int]]:
    """Groups (candidate indices, each ascending, groups by first member) of candidates that are one instance.

    Args:
        means: float [N, 3] Gaussian centres, world metres. cands: the candidates.
        embeddings: their core embeddings (:func:`core_embedding`). config: thresholds. voxel_size: metres.
    """
    n = len(cands)
    boxes = [fit_oriented_box(means[c.indices]) for c in cands]
    parent = list(range(n))
    for i in range(n):
        for j in range(i + 1, n):
            if float(embeddings[i] @ embeddings[j]) < config.merge_cosine:
                continue
            if _stacked(means, cands[i].indices, cands[j].indices, (boxes[i], boxes[j]), config, voxel_size):
                parent[_find(parent, j)] = _find(parent, i)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(_find(parent, i), []).append(i)
    return sorted(groups.values(), key=lambda g: g[0])


def merged(cands: list[Candidate], group: list[int], gaussian_sim: np.ndarray) -> Candidate:
    """One candidate from a group: union of the Gaussians, lowest threshold, first source, best agreement."""
    if len(group) == 1:
        return cands[group[0]]
    idx = np.unique(np.concatenate([cands[i].indices for i in group]))
    agr = [cands[i].agreement for i in group if cands[i].agreement is not None]
    return Candidate(idx, min(cands[i].threshold for i in group), cands[group[0]].source,
                     max(agr) if agr else None, float(gaussian_sim[idx].mean()))


def instances(cands: list[Candidate], means: np.ndarray, gaussian_sim: np.ndarray, rows: np.ndarray,
              unit: UnitEmbeddings, query: np.ndarray, config: InstanceConfig, voxel_size: float) -> list[Candidate]:
    """The instance stage (module docstring): drop weak candidates, merge stacked parts.

    Args:
        cands: adaptive candidates. means: float [N, 3] Gaussian centres (world metres).
        gaussian_sim: float32 [N] normalised similarity. rows: int64 [N] Gaussian -> voxel row (-1 = none).
        unit: unit voxel embeddings. query: float32 [D] unit query embedding. config: settings.
        voxel_size: metres.
    """
    if not config.enabled or not cands:
        return list(cands)
    kept = [c for c, weak in zip(cands, weak_candidates(cands, config)) if not weak]
    emb = [core_embedding(c.indices, rows, unit, query) for c in kept]
    return [merged(kept, g, gaussian_sim) for g in stacked_groups(means, kept, emb, config, voxel_size)]


def confidence(score: float, agreement: float | None, weight: bool = False) -> float:
    """An object's confidence in [0, 1]: its normalised score (the mean similarity of its Gaussians), times the
    judge's agreement when ``weight`` (1 when the judge reported none)."""
    a = 1.0 if agreement is None or not weight else float(agreement)
    return float(np.clip(score * a, 0.0, 1.0))


__all__ = [
    "Candidate",
    "InstanceConfig",
    "confidence",
    "core_embedding",
    "footprint_fraction",
    "instances",
    "merged",
    "stacked_groups",
    "vertical_gap",
    "weak_candidates",
]
