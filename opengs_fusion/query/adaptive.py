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
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable

import numpy as np

from opengs_fusion.map.snapshot import MapSnapshot
from opengs_fusion.query.clustering import dbscan_clusters, keep_seed_components
from opengs_fusion.query.judges.base import Judge, JudgeContext, JudgeError
from opengs_fusion.query.rendering import crop_window, paste_mask, render_candidate
from opengs_fusion.query.views import score_keyframes, select_views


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
            Stage-1 seed Gaussian; not in the paper); None disables them. Assumption: None. Measured on the
            segmentation benchmark (3 rooms, oracle ambiguity with context_mix 0.4 and confusion 0.6): 0.6 gave
            41.87 mIoU with the offline judge and 51.71 with the oracle judge, None 45.15 and 53.49 (fixed 0.6:
            29.35): the judge vouched for too many wrong low clusters (a bed and floor for "chair"). Requiring an
            agreement of 0.8 for low seeds gave 43.09.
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


@dataclasses.dataclass
class QueryProgress:
    """One progress event (the viewer shows them live).

    Attributes:
        stage: 1-4 (paper stages); 0 for the final "done" event.
        iteration: refinement iteration (0-based), or -1 outside the loop.
        cluster_index: Stage-1 cluster index, or -1.
        num_clusters: number of Stage-1 clusters (known from the end of Stage 1).
        message: one line for humans.
        thresholds: candidate thresholds of this round (Stage 3/4) or None.
        images: candidate renders, uint8 [h, w, 3] each (Stage 3/4) or None.
        keyframe_index: the view being judged, or None.
        chosen_threshold: the judge's pick (Stage 4, per view) or the aggregated threshold (end of an iteration).
    """

    stage: int
    iteration: int
    cluster_index: int
    num_clusters: int
    message: str
    thresholds: list[float] | None = None
    images: list[np.ndarray] | None = None
    keyframe_index: int | None = None
    chosen_threshold: float | None = None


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
    g = snapshot.gaussians
    means = np.asarray(g.means, dtype=np.float64)
    vs = float(snapshot.voxel_size)
    eps = config.dbscan_eps_voxels * vs
    timings = {"stage1_ms": 0.0, "stage2_ms": 0.0, "render_ms": 0.0, "judge_ms": 0.0}
    judge_calls = 0
    judge_fallbacks = 0
    judge_broken = False

    def emit(ev: QueryProgress) -> None:
        if on_progress is not None:
            on_progress(ev)

    def check() -> None:
        if is_cancelled(cancel):
            raise QueryCancelled("query cancelled")

    # Stage 1
    t0 = time.perf_counter()
    sel1 = np.flatnonzero(gaussian_sim >= config.delta1)
    seeds = [sel1[c] for c in dbscan_clusters(means[sel1], eps, config.dbscan_min_samples)]
    n_main = len(seeds)
    if config.seed_floor is not None and config.seed_floor < config.delta1 and judge is not None:
        seeds += low_seeds(means, gaussian_sim, sel1, config, eps)
    timings["stage1_ms"] = (time.perf_counter() - t0) * 1e3
    nc = len(seeds)
    emit(
        QueryProgress(
            1, -1, -1, nc,
            f"stage 1: {sel1.size} Gaussians >= {config.delta1:g} -> {n_main} clusters"
            + (f" (+{nc - n_main} below it, >= {config.seed_floor:g})" if nc > n_main else ""),
        )
    )
    reference = query_reference(snapshot, query_embedding)

    claimed = np.zeros(len(g), dtype=bool)
    results: list[ClusterResult] = []
    for l, seed in enumerate(seeds):
        check()
        extra = l >= n_main
        if claimed[seed].mean() >= config.dedupe_overlap:
            results.append(ClusterResult(l, seed, np.zeros(0, np.int64), float("nan"), "adaptive", [], skipped=True))
            emit(QueryProgress(2, -1, l, nc, f"cluster {l}: merged into an earlier object, skipped"))
            continue
        lo_b = means[seed].min(axis=0) - config.neighbourhood_margin
        hi_b = means[seed].max(axis=0) + config.neighbourhood_margin
        nb = np.flatnonzero(np.all((means >= lo_b) & (means <= hi_b), axis=1))
        nb_sim = gaussian_sim[nb]
        centroid = means[seed].mean(axis=0)

        # Stage 2
        t0 = time.perf_counter()
        views = select_views(
            score_keyframes(means[seed], snapshot.keyframes, config.depth_tolerance_voxels * vs, config.score_eps),
            config.num_views,
            config.min_coverage,
        )
        timings["stage2_ms"] += (time.perf_counter() - t0) * 1e3
        emit(
            QueryProgress(
                2,
                -1,
                l,
                nc,
                f"cluster {l}: {seed.size} seed Gaussians, views "
                + (", ".join(f"kf{v.keyframe_index} (E={v.score:.3g}, cov={v.coverage:.2f})" for v in views) or "none"),
            )
        )

        history: list[float] = []
        last_agreements: list[float] = []
        source = "adaptive"
        if extra and (not views or judge_broken):
            results.append(ClusterResult(l, seed, np.zeros(0, np.int64), float("nan"), "adaptive", [], skipped=True,
                                         extra=True, rejected=True))
            emit(QueryProgress(2, -1, l, nc, f"cluster {l}: below delta1 and no usable view, dropped"))
            continue
        if not views or judge is None or judge_broken:
            delta = config.fallback_threshold
            source = "adaptive-fallback"
        else:
            lo_w, hi_w = config.window
            decisions = 0
            fallbacks_here = 0
            delta = config.fallback_threshold
            for it in range(config.iterations):
                thresholds = np.linspace(lo_w, hi_w, config.samples)
                cands = [nb[nb_sim >= t] for t in thresholds]
                superset = cands[0] if cands[0].size else seed
                picks: list[float] = []
                agreements: list[float] = []
                abstained: list[float] = []
                abstained_agreements: list[float] = []
                for v in views:
                    check()
                    kf = snapshot.keyframes[v.keyframe_index]
                    win = crop_window(means[superset], kf, config.render_max_side, config.crop_margin)
                    if win is None:
                        continue
                    t0 = time.perf_counter()
                    rendered = [render_candidate(g.select(c), kf, win, config.background) for c in cands]
                    _, seed_alpha = render_candidate(g.select(seed), kf, win, config.background)
                    timings["render_ms"] += (time.perf_counter() - t0) * 1e3
                    images = [im for im, _ in rendered]
                    ctx = JudgeContext(
                        thresholds=thresholds.copy(),
                        keyframe=kf,
                        keyframe_index=v.keyframe_index,
                        masks=[paste_mask(a > 0.5, win) for _, a in rendered],
                        seed_mask=paste_mask(seed_alpha > 0.5, win),
                        crop=(win.x0, win.y0, win.x1, win.y1),
                        scale=win.scale,
                        query_embedding=np.asarray(query_embedding, dtype=np.float32),
                        cluster_index=l,
                        cluster_centroid=centroid.copy(),
                        iteration=it,
                        query_reference=reference,
                        voxel_size=vs,
                    )
                    emit(
                        QueryProgress(
                            3,
                            it,
                            l,
                            nc,
                            f"cluster {l}, iteration {it + 1}: {len(images)} candidates from kf{v.keyframe_index}",
                            thresholds=[float(x) for x in thresholds],
                            images=images,
                            keyframe_index=v.keyframe_index,
                        )
                    )
                    check()
                    t0 = time.perf_counter()
                    try:
                        dec = judge.pick(query, images, ctx)
                    except JudgeError:
                        if config.on_judge_error == "raise":
                            raise
                        judge_broken = True
                        break
                    finally:
                        timings["judge_ms"] += (time.perf_counter() - t0) * 1e3
                    judge_calls += 1
                    decisions += 1
                    if not 0 <= dec.index < len(images):
                        raise ValueError(f"judge returned index {dec.index} for {len(images)} candidates")
                    if dec.fallback:
                        judge_fallbacks += 1
                        fallbacks_here += 1
                    if dec.abstain and config.ignore_abstentions:
                        abstained.append(float(thresholds[dec.index]))
                        if dec.agreement is not None:
                            abstained_agreements.append(float(dec.agreement))
                    else:
                        picks.append(float(thresholds[dec.index]))
                        if dec.agreement is not None:
                            agreements.append(float(dec.agreement))
                    emit(
                        QueryProgress(
                            4,
                            it,
                            l,
                            nc,
                            f"cluster {l}, iteration {it + 1}: kf{v.keyframe_index} picked {thresholds[dec.index]:.3f}"
                            + (" (fallback)" if dec.fallback else ""),
                            thresholds=[float(x) for x in thresholds],
                            images=images,
                            keyframe_index=v.keyframe_index,
                            chosen_threshold=float(thresholds[dec.index]),
                        )
                    )
                if judge_broken:
                    break
                if not picks and abstained and not history:
                    picks, agreements = abstained, abstained_agreements
                if not picks:
                    break
                delta = float(np.median(picks))
                history.append(delta)
                last_agreements = agreements
                xi = config.xi * config.xi_decay**it
                lo_w, hi_w = max(min(config.min_threshold, lo_w), delta - xi), min(1.0, delta + xi)
                emit(
                    QueryProgress(
                        4,
                        it,
                        l,
                        nc,
                        f"cluster {l}, iteration {it + 1}: threshold {delta:.3f}, window [{lo_w:.3f}, {hi_w:.3f}]",
                        chosen_threshold=delta,
                    )
                )
            if not history:
                delta, source = config.fallback_threshold, "adaptive-fallback"
            elif decisions and fallbacks_here == decisions:
                source = "adaptive-fallback"

        check()
        agreement = float(np.median(last_agreements)) if last_agreements else None
        rejected = (agreement is None or agreement <= 0.0 or agreement < config.min_agreement) if extra else (
            agreement is not None and agreement < config.min_agreement
        )
        if rejected:
            results.append(ClusterResult(l, seed, np.zeros(0, np.int64), float(delta), source, history, skipped=True,
                                         extra=extra, agreement=agreement, rejected=True))
            emit(QueryProgress(4, -1, l, nc, f"cluster {l}: judge agreement "
                               + ("none" if agreement is None else f"{agreement:.2f}") + ", rejected"))
            continue
        final = grow_object(
            means, gaussian_sim >= delta, seed, config.neighbourhood_margin, eps, config.dbscan_min_samples,
            config.max_growth,
        )
        if final.size == 0:
            final = seed
        final = final[~claimed[final]]
        claimed[final] = True
        results.append(ClusterResult(l, seed, final, float(delta), source, history, extra=extra, agreement=agreement))
    emit(QueryProgress(0, -1, -1, nc, f"done: {sum(not r.skipped for r in results)} objects"))
    return AdaptiveOutcome(results, judge_calls, judge_fallbacks, timings)
