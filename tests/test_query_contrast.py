"""Structure contrast (query.contrast): a wall or floor that only resembles the query leaves it, the queried
surfaces themselves stay queryable."""

from __future__ import annotations

import numpy as np
import pytest

from opengs_fusion.query.contrast import (
    ContrastConfig,
    active_negatives,
    claimed_gaussians,
    claimed_voxels,
    level_masks,
    surface_split,
)


def test_a_negative_the_query_is_about_is_inactive() -> None:
    neg = np.eye(3, dtype=np.float32)  # wall, floor, ceiling
    walls = np.array([0.97, 0.1, 0.0], np.float32)
    lamp = np.array([0.2, 0.5, 0.3], np.float32)
    assert active_negatives(walls / np.linalg.norm(walls), neg, ContrastConfig()).tolist() == [False, True, True]
    assert active_negatives(lamp / np.linalg.norm(lamp), neg, ContrastConfig()).all()


def test_claimed_voxels_are_those_a_surface_explains_better() -> None:
    raw = np.array([0.9, 0.88, 0.5, 0.3], np.float32)  # normalised: picture, wall next to it, wall, floor
    neg = np.array([[0.7], [0.95], [0.97], [0.2]], np.float32)  # normalised similarity to "wall"
    assert claimed_voxels(raw, neg, margin=0.0).tolist() == [False, True, True, False]
    assert claimed_voxels(raw, neg, margin=0.1).tolist() == [False, False, True, False]
    assert not claimed_voxels(raw, np.zeros((4, 0), np.float32), 0.0).any()
    rows = np.array([0, 1, -1, 2, 3], np.int64)
    assert claimed_gaussians(claimed_voxels(raw, neg, 0.0), rows).tolist() == [False, True, False, True, False]


def test_the_floor_claims_only_near_the_floor_and_the_ceiling_only_near_the_ceiling() -> None:
    """A chair's seat and back that carry the floor's embedding (context mixing) are not floor: only voxels within
    ``level_band`` of the floor level can be claimed by "floor", and likewise for "ceiling"; walls anywhere (the
    exemplar step's claims when ``level_band`` is set)."""
    heights = np.concatenate([np.zeros(200), np.full(200, 2.6), [0.05, 0.45, 0.9, 2.45, 2.55]])
    banded = ContrastConfig(level_band=0.10)
    m = level_masks(("wall", "floor", "ceiling"), heights, banded)
    assert m[:, 0].all()  # walls: no band
    assert m[:200, 1].all() and not m[200:400, 1].any() and m[400:, 1].tolist() == [True, False, False, False, False]
    assert m[200:400, 2].all() and not m[:200, 2].any() and m[400:, 2].tolist() == [False, False, False, False, True]
    assert level_masks(("floor",), heights, ContrastConfig(level_band=None)).all()  # off: anywhere
    assert ContrastConfig().level_band == 0.10  # on by default (for the exemplar step)
    # wired into the claims: the engine masks each negative's similarity before comparing it with the query
    raw = np.array([0.5, 0.5], np.float32)
    neg = np.where(level_masks(("floor",), np.array([0.0, 0.5]), banded), np.array([[0.9], [0.9]]), -np.inf)
    assert claimed_voxels(raw, neg, 0.0).tolist() == [True, False]


