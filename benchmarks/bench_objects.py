"""Object-level query benchmark on synthetic rooms (issue 14; ScanNet instance-benchmark style, eval.objects).

Per room (``--seeds``): the map is built as benchmarks/bench_segmentation.py builds it (oracle extractor,
``--frames`` frames at 320x240, ``--iters-new`` / ``--iters-window`` iterations per keyframe) or read back from
``--cache DIR`` (one pickled MapSnapshot per room and setting; mapping a room takes minutes on 2 CPU cores). Every
query of the query set (benchmarks/object_queries.json: several phrasings per class, and phrases for classes absent
from every synthetic room) runs three ways: fixed threshold 0.6, adaptive with the offline judge, adaptive with the
ORACLE judge (upper bound; it reads the GT instance mask of the queried class, as in bench_segmentation). Returned
objects are matched to the GT instances of the queried class by 3D oriented-box IoU >= 0.25 (and, reported
separately, by centre distance <= 0.3 m): instance precision / recall / F1 per query, AP@0.25 per class over the
object confidences (objects of all phrasings of a class pooled, per room), and for absent-class queries the number
of returned objects (false positives per query; ``absent_fp_rate`` = mean count per absent query, and
``absent_any_rate`` = fraction of absent queries returning anything).

A held-out check follows (``--heldout-seeds``, default rooms 11 and 12, and
benchmarks/object_queries_heldout.json: other everyday words for the same classes and other absent classes; no
setting of the query was chosen on them), scored the same way for the fixed and the offline adaptive method: how
far the figures of the tuned query set carry to words and rooms nobody looked at.

Prints per-query rows (stderr), then one JSON line (the last line of stdout) with ``fixed``, ``adaptive_offline``,
``adaptive_oracle`` (each ``object_f1``, ``ap25``, ``absent_fp_rate`` and more), ``heldout`` (the same figures per
method on the held-out rooms and words), ``adaptive_query_s`` and the settings.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import pickle  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from oracle_masks import gt_mask_fn  # noqa: E402

from opengs_fusion.datasets.synthetic import InstanceBox, SyntheticConfig, SyntheticSource  # noqa: E402
from opengs_fusion.eval.objects import (  # noqa: E402
    absent_false_positives,
    average_precision,
    best_overlap_labels,
    match_scores,
    match_scores_centre,
)
from opengs_fusion.map.snapshot import MapSnapshot  # noqa: E402
from opengs_fusion.mapping.mapper import Mapper, MapperConfig  # noqa: E402
from opengs_fusion.query import QueryEngine, QueryObject  # noqa: E402
from opengs_fusion.query.judges import OfflineJudge, OracleJudge  # noqa: E402
from opengs_fusion.semantics.oracle import OracleConfig, OracleExtractor  # noqa: E402

METHODS = ("fixed", "adaptive_offline", "adaptive_oracle")
QUERY_SET = Path(__file__).with_name("object_queries.json")
HELDOUT_SET = Path(__file__).with_name("object_queries_heldout.json")
HELDOUT_METHODS = ("fixed", "adaptive_offline")


@dataclasses.dataclass(frozen=True)
class MapSettings:
    """How a room is mapped (the cache key). Defaults: bench_segmentation.py's (reduced iterations for time)."""

    seed: int
    frames: int = 300
    iters_new: int = 2
    iters_window: int = 2

    def cache_name(self) -> str:
        return f"room_s{self.seed}_f{self.frames}_n{self.iters_new}_w{self.iters_window}.pkl"


def build_map(settings: MapSettings) -> tuple[MapSnapshot, float]:
    """Map one synthetic room (as bench_segmentation.map_room does); returns (snapshot, mapping seconds)."""
    cfg = dataclasses.replace(MapperConfig(), iters_new=settings.iters_new, iters_window=settings.iters_window)
    src = SyntheticSource(SyntheticConfig(seed=settings.seed, num_frames=settings.frames))
    ex = OracleExtractor(src.class_names, OracleConfig(seed=settings.seed))
    mapper = Mapper(cfg, semantics=ex)
    t = time.perf_counter()
    for f in src:
        mapper.step(f)
    return mapper.map.snapshot(), time.perf_counter() - t


