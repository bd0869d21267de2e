"""MLLM-assisted adaptive thresholding, all four stages (paper Sec. III-D, Fig. 3).

Stage 1: Gaussians with normalised similarity >= delta1 -> DBSCAN on their centres -> clusters B_l (every
instance). Stage 2: per cluster, keyframes scored E = Cov / (d + eps); keep u. Stage 3: threshold window TW,
``samples`` uniform thresholds; each candidate = the cluster-neighbourhood Gaussians at or above the threshold,
rendered alone (plain background) from each chosen keyframe, cropped to one window per view (the largest
candidate's 2D bounding box plus a margin, so that the n images of a view are directly comparable).
Stage 4: a judge picks one candidate per view; the picks are aggregated (median) into delta;
TW = [delta - xi, delta + xi] clipped to [0, 1]; back to Stage 3 for ``iterations`` rounds.
Each cluster ends with its own threshold; its object is the above-threshold Gaussians of the DBSCAN component(s)
that contain seed Gaussians (searched in the neighbourhood, grown while the component reaches its border).
Clusters that merge at lower thresholds do not produce duplicate objects: a cluster whose seed is already mostly
claimed by an earlier (larger) cluster's object is skipped, and objects are kept disjoint.

Code next to Fig. 3: :func:`run_adaptive` is the driver; ``_stage1_seed_clusters``, ``_stage2_select_views``,
``_stage3_render_candidates`` and ``_stage4_judge_view`` are the stages; ``_refine_threshold`` iterates Stages 3-4
(``_judge_round`` per iteration: every chosen view, then the median and ``_shrink_window``); ``_adapt_cluster``
takes one cluster from Stage 2 to its object (:func:`grow_object`).

Extensions beyond the paper (each a documented config field, "assumption"):

- *Low seeds* (off by default): Stage 1 at delta1 misses instances that the language model finds atypical (their
  similarity stays below delta1 everywhere). DBSCAN components of the Gaussians >= ``seed_floor`` that contain no
  Stage-1 seed Gaussian become extra clusters (largest first, at most ``max_extra_clusters``); they go through
  Stages 2-4 like the others but are kept only when the judge vouches for them (``JudgeDecision.agreement`` >=
  ``min_agreement``); a judge that cannot tell (an MLLM: agreement None) never sees them.
- *Rejection*: a Stage-1 cluster whose median agreement in the last iteration is below ``min_agreement`` (the
  judge found no evidence that it is the queried object, e.g. the sofa for "chair" when the 2D regions say so) is
  dropped.
- *Bounded growth*: the final object may grow beyond the neighbourhood the judge saw (merging seeds), but at most to
  ``max_growth`` times the neighbourhood's object; a small cluster that picked a low threshold cannot swallow the
  room.
- *Window floor* and *abstentions*: refined windows never reach below ``min_threshold``; views whose judge abstains
  (all candidates tied) do not vote (``ignore_abstentions``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from opengs_fusion.map.snapshot import MapSnapshot
from opengs_fusion.query.clustering import dbscan_clusters, keep_seed_components
from opengs_fusion.query.judges.base import Judge, JudgeContext, JudgeDecision, JudgeError
from opengs_fusion.query.rendering import crop_window, paste_mask, render_candidate
from opengs_fusion.query.views import ViewScore, score_keyframes, select_views


class QueryCancelled(RuntimeError):
    """The caller's cancel flag was set; the query stopped between two steps."""


