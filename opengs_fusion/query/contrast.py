"""Structure contrast: the part of an answer that a room surface explains better is not the object (issue 14).

Region embeddings mix in their neighbours (a wall next to two pictures, the floor under four chairs), so the fused
voxels of walls and floors score close to the query of the objects on them: measured in docs/objects.md, the wall
behind a picture reaches raw cosine 0.87-0.90 with "picture" (the picture 0.89), and every "picture" answer was the
wall with the pictures on it; floor patches around chairs came back as "chair" objects. Such voxels still match
their own surface's text better than the query. Every indoor map has walls, a floor and a ceiling, so their names
are negatives that need no vocabulary of the scene: a voxel whose similarity to a negative exceeds its similarity to
the query by more than ``margin`` is *claimed* by that surface. Both similarities are min-max normalised over the
map first: raw cosines live on each phrase's own scale ("coffee table" reaches 0.76 on the table, "table" 0.91, and
every surface name scores high on every voxel), so raw differences would let the surfaces claim the objects of
weakly-worded queries too.

Claims are applied per object, not per voxel: context mixing also pulls an object's own voxels towards the surface
it stands on (a bin's lower half, a rug), so removing every claimed voxel would cut objects apart. An object whose
Gaussians are mostly claimed (``surface_fraction``) is a surface with objects on it: its claimed Gaussians are
removed and what remains is split into DBSCAN components, each a candidate of its own (the pictures on the wall);
a floor patch leaves nothing and is gone. Objects mostly unclaimed stay whole.

A negative is inactive when the query is *about* it: when the query's head noun (English compounds are head-final,
and a phrase's head comes before its first preposition: "white wall" -> "wall", "floor lamp" -> "lamp", "pictures
on the wall" -> "pictures") embeds within ``same_cosine`` of it ("walls", "the floor").
"""

from __future__ import annotations

import dataclasses

import numpy as np

from opengs_fusion.query.clustering import dbscan_clusters


@dataclasses.dataclass(frozen=True)
class ContrastConfig:
    """Structure-contrast settings (``query.contrast``; measurements in docs/objects.md).

    Attributes:
        enabled: run the step (default False: measured on 3 synthetic rooms it returns the pictures and the rug
            for "picture" / "carpet" instead of the wall and the floor, but leaves unclaimed wall and floor pieces
            next to them as extra objects: object F1 0.585 vs 0.591 without it, AP@0.25 0.624 vs 0.614).
        negatives: surface names present in every indoor map (assumption: "wall", "floor", "ceiling"). Empty
            disables the step.
        margin: a negative claims a voxel when its normalised similarity exceeds the query's by more than this
            (assumption: 0.0, the surface simply explains the voxel better).
        same_cosine: the negative is inactive when the query's head noun embeds at least this close to it
            (assumption: 0.93; MiniLM: "walls"/"wall" 0.95, "floors"/"floor" 0.96, "ceiling light"/"ceiling" 0.91).
        surface_fraction: an object with at least this fraction of its Gaussians claimed is a surface: its claimed
            Gaussians are removed and the rest re-split (assumption: 0.8; on room 0 a wall with pictures is 0.9-0.98
            claimed, a floor patch 1.0, a bin 0.47-0.56 and a rug 0.6 (context mixing with the floor they stand on),
            a chair 0.2).
        level_band: for the instance stage's exemplar step (which looks for instances among the Gaussians no
            surface claims), a "floor" negative claims only voxels within this height above the map's floor level,
            a "ceiling" one only within it below the ceiling level (metres, world z up; None = anywhere). Context
            mixing gives a chair's seat and back the floor's embedding too (in the demo room the floor claimed a
            third of one chair, from 0.02 to 0.92 m high, and the ceiling 14 % of it), so the chair's unclaimed
            part was too small to be found. Default 0.10 m (two 5 cm voxels: the floor's own voxels, a rug, the
            floor patch around a chair's feet): it finds all four demo chairs. Before the sibling test
            (``LexiconConfig.sibling_margin``) kept a chair returned for "stool" from being an exemplar, it also
            multiplied those chairs, so it was off; docs/objects.md.
        floor_names, ceiling_names: the negatives that are the floor / the ceiling (assumption: "floor",
            "ceiling").
        level_percentile: the floor level is this percentile of the semantic voxels' heights, the ceiling level
            100 minus it (assumption: 1: robust to a few voxels below the floor; a map that never saw the ceiling
            gets its highest surfaces, where the band is harmless).
    """

    enabled: bool = False
    negatives: tuple[str, ...] = ("wall", "floor", "ceiling")
    margin: float = 0.0
    same_cosine: float = 0.93
    surface_fraction: float = 0.8
    level_band: float | None = 0.10
    floor_names: tuple[str, ...] = ("floor",)
    ceiling_names: tuple[str, ...] = ("ceiling",)
    level_percentile: float = 1.0


