"""One instance -> one object, nothing when nothing is there (issue 14), on hand-built rooms with the real engine,
offline judge and instance stage."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hand_room import grid_box, intrinsics, look_at, zbuffer

from opengs_fusion.map.snapshot import GaussianArrays, KeyframeInfo, MapSnapshot, SemanticArrays
from opengs_fusion.map.voxels import voxel_ids
from opengs_fusion.query import QueryConfig, QueryEngine
from opengs_fusion.query.instances import Candidate, InstanceConfig, instances, structure_split
from opengs_fusion.query.judges import OfflineJudge
from opengs_fusion.query.relevance import RelevanceConfig
from opengs_fusion.query.similarity import normalized_embeddings, voxel_lookup

VOXEL = 0.05
D = 8
AXIS = {"floor": 0, "sofa": 1, "chair": 2, "bin": 3}


def class_vec(name: str) -> np.ndarray:
    """Unit class embedding; "odd chair" is an atypical chair (raw cosine 0.68 with "chair", normalised about
    0.65 in these rooms: under every Stage-1 seed)."""
    v = np.zeros(D, np.float32)
    if name == "odd chair":
        v[AXIS["chair"]], v[5] = 1.0, 1.126
    elif name == "floor chair":  # a chair whose regions saw mostly the floor around it (context mixing)
        v[AXIS["chair"]], v[AXIS["floor"]] = 1.0, 1.1
    else:
        v[AXIS[name]] = 1.0
    v[7] = 0.3
    return v / np.linalg.norm(v)


class RoomEncoder:
    """Words -> fixed vectors; "couch" is a synonym of "sofa"; unknown words get an unrelated vector."""

    dim = D
    WORDS = {"sofa": "sofa", "couch": "sofa", "chair": "chair", "chairs": "chair", "bin": "bin", "floor": "floor"}

    def encode_text(self, texts: list[str]) -> np.ndarray:
        out = []
        for t in texts:
            name = self.WORDS.get(t.strip().lower())
            v = class_vec(name) if name else np.eye(D, dtype=np.float32)[6]
            out.append(v)
        return np.stack(out).astype(np.float32)


def build_room(parts: list[tuple[str, np.ndarray]], n_views: int = 8) -> tuple[MapSnapshot, np.ndarray]:
    """Snapshot of a floor plus ``parts`` = (class name, points) per instance (instance id = index + 1), with
    keyframes on a circle carrying depth and instance regions. Returns (snapshot, int64 [N] instance per
    Gaussian, 0 = floor)."""
    rng = np.random.default_rng(0)
    floor = grid_box(np.zeros(3), (5.0, 5.0, 0.001), 0.04)
    means = np.concatenate([floor] + [p for _, p in parts]).astype(np.float32)
    inst = np.concatenate([np.zeros(len(floor))] + [np.full(len(p), k + 1) for k, (_, p) in enumerate(parts)])
    inst = inst.astype(np.int64)
    names = ["floor"] + [n for n, _ in parts]
    n = len(means)
    vid = voxel_ids(means, VOXEL)
    g = GaussianArrays(ids=np.arange(n, dtype=np.int64), means=means,
                       quats=np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
                       scales=np.full((n, 3), 0.02, np.float32), opacities=np.full(n, 0.9, np.float32),
                       colors=np.full((n, 3), 0.5, np.float32), voxel_ids=vid, keyframes=np.zeros(n, np.int32))
    uv, inv = np.unique(vid, return_inverse=True)
    vox_inst = np.zeros(len(uv), np.int64)
    np.maximum.at(vox_inst, inv, inst)
    emb = np.stack([class_vec(names[k]) for k in vox_inst]) + rng.normal(0, 0.02, (len(uv), D))
    sem = SemanticArrays(uv, emb.astype(np.float16), np.ones(len(uv), np.float32))
    w, h = 160, 120
    K = intrinsics(w, h, 0.55 * w)
    region_emb = np.stack([class_vec(nm) for nm in names]).astype(np.float16)
    kfs = []
    for j in range(n_views):
        a = 2 * np.pi * j / n_views + 0.3
        T = look_at(np.array([3.6 * np.cos(a), 3.6 * np.sin(a), 2.0]), np.array([0.0, 0.0, 0.3]))
        depth, lab = zbuffer(means, inst + 1, T, K, w, h)
        kfs.append(KeyframeInfo(10 * j, T, K, w, h, depth=depth, region_labels=lab, region_embeddings=region_emb,
                                region_confidences=np.ones(len(names), np.float32)))
    return MapSnapshot(1, VOXEL, g, sem, tuple(kfs), 80), inst


def sofa_parts() -> list[tuple[str, np.ndarray]]:
    """A sofa whose back cushion floats 0.15 m above the seat (the strip between them not reconstructed)."""
    seat = grid_box(np.array([0.0, 0.0, 0.25]), (1.8, 0.8, 0.4), 0.04)
    back = grid_box(np.array([0.0, 0.32, 0.85]), (1.8, 0.16, 0.5), 0.04)
    return [("sofa", np.concatenate([seat, back]))]


def chair_points(center: np.ndarray) -> np.ndarray:
    """Seat + back above four legs, with a 0.12 m gap between the legs and the seat (thin joints unresolved)."""
    body = grid_box(center + np.array([0.0, 0.0, 0.55]), (0.45, 0.45, 0.2), 0.03)
    back = grid_box(center + np.array([0.0, 0.2, 0.85]), (0.45, 0.06, 0.4), 0.03)
    legs = [grid_box(center + np.array([sx * 0.18, sy * 0.18, 0.16]), (0.06, 0.06, 0.32), 0.03)
            for sx in (-1, 1) for sy in (-1, 1)]
    return np.concatenate([body, back, *legs])


CHAIRS = [np.array([x, y, 0.0]) for x, y in ((-1.2, -1.2), (1.2, -1.2), (-1.2, 1.2), (1.2, 1.2))]


def engine(floor: float = 0.5) -> QueryEngine:
    cfg = QueryConfig(relevance=RelevanceConfig(floors=(("RoomEncoder", floor),)))
    return QueryEngine(RoomEncoder(), OfflineJudge(), cfg)


@pytest.mark.parametrize("text", ["sofa", "couch"])
def test_one_sofa_is_one_object_for_sofa_and_couch(text: str) -> None:
    snap, inst = build_room(sofa_parts())
    res = engine().query(snap, text, mode="adaptive")
    assert len(res.objects) == 1 and res.reason == ""
    o = res.objects[0]
    assert np.mean(inst[o.gaussian_index] == 1) > 0.9  # on the sofa
    assert np.mean(np.isin(np.flatnonzero(inst == 1), o.gaussian_index)) > 0.8  # seat and back together
    assert 0.0 <= o.confidence <= 1.0


def test_four_chairs_are_four_objects_each_box_containing_its_chair() -> None:
    snap, inst = build_room([("chair", chair_points(c)) for c in CHAIRS])
    res = engine().query(snap, "chairs", mode="adaptive")
    assert len(res.objects) == 4
    means = snap.gaussians.means
    found = set()
    for o in res.objects:
        k = int(np.bincount(inst[o.gaussian_index]).argmax())
        found.add(k)
        chair = means[inst == k]
        assert np.mean(o.box.contains(chair, tol=VOXEL)) > 0.9  # the whole chair, legs included
    assert found == {1, 2, 3, 4}
    conf = [o.confidence for o in res.objects]
    assert conf == sorted(conf, reverse=True) and all(0.0 <= c <= 1.0 for c in conf)


def test_atypical_chairs_no_seed_reaches_are_found_as_chairs_like_the_returned_ones() -> None:
    """Two typical and two atypical chairs: the adaptive loop alone returns the two typical ones; the instance
    stage's exemplar step adds the other two, ranked below them, each box containing its chair."""
    def solid_chair(center: np.ndarray) -> np.ndarray:  # a chair whose legs the map joins to its seat
        return np.concatenate([grid_box(center + np.array([0.0, 0.0, 0.3]), (0.45, 0.45, 0.6), 0.03),
                               grid_box(center + np.array([0.0, 0.2, 0.85]), (0.45, 0.06, 0.5), 0.03)])

    names = ["chair", "odd chair", "chair", "odd chair"]
    snap, inst = build_room([(n, solid_chair(c)) for n, c in zip(names, CHAIRS)])
    _, _, gsim = engine().similarity(snap, "chair")
    odd = np.isin(inst, [2, 4])
    assert 0.5 < np.median(gsim[odd]) < 0.8
    plain = QueryEngine(RoomEncoder(), OfflineJudge(), dataclasses.replace(
        engine().config, instances=InstanceConfig(exemplar_threshold=None)))
    assert {int(np.bincount(inst[o.gaussian_index]).argmax()) for o in plain.query(snap, "chair").objects} == {1, 3}
    res = engine().query(snap, "chair")
    found = [int(np.bincount(inst[o.gaussian_index]).argmax()) for o in res.objects]
    assert sorted(found) == [1, 2, 3, 4]
    assert [o.threshold_source for o in res.objects][2:] == ["exemplar", "exemplar"] and set(found[2:]) == {2, 4}
    for o, k in zip(res.objects, found):
        assert np.mean(o.box.contains(snap.gaussians.means[inst == k], tol=VOXEL)) > 0.9