@dataclasses.dataclass(frozen=True)
class AdaptiveConfig:
    """Adaptive-threshold settings.

    Attributes:
        delta1: Stage-1 threshold on the normalised similarity (paper: 0.8).
        dbscan_eps_voxels: DBSCAN radius in voxel edges (assumption: 2 -> 0.1 m at 5 cm voxels).
        dbscan_min_samples: DBSCAN core size (assumption: 10).
        num_views: u, keyframes per cluster (paper: 3).
        depth_tolerance_voxels: occlusion test tolerance in voxel edges against the stored measured depth
            (assumption: 2).
        score_eps: eps of E = Cov / (d + eps), metres (assumption: 1e-6).
        min_coverage: a keyframe must see at least this fraction of the cluster to be used (assumption: 0.05).
        window: initial threshold window TW (paper: [0.5, 1.0]).
        samples: thresholds sampled uniformly in the window, end points included (paper: 5).
        xi: half-width of the refined window (paper: 0.2).
        xi_decay: factor applied to xi after each iteration (assumption: 1.0, the paper's constant window).
        iterations: refinement rounds (paper: 2-3; default 3).
        neighbourhood_margin: candidate Gaussians lie within this margin (metres) of the seed cluster's
            axis-aligned bounding box (assumption: 0.3).
        render_max_side: keyframes are rendered at a scale with max(width, height) <= this (assumption: 640).
        crop_margin: crop = candidates' 2D bounding box grown by this fraction per side (assumption: 0.15).
        background: render background RGB in [0, 1] (assumption: black).
        fallback_threshold: used when a cluster has no usable keyframe or no judge is configured (assumption:
            0.6, the paper's fixed-threshold baseline).
        dedupe_overlap: a cluster whose seed Gaussians are at least this fraction inside earlier objects is
            skipped as a duplicate (assumption: 0.5).
        on_judge_error: "raise" (propagate :class:`JudgeError`) or "fallback" (stop calling the judge for this
            query and use ``fallback_threshold``) (assumption: "raise").
        seed_floor: level of the extra "low seed" clusters (components of the Gaussians >= seed_floor without a
            Stage-1 seed Gaussian; not in the paper); None disables them. Assumption: None; 0.6 lowered the
            segmentation benchmark's mIoU, the judge vouching for wrong low clusters (docs/decisions.md "Query").
        max_extra_clusters: assumption: 8. At most this many low-seed clusters per query (largest first).
        extra_min_gaussians: assumption: 30. Low-seed components smaller than this are ignored.
        min_agreement: assumption: 0.2. Clusters whose judge agreement (median over the views of the last
            iteration) is below this are rejected; only judges that report an agreement can reject. 0 disables
            rejection of Stage-1 clusters (low seeds still need a reported agreement > 0).
        min_threshold: assumption: 0.3 (the paper clips the refined window to [0, 1] only). Refined windows never
            reach below this, so a judge that keeps preferring the most inclusive candidate cannot drift to
            selecting the whole room.
        max_growth: assumption: 4.0. The final object may grow beyond the judged neighbourhood to at most this
            many times the neighbourhood's object; beyond that it stays the neighbourhood's object.
        ignore_abstentions: assumption: True. A judge decision with ``abstain`` set (all candidates tied in that
            view) is not a vote: the iteration's threshold is the median of the other views' picks, and an
            iteration in which every view abstains ends the refinement with the previous iteration's threshold
            (in the first iteration the abstaining picks are used). Without this, ties going to the lowest
            threshold let clusters whose views are saturated (a wall filling the image) drift to the window floor
            and swallow the floor.
    """

    delta1: float = 0.8
    dbscan_eps_voxels: float = 2.0
    dbscan_min_samples: int = 10
    num_views: int = 3
    depth_tolerance_voxels: float = 2.0
    score_eps: float = 1e-6
    min_coverage: float = 0.05
    window: tuple[float, float] = (0.5, 1.0)
    samples: int = 5
    xi: float = 0.2
    xi_decay: float = 1.0
    iterations: int = 3
    neighbourhood_margin: float = 0.3
    render_max_side: int = 640
    crop_margin: float = 0.15
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fallback_threshold: float = 0.6
    dedupe_overlap: float = 0.5
    on_judge_error: str = "raise"
    seed_floor: float | None = None
    max_extra_clusters: int = 8
    extra_min_gaussians: int = 30
    min_agreement: float = 0.2
    min_threshold: float = 0.3
    max_growth: float = 4.0
    ignore_abstentions: bool = True

    def validate(self) -> None:
        lo, hi = self.window
        if not (0.0 <= lo <= hi <= 1.0):
            raise ValueError(f"AdaptiveConfig.window must satisfy 0 <= lo <= hi <= 1, got {self.window}")
        if self.samples < 2 or self.iterations < 1 or self.num_views < 1:
            raise ValueError("AdaptiveConfig needs samples >= 2, iterations >= 1 and num_views >= 1")
        if self.on_judge_error not in ("raise", "fallback"):
            raise ValueError(
                f"AdaptiveConfig.on_judge_error must be 'raise' or 'fallback', got {self.on_judge_error!r}"
            )


#: ``QueryProgress.stage`` of the final event (the paper's stages are 1-4).
DONE = 0

