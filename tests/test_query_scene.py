"""Similarity, lookup and fixed/top-k engine tests on the hand-built query room (tests/hand_room.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hand_room import BIN_CENTERS, VOXEL, D, FakeTextEncoder, make_room

from opengs_fusion.map.snapshot import GaussianArrays, MapSnapshot, SemanticArrays
from opengs_fusion.query import QueryEngine
from opengs_fusion.query.similarity import (
    cosine_similarity,
    gaussian_similarity,
    minmax,
    normalized_embeddings,
    voxel_lookup,
)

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


def test_engine_fixed_finds_both_bins_and_topk(query_room: tuple[MapSnapshot, dict[str, np.ndarray]]) -> None:
    snap, gt = query_room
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