def cached_map(settings: MapSettings, cache: Path | None) -> tuple[MapSnapshot, float]:
    """The room's snapshot from ``cache`` (pickle) when present, else :func:`build_map` (and store it there).

    Returns (snapshot, mapping seconds; 0 when read from the cache).
    """
    path = cache / settings.cache_name() if cache is not None else None
    if path is not None and path.is_file():
        with open(path, "rb") as f:
            return pickle.load(f), 0.0
    snap, secs = build_map(settings)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        with open(tmp, "wb") as f:
            pickle.dump(snap, f, protocol=pickle.HIGHEST_PROTOCOL)
        tmp.replace(path)
    return snap, secs


def load_query_set(path: Path = QUERY_SET) -> dict:
    """The query set: {"queries": [{"text", "classes", "kind"}], "absent": [{"text"}], "distractors": {...}}."""
    with open(path) as f:
        qs = json.load(f)
    for q in qs["queries"]:
        if not q["classes"]:
            raise ValueError(f"{path}: query {q['text']!r} names no class")
    return qs


def confidence_of(obj: QueryObject) -> float:
    """The object's confidence for AP ranking: ``confidence`` when the object carries one, else its ``score``."""
    c = getattr(obj, "confidence", None)
    return float(obj.score if c is None else c)


def fragments_per_instance(objects: list[QueryObject], gts: list[InstanceBox], grow: float = 0.1) -> list[int]:
    """For each GT instance: how many returned objects have their box centre inside its box grown by ``grow`` m."""
    out = []
    for g in gts:
        R = g.rotation()
        n = 0
        for o in objects:
            local = (np.asarray(o.box.center) - g.center) @ R
            n += int(np.all(np.abs(local) <= g.size / 2 + grow))
        out.append(n)
    return out


def gaussian_instances(snap: MapSnapshot, gt) -> np.ndarray:
    """int64 [N] GT instance id of each Gaussian: that of the nearest GT point within one voxel (0 = none)."""
    from scipy.spatial import cKDTree

    d, idx = cKDTree(np.asarray(gt.points, np.float64)).query(np.asarray(snap.gaussians.means, np.float64), k=1,
                                                              distance_upper_bound=snap.voxel_size)
    out = np.zeros(len(snap.gaussians), dtype=np.int64)
    ok = np.isfinite(d)
    out[ok] = np.asarray(gt.instance_ids, np.int64)[idx[ok]]
    return out


def composition(objects: list[QueryObject], g_inst: np.ndarray, instances: list[InstanceBox]) -> list[dict]:
    """Per object (diagnosis): its main GT instance (most of its Gaussians), that instance's class, the fraction
    of the object's Gaussians on it (purity) and the fraction of the instance's Gaussians in the object (cover)."""
    names = {i.id: i.class_name for i in instances}
    totals = np.bincount(g_inst, minlength=max(names) + 1)
    out = []
    for o in objects:
        ids = g_inst[o.gaussian_index]
        cnt = np.bincount(ids, minlength=totals.shape[0])
        cnt[0] = 0
        main = int(cnt.argmax())
        n = max(1, ids.size)
        out.append({"inst": main, "cls": names.get(main, "none") if cnt[main] else "none",
                    "purity": round(float(cnt[main]) / n, 2),
                    "cover": round(float(cnt[main]) / max(1, int(totals[main])), 2)})
    return out


def score_query(objects: list[QueryObject], instances: list[InstanceBox], classes: set[str],
                distractors: set[str]) -> dict:
    """One query's row: counts, precision/recall/F1 (box IoU >= 0.25 and centre distance), AP@0.25, and what
    each returned box lies on (diagnosis)."""
    objs = [i for i in instances if i.is_object]
    gts = [i for i in objs if i.class_name in classes]
    boxes = [o.box for o in objects]
    conf = np.array([confidence_of(o) for o in objects], dtype=np.float64)
    m = match_scores(boxes, gts)
    mc = match_scores_centre(boxes, gts)
    on = best_overlap_labels(boxes, objs, [i.class_name for i in objs])
    return {
        "num_objects": len(objects), "num_gt": len(gts), "tp": m.tp,
        "precision": m.precision, "recall": m.recall, "f1": m.f1, "f1_centre": mc.f1,
        "ap25": average_precision(conf, boxes, gts) if gts else None,
        "ap25_by_score": average_precision(np.array([o.score for o in objects]), boxes, gts) if gts else None,
        "on": on, "confidence": [round(float(c), 3) for c in conf],
        "num_gaussians": [int(o.gaussian_index.size) for o in objects],
        "fragments": fragments_per_instance(objects, gts),
        "distractor_hits": sum(1 for x in on if x in distractors), "has_distractor": bool(distractors),
    }


