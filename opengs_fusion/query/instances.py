"""From adaptive clusters to instances: one object per instance (issue 14), after the four adaptive stages.

The adaptive loop returns one candidate per Stage-1 cluster. Two failures remain (measured in
docs/objects.md): an instance whose thin parts the map does not resolve (a plant's stem, a lamp's pole)
comes back as several stacked pieces, each with its own cluster and threshold; clusters seeded on surfaces that
context made similar to the query (the floor around chairs, the wall behind a plant) come back as weak objects
whose threshold drifted down; and a seed on a picture or a rug whose threshold the wall or floor around it also
passes grows into a room-sized blob of structure with the objects on it. This stage, in order:

0. splits structure blobs (:func:`structure_split`): a candidate wider than ``structure_extent`` whose Gaussians
   are at least ``structure_claimed`` claimed by a wall / floor / ceiling negative (``query.contrast``; none is
   active when the query is about a surface, so "wall" answers stay whole) is re-thresholded in steps of
   ``structure_step`` until no DBSCAN component of it is that wide; the components are the new candidates, less
   those a surface claims mostly (``structure_part_claimed``). A long object that is not structure (a 3 m sofa,
   little of it claimed) is never cut;
0b. removes the wall that grew into a candidate (:func:`surface_part`): Gaussians that continue the claimed
   wall next to the candidate in plane and colour (a picture's seed grows into the wall around it when context
   mixing made the wall as picture-like as the picture; the two differ in colour, not in embedding); the rest is
   split into DBSCAN components. Off when the query is about a surface;
1. drops candidates with fewer than ``min_gaussians`` Gaussians (except the answer's largest: in a sparse map a
   whole bin has 10-30) or whose normalised score (mean similarity of their Gaussians) is more than
   ``score_margin`` below the query's best candidate (:func:`weak_candidates`);
2. merges the survivors that are parts of one instance (:func:`stacked_groups`): their core embeddings agree
   (cosine >= ``merge_cosine``; the core = the object's voxels at or above its median raw cosine with the query),
   they are stacked (vertical gap between their boxes <= ``merge_vertical_gap`` metres) and one lies over the
   other (at least ``merge_footprint`` of its Gaussians fall inside the other's horizontal footprint, grown by a
   voxel). Two instances side by side, touching or not, do not lie over one another and stay two;
2b. drops fragments (:func:`fragments`): merged objects small both in Gaussians and next to the answer's largest
   object, the pieces of wall and floor, and of objects another box holds, that passed every test above;
2c. drops flat patches of a surface (:func:`flat_patch`): a merged object a voxel high that a surface negative
   claims mostly ("floor lamp" reads floor-like to the encoder, so pieces of floor pass its thresholds; a lamp's
   flat base, claimed as well, has joined its lamp by then). Off when the query is about a surface;
3. adds the instances that look like a returned one but score lower (:func:`exemplars`): an atypical chair whose
   embedding lies further from the class text than the others' reaches no Stage-1 seed, and any threshold low
   enough for it lets the sofa in first. At ``exemplar_threshold``, the Gaussians that no surface claims and no
   returned object holds are split into DBSCAN components; a component whose gravity box matches a returned
   object's (or an already added one's) in every extent (within ``exemplar_tolerance``) and that lies apart from
   every returned object (``exemplar_gap``) is one more instance of the same kind. Its score is its own mean
   similarity, so it ranks below the objects it was matched to. Off when the query is about a surface.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from opengs_fusion.query.clustering import dbscan_clusters
from opengs_fusion.query.objects import OrientedBox, fit_oriented_box
from opengs_fusion.query.similarity import UnitEmbeddings


@dataclasses.dataclass(frozen=True)
class InstanceConfig:
    """Instance-stage settings (adaptive mode; docs/objects.md has the measurements).

    Attributes:
        enabled: run the stage (assumption: True; False returns the adaptive clusters as they are).
        structure_extent: metres; a candidate whose gravity box is wider than this in x or y may be a structure blob
            (assumption: 2.5; the largest object instances of the synthetic rooms, beds and sofas, span 2.0-2.3 m,
            and the blobs 3-7 m). None disables step 0.
        structure_claimed: minimum fraction of a wide candidate's Gaussians claimed by a surface for it to be
            structure (assumption: 0.3; measured: beds, sofas and sofa+chair merges 0.0-0.26, wall or floor blobs
            0.6-0.96).
        structure_step: threshold step of the re-split, normalised similarity (assumption: 0.05).
        structure_part_claimed: a part of a split blob this much claimed is the surface itself and is dropped
            (assumption: 0.8 = ``ContrastConfig.surface_fraction``).
        surface_colour: RGB distance (colours in [0, 1], Euclidean) under which a Gaussian of a candidate has the
            colour of the surface next to it (step 0b; assumption: 0.1: wall patches that grew with a picture's seed
            are 0.045-0.069 (median) from the wall around them, the pictures 0.25-0.84; None disables the step).
        surface_plane: metres; a Gaussian this close to the plane of the surface next to it (and turned like it)
            lies on that surface (assumption: 0.02, under half a voxel; a chair seat is 0.4 m above the floor).
        surface_max_up: only surfaces whose normal's vertical component is below this are removed, i.e. walls
            (assumption: 0.5, tilted more than 60 degrees from the floor; on the floor, a lamp's base and a chair's
            feet lie on the floor's plane with the floor's colour, and removing them cost every lamp its box).
        surface_ring: metres; the surface next to a candidate is the map within this of it (assumption: 0.15, three
            voxels).
        surface_min_removed: a candidate is cut only when at least this fraction of it is surface (assumption:
            0.1).
        patch_height: metres; an object flatter than this (5th-95th height percentile) and mostly claimed
            (``structure_part_claimed``) is a patch of floor (step 2c; assumption: 0.06, a voxel and a bit: the
            floor pieces "floor lamp" and "carpet" return are 0.00-0.05 m high and claimed 1.0, the rugs 0.01 m
            and claimed 0.08-0.49; no right object of the synthetic rooms' answers, a stool's top 0.03 m high
            among them, was dropped). None disables step 2c.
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
        exemplar_threshold: normalised similarity at which step 3 looks for more instances like the returned ones
            (assumption: 0.5; the atypical chairs of the synthetic rooms have median 0.63-0.64, the typical ones
            0.82-0.93). None disables step 3.
        exemplar_tolerance: relative difference allowed on each extent (long side, short side, height; relative to
            the larger of the two) between a component and a returned or already added object (assumption: 0.2;
            the boxes of the chairs of one synthetic room, as the query returns them, differ by up to 16 %; a stool
            and a bed's edge differ from a chair by 40 % or more in some extent).
        exemplar_gap: metres; a component closer than this to a returned object's Gaussians is a part of it the
            threshold left out, not another instance (assumption: 0.1, two voxels).
        fragment_gaussians: a merged object (step 2b) with fewer Gaussians than this and than ``fragment_fraction``
            of the answer's largest object is a fragment and dropped; step 3 adds none (assumption: 100 at the
            default 5 cm voxels; measured on the adaptive answers of the synthetic rooms: 18 of 33 wrong objects,
            pieces of wall, floor and of objects another box holds, have 33-80 Gaussians and 0.8-13 % of their
            answer's largest object; 2 of 140 right ones have fewer than 100; the smallest whole objects, bins
            and vases, 122+. Unlike a larger ``min_gaussians`` it is applied after the merge, so a lamp's shade
            and base count together). None disables it.
        fragment_fraction: the relative half of the fragment test (assumption: 0.25): in a map where every object
            is small (few frames, low resolution: a bin of 32 Gaussians) an answer's only or largest object is
            never a fragment.
    """

    enabled: bool = True
    structure_extent: float | None = 2.5
    structure_claimed: float = 0.3
    structure_step: float = 0.05
    structure_part_claimed: float = 0.8
    surface_colour: float | None = 0.1
    surface_plane: float = 0.02
    surface_max_up: float = 0.5
    surface_ring: float = 0.15
    surface_min_removed: float = 0.1
    patch_height: float | None = 0.06
    min_gaussians: int = 30
    score_margin: float = 0.15
    merge_cosine: float = 0.85
    merge_vertical_gap: float = 0.8
    merge_footprint: float = 0.3
    agreement_weight: bool = False
    exemplar_threshold: float | None = 0.5
    exemplar_tolerance: float = 0.2
    exemplar_gap: float = 0.1
    fragment_gaussians: int | None = 100
    fragment_fraction: float = 0.25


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


def box_extents(points: np.ndarray) -> np.ndarray:
    """float64 [3] metres: the gravity box of ``points`` (float [P, 3], world, z up) as (long side, short side,
    height)."""
    return np.asarray(fit_oriented_box(points).size, np.float64)


def horizontal_extent(points: np.ndarray) -> float:
    """Metres: the larger horizontal side of the gravity box of ``points`` (float [P, 3], world, z up)."""
    return float(box_extents(points)[:2].max())


def structure_split(cand: Candidate, gaussian_sim: np.ndarray, claimed: np.ndarray, means: np.ndarray,
                    config: InstanceConfig, eps: float, min_samples: int) -> list[Candidate]:
    """Step 0 for one candidate (module docstring): ``[cand]`` when it is not a structure blob, else its parts.

    Args:
        cand: the candidate. gaussian_sim: float32 [N] normalised similarity per Gaussian.
        claimed: bool [N], Gaussians a surface negative explains better (``contrast.claimed_gaussians``).
        means: float [N, 3] Gaussian centres, world metres. config: thresholds.
        eps: DBSCAN radius, metres. min_samples: DBSCAN core size (also the smallest part kept).
    Returns:
        the candidates replacing it (possibly none: a blob that thins out to nothing wide-free was structure only).
    """
    idx = cand.indices
    if (config.structure_extent is None or idx.size == 0 or claimed[idx].mean() < config.structure_claimed
            or horizontal_extent(means[idx]) <= config.structure_extent):
        return [cand]
    t = float(cand.threshold)
    while t + config.structure_step < 1.0:
        t += config.structure_step
        sel = idx[gaussian_sim[idx] >= t]
        if sel.size < min_samples:
            break
        parts = [sel[p] for p in dbscan_clusters(means[sel], eps, min_samples) if p.size >= min_samples]
        if parts and all(horizontal_extent(means[p]) <= config.structure_extent for p in parts):
            return [dataclasses.replace(cand, indices=p, threshold=t, score=float(gaussian_sim[p].mean()))
                    for p in parts if claimed[p].mean() < config.structure_part_claimed]
    return []


def gaussian_normals(quats: np.ndarray, scales: np.ndarray, flat: float = 0.5) -> np.ndarray:
    """float64 [N, 3] unit normals of flat Gaussians: the rotation's axis of the smallest scale (quats [N, 4] as
    (w, x, y, z), scales [N, 3] metres); 0 where the Gaussian is not flat (smallest scale above ``flat`` x the
    middle one: no plane to lie on)."""
    import torch

    from opengs_fusion.map.gaussians import quat_to_rotmat

    q = torch.from_numpy(np.asarray(quats, np.float64))
    R = quat_to_rotmat(q / q.norm(dim=1, keepdim=True)).numpy()
    k = np.argmin(scales, axis=1)
    srt = np.sort(scales, axis=1)
    return np.where((srt[:, 0] <= flat * srt[:, 1])[:, None], R[np.arange(len(k)), :, k], 0.0)


def surface_part(cand: Candidate, gaussian_sim: np.ndarray, claimed: np.ndarray, means: np.ndarray,
                 colors: np.ndarray, normals: np.ndarray, config: InstanceConfig, eps: float, min_samples: int
                 ) -> list[Candidate]:
    """Step 0b for one candidate: ``[cand]``, or its parts once the surface in it is removed.

    A picture's seed grows into the wall around it when context mixing made that wall as picture-like as the
    picture; wall and picture then differ in colour, not in embedding. A Gaussian of the candidate is surface
    when its nearest claimed Gaussian outside it (of those within ``surface_ring`` of it; claimed: a surface
    negative explains it better than the query, which the object's own unselected parts are not) has its
    colour (closer than ``surface_colour``) and it lies on that Gaussian's plane (within ``surface_plane``,
    normals within 25 degrees), a wall's (``surface_max_up``): the wall continued into the candidate. When that
    is at least ``surface_min_removed`` of the candidate it is removed and the rest split into DBSCAN components
    (those of at least ``min_samples``). A picture keeps its own colour; a chair is off the wall's plane.

    Args:
        cand: the candidate. gaussian_sim: float32 [N] normalised similarity. claimed: bool [N] (as
            :func:`structure_split`). means: float [N, 3] world metres. colors: float [N, 3] RGB in [0, 1].
        normals: float [N, 3] unit normals (:func:`gaussian_normals`).
        config: thresholds. eps: DBSCAN radius, metres. min_samples: DBSCAN core size.
    """
    from scipy.spatial import cKDTree

    idx = cand.indices
    r = config.surface_ring
    lo, hi = means[idx].min(0) - r, means[idx].max(0) + r
    near = np.flatnonzero(claimed & np.all((means >= lo) & (means <= hi), axis=1))
    ring = np.setdiff1d(near, idx)
    if ring.size < min_samples:
        return [cand]
    d_ring, _ = cKDTree(means[idx]).query(means[ring], k=1, distance_upper_bound=r)
    ring = ring[np.isfinite(d_ring)]
    if ring.size < min_samples:
        return [cand]
    _, j = cKDTree(means[ring]).query(means[idx], k=1)
    nb = ring[j]
    n = normals[nb]
    on_plane = np.abs(((means[idx] - means[nb]) * n).sum(1)) < config.surface_plane
    turned = np.abs((normals[idx] * n).sum(1)) > np.cos(np.radians(25.0))
    turned &= np.abs(n[:, 2]) < config.surface_max_up  # a wall, not the floor
    same = np.linalg.norm(colors[idx] - colors[nb], axis=1) < config.surface_colour
    surface = on_plane & turned & same
    if surface.sum() < config.surface_min_removed * idx.size:
        return [cand]
    rest = idx[~surface]
    if rest.size < min_samples:
        return []
    return [dataclasses.replace(cand, indices=rest[p], score=float(gaussian_sim[rest[p]].mean()))
            for p in dbscan_clusters(means[rest], eps, min_samples) if p.size >= min_samples]


def flat_patch(cand: Candidate, claimed: np.ndarray, means: np.ndarray, config: InstanceConfig) -> bool:
    """Step 2c for one object: whether it is a patch of floor (or of another horizontal surface) and nothing
    else: flat (the 5th to 95th percentile of its heights spans less than ``patch_height``, so that the few
    Gaussians of a sofa's edge that a floor patch took along do not make it tall) and claimed by a surface
    negative for at least ``structure_part_claimed`` of its Gaussians. A rug is as flat but the floor claims
    little of it; a lamp that the floor claims almost wholly (context mixing) is not flat.

    Args:
        cand: the candidate. claimed: bool [N] (as :func:`structure_split`). means: float [N, 3] world metres.
        config: thresholds.
    """
    idx = cand.indices
    if config.patch_height is None or idx.size == 0:
        return False
    z = np.percentile(means[idx, 2], (5.0, 95.0))
    flat = float(z[1] - z[0]) < config.patch_height
    return bool(flat and claimed[idx].mean() >= config.structure_part_claimed)


def weak_candidates(cands: list[Candidate], config: InstanceConfig) -> list[bool]:
    """Which candidates step 1 drops (see the module docstring; low-seed candidates only by size)."""
    if not cands:
        return []
    best = max(c.score for c in cands)
    largest = max(c.indices.size for c in cands)  # never too small: a sparse map's only bin has 10-30 Gaussians
    return [(c.indices.size < config.min_gaussians and c.indices.size < largest)
            or (not c.extra and c.score < best - config.score_margin) for c in cands]


def fragments(sizes: list[int], config: InstanceConfig, largest: int | None = None) -> list[bool]:
    """Which objects of an answer (Gaussian counts ``sizes``) step 2b drops: fewer Gaussians than
    ``fragment_gaussians`` and than ``fragment_fraction`` x the largest (of ``sizes``, or ``largest`` when given)."""
    if config.fragment_gaussians is None or not sizes:
        return [False] * len(sizes)
    top = max(sizes) if largest is None else largest
    return [n < config.fragment_gaussians and n < config.fragment_fraction * top for n in sizes]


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


def shaped_like(extents: np.ndarray, shapes: np.ndarray, tolerance: float) -> bool:
    """Whether ``extents`` (float [3] metres, :func:`box_extents`) match some row of ``shapes`` (float [K, 3]) on
    every extent within ``tolerance``, relative to the larger of the two."""
    rel = np.abs(extents - shapes) / np.maximum(np.maximum(extents, shapes), 1e-6)
    return bool(np.any(np.all(rel <= tolerance, axis=1)))


def exemplars(kept: list[Candidate], gaussian_sim: np.ndarray, claimed: np.ndarray, means: np.ndarray,
              config: InstanceConfig, eps: float, min_samples: int) -> list[Candidate]:
    """Step 3 (module docstring): the further instances, each shaped like a returned object; [] when none.

    Args:
        kept: the returned candidates after step 2 (the exemplars). gaussian_sim: float32 [N] normalised
            similarity. claimed: bool [N] Gaussians a surface negative claims. means: float [N, 3] world metres.
        config: thresholds. eps: DBSCAN radius, metres. min_samples: DBSCAN core size.
    """
    from scipy.spatial import cKDTree

    if config.exemplar_threshold is None or not kept:
        return []
    taken = np.zeros(len(gaussian_sim), bool)
    for c in kept:
        taken[c.indices] = True
    sel = np.flatnonzero((gaussian_sim >= config.exemplar_threshold) & ~claimed & ~taken)
    if sel.size < config.min_gaussians:
        return []
    shapes = [box_extents(means[c.indices]) for c in kept]
    tree = cKDTree(means[taken])
    parts = [sel[p] for p in dbscan_clusters(means[sel], eps, min_samples) if p.size >= config.min_gaussians]
    largest = max(c.indices.size for c in kept)
    parts = [p for p, small in zip(parts, fragments([p.size for p in parts], config, largest)) if not small]
    parts = [p for p in parts
             if not np.isfinite(tree.query(means[p], k=1, distance_upper_bound=config.exemplar_gap)[0]).any()]
    pending = {k: box_extents(means[p]) for k, p in enumerate(parts)}
    found: list[Candidate] = []
    while True:  # an added instance is an exemplar too
        ref = np.stack(shapes)
        match = [k for k, e in pending.items() if shaped_like(e, ref, config.exemplar_tolerance)]
        if not match:
            return found
        for k in match:
            found.append(Candidate(parts[k], float(config.exemplar_threshold), "exemplar", None,
                                   float(gaussian_sim[parts[k]].mean())))
            shapes.append(pending.pop(k))


def wide_candidates(cands: list[Candidate], means: np.ndarray, config: InstanceConfig) -> bool:
    """Whether any candidate is wider than ``structure_extent`` (then step 0 needs the surface claims)."""
    ext = config.structure_extent
    return config.enabled and ext is not None and any(
        c.indices.size and horizontal_extent(means[c.indices]) > ext for c in cands)


def instances(cands: list[Candidate], means: np.ndarray, gaussian_sim: np.ndarray, rows: np.ndarray,
              unit: UnitEmbeddings, query: np.ndarray, config: InstanceConfig, voxel_size: float,
              claimed: np.ndarray | None = None, dbscan: tuple[float, int] = (2.0, 10),
              surface: tuple[np.ndarray, np.ndarray] | None = None,
              exemplar_claimed: np.ndarray | None = None,
              exemplar_veto: Callable[[list[Candidate]], list[Candidate]] | None = None) -> list[Candidate]:
    """The instance stage (module docstring): split structure blobs, drop weak candidates, merge stacked parts,
    drop fragments and flat patches, add the instances shaped like a returned one.

    Args:
        cands: adaptive candidates. means: float [N, 3] Gaussian centres (world metres).
        gaussian_sim: float32 [N] normalised similarity. rows: int64 [N] Gaussian -> voxel row (-1 = none).
        unit: unit voxel embeddings. query: float32 [D] unit query embedding. config: settings.
        voxel_size: metres.
        claimed: bool [N] Gaussians a surface negative claims (``contrast.claimed_gaussians``), or None to skip
            step 0.
        dbscan: (radius in voxel edges, core size) of the re-split's DBSCAN (``AdaptiveConfig``'s).
        surface: (colours float [N, 3] RGB in [0, 1], unit normals float [N, 3]) for step 0b, or None to skip it
            and steps 2c and 3 (a query about a surface).
        exemplar_claimed: bool [N] the claims step 3 leaves out (None: ``claimed``).
        exemplar_veto: the candidates step 3 may take as exemplars, of those kept so far (None: all; the engine
            leaves out the homes of the query's sibling kinds, so that a chair returned for "stool" does not bring
            the other chairs along).
    """
    if not config.enabled or not cands:
        return list(cands)
    eps, min_samples = dbscan[0] * voxel_size, int(dbscan[1])
    if claimed is not None:
        cands = [p for c in cands for p in structure_split(c, gaussian_sim, claimed, means, config, eps, min_samples)]
    if claimed is not None and surface is not None and config.surface_colour is not None:
        colors, normals = surface
        cands = [p for c in cands
                 for p in surface_part(c, gaussian_sim, claimed, means, colors, normals, config, eps, min_samples)]
    kept = [c for c, weak in zip(cands, weak_candidates(cands, config)) if not weak]
    emb = [core_embedding(c.indices, rows, unit, query) for c in kept]
    out = [merged(kept, g, gaussian_sim) for g in stacked_groups(means, kept, emb, config, voxel_size)]
    out = [c for c, small in zip(out, fragments([c.indices.size for c in out], config)) if not small]
    if claimed is not None and surface is not None:  # not a query about a surface
        out = [c for c in out if not flat_patch(c, claimed, means, config)]
        ex_claimed = claimed if exemplar_claimed is None else exemplar_claimed
        shown = out if exemplar_veto is None else exemplar_veto(out)
        out += exemplars(shown, gaussian_sim, ex_claimed, means, config, eps, min_samples)
    return out


def confidence(score: float, agreement: float | None, weight: bool = False) -> float:
    """An object's confidence in [0, 1]: its normalised score (the mean similarity of its Gaussians), times the
    judge's agreement when ``weight`` (1 when the judge reported none)."""
    a = 1.0 if agreement is None or not weight else float(agreement)
    return float(np.clip(score * a, 0.0, 1.0))


__all__ = [
    "Candidate",
    "InstanceConfig",
    "box_extents",
    "confidence",
    "core_embedding",
    "exemplars",
    "flat_patch",
    "footprint_fraction",
    "fragments",
    "horizontal_extent",
    "instances",
    "merged",
    "shaped_like",
    "stacked_groups",
    "structure_split",
    "vertical_gap",
    "weak_candidates",
    "wide_candidates",
]