def test_a_chair_that_reads_like_the_floor_is_not_floor_above_the_floor() -> None:
    """Two chairs whose embedding the floor dominates: without the height band the floor negative claims them
    over their whole height and the exemplar step cannot see them; with it (the default) the floor claims only
    near the floor for that step, and all four chairs come back, each box containing its chair."""
    from opengs_fusion.query.contrast import ContrastConfig

    def solid_chair(center: np.ndarray) -> np.ndarray:
        return np.concatenate([grid_box(center + np.array([0.0, 0.0, 0.3]), (0.45, 0.45, 0.6), 0.03),
                               grid_box(center + np.array([0.0, 0.2, 0.85]), (0.45, 0.06, 0.5), 0.03)])

    names = ["chair", "floor chair", "chair", "floor chair"]
    snap, inst = build_room([(n, solid_chair(c)) for n, c in zip(names, CHAIRS)])
    floorish = np.isin(inst, [2, 4])
    eng_unbanded = QueryEngine(RoomEncoder(), OfflineJudge(),
                               dataclasses.replace(engine().config, contrast=ContrastConfig(level_band=None)))
    banded = engine()
    assert banded.config.contrast.level_band == 0.10
    q, _, gsim = eng_unbanded.similarity(snap, "chair")
    _, _, raw = eng_unbanded._similarities(snap, q)
    assert eng_unbanded._claimed(snap, "chair", raw, always=True)[floorish].mean() > 0.9  # the whole chair
    assert 0.5 < np.median(gsim[floorish]) < 0.8
    res = eng_unbanded.query(snap, "chair")
    assert {int(np.bincount(inst[o.gaussian_index]).argmax()) for o in res.objects} == {1, 3}
    claimed = banded._claimed(snap, "chair", raw, always=True, banded=True)  # the exemplar step's claims
    assert claimed[floorish].mean() < 0.3  # left: the floor's band at their feet (and a few wall claims)
    res = banded.query(snap, "chair")
    found = [int(np.bincount(inst[o.gaussian_index]).argmax()) for o in res.objects]
    assert sorted(found) == [1, 2, 3, 4]
    for o, k in zip(res.objects, found):
        assert np.mean(o.box.contains(snap.gaussians.means[inst == k], tol=VOXEL)) > 0.9