def query_engines(ex: OracleExtractor, src: SyntheticSource, class_ids: list[int], gt) -> dict[str, tuple]:
    """method -> (engine, mode) for one query (the oracle judge depends on the queried classes)."""
    offline = QueryEngine(ex.text_encoder, OfflineJudge())
    oracle = QueryEngine(ex.text_encoder,
                         OracleJudge(gt_mask_fn(src, class_ids, gt.points, gt.instance_ids, gt.class_ids)))
    return {"fixed": (offline, "fixed"), "adaptive_offline": (offline, "adaptive"),
            "adaptive_oracle": (oracle, "adaptive")}


def evaluate_room(seed: int, snap: MapSnapshot, qset: dict, methods: tuple[str, ...] = METHODS) -> list[dict]:
    """Every query of ``qset`` on one room's map, by every method: a list of rows (see :func:`score_query`)."""
    src = SyntheticSource(SyntheticConfig(seed=seed, num_frames=300))
    ex = OracleExtractor(src.class_names, OracleConfig(seed=seed))
    gt = src.gt_points()
    g_inst = gaussian_instances(snap, gt)
    names = src.class_names
    rows = []
    items = [(q, True) for q in qset["queries"]] + [({**q, "classes": []}, False) for q in qset["absent"]]
    for q, present in items:
        classes = set(q["classes"])
        distractors = {qset["distractors"][c] for c in classes if c in qset["distractors"]} - classes
        engines = query_engines(ex, src, [names.index(c) for c in classes], gt)
        for m in methods:
            eng, mode = engines[m]
            t = time.perf_counter()
            res = eng.query(snap, q["text"], mode=mode, threshold=0.6 if mode == "fixed" else None)
            secs = time.perf_counter() - t
            row = {"seed": seed, "method": m, "query": q["text"], "classes": sorted(classes), "present": present,
                   "kind": q.get("kind", "absent"), "query_s": round(secs, 3),
                   **score_query(res.objects, src.instances, classes, distractors),
                   "parts": composition(res.objects, g_inst, src.instances), "timings": res.timings}
            reason = getattr(res, "reason", None)
            if reason:
                row["reason"] = reason
            rows.append(row)
            print(json.dumps({k: row[k] for k in ("seed", "method", "query", "num_objects", "num_gt", "tp", "f1",
                                                  "ap25", "on", "confidence")}), file=sys.stderr, flush=True)
    return rows