#: What each ``QueryProgress.stage`` is called (Fig. 3 of the paper), for displays.
STAGE_NAMES = {1: "seed clustering", 2: "view selection", 3: "candidate rendering", 4: "judging", DONE: "done"}


@dataclasses.dataclass(frozen=True)
class QueryProgress:
    """One progress event (the viewer shows them live).

    Attributes:
        stage: 1-4 (paper stages, see ``STAGE_NAMES``); ``DONE`` (0) for the final event.
        message: one line for humans.
        clusters: number of clusters (Stage-1 plus low-seed clusters; known from the end of Stage 1).
        cluster: index of the cluster the event is about, or None (Stage 1, done).
        iteration: refinement iteration (0-based), or None outside the refinement loop.
        thresholds: candidate thresholds of this round, ascending (Stage 3/4 per view) or None.
        images: candidate renders, uint8 [h, w, 3] each, same order as ``thresholds`` (Stage 3/4) or None.
        keyframe_index: the view being judged (index into ``MapSnapshot.keyframes``), or None.
        chosen_threshold: the judge's pick (Stage 4, per view) or the aggregated threshold (end of an iteration).
    """

    stage: int
    message: str
    clusters: int
    cluster: int | None = None
    iteration: int | None = None
    thresholds: list[float] | None = None
    images: list[np.ndarray] | None = None
    keyframe_index: int | None = None
    chosen_threshold: float | None = None

    @property
    def stage_name(self) -> str:
        """``STAGE_NAMES[stage]``."""
        return STAGE_NAMES[self.stage]


def is_cancelled(cancel: threading.Event | Callable[[], bool] | None) -> bool:
    if cancel is None:
        return False
    if isinstance(cancel, threading.Event):
        return cancel.is_set()
    return bool(cancel())


@dataclasses.dataclass
class ClusterResult:
    """Outcome of one Stage-1 cluster.

    Attributes:
        cluster_index: Stage-1 index.
        seed: int64 row indices of the seed Gaussians (>= delta1).
        indices: int64 row indices of the final object's Gaussians (empty when skipped as a duplicate).
        threshold: final threshold.
        source: "adaptive" or "adaptive-fallback".
        history: aggregated threshold after each iteration.
        skipped: True when the cluster duplicated an earlier object or was rejected (``indices`` empty).
        extra: True for a low-seed cluster (below delta1, see ``AdaptiveConfig.seed_floor``).
        agreement: median judge agreement of the last iteration, or None when the judge reported none.
        rejected: True when the judge's agreement was below ``AdaptiveConfig.min_agreement``.
    """

    cluster_index: int
    seed: np.ndarray
    indices: np.ndarray
    threshold: float
    source: str
    history: list[float]
    skipped: bool = False
    extra: bool = False
    agreement: float | None = None
    rejected: bool = False


@dataclasses.dataclass
class AdaptiveOutcome:
    clusters: list[ClusterResult]
    judge_calls: int
    judge_fallbacks: int
    timings: dict[str, float]


def grow_object(
    means: np.ndarray,
    above: np.ndarray,
    seed: np.ndarray,
    margin: float,
    eps: float,
    min_samples: int,
    max_growth: float | None = None,
) -> np.ndarray:
    """The final object of a cluster: DBSCAN components of the above-threshold Gaussians that contain seed points.

    Starts in the seed's bounding box grown by ``margin``; while a kept component reaches the region's border
    (within ``eps``), the margin doubles (so two seeds that merge at a lower threshold yield one complete object,
    not one cut at the neighbourhood border), until the region holds the whole map.

    Args:
        means: float64 [N, 3] Gaussian centres.
        above: bool [N] similarity >= the cluster's threshold.
        seed: int64 row indices of the seed cluster.
        margin, eps: metres; min_samples: DBSCAN core size.
        max_growth: when the grown object exceeds this many times the object found within the first margin, the
            first-margin object is returned instead (None: unbounded).
    Returns:
        int64 sorted row indices (may be empty).
    """
    lo_b, hi_b = means[seed].min(axis=0), means[seed].max(axis=0)
    map_lo, map_hi = means.min(axis=0), means.max(axis=0)
    m = max(margin, eps)
    first: np.ndarray | None = None
    while True:
        lo, hi = lo_b - m, hi_b + m
        cand = np.flatnonzero(above & np.all((means >= lo) & (means <= hi), axis=1))
        if cand.size == 0:
            return cand
        final = cand[keep_seed_components(means[cand], np.isin(cand, seed), eps, min_samples)]
        if first is None:
            first = final
        elif max_growth is not None and final.size > max_growth * max(first.size, 1):
            return first
        whole_map = bool(np.all(lo <= map_lo) and np.all(hi >= map_hi))
        if final.size == 0 or whole_map:
            return final
        fmin, fmax = means[final].min(axis=0), means[final].max(axis=0)
        if not (np.any(fmin <= lo + eps) or np.any(fmax >= hi - eps)):
            return final
        m *= 2.0


