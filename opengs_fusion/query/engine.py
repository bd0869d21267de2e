"""The query engine: text -> similarity over the map -> objects with 9-DoF boxes (paper Sec. III-D)."""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable

import numpy as np

from opengs_fusion.map.snapshot import MapSnapshot
from opengs_fusion.query.adaptive import AdaptiveConfig, QueryCancelled, QueryProgress, is_cancelled, run_adaptive
from opengs_fusion.query.clustering import dbscan_clusters
from opengs_fusion.query.judges.base import Judge
from opengs_fusion.query.objects import QueryObject, fit_oriented_box
from opengs_fusion.query.similarity import (
    cosine_similarity,
    gaussian_similarity,
    minmax,
    normalized_embeddings,
    voxel_lookup,
)
from opengs_fusion.semantics.base import TextEncoder, l2_normalize

MODES = ("adaptive", "fixed", "topk")


@dataclasses.dataclass(frozen=True)
class QueryConfig:
    """Query settings.

    Attributes:
        fixed_threshold: threshold of ``mode="fixed"`` (paper's baseline: 0.6).
        topk: default k of ``mode="topk"``: the k Gaussians with the highest similarity (assumption: 2000).
        box_mode: "gravity" (z-up, yaw only; default, assumption) or "pca" (full 3D PCA), see ``objects``.
        min_object_gaussians: objects with fewer Gaussians are dropped (assumption: 10 = DBSCAN min_samples).
        adaptive: the adaptive-threshold settings (its DBSCAN parameters also split fixed/top-k selections
            into objects).
    """

    fixed_threshold: float = 0.6
    topk: int = 2000
    box_mode: str = "gravity"
    min_object_gaussians: int = 10
    adaptive: AdaptiveConfig = dataclasses.field(default_factory=AdaptiveConfig)


@dataclasses.dataclass
class QueryResult:
    """What a query returns.

    Attributes:
        query: the text.
        mode: "adaptive", "fixed" or "topk".
        objects: found objects (largest seed cluster first in adaptive mode, largest first otherwise).
        similarity: float32 [V] normalised similarity per semantic voxel, aligned with
            ``snapshot.semantics.voxel_ids`` (the viewer's heatmap).
        gaussian_similarity: float32 [N] per Gaussian (row order of ``snapshot.gaussians``; 0 without embedding).
        timings: milliseconds per step ("encode_ms", "similarity_ms", "stage1_ms", ..., "total_ms").
        judge_calls: number of judge decisions.
        judge_fallbacks: how many of them were fallbacks.
        snapshot_version: version of the snapshot queried.
    """

    query: str
    mode: str
    objects: list[QueryObject]
    similarity: np.ndarray
    gaussian_similarity: np.ndarray
    timings: dict[str, float]
    judge_calls: int = 0
    judge_fallbacks: int = 0
    snapshot_version: int = -1

    def to_json(self) -> dict:
        return {
            "query": self.query,
            "mode": self.mode,
            "objects": [o.to_json() for o in self.objects],
            "timings": {k: float(v) for k, v in self.timings.items()},
            "judge_calls": int(self.judge_calls),
            "judge_fallbacks": int(self.judge_fallbacks),
        }


