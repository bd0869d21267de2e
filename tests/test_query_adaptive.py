"""Adaptive thresholding end to end on hand-built rooms, with the real rasteriser and real judges."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest
from hand_room import (
    VOXEL,
    FakeTextEncoder,
    class_vec,
    grid_box,
    intrinsics,
    look_at,
    zbuffer,
)
from mllm_server import MLLMServer, Scripted

from opengs_fusion.map.snapshot import GaussianArrays, KeyframeInfo, MapSnapshot, SemanticArrays
from opengs_fusion.map.voxels import voxel_ids
from opengs_fusion.query import AdaptiveConfig, QueryCancelled, QueryConfig, QueryEngine, QueryProgress
from opengs_fusion.query.clustering import dbscan_clusters, dbscan_labels
from opengs_fusion.query.instances import InstanceConfig
from opengs_fusion.query.judges import (
    JudgeContext,
    JudgeDecision,
    JudgeError,
    OfflineJudge,
    OpenAIJudge,
    OpenAIJudgeConfig,
)
from opengs_fusion.query.views import score_keyframes


class NearestJudge:
    """Scripted judge: prefers the candidate whose threshold is nearest to ``target``; records what it saw."""

    def __init__(self, target: float) -> None:
        self.target = target
        self.calls: list[tuple[list[np.ndarray], JudgeContext]] = []

    def pick(self, query: str, images: list[np.ndarray], context: JudgeContext) -> JudgeDecision:
        self.calls.append((images, context))
        return JudgeDecision(int(np.argmin(np.abs(context.thresholds - self.target))))


def _iou_with_instance(rows: np.ndarray, inst: np.ndarray) -> float:
    k = np.bincount(inst[rows]).argmax()
    sel = np.zeros(inst.shape[0], bool)
    sel[rows] = True
    gt = inst == k
    return float((sel & gt).sum() / (sel | gt).sum())


def test_stage1_dbscan_returns_every_bin(query_room) -> None:
    snap, gt = query_room
    _, _, gsim = QueryEngine(FakeTextEncoder()).similarity(snap, "bin")
    sel = np.flatnonzero(gsim >= 0.8)
    clusters = dbscan_clusters(snap.gaussians.means[sel], 2 * VOXEL, 10)
    assert len(clusters) == 2
    assert sorted(int(np.bincount(gt["instance"][sel[c]]).argmax()) for c in clusters) == [1, 2]
    # without a judge every cluster still becomes an object, flagged as a fallback threshold
    res = QueryEngine(FakeTextEncoder(), judge=None).query(snap, "bin")
    assert len(res.objects) == 2 and {o.threshold_source for o in res.objects} == {"adaptive-fallback"}
    assert all(o.threshold == 0.6 for o in res.objects)


def test_keyframe_scoring_prefers_close_unoccluded_views() -> None:
    blob = grid_box(np.zeros(3), (0.3, 0.0, 0.3), 0.02)  # a surface patch facing the cameras (along y)
    w, h = 120, 90
    K = intrinsics(w, h, 80.0)
    near_T = look_at(np.array([0.0, -1.2, 0.0]), np.zeros(3))
    far_T = look_at(np.array([0.0, 2.5, 0.3]), np.zeros(3))
    away_T = look_at(np.array([0.0, 1.0, 0.0]), np.array([0.0, 3.0, 0.0]))
    wall = np.full((h, w), 0.6, np.float32)  # an occluder 0.6 m in front of the near camera
    free, _ = zbuffer(blob, np.ones(len(blob), np.int64), far_T, K, w, h)
    kfs = [
        KeyframeInfo(0, near_T, K, w, h, depth=wall),
        KeyframeInfo(1, far_T, K, w, h, depth=free),
        KeyframeInfo(2, away_T, K, w, h, depth=None),
    ]
    s = score_keyframes(blob, kfs, depth_tolerance=2 * VOXEL)
    assert [v.keyframe_index for v in s] == [1, 0, 2]
    by = {v.keyframe_index: v for v in s}
    assert by[1].coverage > 0.95 and by[0].coverage == 0.0 and by[2].coverage == 0.0
    assert by[1].score == pytest.approx(by[1].coverage / by[1].distance, rel=1e-4)
    # the same near view without the occluder (no depth stored -> no occlusion test) wins: it is closer
    kfs[0] = KeyframeInfo(0, near_T, K, w, h, depth=None)
    s2 = score_keyframes(blob, kfs, depth_tolerance=2 * VOXEL)
    assert s2[0].keyframe_index == 0 and s2[0].coverage > 0.95
    # a partial occluder lowers the coverage in proportion
    half = np.zeros((h, w), np.float32)
    half[:, : w // 2] = 0.6
    kfs[0] = KeyframeInfo(0, near_T, K, w, h, depth=half)
    cov = {v.keyframe_index: v.coverage for v in score_keyframes(blob, kfs, 2 * VOXEL)}
    assert 0.3 < cov[0] < 0.7


@pytest.mark.slow
def test_window_refinement_converges_and_reports_progress(query_room) -> None:
    snap, gt = query_room
    judge = NearestJudge(0.72)
    events: list[QueryProgress] = []
    res = QueryEngine(FakeTextEncoder(), judge).query(snap, "bin", on_progress=events.append)
    assert len(res.objects) == 2
    for o in res.objects:
        assert abs(o.threshold - 0.72) <= 0.05 and o.threshold_source == "adaptive"
        assert _iou_with_instance(o.gaussian_index, gt["instance"]) > 0.95
    # 2 clusters x 3 views x 3 iterations, five candidates each, ascending thresholds, window shrinks around 0.75
    assert res.judge_calls == len(judge.calls) == 18 and res.judge_fallbacks == 0
    first_windows = {tuple(np.round(c.thresholds, 3)) for _, c in judge.calls if c.iteration == 0}
    assert first_windows == {(0.5, 0.625, 0.75, 0.875, 1.0)}
    later = {tuple(np.round(c.thresholds, 3)) for _, c in judge.calls if c.iteration == 2}
    assert later == {(0.55, 0.65, 0.75, 0.85, 0.95)}
    images, ctx = judge.calls[0]
    assert len(images) == 5 and all(im.dtype == np.uint8 and im.ndim == 3 and im.shape[2] == 3 for im in images)
    areas = [int(m.sum()) for m in ctx.masks]
    assert areas[0] > 0 and areas == sorted(areas, reverse=True)  # higher threshold -> fewer Gaussians
    assert ctx.seed_mask is not None and ctx.seed_mask.any() and images[0].max() > 0
    assert len({c.keyframe_index for _, c in judge.calls if c.cluster_index == 0}) == 3
    stages = [e.stage for e in events]
    assert stages[0] == 1 and stages[-1] == 0 and {2, 3, 4} <= set(stages)
    picks = [e for e in events if e.stage == 4 and e.keyframe_index is not None]
    assert len(picks) == 18 and all(e.chosen_threshold == pytest.approx(0.75) for e in picks)
    assert all(e.images is not None and len(e.images) == 5 for e in events if e.stage == 3)


@pytest.mark.slow
def test_offline_judge_beats_fixed_threshold(query_room) -> None:
    snap, gt = query_room
    eng = QueryEngine(FakeTextEncoder(), OfflineJudge())
    res = eng.query(snap, "bin")
    fixed = eng.query(snap, "bin", mode="fixed")
    assert len(res.objects) == 2 == len(fixed.objects)
    assert res.judge_fallbacks == 0 and all(o.threshold_source == "adaptive" for o in res.objects)
    ada = sorted(_iou_with_instance(o.gaussian_index, gt["instance"]) for o in res.objects)
    fix = sorted(_iou_with_instance(o.gaussian_index, gt["instance"]) for o in fixed.objects)
    assert all(a > f for a, f in zip(ada, fix)), (ada, fix)
    assert all(o.threshold > 0.6 for o in res.objects)  # it cuts the floor spill that 0.6 keeps


def _two_blobs_with_bridge() -> MapSnapshot:
    """Two "bin" blobs 0.3 m apart (separate at delta1) joined by a bridge of medium similarity."""
    a = grid_box(np.array([0.0, 0.0, 0.3]), (0.15, 0.15, 0.15), 0.03)
    b = grid_box(np.array([0.35, 0.0, 0.3]), (0.15, 0.15, 0.15), 0.03)
    bridge = grid_box(np.array([0.175, 0.0, 0.3]), (0.2, 0.06, 0.06), 0.03)
    floor = grid_box(np.array([0.0, 0.0, 0.0]), (2.0, 2.0, 0.0), 0.05)
    means = np.concatenate([a, b, bridge, floor]).astype(np.float32)
    weight = np.concatenate([np.ones(len(a) + len(b)), np.full(len(bridge), 0.45), np.zeros(len(floor))])
    n = len(means)
    vid = voxel_ids(means, VOXEL)
    uv, inv = np.unique(vid, return_inverse=True)
    wv = np.zeros(len(uv))
    np.maximum.at(wv, inv, weight)
    emb = (1 - wv)[:, None] * class_vec("floor") + wv[:, None] * class_vec("bin")
    g = GaussianArrays(
        ids=np.arange(n, dtype=np.int64),
        means=means,
        quats=np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
        scales=np.full((n, 3), 0.02, np.float32),
        opacities=np.full(n, 0.9, np.float32),
        colors=np.full((n, 3), 0.5, np.float32),
        voxel_ids=vid,
        keyframes=np.zeros(n, np.int32),
    )
    sem = SemanticArrays(uv, emb.astype(np.float16), np.ones(len(uv), np.float32))
    K = intrinsics(120, 90, 70.0)
    kfs = tuple(
        KeyframeInfo(i, look_at(np.array([2 * np.cos(t), 2 * np.sin(t), 1.2]), np.array([0.17, 0, 0.3])), K, 120, 90)
        for i, t in enumerate(np.linspace(0, 2 * np.pi, 4, endpoint=False) + 0.4)
    )
    return MapSnapshot(1, VOXEL, g, sem, kfs, 40)


class LowestJudge:
    def pick(self, query: str, images: list[np.ndarray], context: JudgeContext) -> JudgeDecision:
        return JudgeDecision(0)


def test_clusters_merging_at_lower_thresholds_give_one_object() -> None:
    snap = _two_blobs_with_bridge()
    _, _, gsim = QueryEngine(FakeTextEncoder()).similarity(snap, "bin")
    sel = np.flatnonzero(gsim >= 0.8)
    assert len(dbscan_clusters(snap.gaussians.means[sel], 2 * VOXEL, 10)) == 2  # two seeds at delta1
    events: list[QueryProgress] = []
    cfg = QueryConfig(adaptive=AdaptiveConfig(iterations=2, num_views=2))
    res = QueryEngine(FakeTextEncoder(), LowestJudge(), cfg).query(snap, "bin", on_progress=events.append)
    assert len(res.objects) == 1
    o = res.objects[0]
    assert o.threshold < 0.5
    n_blob = 2 * 125
    assert np.isin(np.arange(n_blob), o.gaussian_index).all()  # both blobs and the bridge in one object
    assert any("skipped" in e.message for e in events)
    ids = np.concatenate([x.gaussian_ids for x in res.objects])
    assert len(ids) == len(np.unique(ids))


def _blobs(weights: list[float], spacing: float = 0.6) -> MapSnapshot:
    """"bin" blobs in a row, ``spacing`` apart (well beyond DBSCAN eps), with the given bin weights, on a floor."""
    blobs = [grid_box(np.array([i * spacing, 0.0, 0.3]), (0.15, 0.15, 0.15), 0.03) for i in range(len(weights))]
    floor = grid_box(np.array([0.0, 0.0, 0.0]), (3.0, 2.0, 0.0), 0.05)
    means = np.concatenate([*blobs, floor]).astype(np.float32)
    weight = np.concatenate([np.full(len(b), w) for b, w in zip(blobs, weights)] + [np.zeros(len(floor))])
    n = len(means)
    vid = voxel_ids(means, VOXEL)
    uv, inv = np.unique(vid, return_inverse=True)
    wv = np.zeros(len(uv))
    np.maximum.at(wv, inv, weight)
    emb = (1 - wv)[:, None] * class_vec("floor") + wv[:, None] * class_vec("bin")
    g = GaussianArrays(
        ids=np.arange(n, dtype=np.int64),
        means=means,
        quats=np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
        scales=np.full((n, 3), 0.02, np.float32),
        opacities=np.full(n, 0.9, np.float32),
        colors=np.full((n, 3), 0.5, np.float32),
        voxel_ids=vid,
        keyframes=np.zeros(n, np.int32),
    )
    sem = SemanticArrays(uv, emb.astype(np.float16), np.ones(len(uv), np.float32))
    K = intrinsics(120, 90, 70.0)
    c = np.array([spacing * (len(weights) - 1) / 2, 0.0, 0.3])
    kfs = tuple(
        KeyframeInfo(i, look_at(c + np.array([2.5 * np.cos(t), 2.5 * np.sin(t), 1.2]), c), K, 120, 90)
        for i, t in enumerate(np.linspace(0, 2 * np.pi, 4, endpoint=False) + 0.4)
    )
    return MapSnapshot(1, VOXEL, g, sem, kfs, 40)


class AgreementJudge:
    """Picks the middle candidate and reports a fixed agreement (None: an MLLM-like judge that cannot tell)."""

    def __init__(self, agreement: float | None) -> None:
        self.agreement = agreement

    def pick(self, query: str, images: list[np.ndarray], context: JudgeContext) -> JudgeDecision:
        return JudgeDecision(len(images) // 2, agreement=self.agreement)


@pytest.mark.slow
def test_low_seeds_found_only_when_the_judge_vouches_and_rejection() -> None:
    snap = _blobs([1.0, 0.5])  # the second "bin" is atypical: below delta1 everywhere, above seed_floor 0.6
    _, _, gsim = QueryEngine(FakeTextEncoder()).similarity(snap, "bin")
    n_blob = 125
    assert gsim[n_blob : 2 * n_blob].max() < 0.8 and gsim[n_blob : 2 * n_blob].min() >= 0.6
    no_exemplars = InstanceConfig(exemplar_threshold=None)  # the instance stage's step 3 would add it too
    cfg = QueryConfig(adaptive=AdaptiveConfig(iterations=1, num_views=2, seed_floor=0.6), instances=no_exemplars)
    events: list[QueryProgress] = []
    res = QueryEngine(FakeTextEncoder(), AgreementJudge(0.9), cfg).query(snap, "bin", on_progress=events.append)
    found = sorted(int(np.bincount(o.gaussian_index // n_blob).argmax()) for o in res.objects)
    assert found == [0, 1]  # both bins, the atypical one through a low seed
    assert any("below it" in e.message for e in events if e.stage == 1)
    # low seeds are off by default (the paper's Stage 1 only): one bin
    plain = QueryConfig(adaptive=AdaptiveConfig(iterations=1, num_views=2), instances=no_exemplars)
    res = QueryEngine(FakeTextEncoder(), AgreementJudge(0.9), plain).query(snap, "bin")
    assert len(res.objects) == 1 and np.all(res.objects[0].gaussian_index < n_blob)
    # ... but the default instance stage adds the atypical bin as an instance shaped like the returned one
    res = QueryEngine(FakeTextEncoder(), AgreementJudge(0.9), dataclasses.replace(plain, instances=InstanceConfig())
                      ).query(snap, "bin")
    assert [o.threshold_source for o in res.objects] == ["adaptive", "exemplar"]
    assert np.all(res.objects[1].gaussian_index // n_blob == 1)
    assert res.objects[1].confidence < res.objects[0].confidence
    # a judge that cannot tell (MLLM) never sees low seeds: the paper's behaviour, one bin
    res = QueryEngine(FakeTextEncoder(), AgreementJudge(None), cfg).query(snap, "bin")
    assert len(res.objects) == 1 and np.all(res.objects[0].gaussian_index < n_blob)
    # agreement below min_agreement rejects Stage-1 clusters too; min_agreement=0 keeps them
    assert QueryEngine(FakeTextEncoder(), AgreementJudge(0.05), cfg).query(snap, "bin").objects == []
    keep = QueryConfig(adaptive=AdaptiveConfig(iterations=1, num_views=2, min_agreement=0.0, seed_floor=None),
                       instances=no_exemplars)
    assert len(QueryEngine(FakeTextEncoder(), AgreementJudge(0.05), keep).query(snap, "bin").objects) == 1


def test_growth_is_bounded_by_max_growth() -> None:
    from opengs_fusion.query.adaptive import grow_object

    line = np.stack([np.arange(0, 3.0, 0.02), np.zeros(150), np.zeros(150)], axis=1)  # a 3 m strip of Gaussians
    above = np.ones(150, bool)
    seed = np.arange(5)
    full = grow_object(line, above, seed, 0.1, 0.05, 3)
    assert full.size == 150  # unbounded: the component is followed to its end
    bounded = grow_object(line, above, seed, 0.1, 0.05, 3, max_growth=4.0)
    assert 5 <= bounded.size < 40 and np.all(line[bounded, 0] <= 0.08 + 0.1 + 1e-9)


def test_cancel_between_steps(query_room) -> None:
    snap, _ = query_room
    stop = threading.Event()

    def on_progress(ev: QueryProgress) -> None:
        if ev.stage == 3:
            stop.set()

    judge = NearestJudge(0.7)
    with pytest.raises(QueryCancelled):
        QueryEngine(FakeTextEncoder(), judge).query(snap, "bin", on_progress=on_progress, cancel=stop)
    assert judge.calls == []  # cancelled right after the first renders, before judging
    with pytest.raises(QueryCancelled):
        QueryEngine(FakeTextEncoder(), judge).query(snap, "bin", mode="fixed", cancel=lambda: True)


@pytest.mark.slow
def test_mllm_judge_through_the_engine(query_room, monkeypatch: pytest.MonkeyPatch) -> None:
    snap, _ = query_room
    monkeypatch.setenv("OGSF_TEST_KEY", "sk-engine-test")
    cfg = QueryConfig(adaptive=AdaptiveConfig(iterations=2, num_views=2))
    with MLLMServer([Scripted(200, "3")]) as srv:
        judge = OpenAIJudge(OpenAIJudgeConfig(base_url=srv.base_url, model="m", api_key_env="OGSF_TEST_KEY"))
        res = QueryEngine(FakeTextEncoder(), judge, cfg).query(snap, "trash bin")
    assert len(res.objects) == 2 and all(o.threshold == pytest.approx(0.75) for o in res.objects)
    assert res.judge_calls == len(srv.requests) == 2 * 2 * 2
    parts = srv.requests[0].json["messages"][0]["content"]
    assert sum(p["type"] == "image_url" for p in parts) == 5 and "'trash bin'" in parts[0]["text"]
    # an endpoint that is down: the query fails with the judge's one-line error, or degrades when configured to
    dead = OpenAIJudge(OpenAIJudgeConfig(base_url="http://127.0.0.1:9/v1", max_retries=0, timeout=1.0))
    with pytest.raises(JudgeError):
        QueryEngine(FakeTextEncoder(), dead, cfg).query(snap, "bin")
    soft = QueryConfig(adaptive=AdaptiveConfig(iterations=2, num_views=2, on_judge_error="fallback"))
    res2 = QueryEngine(FakeTextEncoder(), dead, soft).query(snap, "bin")
    assert len(res2.objects) == 2 and {o.threshold_source for o in res2.objects} == {"adaptive-fallback"}


class AbstainingJudge:
    """Finds every candidate equally good: the lowest index, flagged as an abstention."""

    def pick(self, query: str, images: list[np.ndarray], context: JudgeContext) -> JudgeDecision:
        return JudgeDecision(0, abstain=True, agreement=1.0)


@pytest.mark.slow
def test_abstentions_do_not_drag_the_threshold_to_the_window_floor(query_room) -> None:
    snap, _ = query_room
    cfg = QueryConfig(adaptive=AdaptiveConfig(iterations=3, seed_floor=None))
    res = QueryEngine(FakeTextEncoder(), AbstainingJudge(), cfg).query(snap, "bin")
    # first iteration: the abstaining picks are all there is (0.5); then nothing more is learnt -> it stays 0.5
    assert res.objects and all(o.threshold == pytest.approx(0.5) for o in res.objects)
    old = QueryConfig(adaptive=AdaptiveConfig(iterations=3, seed_floor=None, ignore_abstentions=False))
    drift = QueryEngine(FakeTextEncoder(), AbstainingJudge(), old).query(snap, "bin")
    assert all(o.threshold == pytest.approx(0.3) for o in drift.objects)  # the floor of the refined windows


def test_dbscan_labels_are_scikit_learns() -> None:
    """The k-d tree DBSCAN gives scikit-learn's labels exactly: cluster numbers, noise, and which cluster a border
    point between two clusters joins."""
    from sklearn.cluster import DBSCAN

    rng = np.random.default_rng(0)
    for _ in range(25):
        n = int(rng.integers(1, 2500))
        centres = rng.random((int(rng.integers(1, 8)), 3)) * 2
        pts = centres[rng.integers(len(centres), size=n)] + rng.normal(scale=rng.uniform(0.02, 0.2), size=(n, 3))
        eps, min_samples = float(rng.uniform(0.02, 0.2)), int(rng.integers(1, 15))
        ref = DBSCAN(eps=eps, min_samples=min_samples, algorithm="kd_tree").fit(pts).labels_
        assert np.array_equal(dbscan_labels(pts, eps, min_samples), ref)
    assert dbscan_labels(np.zeros((0, 3)), 0.1, 3).shape == (0,)
    line = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [5.0, 0, 0]])  # one core, two borders, one noise
    assert dbscan_labels(line, 0.15, 3).tolist() == [0, 0, 0, -1]