def low_seeds(
    means: np.ndarray, gaussian_sim: np.ndarray, sel1: np.ndarray, config: AdaptiveConfig, eps: float
) -> list[np.ndarray]:
    """Extra clusters below delta1: DBSCAN components of the Gaussians >= ``config.seed_floor`` that contain no
    Gaussian >= delta1, with at least ``extra_min_gaussians`` members; largest first, at most ``max_extra_clusters``.

    Args:
        means: float64 [N, 3] Gaussian centres, metres.
        gaussian_sim: float32 [N] normalised similarity.
        sel1: int64 rows >= delta1 (the Stage-1 selection).
        config: settings; eps: DBSCAN radius, metres.
    Returns:
        int64 row-index arrays.
    """
    assert config.seed_floor is not None
    low = np.flatnonzero(gaussian_sim >= config.seed_floor)
    if low.size == 0:
        return []
    above1 = np.zeros(gaussian_sim.shape[0], dtype=bool)
    above1[sel1] = True
    out = []
    for c in dbscan_clusters(means[low], eps, config.dbscan_min_samples):
        rows = low[c]
        if rows.size >= config.extra_min_gaussians and not above1[rows].any():
            out.append(rows)
        if len(out) >= config.max_extra_clusters:
            break
    return out


def query_reference(snapshot: MapSnapshot, query_embedding: np.ndarray) -> float | None:
    """Best cosine between the query and any region embedding stored in the snapshot's keyframes, or None."""
    q = np.asarray(query_embedding, dtype=np.float32).reshape(-1)
    q = q / max(float(np.linalg.norm(q)), 1e-12)
    best: float | None = None
    for kf in snapshot.keyframes:
        e = kf.region_embeddings
        if e is None or len(e) == 0 or np.asarray(e).shape[1] != q.shape[0]:
            continue
        e = np.asarray(e, dtype=np.float32)
        c = float(((e / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-12)) @ q).max())
        best = c if best is None else max(best, c)
    return best


