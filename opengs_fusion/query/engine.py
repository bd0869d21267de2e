"""The query engine: text -> similarity over the map -> objects with 9-DoF boxes (paper Sec. III-D)."""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
from scipy.spatial import cKDTree

from opengs_fusion.map.snapshot import MapSnapshot
from opengs_fusion.map.voxels import voxel_centers
from opengs_fusion.query.adaptive import (
    AdaptiveConfig,
    AdaptiveOutcome,
    QueryCancelled,
    QueryProgress,
    is_cancelled,
    run_adaptive,
)
from opengs_fusion.query.clustering import dbscan_clusters
from opengs_fusion.query.contrast import (
    ContrastConfig,
    active_negatives,
    claimed_gaussians,
    claimed_voxels,
    level_masks,
    surface_split,
)
from opengs_fusion.query.instances import (
    Candidate,
    InstanceConfig,
    confidence,
    gaussian_normals,
    instances,
    wide_candidates,
)
from opengs_fusion.query.judges.base import Judge
from opengs_fusion.query.lexicon import (
    LexiconConfig,
    definitions,
    described_nouns,
    genera,
    head_reading,
    sibling_kinds,
)
from opengs_fusion.query.objects import QueryObject, fit_oriented_box
from opengs_fusion.query.phrase import encoder_phrase, head_noun, strip_determiners
from opengs_fusion.query.relations import Relation, RelationConfig, parse_relation, relation_holds, relation_limit
from opengs_fusion.query.relevance import REASON_JUDGE, REASON_NONE, RelevanceConfig, floor_for, relevance_reason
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
        relevance: the "not in this map" test, run in every mode before any clustering (``query.relevance``).
        contrast: the structure contrast (off by default, measured in docs/objects.md), every mode: an object
            whose Gaussians a wall / floor / ceiling negative explains better is that surface; what lies on it is
            split off (``query.contrast``).
        instances: the instance stage after the adaptive loop (adaptive mode only; ``query.instances``).
        relations: spatial relations in the phrase ("pictures on the wall"; ``query.relations``), every mode.
        lexicon: a phrase that fails the relevance test is read by its dictionary definitions ("settee": "small
            sofa"), its specific hypernym ("trash can": "bin"), its head noun ("garbage bin": "bin") or the noun
            whose definition a description matches ("somewhere to sleep": "bed"; ``query.lexicon``), every mode.
    """

    fixed_threshold: float = 0.6
    topk: int = 2000
    box_mode: str = "gravity"
    min_object_gaussians: int = 10
    adaptive: AdaptiveConfig = dataclasses.field(default_factory=AdaptiveConfig)
    relevance: RelevanceConfig = dataclasses.field(default_factory=RelevanceConfig)
    contrast: ContrastConfig = dataclasses.field(default_factory=ContrastConfig)
    instances: InstanceConfig = dataclasses.field(default_factory=InstanceConfig)
    relations: RelationConfig = dataclasses.field(default_factory=RelationConfig)
    lexicon: LexiconConfig = dataclasses.field(default_factory=LexiconConfig)


@dataclasses.dataclass
class QueryResult:
    """What a query returns.

    Attributes:
        query: the text.
        mode: "adaptive", "fixed" or "topk".
        objects: found objects (highest confidence first in adaptive mode, largest first otherwise); empty when
            the query is not in the map (then ``reason`` says why).
        similarity: float32 [V] normalised similarity per semantic voxel, aligned with
            ``snapshot.semantics.voxel_ids`` (the viewer's heatmap).
        gaussian_similarity: float32 [N] per Gaussian (row order of ``snapshot.gaussians``; 0 without embedding).
        timings: milliseconds per step ("encode_ms", "similarity_ms", "stage1_ms", ..., "total_ms").
        judge_calls: number of judge decisions.
        judge_fallbacks: how many of them were fallbacks.
        snapshot_version: version of the snapshot queried.
        reason: "" when objects were found; else one line on why none was ("best raw similarity 0.62 is below
            the relevance floor 0.71", the judge rejected every candidate, ...), for "no <query> found: <reason>".
        reading: "" when the phrase was queried as typed; else what was queried in its place (``query.lexicon``):
            its dictionary definition ("small sofa" for "settee"), its specific hypernym ("bin" for "trash can"),
            its head noun ("plant" for "potted plant") or the noun a description names ("bed" for "somewhere to
            sleep").
        reading_source: "definition", "genus", "head noun", "head noun's definition" or "described noun" (""
            when read as typed; ``lexicon.reading_label`` names it to a person).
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
    reason: str = ""
    reading: str = ""
    reading_source: str = ""

    def to_json(self) -> dict:
        return {
            "query": self.query,
            "mode": self.mode,
            "objects": [o.to_json() for o in self.objects],
            "reason": self.reason,
            "reading": self.reading,
            "reading_source": self.reading_source,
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
        self._negatives: np.ndarray | None = None
        self._negatives_raw: tuple[np.ndarray, np.ndarray] | None = None  # (unit embeddings, their [V, K] cosines)
        self._siblings: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # noun -> _sibling_embeddings
        self._surfaces: np.ndarray | None = None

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
        q = self._encode(encoder_phrase(text))
        return (q, *self._similarity_to(snapshot, q))

    def _similarity_to(self, snapshot: MapSnapshot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(voxel similarity float32 [V], Gaussian similarity float32 [N]) of a normalised query embedding: cosine,
        min-max normalised over the map's voxels; each Gaussian reads its semantic voxel (0 without one)."""
        vsim, gsim, _ = self._similarities(snapshot, q)
        return vsim, gsim

    def _similarities(self, snapshot: MapSnapshot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(normalised voxel similarity float32 [V], Gaussian similarity float32 [N], raw cosine float32 [V])."""
        unit, rows = self._prepared(snapshot)
        raw = cosine_similarity(unit, q)
        vsim = minmax(raw)
        return vsim, gaussian_similarity(vsim, rows), raw

    def _claimed(self, snapshot: MapSnapshot, text: str, raw: np.ndarray, always: bool = False,
                 active: np.ndarray | None = None, banded: bool = False) -> np.ndarray:
        """bool [N]: Gaussians whose voxel an active surface negative explains better than the query
        (``query.contrast``; all False when the step is off, unless ``always`` (the instance stage's structure
        split uses the claims with the step off), or when every negative is what the query is about). ``active``:
        :meth:`_active_surfaces` of ``text`` when the caller has it. ``banded``: the floor and ceiling claim only
        within ``contrast.level_band`` of their levels (the exemplar step's claims)."""
        cfg = self.config.contrast
        unit, rows = self._prepared(snapshot)
        if not (cfg.enabled or always) or not cfg.negatives:
            return np.zeros(rows.shape[0], dtype=bool)
        active = self._active_surfaces(text) if active is None else active
        if not active.any():
            return np.zeros(rows.shape[0], dtype=bool)
        neg = np.stack([minmax(cosine_similarity(unit, n)) for n in self._surfaces[active]], axis=1)
        names = tuple(n for n, a in zip(cfg.negatives, active, strict=True) if a)
        if banded and cfg.level_band is not None:  # the floor claims only near the floor
            heights = voxel_centers(snapshot.semantics.voxel_ids, snapshot.voxel_size)[:, 2]
            neg = np.where(level_masks(names, heights, cfg), neg, -np.inf)
        return claimed_gaussians(claimed_voxels(minmax(raw), neg, cfg.margin), rows)

    def _active_surfaces(self, text: str) -> np.ndarray:
        """bool [K]: the surface negatives (``contrast.negatives``) the query is not about (``active_negatives``)."""
        cfg = self.config.contrast
        if not cfg.negatives:
            return np.zeros(0, dtype=bool)
        if self._surfaces is None:
            self._surfaces = np.stack([self._encode(t) for t in cfg.negatives])
        return active_negatives(self._encode(head_noun(text)), self._surfaces, cfg)

    def _surface_split(self, snapshot: MapSnapshot, cands: list[Candidate], claimed: np.ndarray,
                       gsim: np.ndarray) -> list[Candidate]:
        """Candidates after the structure contrast: a mostly-claimed one is replaced by the parts left on it."""
        a = self.config.adaptive
        eps = a.dbscan_eps_voxels * snapshot.voxel_size
        means = snapshot.gaussians.means
        out: list[Candidate] = []
        for c in cands:
            parts = surface_split(c.indices, claimed, means, eps, a.dbscan_min_samples, self.config.contrast)
            if parts is None:
                out.append(c)
                continue
            out += [dataclasses.replace(c, indices=p, score=float(gsim[p].mean())) for p in parts
                    if p.size >= self.config.min_object_gaussians]
        return out

    def _relevance(self, snapshot: MapSnapshot, raw: np.ndarray) -> str:
        """"" when the query may be in the map, else the reason (``query.relevance``)."""
        cfg = self.config.relevance
        neg = None
        if cfg.negative_margin is not None and cfg.negatives:
            if self._negatives is None:
                self._negatives = np.stack([self._encode(t) for t in cfg.negatives])
            unit, _ = self._prepared(snapshot)
            with self._lock:
                cached = self._negatives_raw
            if cached is not None and cached[0] is unit:
                neg = cached[1]
            else:  # the same for every query of this map: computed once per snapshot
                neg = np.stack([cosine_similarity(unit, n) for n in self._negatives], axis=1)
                with self._lock:
                    self._negatives_raw = (unit, neg)
        return relevance_reason(raw, neg, cfg, floor_for(cfg, self.text_encoder))

    def _encode(self, text: str) -> np.ndarray:
        emb = np.asarray(self.text_encoder.encode_text([text]), dtype=np.float32)
        if emb.ndim != 2 or emb.shape[0] != 1:
            raise ValueError(f"text encoder returned shape {emb.shape}, expected [1, D]")
        return l2_normalize(emb[0])

    def _make_object(
        self, oid: int, text: str, snapshot: MapSnapshot, idx: np.ndarray, gsim: np.ndarray, thr: float, source: str,
        agreement: float | None = None,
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
            confidence=confidence(float(gsim[idx].mean()), agreement, self.config.instances.agreement_weight),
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
            text: the query ("trash bin"; with a spatial relation, "pictures on the wall", the target and the
                anchor are queried on their own and the target's objects in the relation are returned, see
                ``query.relations``).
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
        rel = parse_relation(text) if self.config.relations.enabled else None
        if rel is not None:
            return self._relational(snapshot, text, rel, mode, threshold, k, on_progress, cancel)
        timings: dict[str, float] = {}
        with _stopwatch(timings, "encode_ms"):
            q = self._encode(encoder_phrase(text))
        with _stopwatch(timings, "similarity_ms"):
            vsim, gsim, raw = self._similarities(snapshot, q)
        with _stopwatch(timings, "relevance_ms"):
            reason = self._relevance(snapshot, raw)
        reading = reading_source = ""
        if reason:
            with _stopwatch(timings, "lexicon_ms"):
                found = self._by_definition(snapshot, text)
            if isinstance(found, tuple):
                reading, reading_source, q, vsim, gsim, raw = found
                reason = ""
            elif found:
                reason += f"; {found}"
        if is_cancelled(cancel):
            raise QueryCancelled("query cancelled")
        calls = fallbacks = 0
        objects: list[QueryObject] = []
        if reason:
            timings["total_ms"] = (time.perf_counter() - t_start) * 1e3
            return QueryResult(text, mode, objects, vsim, gsim, timings, snapshot_version=snapshot.version,
                               reason=reason)
        noun = encoder_phrase(text) if not reading else (
            reading if reading_source in ("genus", "head noun", "described noun") else "")
        if mode == "adaptive":
            out = run_adaptive(snapshot, gsim, text, q, self.judge, self.config.adaptive, on_progress, cancel)
            timings.update(out.timings)
            calls, fallbacks = out.judge_calls, out.judge_fallbacks
            with _stopwatch(timings, "instances_ms"):
                objects = self._adaptive_objects(snapshot, text, gsim, out, q, raw, noun)
            if not objects and any(r.rejected for r in out.clusters):
                reason = REASON_JUDGE
        else:
            sel, thr, source = self._selection(mode, gsim, threshold, k)
            with _stopwatch(timings, "clustering_ms"):
                objects = self._split_objects(snapshot, text, gsim, sel, thr, source,
                                              self._claimed(snapshot, text, raw))
        with _stopwatch(timings, "siblings_ms"):
            objects, others = self._without_siblings(snapshot, noun, objects, q)
        if not objects and others:
            reason = f"every object found is better explained as {' or '.join(others)}"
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
            reason="" if objects else (reason or REASON_NONE),
            reading=reading,
            reading_source=reading_source,
        )

    def _by_definition(self, snapshot: MapSnapshot, text: str
                       ) -> tuple[str, str, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | str:
        """What to query instead of a phrase that failed the relevance test (``query.lexicon``), the first stage
        with a reading that passes the test: its best WordNet definition, its best specific genus ("trash can" ->
        "bin"), its head noun ("potted plant" -> "plant"), the head noun's best definition ("wooden crate" ->
        "rugged box"), the best noun whose definition the phrase describes ("somewhere to sleep" -> "bed"). As
        (text, source (``QueryResult.reading_source``), query embedding [D], voxel similarity [V], Gaussian
        similarity [N], raw cosine [V]); when nothing passes, what was tried, for the reason ("its 2 WordNet
        definitions did not pass either", "" when the dictionary had nothing).
        "Best": the highest raw cosine on its best voxel."""
        phrase = encoder_phrase(text)
        cfg = self.config.lexicon
        found = definitions(phrase, cfg)
        head = head_reading(phrase, cfg)
        stages: list[tuple[str, Callable[[], list[str]]]] = [  # tried in this order; later ones only if needed
            ("definition", lambda: [d.gloss for d in found]),
            ("genus", lambda: genera(phrase, cfg)),
            ("head noun", lambda: [head] if head else []),
            ("head noun's definition", lambda: [d.gloss for d in definitions(head, cfg)] if head else []),
            ("described noun", lambda: self._described(snapshot, phrase)),
        ]
        for source, readings_of in stages:
            best = self._best_reading(snapshot, readings_of())
            if best is not None:
                return best[0], source, *best[1:]
        if found:
            what = "WordNet definition" if len(found) == 1 else f"{len(found)} WordNet definitions"
            return f"its {what} did not pass either"
        looked_at = len(described_nouns(phrase, cfg))
        return f"no WordNet noun it may describe passed either ({looked_at} looked at)" if looked_at else ""

    def _best_reading(self, snapshot: MapSnapshot, readings: list[str]
                      ) -> tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """Of ``readings``, the one that passes the relevance test with the highest raw cosine on its best voxel, as
        (text, query embedding [D], voxel similarity [V], Gaussian similarity [N], raw cosine [V]); None if none
        passes."""
        best: tuple[float, tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] | None = None
        for reading in readings:
            q = self._encode(reading)
            vsim, gsim, raw = self._similarities(snapshot, q)
            top = float(raw.max())
            if (best is None or top > best[0]) and not self._relevance(snapshot, raw):
                best = (top, (reading, q, vsim, gsim, raw))
        return None if best is None else best[1]

    def _described(self, snapshot: MapSnapshot, phrase: str) -> list[str]:
        """The nouns a description may name ("somewhere to sleep" -> "bed"; ``lexicon.described_nouns``): those of
        the ``described_top`` WordNet definitions closest to the phrase in the encoder's space whose definition
        passes the relevance test on this map too (the noun alone may pass for a word it shares with what is there:
        "operating table", defined "table on which the patient lies", for "somewhere to lie down")."""
        found = described_nouns(phrase, self.config.lexicon)
        if not found:
            return []
        glosses = np.asarray(self.text_encoder.encode_text([d.gloss for d in found]), dtype=np.float32)
        glosses /= np.maximum(np.linalg.norm(glosses, axis=1, keepdims=True), 1e-12)
        order = np.argsort(-(glosses @ self._encode(phrase)), kind="stable")[: self.config.lexicon.described_top]
        unit, _ = self._prepared(snapshot)
        return list(dict.fromkeys(found[i].lemmas[0] for i in order
                                  if not self._relevance(snapshot, cosine_similarity(unit, glosses[i]))))

    def _relational(self, snapshot: MapSnapshot, text: str, rel: Relation, mode: str, threshold: float | None,
                    k: int | None, on_progress: Callable[[QueryProgress], None] | None,
                    cancel: threading.Event | Callable[[], bool] | None) -> QueryResult:
        """A phrase with a spatial relation (``query.relations``): the target's objects (a query of their own, in
        ``mode``) that are in the relation with some object of the anchor (a fixed-threshold query of its core,
        ``RelationConfig.anchor_threshold``); labelled with the whole phrase."""
        t_start = time.perf_counter()
        args = (mode, threshold, k, on_progress, cancel)
        target = self.query(snapshot, rel.target, *args)
        timings = {f"target_{name}": v for name, v in target.timings.items()}
        calls, fallbacks = target.judge_calls, target.judge_fallbacks
        objects: list[QueryObject] = []
        reason = target.reason
        if target.objects:
            at = self.config.relations.anchor_threshold
            anchor = (self.query(snapshot, rel.anchor, *args) if at is None
                      else self.query(snapshot, rel.anchor, "fixed", at, None, on_progress, cancel))
            timings.update({f"anchor_{name}": v for name, v in anchor.timings.items()})
            calls, fallbacks = calls + anchor.judge_calls, fallbacks + anchor.judge_fallbacks
            if not anchor.objects:
                reason = f"no {strip_determiners(rel.anchor)} found ({anchor.reason or REASON_NONE})"
            else:
                means = snapshot.gaussians.means
                tree = cKDTree(np.concatenate([means[o.gaussian_index] for o in anchor.objects]).astype(np.float64))
                objects = [dataclasses.replace(o, query=text) for o in target.objects
                           if relation_holds(means[o.gaussian_index], tree, rel.kind, self.config.relations)]
                reason = "" if objects else (
                    f"{len(target.objects)} {rel.target} found, none within "
                    f"{relation_limit(rel.kind, self.config.relations):.2f} m of any "
                    f"{strip_determiners(rel.anchor)} ({len(anchor.objects)} found)")
        timings["total_ms"] = (time.perf_counter() - t_start) * 1e3
        return QueryResult(text, mode, objects, target.similarity, target.gaussian_similarity, timings,
                           judge_calls=calls, judge_fallbacks=fallbacks, snapshot_version=snapshot.version,
                           reason=reason if not objects else "", reading=target.reading,
                           reading_source=target.reading_source)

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
        self, snapshot: MapSnapshot, text: str, gsim: np.ndarray, outcome: AdaptiveOutcome, q: np.ndarray,
        raw: np.ndarray, noun: str = "",
    ) -> list[QueryObject]:
        """The adaptive clusters that were kept and have at least ``min_object_gaussians`` Gaussians, through the
        structure contrast (``query.contrast``, when on) and the instance stage (``query.instances``: structure
        blobs split, weak ones dropped, stacked parts of one instance merged), highest confidence first.

        Args:
            raw: float32 [V] raw cosine of the query per voxel (for the surface claims).
            noun: the noun queried (its sibling kinds' homes are no exemplars for step 3; "" = none).
        """
        n_min = self.config.min_object_gaussians
        cands = [Candidate(r.indices, r.threshold, r.source, r.agreement, float(gsim[r.indices].mean()), r.extra)
                 for r in outcome.clusters if not r.skipped and r.indices.size >= n_min]
        if self.config.contrast.enabled:
            cands = self._surface_split(snapshot, cands, self._claimed(snapshot, text, raw), gsim)
        unit, rows = self._prepared(snapshot)
        means = np.asarray(snapshot.gaussians.means, np.float64)
        icfg, a = self.config.instances, self.config.adaptive
        active = self._active_surfaces(text)
        surface = None
        wanted = (icfg.surface_colour, icfg.patch_height, icfg.exemplar_threshold) != (None, None, None)
        if wanted and active.size and active.all():  # not a query about a surface: steps 0b, 2c and 3
            g = snapshot.gaussians
            surface = (np.asarray(g.colors, np.float64), gaussian_normals(np.asarray(g.quats, np.float64),
                                                                          np.asarray(g.scales, np.float64)))
        need = surface is not None or wide_candidates(cands, means, icfg)
        claims = self._claimed(snapshot, text, raw, always=True, active=active) if need else None
        ex_claims = None
        if surface is not None and icfg.exemplar_threshold is not None and self.config.contrast.level_band is not None:
            ex_claims = self._claimed(snapshot, text, raw, always=True, active=active, banded=True)
        def not_siblings(cs: list[Candidate]) -> list[Candidate]:
            homes = self._sibling_homes(snapshot, noun, [c.indices for c in cs], q)
            return [c for c, h in zip(cs, homes, strict=True) if not h]

        cands = instances(cands, means, gsim, rows, unit, q, icfg, snapshot.voxel_size, claims,
                          (a.dbscan_eps_voxels, a.dbscan_min_samples), surface, ex_claims, not_siblings)
        objs = [self._make_object(0, text, snapshot, c.indices, gsim, c.threshold, c.source, c.agreement)
                for c in cands]
        objs.sort(key=lambda o: -o.confidence)
        for i, o in enumerate(objs):
            o.id = i
        return objs

    def _without_siblings(self, snapshot: MapSnapshot, noun: str, objects: list[QueryObject], q: np.ndarray
                          ) -> tuple[list[QueryObject], list[str]]:
        """``objects`` without those that are the home of a sibling kind of ``noun`` (:meth:`_sibling_homes`).
        Returns (kept objects renumbered, the siblings that explained the dropped ones)."""
        homes = self._sibling_homes(snapshot, noun, [o.gaussian_index for o in objects], q)
        kept = [o for o, h in zip(objects, homes, strict=True) if not h]
        for i, o in enumerate(kept):
            o.id = i
        return kept, list(dict.fromkeys(h for h in homes if h))

    def _sibling_homes(self, snapshot: MapSnapshot, noun: str, parts: list[np.ndarray], q: np.ndarray) -> list[str]:
        """For each part (int64 Gaussian rows), the sibling kind of ``noun`` whose home it is, or "": a co-hyponym
        (``lexicon.sibling_kinds``; "sofa" for "chair") that matches the part's mean voxel embedding better than
        the query embedding ``q`` [D] and their common parent ("seat") do, within ``LexiconConfig.sibling_margin``
        of that sibling's best voxel in the map."""
        pairs = sibling_kinds(noun, self.config.lexicon) if noun and parts else []
        if not pairs:
            return [""] * len(parts)
        sibs = [w for w, _ in pairs]
        emb, parent_emb, parent_of = self._sibling_embeddings(noun, pairs)
        unit, rows = self._prepared(snapshot)
        best: dict[int, float] = {}  # sibling -> its best voxel's cosine, computed when first needed
        margin = float(self.config.lexicon.sibling_margin or 0.0)
        out: list[str] = []
        for idx in parts:
            vr = rows[idx]
            vr = vr[vr >= 0]
            mean = (unit.rows[vr].astype(np.float32) * unit.inv_norm[vr, None]).mean(axis=0)
            mean /= max(float(np.linalg.norm(mean)), 1e-12)
            theirs = emb @ mean
            above = theirs > np.maximum(float(mean @ q), (parent_emb @ mean)[parent_of])
            home = ""
            for j in (int(i) for i in np.nonzero(above)[0][np.argsort(-theirs[above])]):
                if j not in best:
                    best[j] = float(cosine_similarity(unit, emb[j]).max())
                if theirs[j] >= best[j] - margin:
                    home = sibs[j]
                    break
            out.append(home)
        return out

    def _sibling_embeddings(self, noun: str, pairs: list[tuple[str, str]]
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(unit sibling embeddings [M, D], unit parent embeddings [P, D], int [M] parent of each sibling), encoded
        once per noun."""
        with self._lock:
            hit = self._siblings.get(noun)
        if hit is not None:
            return hit
        sibs = [w for w, _ in pairs]
        parents = sorted({p for _, p in pairs})
        emb = np.asarray(self.text_encoder.encode_text(sibs + parents), dtype=np.float32)
        emb /= np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
        out = (emb[: len(sibs)], emb[len(sibs):], np.array([parents.index(p) for _, p in pairs], dtype=np.int64))
        with self._lock:
            if len(self._siblings) >= 64:
                self._siblings.clear()
            self._siblings[noun] = out
        return out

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
        self, snapshot: MapSnapshot, text: str, gsim: np.ndarray, sel: np.ndarray, thr: float, source: str,
        claimed: np.ndarray,
    ) -> list[QueryObject]:
        """A fixed/top-k selection split into objects: its DBSCAN clusters with >= ``min_object_gaussians``, after
        the structure contrast (``claimed``: bool [N] per Gaussian)."""
        cfg = self.config
        eps = cfg.adaptive.dbscan_eps_voxels * snapshot.voxel_size
        clusters = dbscan_clusters(snapshot.gaussians.means[sel], eps, cfg.adaptive.dbscan_min_samples)
        cands = [Candidate(sel[c], thr, source, None, float(gsim[sel[c]].mean())) for c in clusters
                 if c.size >= cfg.min_object_gaussians]
        cands = self._surface_split(snapshot, cands, claimed, gsim)
        return [self._make_object(i, text, snapshot, c.indices, gsim, thr, source) for i, c in enumerate(cands)]