class QueryEngine:
    """Answers text queries on map snapshots.

    Args:
        text_encoder: same model family as the map's region embeddings.
        judge: picks candidates in adaptive mode (None -> adaptive clusters use the fallback threshold).
        config: settings.

    The normalised voxel embeddings and the Gaussian-to-voxel lookup are cached for the last snapshot seen
    (keyed on array identity), so repeated queries on one snapshot cost one matrix-vector product each.
    Thread-safe: the cache is guarded by a lock; queries themselves share nothing mutable.
    """

    def __init__(
        self, text_encoder: TextEncoder, judge: Judge | None = None, config: QueryConfig | None = None
    ) -> None:
        self.text_encoder = text_encoder
        self.judge = judge
        self.config = config or QueryConfig()
        self._lock = threading.Lock()
        self._cache: tuple[object, object, object, np.ndarray, np.ndarray] | None = None

    def _prepared(self, snapshot: MapSnapshot) -> tuple[np.ndarray, np.ndarray]:
        sem, g = snapshot.semantics, snapshot.gaussians
        with self._lock:
            c = self._cache
            if c is not None and c[0] is sem.embeddings and c[1] is sem.voxel_ids and c[2] is g.voxel_ids:
                return c[3], c[4]
        unit = normalized_embeddings(sem.embeddings)
        rows = voxel_lookup(sem.voxel_ids, g.voxel_ids)
        with self._lock:
            self._cache = (sem.embeddings, sem.voxel_ids, g.voxel_ids, unit, rows)
        return unit, rows

    def similarity(self, snapshot: MapSnapshot, text: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(query embedding float32 [D], voxel similarity float32 [V], Gaussian similarity float32 [N])."""
        q = self._encode(text)
        unit, rows = self._prepared(snapshot)
        vsim = minmax(cosine_similarity(unit, q))
        return q, vsim, gaussian_similarity(vsim, rows)

    def _encode(self, text: str) -> np.ndarray:
        emb = np.asarray(self.text_encoder.encode_text([text]), dtype=np.float32)
        if emb.ndim != 2 or emb.shape[0] != 1:
            raise ValueError(f"text encoder returned shape {emb.shape}, expected [1, D]")
        return l2_normalize(emb[0])

    def _make_object(
        self, oid: int, text: str, snapshot: MapSnapshot, idx: np.ndarray, gsim: np.ndarray, thr: float, source: str
    ) -> QueryObject:
        g = snapshot.gaussians
        idx = np.sort(np.asarray(idx, dtype=np.int64))
        return QueryObject(
            id=oid,
            query=text,
            gaussian_ids=g.ids[idx].astype(np.int64),
            voxel_ids=np.unique(g.voxel_ids[idx]).astype(np.int64),
            box=fit_oriented_box(g.means[idx], self.config.box_mode),
            score=float(gsim[idx].mean()),
            threshold=float(thr),
            threshold_source=source,
            gaussian_index=idx,
        )

    def query(
        self,
        snapshot: MapSnapshot,
        text: str,
        mode: str = "adaptive",
        threshold: float | None = None,
        k: int | None = None,
        on_progress: Callable[[QueryProgress], None] | None = None,
        cancel: threading.Event | Callable[[], bool] | None = None,
    ) -> QueryResult:
        """Run one query.

        Args:
            snapshot: the map.
            text: the query ("trash bin").
            mode: "adaptive" (paper AT-MLLM), "fixed" (threshold, default ``config.fixed_threshold``) or "topk"
                (the k Gaussians with the highest similarity, default ``config.topk``).
            threshold: overrides the fixed threshold (mode "fixed").
            k: overrides k (mode "topk").
            on_progress: receives :class:`QueryProgress` events (adaptive mode: every stage, with renders).
            cancel: threading.Event or callable returning True to stop; checked between steps.
        Raises:
            ValueError: empty text, empty map, unknown mode or bad threshold/k (one-line message).
            QueryCancelled: the cancel flag was set.
            JudgeError: the judge is unreachable (and ``on_judge_error == "raise"``).
        """
        t_start = time.perf_counter()
        text = (text or "").strip()
        if not text:
            raise ValueError("empty query text")
        if mode not in MODES:
            raise ValueError(f"unknown query mode {mode!r} (expected one of {', '.join(MODES)})")
        if len(snapshot.gaussians) == 0 or len(snapshot.semantics) == 0:
            raise ValueError("the map is empty: no Gaussians or no semantic voxels to query yet")
        if snapshot.semantics.embeddings.shape[1] != self.text_encoder.dim:
            raise ValueError(
                f"map embeddings have D={snapshot.semantics.embeddings.shape[1]} but the text encoder has "
                f"D={self.text_encoder.dim}"
            )
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        q = self._encode(text)
        timings["encode_ms"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        unit, rows = self._prepared(snapshot)
        vsim = minmax(cosine_similarity(unit, q))
        gsim = gaussian_similarity(vsim, rows)
        timings["similarity_ms"] = (time.perf_counter() - t0) * 1e3
        if is_cancelled(cancel):
            raise QueryCancelled("query cancelled")

        cfg = self.config
        means = snapshot.gaussians.means
        eps = cfg.adaptive.dbscan_eps_voxels * snapshot.voxel_size
        objects: list[QueryObject] = []
        calls = fallbacks = 0
        if mode == "adaptive":
            out = run_adaptive(snapshot, gsim, text, q, self.judge, cfg.adaptive, on_progress, cancel)
            timings.update(out.timings)
            calls, fallbacks = out.judge_calls, out.judge_fallbacks
            for r in out.clusters:
                if r.skipped or r.indices.size < cfg.min_object_gaussians:
                    continue
                objects.append(self._make_object(len(objects), text, snapshot, r.indices, gsim, r.threshold, r.source))
        else:
            if mode == "fixed":
                thr = cfg.fixed_threshold if threshold is None else float(threshold)
                if not 0.0 <= thr <= 1.0:
                    raise ValueError(f"threshold must be in [0, 1], got {thr}")
                sel = np.flatnonzero(gsim >= thr)
                source = "fixed"
            else:
                kk = cfg.topk if k is None else int(k)
                if kk < 1:
                    raise ValueError(f"k must be >= 1, got {kk}")
                kk = min(kk, gsim.shape[0])
                sel = np.argpartition(-gsim, kk - 1)[:kk]
                thr = float(gsim[sel].min())
                source = "topk"
            t0 = time.perf_counter()
            for c in dbscan_clusters(means[sel], eps, cfg.adaptive.dbscan_min_samples):
                if c.size >= cfg.min_object_gaussians:
                    objects.append(self._make_object(len(objects), text, snapshot, sel[c], gsim, thr, source))
            timings["clustering_ms"] = (time.perf_counter() - t0) * 1e3
        timings["total_ms"] = (time.perf_counter() - t_start) * 1e3
        return QueryResult(
            query=text,
            mode=mode,
            objects=objects,
            similarity=vsim,
            gaussian_similarity=gsim,
            timings=timings,
            judge_calls=calls,
            judge_fallbacks=fallbacks,
            snapshot_version=snapshot.version,
        )