@dataclasses.dataclass
class _AdaptiveRun:
    """What the stages of one query share: its inputs, the progress/cancel hooks and the running tallies.

    Attributes:
        snapshot: the map; means: float64 [N, 3] Gaussian centres, world metres.
        sim: float32 [N] normalised similarity per Gaussian.
        query: the text; embedding: float32 [D] normalised query embedding.
        reference: :func:`query_reference` of the query in this map, or None.
        judge: the judge, or None; config: settings; eps: DBSCAN radius, metres.
        on_progress, cancel: as in :func:`run_adaptive`.
        clusters: number of clusters (set at the end of Stage 1; reported with every event).
        timings: milliseconds per stage ("stage1_ms", "stage2_ms", "render_ms", "judge_ms").
        judge_calls, judge_fallbacks: decisions so far and how many of them were fallbacks.
        judge_broken: the judge raised :class:`JudgeError` under ``on_judge_error="fallback"``; it is not called
            again in this query.
    """

    snapshot: MapSnapshot
    means: np.ndarray
    sim: np.ndarray
    query: str
    embedding: np.ndarray
    reference: float | None
    judge: Judge | None
    config: AdaptiveConfig
    eps: float
    on_progress: Callable[[QueryProgress], None] | None
    cancel: threading.Event | Callable[[], bool] | None
    clusters: int = 0
    timings: dict[str, float] = dataclasses.field(
        default_factory=lambda: {"stage1_ms": 0.0, "stage2_ms": 0.0, "render_ms": 0.0, "judge_ms": 0.0}
    )
    judge_calls: int = 0
    judge_fallbacks: int = 0
    judge_broken: bool = False

    def emit(self, stage: int, message: str, cluster: int | None = None, **fields: Any) -> None:
        """Send a :class:`QueryProgress` (``fields``: its optional attributes) to ``on_progress``."""
        if self.on_progress is not None:
            self.on_progress(QueryProgress(stage, message, self.clusters, cluster, **fields))

    def check(self) -> None:
        """Raise :class:`QueryCancelled` when the cancel flag is set."""
        if is_cancelled(self.cancel):
            raise QueryCancelled("query cancelled")

    @contextlib.contextmanager
    def timed(self, key: str) -> Iterator[None]:
        """Add the wall time of the block to ``timings[key]`` (milliseconds), also when it raises."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.timings[key] += (time.perf_counter() - t0) * 1e3


@dataclasses.dataclass(frozen=True)
class _Cluster:
    """One cluster B_l on its way through Stages 2-4.

    Attributes:
        index: l (Stage-1 clusters first, then low-seed clusters).
        seed: int64 row indices of its seed Gaussians.
        extra: True for a low-seed cluster (below delta1).
        neighbourhood: int64 rows of all Gaussians within ``neighbourhood_margin`` (metres) of the seed's
            axis-aligned bounding box; the candidates are drawn from these.
        centroid: float64 [3] seed centroid, world metres.
    """

    index: int
    seed: np.ndarray
    extra: bool
    neighbourhood: np.ndarray
    centroid: np.ndarray


@dataclasses.dataclass(frozen=True)
class _Candidates:
    """The n candidates of one round: ``thresholds`` float64 [n] ascending; ``rows[i]`` int64 neighbourhood rows
    with similarity >= thresholds[i]; ``superset`` the largest candidate (the seed when that is empty), around
    which the crop window is fitted."""

    thresholds: np.ndarray
    rows: list[np.ndarray]
    superset: np.ndarray


@dataclasses.dataclass
class _Votes:
    """The judge decisions of one refinement round over the chosen views.

    Attributes:
        picks, agreements: thresholds picked by the views that voted, and the agreements they reported.
        abstained, abstained_agreements: the same for views whose judge abstained (all candidates tied).
        decisions, fallbacks: decisions taken in this round and how many of them were fallbacks.
    """

    picks: list[float] = dataclasses.field(default_factory=list)
    agreements: list[float] = dataclasses.field(default_factory=list)
    abstained: list[float] = dataclasses.field(default_factory=list)
    abstained_agreements: list[float] = dataclasses.field(default_factory=list)
    decisions: int = 0
    fallbacks: int = 0

    def add(self, threshold: float, decision: JudgeDecision, ignore_abstentions: bool) -> None:
        self.decisions += 1
        self.fallbacks += int(decision.fallback)
        abstains = decision.abstain and ignore_abstentions
        (self.abstained if abstains else self.picks).append(threshold)
        if decision.agreement is not None:
            (self.abstained_agreements if abstains else self.agreements).append(float(decision.agreement))

    def counted(self, first_round: bool) -> tuple[list[float], list[float]]:
        """(picks, agreements) that count; in the first round, when every view abstained, the abstentions."""
        if not self.picks and self.abstained and first_round:
            return self.abstained, self.abstained_agreements
        return self.picks, self.agreements


@dataclasses.dataclass
class _Refinement:
    """Outcome of the Stage 3-4 loop of one cluster.

    Attributes:
        history: aggregated threshold delta after each completed iteration.
        agreements: the agreements that counted in the last completed iteration.
        decisions, fallbacks: judge decisions over all iterations and how many were fallbacks.
    """

    history: list[float] = dataclasses.field(default_factory=list)
    agreements: list[float] = dataclasses.field(default_factory=list)
    decisions: int = 0
    fallbacks: int = 0


def _stage1_seed_clusters(run: _AdaptiveRun) -> tuple[list[np.ndarray], int]:
    """Stage 1: Gaussians with similarity >= delta1, DBSCAN on their centres -> clusters B_l (every instance).

    Low-seed clusters (``config.seed_floor``, only with a judge) are appended after the Stage-1 clusters. Sets
    ``run.clusters``.
    Returns:
        (int64 seed row arrays, largest first within each kind; number of Stage-1 clusters among them).
    """
    cfg = run.config
    with run.timed("stage1_ms"):
        sel1 = np.flatnonzero(run.sim >= cfg.delta1)
        seeds = [sel1[c] for c in dbscan_clusters(run.means[sel1], run.eps, cfg.dbscan_min_samples)]
        n_main = len(seeds)
        if cfg.seed_floor is not None and cfg.seed_floor < cfg.delta1 and run.judge is not None:
            seeds += low_seeds(run.means, run.sim, sel1, cfg, run.eps)
    run.clusters = len(seeds)
    low = f" (+{len(seeds) - n_main} below it, >= {cfg.seed_floor:g})" if len(seeds) > n_main else ""
    run.emit(1, f"stage 1: {sel1.size} Gaussians >= {cfg.delta1:g} -> {n_main} clusters" + low)
    return seeds, n_main


def _stage2_select_views(run: _AdaptiveRun, cluster: _Cluster) -> list[ViewScore]:
    """Stage 2: score every keyframe E = Cov / (d + eps) for the cluster's seed and keep the u best."""
    cfg, seed = run.config, cluster.seed
    with run.timed("stage2_ms"):
        tol = cfg.depth_tolerance_voxels * float(run.snapshot.voxel_size)
        scores = score_keyframes(run.means[seed], run.snapshot.keyframes, tol, cfg.score_eps)
        views = select_views(scores, cfg.num_views, cfg.min_coverage)
    shown = ", ".join(f"kf{v.keyframe_index} (E={v.score:.3g}, cov={v.coverage:.2f})" for v in views) or "none"
    run.emit(2, f"cluster {cluster.index}: {seed.size} seed Gaussians, views {shown}", cluster.index)
    return views