@pytest.mark.parametrize("mode", ["adaptive", "fixed"])
def test_an_absent_class_returns_no_object_and_says_why(mode: str) -> None:
    snap, _ = build_room(sofa_parts())
    res = engine().query(snap, "piano", mode=mode)
    assert res.objects == [] and "below the relevance floor" in res.reason
    assert res.to_json()["reason"] == res.reason
    # without a floor for this encoder the same query is answered (the normalised similarity peaks somewhere)
    loose = QueryEngine(RoomEncoder(), OfflineJudge(), QueryConfig(relevance=RelevanceConfig(floors=())))
    assert loose.query(snap, "piano", mode="fixed").reason != res.reason


def test_two_touching_instances_of_one_class_stay_two_in_the_instance_stage() -> None:
    # two bins side by side, faces touching: two candidates that must not merge; a bin's lid floating above it
    # (stacked, same embedding) must merge with its bin.
    bin_a = grid_box(np.array([0.0, 0.0, 0.3]), (0.3, 0.3, 0.6), 0.03)
    bin_b = grid_box(np.array([0.3, 0.0, 0.3]), (0.3, 0.3, 0.6), 0.03)
    lid_a = grid_box(np.array([0.0, 0.0, 0.75]), (0.3, 0.3, 0.03), 0.03)
    snap, inst = build_room([("bin", bin_a), ("bin", bin_b), ("bin", lid_a)])
    unit = normalized_embeddings(snap.semantics.embeddings)
    rows = voxel_lookup(snap.semantics.voxel_ids, snap.gaussians.voxel_ids)
    q = class_vec("bin")
    gsim = np.where(inst > 0, 1.0, 0.1).astype(np.float32)
    cands = [Candidate(np.flatnonzero(inst == k), 0.8, "adaptive", 1.0, 1.0) for k in (1, 2, 3)]
    out = instances(cands, snap.gaussians.means.astype(np.float64), gsim, rows, unit, q, InstanceConfig(), VOXEL)
    assert len(out) == 2
    sets = sorted(set(np.unique(inst[c.indices]).tolist()) for c in out)
    assert sets == [{1, 3}, {2}]