def summarize(rows: list[dict], method: str) -> dict:
    """Means over the rows of one method: object_f1 / precision / recall / f1_centre / ap25 over present-class
    queries, absent_fp_rate and absent_any_rate over absent-class queries, distractor_fp_rate over queries of a
    class with a distractor, objects_per_instance = returned objects / GT instances over present queries."""
    pres = [r for r in rows if r["method"] == method and r["present"]]
    absn = [r for r in rows if r["method"] == method and not r["present"]]
    dis = [r for r in pres if r["has_distractor"]]
    fp_rate, any_rate = absent_false_positives([r["num_objects"] for r in absn])
    aps = [r["ap25"] for r in pres if r["ap25"] is not None]
    aps_s = [r["ap25_by_score"] for r in pres if r.get("ap25_by_score") is not None]

    def mean(key: str) -> float:
        return round(float(np.mean([r[key] for r in pres])), 4) if pres else 0.0

    return {
        "object_f1": mean("f1"), "precision": mean("precision"), "recall": mean("recall"),
        "f1_centre": mean("f1_centre"), "ap25": round(float(np.mean(aps)), 4) if aps else 0.0,
        "ap25_by_score": round(float(np.mean(aps_s)), 4) if aps_s else 0.0,
        "absent_fp_rate": round(fp_rate, 4), "absent_any_rate": round(any_rate, 4),
        "distractor_fp_rate": round(float(np.mean([r["distractor_hits"] for r in dis])), 4) if dis else 0.0,
        "objects_per_instance": round(sum(r["num_objects"] for r in pres) / max(1, sum(r["num_gt"] for r in pres)),
                                      3),
        "query_s": round(float(np.mean([r["query_s"] for r in pres + absn])), 3) if pres + absn else 0.0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--iters-new", type=int, default=2)
    ap.add_argument("--iters-window", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=None, help="folder of cached room maps (read, and written)")
    ap.add_argument("--map-only", action="store_true", help="only build / cache the maps")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--queries", type=Path, default=QUERY_SET)
    ap.add_argument("--heldout-seeds", default="11,12",
                    help="rooms for the held-out check ('' skips it): words and rooms no setting was tuned on")
    ap.add_argument("--heldout-queries", type=Path, default=HELDOUT_SET)
    ap.add_argument("--dump", type=Path, default=None, help="write every per-query row to this JSON file")
    args = ap.parse_args()
    methods = tuple(m for m in args.methods.split(",") if m)
    qset = load_query_set(args.queries)
    rows: list[dict] = []
    map_s = {}
    for seed in [int(s) for s in args.seeds.split(",")]:
        st = MapSettings(seed, args.frames, args.iters_new, args.iters_window)
        snap, secs = cached_map(st, args.cache)
        map_s[seed] = round(secs, 1)
        print(json.dumps({"seed": seed, "map_s": round(secs, 1), "gaussians": len(snap.gaussians)}),
              file=sys.stderr, flush=True)
        if not args.map_only:
            rows += evaluate_room(seed, snap, qset, methods)
    held_methods = tuple(m for m in methods if m in HELDOUT_METHODS)
    held_seeds = [int(s) for s in args.heldout_seeds.split(",") if s.strip()]
    held_qset = load_query_set(args.heldout_queries) if held_seeds and held_methods else None
    held_rows: list[dict] = []
    for seed in held_seeds if held_qset is not None else []:
        snap, secs = cached_map(MapSettings(seed, args.frames, args.iters_new, args.iters_window), args.cache)
        map_s[seed] = round(secs, 1)
        if not args.map_only:
            held_rows += [{**r, "heldout": True} for r in evaluate_room(seed, snap, held_qset, held_methods)]
    if args.map_only:
        return
    if args.dump is not None:
        args.dump.write_text(json.dumps(rows + held_rows, indent=1))
    out: dict[str, object] = {m: summarize(rows, m) for m in methods}
    if held_rows:
        out["heldout"] = {m: summarize(held_rows, m) for m in held_methods}
    if "adaptive_offline" in methods:
        out["adaptive_query_s"] = out["adaptive_offline"]["query_s"]  # type: ignore[index]
    out["settings"] = {"seeds": args.seeds, "frames": args.frames, "size": "320x240", "iters_new": args.iters_new,
                       "iters_window": args.iters_window, "queries": len(qset["queries"]),
                       "absent_queries": len(qset["absent"]), "heldout_seeds": args.heldout_seeds,
                       "heldout_queries": len(held_qset["queries"]) if held_qset else 0, "map_s": map_s}
    print("| method | object F1 | AP@0.25 | absent FP/query | objects/instance |\n|---|---|---|---|---|")
    for m in methods:
        s = out[m]
        print(f"| {m} | {s['object_f1']:.3f} | {s['ap25']:.3f} | {s['absent_fp_rate']:.2f} | "  # type: ignore[index]
              f"{s['objects_per_instance']:.2f} |")  # type: ignore[index]
    for m, s in (out.get("heldout") or {}).items():  # type: ignore[union-attr]
        print(f"| {m}, held-out | {s['object_f1']:.3f} | {s['ap25']:.3f} | {s['absent_fp_rate']:.2f} | "
              f"{s['objects_per_instance']:.2f} |")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