def _candidates(run: _AdaptiveRun, cluster: _Cluster, window: tuple[float, float]) -> _Candidates:
    """``samples`` thresholds uniform in the window (end points included) and the Gaussians at or above each."""
    thresholds = np.linspace(window[0], window[1], run.config.samples)
    nb = cluster.neighbourhood
    nb_sim = run.sim[nb]
    rows = [nb[nb_sim >= t] for t in thresholds]
    return _Candidates(thresholds, rows, rows[0] if rows[0].size else cluster.seed)


def _stage3_render_candidates(
    run: _AdaptiveRun, cluster: _Cluster, view: ViewScore, cands: _Candidates, iteration: int
) -> tuple[list[np.ndarray], JudgeContext] | None:
    """Stage 3: render each candidate alone (plain background) from one chosen keyframe, all in one crop window.

    Returns:
        (n uint8 [h, w, 3] images, the judge's context), or None when the candidates are not in the view.
    """
    cfg, g = run.config, run.snapshot.gaussians
    kf = run.snapshot.keyframes[view.keyframe_index]
    win = crop_window(run.means[cands.superset], kf, cfg.render_max_side, cfg.crop_margin)
    if win is None:
        return None
    with run.timed("render_ms"):
        rendered = [render_candidate(g.select(c), kf, win, cfg.background) for c in cands.rows]
        _, seed_alpha = render_candidate(g.select(cluster.seed), kf, win, cfg.background)
    images = [im for im, _ in rendered]
    ctx = JudgeContext(
        thresholds=cands.thresholds.copy(), keyframe=kf, keyframe_index=view.keyframe_index,
        masks=[paste_mask(a > 0.5, win) for _, a in rendered], seed_mask=paste_mask(seed_alpha > 0.5, win),
        crop=(win.x0, win.y0, win.x1, win.y1), scale=win.scale,
        query_embedding=np.asarray(run.embedding, dtype=np.float32), cluster_index=cluster.index,
        cluster_centroid=cluster.centroid.copy(), iteration=iteration, query_reference=run.reference,
        voxel_size=float(run.snapshot.voxel_size),
    )
    run.emit(
        3, f"cluster {cluster.index}, iteration {iteration + 1}: {len(images)} candidates from kf{view.keyframe_index}",
        cluster.index, iteration=iteration, thresholds=[float(x) for x in cands.thresholds], images=images,
        keyframe_index=view.keyframe_index,
    )
    return images, ctx