def test_a_wall_with_two_pictures_splits_into_the_pictures_and_a_chair_stays_whole() -> None:
    from hand_room import grid_box

    wall = grid_box(np.array([0.0, 0.0, 1.2]), (0.02, 4.0, 2.4), 0.04)
    pics = [grid_box(np.array([0.03, y, 1.5]), (0.02, 0.6, 0.5), 0.04) for y in (-1.0, 1.0)]
    means = np.concatenate([wall, *pics])
    claimed = np.zeros(len(means), bool)
    claimed[: len(wall)] = True
    parts = surface_split(np.arange(len(means)), claimed, means, eps=0.1, min_samples=5, config=ContrastConfig())
    assert parts is not None and len(parts) == 2
    assert sorted(len(p) for p in parts) == [len(pics[0]), len(pics[1])]
    assert all(np.all(p >= len(wall)) for p in parts)
    # an object with half its Gaussians claimed (a bin, context-mixed with the floor it stands on) stays whole
    few = np.zeros(len(means), bool)
    few[: len(means) // 2] = True
    assert surface_split(np.arange(len(means)), few, means, 0.1, 5, ContrastConfig()) is None
    # a floor patch: everything claimed, nothing left
    assert surface_split(np.arange(len(wall)), claimed, means, 0.1, 5, ContrastConfig()) == []


class WallEncoder:
    """"wall" and "picture" on two axes and a shared indoor component; other words unrelated."""

    dim = 4

    def encode_text(self, texts: list[str]) -> np.ndarray:
        table = {"wall": [1.0, 0.0, 0.3, 0.0], "picture": [0.0, 1.0, 0.3, 0.0], "pictures": [0.0, 1.0, 0.3, 0.0]}
        out = [np.array(table.get(t.strip().lower(), [0.0, 0.0, 0.0, 1.0]), np.float32) for t in texts]
        return np.stack([v / np.linalg.norm(v) for v in out])


def wall_with_pictures():
    from hand_room import grid_box

    from opengs_fusion.map.snapshot import GaussianArrays, MapSnapshot, SemanticArrays
    from opengs_fusion.map.voxels import voxel_ids

    wall = grid_box(np.array([0.0, 0.0, 1.2]), (0.04, 4.0, 2.4), 0.05)
    pics = [grid_box(np.array([0.05, y, 1.5]), (0.04, 0.6, 0.5), 0.05) for y in (-1.0, 1.0)]
    other = grid_box(np.array([3.0, 0.0, 0.5]), (0.5, 0.5, 0.5), 0.05)  # something unrelated, far away
    means = np.concatenate([wall, *pics, other]).astype(np.float32)
    is_pic = np.r_[np.zeros(len(wall), bool), np.ones(len(pics[0]) + len(pics[1]), bool), np.zeros(len(other), bool)]
    is_other = np.r_[np.zeros(len(means) - len(other), bool), np.ones(len(other), bool)]
    n = len(means)
    vid = voxel_ids(means, 0.05)
    uv, inv = np.unique(vid, return_inverse=True)
    pic_vox, other_vox = np.zeros(len(uv), bool), np.zeros(len(uv), bool)
    np.logical_or.at(pic_vox, inv, is_pic)
    np.logical_or.at(other_vox, inv, is_other)
    enc = WallEncoder()
    w, p, o = enc.encode_text(["wall", "picture", "stuff"])
    emb = np.where(pic_vox[:, None], p + 0.3 * w, w + 0.8 * p)  # context mixing: the wall is picture-like
    emb[other_vox] = o
    g = GaussianArrays(ids=np.arange(n, dtype=np.int64), means=means,
                       quats=np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
                       scales=np.full((n, 3), 0.02, np.float32), opacities=np.full(n, 0.9, np.float32),
                       colors=np.full((n, 3), 0.5, np.float32), voxel_ids=vid, keyframes=np.zeros(n, np.int32))
    sem = SemanticArrays(uv, emb.astype(np.float16), np.ones(len(uv), np.float32))
    return MapSnapshot(1, 0.05, g, sem, (), 1), is_pic, is_other


@pytest.mark.parametrize("text", ["picture", "pictures"])
def test_enabled_contrast_returns_the_pictures_not_the_wall_they_hang_on(text: str) -> None:
    from opengs_fusion.query import QueryConfig, QueryEngine
    from opengs_fusion.query.relevance import RelevanceConfig

    snap, is_pic, is_other = wall_with_pictures()
    off = QueryConfig(relevance=RelevanceConfig(floors=()))
    on = QueryConfig(relevance=RelevanceConfig(floors=()), contrast=ContrastConfig(enabled=True))
    before = QueryEngine(WallEncoder(), None, off).query(snap, text, mode="fixed", threshold=0.5).objects
    assert len(before) == 1 and not is_pic[before[0].gaussian_index].all()  # the wall with both pictures
    after = QueryEngine(WallEncoder(), None, on).query(snap, text, mode="fixed", threshold=0.5).objects
    assert len(after) == 2 and all(is_pic[o.gaussian_index].all() for o in after)
    assert sorted(o.box.center[1] for o in after) == pytest.approx([-1.0, 1.0], abs=0.05)


def test_a_query_about_the_wall_keeps_the_wall() -> None:
    from opengs_fusion.query import QueryConfig, QueryEngine
    from opengs_fusion.query.relevance import RelevanceConfig

    snap, is_pic, is_other = wall_with_pictures()
    cfg = QueryConfig(relevance=RelevanceConfig(floors=()), contrast=ContrastConfig(enabled=True))
    objs = QueryEngine(WallEncoder(), None, cfg).query(snap, "wall", mode="fixed", threshold=0.5).objects
    assert len(objs) == 1 and (~is_pic[objs[0].gaussian_index]).sum() == (~is_pic & ~is_other).sum()