def active_negatives(head_embedding: np.ndarray, negative_embeddings: np.ndarray, config: ContrastConfig) -> np.ndarray:
    """bool [K]: which negatives apply to a query whose head noun embeds as ``head_embedding``.

    Args:
        head_embedding: float32 [D] unit embedding of the head noun. negative_embeddings: float32 [K, D] unit.
    """
    if negative_embeddings.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    return (negative_embeddings @ np.asarray(head_embedding, np.float32)) < config.same_cosine


def claimed_voxels(sim: np.ndarray, negatives_sim: np.ndarray, margin: float) -> np.ndarray:
    """bool [V]: voxels that some negative explains better than the query by more than ``margin``.

    Args:
        sim: float32 [V] min-max normalised similarity of the query per voxel.
        negatives_sim: float32 [V, K] the same for each active negative (K may be 0).
    """
    if negatives_sim.shape[1] == 0:
        return np.zeros(sim.shape[0], dtype=bool)
    return negatives_sim.max(axis=1) > sim + margin


def level_masks(names: tuple[str, ...], heights: np.ndarray, config: ContrastConfig) -> np.ndarray:
    """bool [V, K]: where each negative may claim: everywhere, except the floor (ceiling) negatives, which only
    within ``level_band`` of the floor (ceiling) level.

    Args:
        names: the K active negatives' names. heights: float [V] the semantic voxels' centre heights, metres
            (world z up).
    """
    out = np.ones((heights.shape[0], len(names)), dtype=bool)
    if config.level_band is None or heights.size == 0:
        return out
    floor = float(np.percentile(heights, config.level_percentile))
    ceiling = float(np.percentile(heights, 100.0 - config.level_percentile))
    for k, name in enumerate(names):
        if name in config.floor_names:
            out[:, k] = heights <= floor + config.level_band
        elif name in config.ceiling_names:
            out[:, k] = heights >= ceiling - config.level_band
    return out


def claimed_gaussians(claimed: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """bool [N]: Gaussians whose semantic voxel is claimed (False without a voxel).

    Args:
        claimed: bool [V] per voxel (:func:`claimed_voxels`). rows: int64 [N] Gaussian -> voxel row (-1 = none).
    """
    out = np.zeros(rows.shape[0], dtype=bool)
    ok = rows >= 0
    out[ok] = claimed[rows[ok]]
    return out


def surface_split(indices: np.ndarray, claimed: np.ndarray, means: np.ndarray, eps: float, min_samples: int,
                  config: ContrastConfig) -> list[np.ndarray] | None:
    """None when the object stays whole, else the parts (int64 Gaussian rows each, possibly none) that remain of a
    mostly-claimed object once its claimed Gaussians are removed: DBSCAN components, largest first.

    Args:
        indices: int64 [n] the object's Gaussian rows. claimed: bool [N] per Gaussian (:func:`claimed_gaussians`).
        means: float [N, 3] Gaussian centres, world metres. eps: DBSCAN radius, metres. min_samples: DBSCAN.
    """
    c = claimed[indices]
    if indices.size == 0 or c.mean() < config.surface_fraction:
        return None
    rest = indices[~c]
    if rest.size < min_samples:
        return []
    return [rest[p] for p in dbscan_clusters(means[rest], eps, min_samples)]


__all__ = ["ContrastConfig", "active_negatives", "claimed_gaussians", "claimed_voxels", "level_masks",
           "surface_split"]