def _stage4_judge_view(
    run: _AdaptiveRun, cluster: _Cluster, cands: _Candidates, images: list[np.ndarray], ctx: JudgeContext
) -> JudgeDecision | None:
    """Stage 4 in one view: the judge picks one candidate. None when the judge failed (``on_judge_error="fallback"``).

    Raises:
        JudgeError: the judge failed and ``on_judge_error == "raise"``.
        ValueError: the judge returned an index outside the candidates.
    """
    assert run.judge is not None
    run.check()
    try:
        with run.timed("judge_ms"):
            dec = run.judge.pick(run.query, images, ctx)
    except JudgeError:
        if run.config.on_judge_error == "raise":
            raise
        run.judge_broken = True
        return None
    run.judge_calls += 1
    if not 0 <= dec.index < len(images):
        raise ValueError(f"judge returned index {dec.index} for {len(images)} candidates")
    run.judge_fallbacks += int(dec.fallback)
    picked = float(cands.thresholds[dec.index])
    run.emit(
        4, f"cluster {cluster.index}, iteration {ctx.iteration + 1}: kf{ctx.keyframe_index} picked {picked:.3f}"
        + (" (fallback)" if dec.fallback else ""),
        cluster.index, iteration=ctx.iteration, thresholds=[float(x) for x in cands.thresholds], images=images,
        keyframe_index=ctx.keyframe_index, chosen_threshold=picked,
    )
    return dec


def _judge_round(run: _AdaptiveRun, cluster: _Cluster, views: list[ViewScore], window: tuple[float, float],
                 iteration: int) -> _Votes:
    """One refinement round: Stage 3 then Stage 4 in each chosen view (stops early when the judge fails)."""
    cands = _candidates(run, cluster, window)
    votes = _Votes()
    for view in views:
        run.check()
        shown = _stage3_render_candidates(run, cluster, view, cands, iteration)
        if shown is None:
            continue
        dec = _stage4_judge_view(run, cluster, cands, *shown)
        if dec is None:
            break
        votes.add(float(cands.thresholds[dec.index]), dec, run.config.ignore_abstentions)
    return votes


def _shrink_window(config: AdaptiveConfig, window: tuple[float, float], delta: float, iteration: int
                   ) -> tuple[float, float]:
    """TW = [delta - xi, delta + xi], the low end clipped to min(min_threshold, current low end), the high end
    to 1; xi = config.xi * xi_decay**iteration."""
    xi = config.xi * config.xi_decay**iteration
    return max(min(config.min_threshold, window[0]), delta - xi), min(1.0, delta + xi)


def _refine_threshold(run: _AdaptiveRun, cluster: _Cluster, views: list[ViewScore]) -> _Refinement:
    """Stages 3-4 iterated: render, judge, aggregate the picks (median) into delta, shrink the window, repeat.

    Stops early when the judge fails or when no view voted (the previous iteration's threshold then stands).
    """
    window = run.config.window
    out = _Refinement()
    for it in range(run.config.iterations):
        votes = _judge_round(run, cluster, views, window, it)
        out.decisions += votes.decisions
        out.fallbacks += votes.fallbacks
        if run.judge_broken:
            break
        picks, agreements = votes.counted(first_round=not out.history)
        if not picks:
            break
        delta = float(np.median(picks))
        out.history.append(delta)
        out.agreements = agreements
        window = _shrink_window(run.config, window, delta, it)
        run.emit(4, f"cluster {cluster.index}, iteration {it + 1}: threshold {delta:.3f}, "
                 f"window [{window[0]:.3f}, {window[1]:.3f}]", cluster.index, iteration=it, chosen_threshold=delta)
    return out


def _no_object(cluster: _Cluster, extra: bool, threshold: float = float("nan"), source: str = "adaptive",
               history: list[float] | None = None, agreement: float | None = None, rejected: bool = False
               ) -> ClusterResult:
    """The result of a cluster that yields no object (a duplicate, or dropped or rejected)."""
    return ClusterResult(cluster.index, cluster.seed, np.zeros(0, np.int64), float(threshold), source,
                         history or [], skipped=True, extra=extra, agreement=agreement, rejected=rejected)


def _is_rejected(config: AdaptiveConfig, agreement: float | None, extra: bool) -> bool:
    """Stage-1 clusters are rejected on a reported agreement below ``min_agreement``; low seeds need one above."""
    if extra:
        return agreement is None or agreement <= 0.0 or agreement < config.min_agreement
    return agreement is not None and agreement < config.min_agreement