def _wall_with_pictures() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A 4 m wall with two pictures on it: (means float [N, 3], instance int64 [N]: 0 wall, 1-2 pictures,
    normalised similarity float32 [N]: pictures 0.95, the wall 0.72, claimed bool [N]: the wall)."""
    wall = grid_box(np.array([0.0, 0.0, 1.2]), (0.02, 4.0, 2.4), 0.04)
    pics = [grid_box(np.array([0.03, y, 1.5]), (0.02, 0.6, 0.5), 0.04) for y in (-1.0, 1.0)]
    means = np.concatenate([wall, *pics]).astype(np.float64)
    inst = np.concatenate([np.zeros(len(wall)), np.full(len(pics[0]), 1), np.full(len(pics[1]), 2)]).astype(np.int64)
    gsim = np.where(inst > 0, 0.95, 0.72).astype(np.float32)
    return means, inst, gsim, inst == 0


def test_a_wall_blob_with_two_pictures_splits_into_the_two_pictures() -> None:
    means, inst, gsim, claimed = _wall_with_pictures()
    blob = Candidate(np.arange(len(means)), 0.7, "adaptive", 1.0, float(gsim.mean()))
    out = structure_split(blob, gsim, claimed, means, InstanceConfig(), eps=0.1, min_samples=10)
    assert len(out) == 2
    assert sorted(set(inst[c.indices].tolist()) for c in out) == [{1}, {2}]
    assert all(c.threshold > blob.threshold and c.score == pytest.approx(0.95) for c in out)
    # the whole instance stage does the same, and a queried surface (no claims) stays one wall
    rows = np.full(len(means), -1, np.int64)
    unit = normalized_embeddings(np.ones((1, D), np.float32))
    q = class_vec("chair")
    split = instances([blob], means, gsim, rows, unit, q, InstanceConfig(), VOXEL, claimed, (2.0, 10))
    assert sorted(set(inst[c.indices].tolist()) for c in split) == [{1}, {2}]
    whole = instances([blob], means, gsim, rows, unit, q, InstanceConfig(), VOXEL, np.zeros(len(means), bool))
    assert len(whole) == 1 and whole[0].indices.size == len(means)


def test_a_long_object_that_is_not_structure_is_never_cut() -> None:
    sofa = grid_box(np.array([0.0, 0.0, 0.45]), (3.2, 0.9, 0.9), 0.05).astype(np.float64)
    gsim = np.linspace(0.7, 1.0, len(sofa)).astype(np.float32)  # a gradient that rising thresholds would cut
    claimed = np.zeros(len(sofa), bool)
    claimed[: len(sofa) // 10] = True  # context mixing with the floor under it: 10 % claimed
    cand = Candidate(np.arange(len(sofa)), 0.7, "adaptive", 1.0, float(gsim.mean()))
    assert structure_split(cand, gsim, claimed, sofa, InstanceConfig(), eps=0.1, min_samples=10) == [cand]
    off = InstanceConfig(structure_extent=None)
    claimed[:] = True
    assert structure_split(cand, gsim, claimed, sofa, off, eps=0.1, min_samples=10) == [cand]


def _flat_sheet(origin: np.ndarray, u: np.ndarray, v: np.ndarray, nu: int, nv: int, step: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Points of a planar grid and the (w, x, y, z) quaternion that turns a Gaussian's z axis to its normal."""
    from scipy.spatial.transform import Rotation

    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    pts = origin + (i.reshape(-1, 1) * u + j.reshape(-1, 1) * v) * step
    R = np.stack([u, v, np.cross(u, v)], 1)
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return pts, np.tile([w, x, y, z], (len(pts), 1))


