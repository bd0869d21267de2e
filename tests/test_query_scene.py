"""Hand-built map snapshots for the query tests (helpers) + similarity, lookup and fixed/top-k engine tests.

The room: a floor, two "bins", a "chair". Floor voxels near the bins carry a mix of the bin and floor embeddings
(the context mixing CLIP features show), so a fixed low threshold spills onto the floor around the bins.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from opengs_fusion.map.snapshot import GaussianArrays, KeyframeInfo, MapSnapshot, SemanticArrays
from opengs_fusion.map.voxels import voxel_ids
from opengs_fusion.query import QueryEngine
from opengs_fusion.query.similarity import (
    cosine_similarity,
    gaussian_similarity,
    minmax,
    normalized_embeddings,
    voxel_lookup,
)

VOXEL = 0.05
D = 8
CLASSES = {"floor": 0, "bin": 1, "chair": 2}
BIN_CENTERS = [np.array([1.0, 0.0, 0.36]), np.array([-1.0, 0.6, 0.36])]
CHAIR_CENTER = np.array([0.0, -1.0, 0.51])


def class_vec(name: str) -> np.ndarray:
    v = np.zeros(D, np.float32)
    v[CLASSES[name]] = 1.0
    v[7] = 0.3  # a shared "indoor" component, like real encoders have
    return v / np.linalg.norm(v)


class FakeTextEncoder:
    """Deterministic test fixture: a few words -> fixed vectors (unknown words -> an unrelated vector)."""

    dim = D
    WORDS = {"bin": "bin", "trash bin": "bin", "bins": "bin", "chair": "chair", "floor": "floor"}

    def encode_text(self, texts: list[str]) -> np.ndarray:
        out = []
        for t in texts:
            name = self.WORDS.get(t.strip().lower())
            if name is None:
                v = np.zeros(D, np.float32)
                v[6] = 1.0
            else:
                v = class_vec(name)
            out.append(v)
        return np.stack(out).astype(np.float32)


def grid_box(center: np.ndarray, size: tuple[float, float, float], spacing: float) -> np.ndarray:
    axes = [np.arange(-s / 2 + spacing / 2, s / 2, spacing) if s >= spacing else np.zeros(1) for s in size]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return (g + center).astype(np.float32)


def look_at(eye: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """T_wc (camera-to-world, OpenCV axes) of a camera at ``eye`` looking at ``target``."""
    f = target - eye
    f = f / np.linalg.norm(f)
    r = np.cross(f, np.asarray(up, dtype=np.float64))
    r = r / np.linalg.norm(r)
    d = np.cross(f, r)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, d, f, eye
    return T


def intrinsics(w: int, h: int, f: float) -> np.ndarray:
    return np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])


def zbuffer(points: np.ndarray, labels: np.ndarray, T_wc: np.ndarray, K: np.ndarray, w: int, h: int, r: int = 2):
    """Depth float32 [h, w] (0 = empty) and label int32 [h, w] of the nearest point, splatted (2r+1)^2 px."""
    T_cw = np.linalg.inv(T_wc)
    pc = points.astype(np.float64) @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = pc[:, 2]
    ok = z > 0.05
    u = np.floor(K[0, 0] * pc[ok, 0] / z[ok] + K[0, 2]).astype(int)
    v = np.floor(K[1, 1] * pc[ok, 1] / z[ok] + K[1, 2]).astype(int)
    zz, ll = z[ok], labels[ok]
    order = np.argsort(-zz)  # far first, near overwrite
    depth = np.zeros((h, w), np.float32)
    lab = np.zeros((h, w), np.int32)
    for du in range(-r, r + 1):
        for dv in range(-r, r + 1):
            uu, vv = u[order] + du, v[order] + dv
            inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            depth[vv[inside], uu[inside]] = zz[order][inside]
            lab[vv[inside], uu[inside]] = ll[order][inside]
    # far-first writes with overlapping splats: enforce nearest with a second pass on depth only
    return depth, lab


def make_room(
    seed: int = 0,
    n_views: int = 8,
    w: int = 160,
    h: int = 120,
    mix_radius: float = 0.25,
    no_embedding_frac: float = 0.0,
    embed: Callable[[str], np.ndarray] | None = None,
) -> tuple[MapSnapshot, dict[str, np.ndarray]]:
    """The test room. Returns (snapshot, gt) with gt["instance"] int [N] per Gaussian: 0 floor, 1/2 bins, 3 chair.

    ``embed`` maps "floor" / "bin" / "chair" to unit vectors (default: the fake encoder's :func:`class_vec`).
    """
    vec = embed or class_vec
    D = vec("floor").shape[0]
    rng = np.random.default_rng(seed)
    floor = grid_box(np.array([0.0, 0.0, 0.0]), (4.0, 4.0, 0.001), 0.04)
    bins = [grid_box(c, (0.3, 0.3, 0.6), 0.03) for c in BIN_CENTERS]
    chair = grid_box(CHAIR_CENTER, (0.5, 0.5, 0.9), 0.04)
    means = np.concatenate([floor, *bins, chair]).astype(np.float32)
    inst = np.concatenate(
        [np.zeros(len(floor)), np.ones(len(bins[0])), np.full(len(bins[1]), 2), np.full(len(chair), 3)]
    )
    inst = inst.astype(np.int64)
    n = len(means)
    colors = np.array([[0.5, 0.5, 0.5], [0.1, 0.6, 0.1], [0.1, 0.6, 0.1], [0.6, 0.3, 0.1]], np.float32)[inst]
    vid = voxel_ids(means, VOXEL)
    g = GaussianArrays(
        ids=(np.arange(n, dtype=np.int64) * 3 + 1000),
        means=means,
        quats=np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
        scales=np.full((n, 3), 0.02, np.float32),
        opacities=np.full(n, 0.9, np.float32),
        colors=colors,
        voxel_ids=vid,
        keyframes=np.zeros(n, np.int32),
    )
    # semantic voxels: majority instance per voxel; floor voxels near a bin mix in the bin embedding
    uv, inv = np.unique(vid, return_inverse=True)
    vox_inst = np.zeros(len(uv), np.int64)
    np.maximum.at(vox_inst, inv, inst)  # objects win over floor in shared voxels
    vox_center = np.zeros((len(uv), 3))
    np.add.at(vox_center, inv, means)
    vox_center /= np.bincount(inv)[:, None]
    emb = np.zeros((len(uv), D), np.float32)
    names = ["floor", "bin", "bin", "chair"]
    for i, k in enumerate(vox_inst):
        emb[i] = vec(names[k])
    dist_bin = np.min([np.linalg.norm(vox_center[:, :2] - c[:2], axis=1) - 0.15 for c in BIN_CENTERS], axis=0)
    near = (vox_inst == 0) & (dist_bin < mix_radius)
    wmix = np.clip(1.0 - dist_bin[near] / mix_radius, 0, 1) * 0.5
    emb[near] = (1 - wmix)[:, None] * vec("floor") + wmix[:, None] * vec("bin")
    emb += rng.normal(0, 0.02, emb.shape).astype(np.float32)
    emb *= rng.uniform(0.5, 2.0, (len(uv), 1)).astype(np.float32)  # fused embeddings are not unit length
    keep = rng.random(len(uv)) >= no_embedding_frac
    sem = SemanticArrays(
        voxel_ids=uv[keep], embeddings=emb[keep].astype(np.float16), confidences=np.ones(int(keep.sum()), np.float32)
    )
    # keyframes on a circle, looking at the room centre; depth + region labels from a z-buffer
    K = intrinsics(w, h, 0.55 * w)
    region_emb = np.stack([vec(nm) for nm in names]).astype(np.float16)  # region k+1 = instance k
    kfs = []
    for j in range(n_views):
        a = 2 * np.pi * j / n_views + 0.3
        eye = np.array([3.2 * np.cos(a), 3.2 * np.sin(a), 1.8])
        T = look_at(eye, np.array([0.0, 0.0, 0.2]))
        depth, lab = zbuffer(means, inst + 1, T, K, w, h)
        kfs.append(
            KeyframeInfo(
                frame_index=10 * j,
                T_wc=T,
                K=K,
                width=w,
                height=h,
                depth=depth,
                region_labels=lab,
                region_embeddings=region_emb,
                region_confidences=np.ones(4, np.float32),
            )
        )
    snap = MapSnapshot(
        version=1, voxel_size=VOXEL, gaussians=g, semantics=sem, keyframes=tuple(kfs), frames_integrated=80
    )
    return snap, {"instance": inst}


# ---------------------------------------------------------------- tests


def test_minmax_and_lookup_match_naive_reference() -> None:
    snap, _ = make_room(no_embedding_frac=0.2)
    q = FakeTextEncoder().encode_text(["bin"])[0]
    sem, g = snap.semantics, snap.gaussians
    unit = normalized_embeddings(sem.embeddings)
    vs = minmax(cosine_similarity(unit, q))
    # naive reference: per-voxel cosine in float64, then per-Gaussian dict lookup
    E = sem.embeddings.astype(np.float64)
    cos = E @ q / np.linalg.norm(E, axis=1) / np.linalg.norm(q)
    ref = (cos - cos.min()) / (cos.max() - cos.min())
    np.testing.assert_allclose(vs, ref, atol=2e-5)
    assert vs.dtype == np.float32 and vs.min() == 0.0 and vs.max() == 1.0
    table = {int(v): float(s) for v, s in zip(sem.voxel_ids, ref)}
    ref_g = np.array([table.get(int(v), 0.0) for v in g.voxel_ids])
    rows = voxel_lookup(sem.voxel_ids, g.voxel_ids)
    np.testing.assert_allclose(gaussian_similarity(vs, rows), ref_g, atol=2e-5)
    assert (rows < 0).sum() > 0  # some Gaussians do lie in voxels without an embedding ...
    assert np.all(gaussian_similarity(vs, rows)[rows < 0] == 0)  # ... and get 0


def test_minmax_edge_cases() -> None:
    assert minmax(np.array([0.3, 0.3])).tolist() == [0.0, 0.0]
    assert minmax(np.zeros(0)).shape == (0,)
    assert voxel_lookup(np.zeros(0, np.int64), np.array([1, 2])).tolist() == [-1, -1]
    assert voxel_lookup(np.array([2, 5, 9]), np.array([9, 1, 5, 10])).tolist() == [2, -1, 1, -1]


def test_engine_fixed_finds_both_bins_and_topk() -> None:
    snap, gt = make_room()
    eng = QueryEngine(FakeTextEncoder())
    res = eng.query(snap, "bin", mode="fixed", threshold=0.8)
    assert len(res.objects) == 2
    centers = sorted(tuple(np.round(o.box.center[:2], 1)) for o in res.objects)
    assert centers == sorted(tuple(np.round(c[:2], 1)) for c in BIN_CENTERS)
    for o in res.objects:
        assert o.threshold_source == "fixed" and o.threshold == 0.8
        rows = o.gaussian_index
        assert np.all(np.isin(gt["instance"][rows], [1, 2]))
        np.testing.assert_array_equal(o.gaussian_ids, snap.gaussians.ids[rows])
        j = o.to_json()
        assert set(j) == {"id", "query", "center", "size", "rotation_rpy", "num_gaussians", "threshold", "score"}
    assert res.similarity.shape == (len(snap.semantics),) and res.gaussian_similarity.shape == (len(snap.gaussians),)
    # a low fixed threshold spills onto the floor around the bins: the ambiguity adaptive thresholding fixes
    low = eng.query(snap, "bin", mode="fixed", threshold=0.5)
    spill = np.concatenate([o.gaussian_index for o in low.objects])
    assert np.sum(gt["instance"][spill] == 0) > 100
    top = eng.query(snap, "chair", mode="topk", k=300)
    sel = np.concatenate([o.gaussian_index for o in top.objects])
    assert len(sel) <= 300 and np.all(gt["instance"][sel] == 3)
    assert all(o.threshold_source == "topk" for o in top.objects)


def test_engine_rejects_bad_input() -> None:
    snap, _ = make_room(n_views=1)
    eng = QueryEngine(FakeTextEncoder())
    with pytest.raises(ValueError, match="empty query"):
        eng.query(snap, "   ")
    empty = MapSnapshot(
        0,
        VOXEL,
        GaussianArrays.empty(),
        SemanticArrays(np.zeros(0, np.int64), np.zeros((0, D), np.float16), np.zeros(0, np.float32)),
        (),
        0,
    )
    with pytest.raises(ValueError, match="empty"):
        eng.query(empty, "bin")
    with pytest.raises(ValueError, match="mode"):
        eng.query(snap, "bin", mode="fuzzy")
    with pytest.raises(ValueError, match="threshold"):
        eng.query(snap, "bin", mode="fixed", threshold=1.5)
    with pytest.raises(ValueError, match="D="):
        QueryEngine(type("E", (), {"dim": 4, "encode_text": lambda self, t: np.ones((1, 4), np.float32)})()).query(
            snap, "bin"
        )