def _adapt_cluster(run: _AdaptiveRun, cluster: _Cluster, claimed: np.ndarray) -> ClusterResult:
    """Stages 2-4 for one cluster, then its object: the seed's component(s) above its threshold.

    ``claimed`` (bool [N], Gaussians already in earlier objects) gets the new object's Gaussians.
    """
    cfg, l = run.config, cluster.index
    views = _stage2_select_views(run, cluster)
    if cluster.extra and (not views or run.judge_broken):
        run.emit(2, f"cluster {l}: below delta1 and no usable view, dropped", l)
        return _no_object(cluster, extra=True, rejected=True)
    ref = _Refinement()
    if views and run.judge is not None and not run.judge_broken:
        ref = _refine_threshold(run, cluster, views)
    delta = ref.history[-1] if ref.history else cfg.fallback_threshold
    judged = bool(ref.history) and not (ref.decisions and ref.fallbacks == ref.decisions)
    source = "adaptive" if judged else "adaptive-fallback"
    run.check()
    agreement = float(np.median(ref.agreements)) if ref.agreements else None
    if _is_rejected(cfg, agreement, cluster.extra):
        run.emit(4, f"cluster {l}: judge agreement " + ("none" if agreement is None else f"{agreement:.2f}")
                 + ", rejected", l)
        return _no_object(cluster, cluster.extra, delta, source, ref.history, agreement, rejected=True)
    final = grow_object(run.means, run.sim >= delta, cluster.seed, cfg.neighbourhood_margin, run.eps,
                        cfg.dbscan_min_samples, cfg.max_growth)
    if final.size == 0:
        final = cluster.seed
    final = final[~claimed[final]]
    claimed[final] = True
    return ClusterResult(l, cluster.seed, final, float(delta), source, ref.history, extra=cluster.extra,
                         agreement=agreement)


def _cluster(run: _AdaptiveRun, index: int, seed: np.ndarray, extra: bool) -> _Cluster:
    """The cluster of a seed: its neighbourhood (seed box grown by ``neighbourhood_margin``) and centroid."""
    margin = run.config.neighbourhood_margin
    lo, hi = run.means[seed].min(axis=0) - margin, run.means[seed].max(axis=0) + margin
    nb = np.flatnonzero(np.all((run.means >= lo) & (run.means <= hi), axis=1))
    return _Cluster(index, seed, extra, nb, run.means[seed].mean(axis=0))


def run_adaptive(
    snapshot: MapSnapshot,
    gaussian_sim: np.ndarray,
    query: str,
    query_embedding: np.ndarray,
    judge: Judge | None,
    config: AdaptiveConfig,
    on_progress: Callable[[QueryProgress], None] | None = None,
    cancel: threading.Event | Callable[[], bool] | None = None,
) -> AdaptiveOutcome:
    """Run the four stages on one snapshot.

    Stage 1 once; then per cluster, largest first: skipped when earlier objects already hold most of its seed,
    else Stage 2, the Stage 3-4 refinement and its object.

    Args:
        snapshot: the map.
        gaussian_sim: float32 [N] normalised similarity per Gaussian (row order of ``snapshot.gaussians``).
        query: the text (passed to the judge).
        query_embedding: float32 [D] normalised.
        judge: picks candidates; None -> every cluster uses ``config.fallback_threshold``.
        config: settings.
        on_progress: called with :class:`QueryProgress` events.
        cancel: Event or callable; checked between steps (raises :class:`QueryCancelled`).
    """
    config.validate()
    run = _AdaptiveRun(
        snapshot, np.asarray(snapshot.gaussians.means, dtype=np.float64), gaussian_sim, query, query_embedding,
        query_reference(snapshot, query_embedding), judge, config,
        config.dbscan_eps_voxels * float(snapshot.voxel_size), on_progress, cancel,
    )
    seeds, n_main = _stage1_seed_clusters(run)
    claimed = np.zeros(len(snapshot.gaussians), dtype=bool)
    results: list[ClusterResult] = []
    for l, seed in enumerate(seeds):
        run.check()
        cluster = _cluster(run, l, seed, extra=l >= n_main)
        if claimed[seed].mean() >= config.dedupe_overlap:
            results.append(_no_object(cluster, extra=False))  # a duplicate is not flagged as a low seed
            run.emit(2, f"cluster {l}: merged into an earlier object, skipped", l)
            continue
        results.append(_adapt_cluster(run, cluster, claimed))
    run.emit(DONE, f"adaptive stages done: {sum(not r.skipped for r in results)} clusters kept")
    return AdaptiveOutcome(results, run.judge_calls, run.judge_fallbacks, run.timings)