def test_surface_part_removes_the_wall_that_grew_with_a_picture() -> None:
    """A candidate of a picture and the wall around it (one embedding, context mixing) loses the wall: the
    Gaussians that continue the claimed wall next to it in plane and colour; the picture stays, and a box
    standing against the same wall, off its plane, is not cut."""
    from opengs_fusion.query.instances import gaussian_normals, surface_part

    ex, ey = np.array([1.0, 0, 0]), np.array([0, 0, 1.0])  # the wall: y = 0, facing -y
    wall, wq = _flat_sheet(np.zeros(3), ex, ey, 60, 50, 0.04)  # 2.4 x 2.0 m
    pic, pq = _flat_sheet(np.array([0.8, -0.01, 0.8]), ex, ey, 12, 10, 0.04)  # 0.48 x 0.4 m, 1 cm proud
    box, bq = _flat_sheet(np.array([1.6, -0.3, 0.0]), ex, np.array([0, 0, 1.0]), 10, 10, 0.04)  # 30 cm off
    near_pic = np.all(np.abs(wall - [1.04, 0, 1.0]) < [0.5, 1, 0.45], axis=1)
    means = np.concatenate([wall, pic, box])
    quats = np.concatenate([wq, pq, bq])
    scales = np.tile([0.02, 0.02, 0.001], (len(means), 1))
    rng = np.random.default_rng(1)
    colors = np.concatenate([np.full((len(wall), 3), 0.7), np.tile([0.4, 0.25, 0.1], (len(pic), 1)),
                             np.full((len(box), 3), 0.7)]) + rng.normal(0, 0.02, (len(means), 3))
    n_wall, n_pic = len(wall), len(pic)
    claimed = np.zeros(len(means), bool)
    claimed[:n_wall] = ~near_pic  # the wall away from the picture is claimed by "wall"
    sim = np.full(len(means), 0.9, np.float32)
    normals = gaussian_normals(quats, scales)
    assert np.allclose(np.abs(normals[:n_wall] @ [0, 1.0, 0]), 1.0)
    cfg = InstanceConfig()
    pic_idx = np.arange(n_wall, n_wall + n_pic)
    cand = Candidate(np.concatenate([np.flatnonzero(near_pic), pic_idx]), 0.8, "stage1", None, 0.9)
    parts = surface_part(cand, sim, claimed, means, colors, normals, cfg, 0.1, 10)
    assert len(parts) == 1 and set(pic_idx) <= set(parts[0].indices)
    assert len(parts[0].indices) - n_pic <= 0.02 * near_pic.sum()  # colour noise keeps a few wall Gaussians
    box_cand = Candidate(np.arange(n_wall + n_pic, len(means)), 0.8, "stage1", None, 0.9)
    assert surface_part(box_cand, sim, claimed, means, colors, normals, cfg, 0.1, 10) == [box_cand]


