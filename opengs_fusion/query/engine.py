"""The query engine: text -> similarity over the map -> objects with 9-DoF boxes (paper Sec. III-D)."""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np

from opengs_fusion.map.snapshot import MapSnapshot
from opengs_fusion.query.adaptive import (
    AdaptiveConfig,
    AdaptiveOutcome,
    QueryCancelled,
    QueryProgress,
    is_cancelled,
    run_adaptive,
)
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

#: The query modes, the one list of them (the CLI and the viewer offer these): "adaptive" (paper AT-MLLM),
#: "fixed" (one similarity threshold) and "topk" (the k most similar Gaussians).
MODES = ("adaptive", "fixed", "topk")


@contextlib.contextmanager
def _stopwatch(timings: dict[str, float], key: str) -> Iterator[None]:
    """Set ``timings[key]`` to the wall time of the block, milliseconds."""
    t0 = time.perf_counter()
    yield
    timings[key] = (time.perf_counter() - t0) * 1e3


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
        return (q, *self._similarity_to(snapshot, q))

    def _similarity_to(self, snapshot: MapSnapshot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(voxel similarity float32 [V], Gaussian similarity float32 [N]) of a normalised query embedding: cosine,
        min-max normalised over the map's voxels; each Gaussian reads its semantic voxel (0 without one)."""
        unit, rows = self._prepared(snapshot)
        vsim = minmax(cosine_similarity(unit, q))
        return vsim, gaussian_similarity(vsim, rows)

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
        text = self._checked_text(snapshot, text, mode)
        timings: dict[str, float] = {}
        with _stopwatch(timings, "encode_ms"):
            q = self._encode(text)
        with _stopwatch(timings, "similarity_ms"):
            vsim, gsim = self._similarity_to(snapshot, q)
        if is_cancelled(cancel):
            raise QueryCancelled("query cancelled")
        calls = fallbacks = 0
        if mode == "adaptive":
            out = run_adaptive(snapshot, gsim, text, q, self.judge, self.config.adaptive, on_progress, cancel)
            timings.update(out.timings)
            calls, fallbacks = out.judge_calls, out.judge_fallbacks
            objects = self._adaptive_objects(snapshot, text, gsim, out)
        else:
            sel, thr, source = self._selection(mode, gsim, threshold, k)
            with _stopwatch(timings, "clustering_ms"):
                objects = self._split_objects(snapshot, text, gsim, sel, thr, source)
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

    def _checked_text(self, snapshot: MapSnapshot, text: str, mode: str) -> str:
        """The stripped query text, after checking the text, the mode and that the map can be queried."""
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
        return text

    def _adaptive_objects(
        self, snapshot: MapSnapshot, text: str, gsim: np.ndarray, outcome: AdaptiveOutcome
    ) -> list[QueryObject]:
        """One object per adaptive cluster that was kept and has at least ``min_object_gaussians`` Gaussians."""
        n_min = self.config.min_object_gaussians
        kept = [r for r in outcome.clusters if not r.skipped and r.indices.size >= n_min]
        return [
            self._make_object(i, text, snapshot, r.indices, gsim, r.threshold, r.source) for i, r in enumerate(kept)
        ]

    def _selection(
        self, mode: str, gsim: np.ndarray, threshold: float | None, k: int | None
    ) -> tuple[np.ndarray, float, str]:
        """Rows selected by mode "fixed" (similarity >= threshold) or "topk" (the k most similar Gaussians).

        Returns:
            (int64 rows into ``snapshot.gaussians``, the threshold applied (top-k: the lowest selected
            similarity), the threshold source "fixed" / "topk").
        """
        if mode == "fixed":
            thr = self.config.fixed_threshold if threshold is None else float(threshold)
            if not 0.0 <= thr <= 1.0:
                raise ValueError(f"threshold must be in [0, 1], got {thr}")
            return np.flatnonzero(gsim >= thr), thr, "fixed"
        kk = self.config.topk if k is None else int(k)
        if kk < 1:
            raise ValueError(f"k must be >= 1, got {kk}")
        kk = min(kk, gsim.shape[0])
        sel = np.argpartition(-gsim, kk - 1)[:kk]
        return sel, float(gsim[sel].min()), "topk"

    def _split_objects(
        self, snapshot: MapSnapshot, text: str, gsim: np.ndarray, sel: np.ndarray, thr: float, source: str
    ) -> list[QueryObject]:
        """A fixed/top-k selection split into objects: its DBSCAN clusters with >= ``min_object_gaussians``."""
        cfg = self.config
        eps = cfg.adaptive.dbscan_eps_voxels * snapshot.voxel_size
        clusters = dbscan_clusters(snapshot.gaussians.means[sel], eps, cfg.adaptive.dbscan_min_samples)
        big = [c for c in clusters if c.size >= cfg.min_object_gaussians]
        return [self._make_object(i, text, snapshot, sel[c], gsim, thr, source) for i, c in enumerate(big)]