def test_exemplars_add_the_weaker_instances_shaped_like_a_returned_one() -> None:
    """An atypical chair (similarity under every seed) shaped like the returned chair is added, with a lower
    score; a stool (a third of the height), a flat rug and the left-out back of the returned chair (touching it)
    are not."""
    from opengs_fusion.query.instances import exemplars

    chair = grid_box(np.array([0.0, 0.0, 0.25]), (0.5, 0.45, 0.5), 0.04)
    odd = grid_box(np.array([2.0, 0.0, 0.26]), (0.48, 0.5, 0.52), 0.04)  # within 15 % on every side
    stool = grid_box(np.array([-2.0, 0.0, 0.09]), (0.45, 0.45, 0.18), 0.04)
    rug = grid_box(np.array([0.0, 2.0, 0.01]), (0.5, 0.45, 0.02), 0.04)
    back = grid_box(np.array([0.0, 0.27, 0.75]), (0.5, 0.04, 0.5), 0.04)
    parts = [chair, odd, stool, rug, back]
    means = np.concatenate(parts).astype(np.float64)
    inst = np.concatenate([np.full(len(p), k) for k, p in enumerate(parts)])
    gsim = np.array([0.95, 0.62, 0.62, 0.62, 0.62], np.float32)[inst]
    claimed = np.zeros(len(means), bool)
    returned = Candidate(np.flatnonzero(inst == 0), 0.8, "adaptive", 1.0, 0.95)
    found = exemplars([returned], gsim, claimed, means, InstanceConfig(), eps=0.1, min_samples=10)
    assert [set(inst[c.indices].tolist()) for c in found] == [{1}]
    assert found[0].source == "exemplar" and found[0].score == pytest.approx(0.62)
    # claimed by a surface, below the threshold, or the step off: nothing
    assert exemplars([returned], gsim, inst == 1, means, InstanceConfig(), 0.1, 10) == []
    assert exemplars([returned], gsim, claimed, means, InstanceConfig(exemplar_threshold=0.7), 0.1, 10) == []
    assert exemplars([returned], gsim, claimed, means, InstanceConfig(exemplar_threshold=None), 0.1, 10) == []
    # through the whole stage, only when the query is not about a surface (``surface`` given)
    rows = np.full(len(means), -1, np.int64)
    unit = normalized_embeddings(np.ones((1, D), np.float32))
    surface = (np.full((len(means), 3), 0.5), np.zeros((len(means), 3)))
    out = instances([returned], means, gsim, rows, unit, class_vec("chair"), InstanceConfig(), VOXEL, claimed,
                    (2.0, 10), surface)
    assert [set(inst[c.indices].tolist()) for c in out] == [{0}, {1}]
    assert len(instances([returned], means, gsim, rows, unit, class_vec("chair"), InstanceConfig(), VOXEL,
                         claimed, (2.0, 10))) == 1
    # a returned candidate the veto refuses as an exemplar (the engine: a sibling kind's home) brings none along
    vetoed = instances([returned], means, gsim, rows, unit, class_vec("chair"), InstanceConfig(), VOXEL, claimed,
                       (2.0, 10), surface, exemplar_veto=lambda cs: [])
    assert [set(inst[c.indices].tolist()) for c in vetoed] == [{0}]


def test_fragments_are_small_next_to_the_answer_and_small_in_themselves() -> None:
    """A 40-Gaussian piece of wall beside a 1,000-Gaussian picture is a fragment; the same piece alone (a bin in
    a map of few frames) or a 130-Gaussian lamp beside a large object is not; through the whole stage the
    piece is dropped and the picture kept."""
    from opengs_fusion.query.instances import fragments

    cfg = InstanceConfig()
    assert fragments([1000, 40], cfg) == [False, True]
    assert fragments([40], cfg) == [False]
    assert fragments([32, 30], cfg) == [False, False]
    assert fragments([2500, 130], cfg) == [False, False]
    assert fragments([1000, 40], InstanceConfig(fragment_gaussians=None)) == [False, False]
    picture = grid_box(np.array([0.0, 0.0, 1.5]), (0.02, 1.2, 0.9), 0.03)
    piece = grid_box(np.array([0.0, 2.0, 1.5]), (0.02, 0.2, 0.2), 0.03)
    means = np.concatenate([picture, piece]).astype(np.float64)
    inst = np.concatenate([np.zeros(len(picture)), np.ones(len(piece))]).astype(np.int64)
    assert len(picture) >= 1000 and 30 <= len(piece) < 100
    gsim = np.full(len(means), 0.9, np.float32)
    cands = [Candidate(np.flatnonzero(inst == k), 0.8, "adaptive", 1.0, 0.9) for k in (0, 1)]
    rows = np.full(len(means), -1, np.int64)
    unit = normalized_embeddings(np.ones((1, D), np.float32))
    out = instances(cands, means, gsim, rows, unit, class_vec("chair"), cfg, VOXEL)
    assert [set(inst[c.indices].tolist()) for c in out] == [{0}]


def test_flat_patches_of_claimed_floor_are_dropped_after_the_merge() -> None:
    """A flat piece of floor that the floor negative claims is dropped; a rug (flat, little claimed) stays; a lamp
    whose flat base the floor claims keeps its base, because the base joins the lamp before the test."""
    from opengs_fusion.query.instances import flat_patch

    patch = grid_box(np.array([2.0, 0.0, 0.0]), (0.8, 0.7, 0.001), 0.04)
    rug = grid_box(np.array([-2.0, 0.0, 0.005]), (1.6, 1.2, 0.01), 0.04)
    base = grid_box(np.array([0.0, 2.0, 0.005]), (0.3, 0.3, 0.01), 0.03)
    shade = grid_box(np.array([0.0, 2.0, 0.75]), (0.3, 0.3, 0.3), 0.03)  # 0.6 m above the base: the pole unseen
    parts = [patch, rug, base, shade]
    means = np.concatenate(parts).astype(np.float64)
    inst = np.concatenate([np.full(len(p), k) for k, p in enumerate(parts)])
    claimed = np.isin(inst, [0, 2, 3])  # context mixing: the floor claims the lamp too
    claimed[np.flatnonzero(inst == 1)[::5]] = True  # and a fifth of the rug
    cands = [Candidate(np.flatnonzero(inst == k), 0.8, "adaptive", 1.0, 0.9) for k in range(4)]
    cfg = InstanceConfig()
    assert [flat_patch(c, claimed, means, cfg) for c in cands] == [True, False, True, False]
    assert not flat_patch(cands[0], claimed, means, InstanceConfig(patch_height=None))
    # a floor patch that took along 3 % of a sofa's edge (0.3 m up) is still flat
    edge = grid_box(np.array([2.3, 0.3, 0.3]), (0.1, 0.1, 0.1), 0.04)[: len(patch) * 3 // 100]
    both = np.concatenate([means, edge])
    taken = Candidate(np.concatenate([cands[0].indices, np.arange(len(means), len(both))]), 0.8, "adaptive", 1.0, 0.9)
    assert flat_patch(taken, np.concatenate([claimed, np.ones(len(edge), bool)]), both, cfg)
    # the whole stage: the base merges with the shade above it (same embedding, stacked) and the lamp stays whole
    snap, _ = build_room([("bin", p) for p in parts])  # one embedding for all four (rows and unit from it)
    unit = normalized_embeddings(snap.semantics.embeddings)
    rows = voxel_lookup(snap.semantics.voxel_ids, snap.gaussians.voxel_ids)[-len(means):]
    gsim = np.full(len(means), 0.9, np.float32)
    surface = (np.full((len(means), 3), 0.5), np.zeros((len(means), 3)))
    out = instances(cands, means, gsim, rows, unit, class_vec("bin"), cfg, VOXEL, claimed, (2.0, 10), surface)
    assert sorted(sorted(set(inst[c.indices].tolist())) for c in out) == [[1], [2, 3]]
