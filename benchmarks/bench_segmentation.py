"""3D open-vocabulary segmentation benchmark on synthetic rooms (paper Table I / IV protocol, eval.segmentation).

Per room (``--seeds``): map with the oracle extractor (``--frames`` frames at 320x240, ``--iters-new`` /
``--iters-window`` iterations per keyframe: reduced for time, recorded in the JSON), link GT points to their nearest
Gaussian within one voxel, query every GT class present (>= 50 GT points) by name, one query at a time, and
score: fixed threshold 0.6, adaptive with the offline judge, adaptive with the ORACLE judge (upper bound: it reads
the GT instance mask rendered from the keyframe pose for the GT instance of the query's class nearest the
cluster). Also: the voxel-size ablation (5 cm vs 10 cm TSDF voxels, first seed), similarity latency over 50k / 200k
/ 1M semantic voxels at D = 384 and 512 (pre-normalised float32 matrix cached per snapshot, one GEMV + min-max per
query, as QueryEngine does), and the whole adaptive query (offline judge) on the room.

Prints a markdown table, then one JSON line with ``fixed``, ``adaptive_offline``, ``adaptive_oracle`` (miou, macc in
percent), ``similarity_ms_200k`` and ``adaptive_query_s``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource  # noqa: E402
from opengs_fusion.eval.protocol import METHODS, LabelledPoints, score_methods  # noqa: E402
from opengs_fusion.eval.segmentation import PointLink  # noqa: E402
from opengs_fusion.map.snapshot import MapSnapshot  # noqa: E402
from opengs_fusion.map.tsdf import TSDFConfig  # noqa: E402
from opengs_fusion.mapping.mapper import Mapper, MapperConfig  # noqa: E402
from opengs_fusion.query.similarity import cosine_similarity, minmax, normalized_embeddings  # noqa: E402
from opengs_fusion.semantics.oracle import OracleConfig, OracleExtractor  # noqa: E402


def map_room(seed: int, frames: int, cfg: MapperConfig) -> tuple[SyntheticSource, MapSnapshot, OracleExtractor, float]:
    src = SyntheticSource(SyntheticConfig(seed=seed, num_frames=frames))
    ex = OracleExtractor(src.class_names, OracleConfig(seed=seed))
    mapper = Mapper(cfg, semantics=ex)
    t = time.perf_counter()
    for f in src:
        mapper.step(f)
    return src, mapper.map.snapshot(), ex, time.perf_counter() - t


def evaluate_room(src: SyntheticSource, snap: MapSnapshot, ex: OracleExtractor,
                  methods: tuple[str, ...] = METHODS) -> tuple[dict, PointLink, dict]:
    """The library protocol (opengs_fusion.eval.protocol.score_methods) on one mapped room."""
    gt = src.gt_points()
    labelled = LabelledPoints(gt.points, gt.class_ids, src.class_names, gt.instance_ids,
                              lambda K, T, w, h: src.render_view(K, T, w, h).instance)
    res = score_methods(snap, ex.text_encoder, labelled, methods)
    return res.scores, res.link, res.query_seconds


def similarity_latency(n: int, d: int, reps: int = 5) -> float:
    rng = np.random.default_rng(0)
    emb = rng.standard_normal((n, d)).astype(np.float16)
    unit = normalized_embeddings(emb)  # cached per snapshot by QueryEngine
    q = rng.standard_normal(d).astype(np.float32)
    minmax(cosine_similarity(unit, q))
    t = time.perf_counter()
    for _ in range(reps):
        minmax(cosine_similarity(unit, q))
    return (time.perf_counter() - t) / reps * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--iters-new", type=int, default=2)
    ap.add_argument("--iters-window", type=int, default=2)
    ap.add_argument("--no-ablation", action="store_true")
    ap.add_argument("--quick", action="store_true", help="room 0 only, 150 frames, no ablation (a before/after check)")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.frames, args.no_ablation = "0", 150, True
    cfg = dataclasses.replace(MapperConfig(), iters_new=args.iters_new, iters_window=args.iters_window)

    rows = []
    agg: dict[str, list] = {m: [] for m in METHODS}
    qtimes: dict[str, list[float]] = {m: [] for m in METHODS}
    first = None
    for seed in [int(s) for s in args.seeds.split(",")]:
        src, snap, ex, map_s = map_room(seed, args.frames, cfg)
        if first is None:
            first = (src, snap, ex)
        scores, link, qt = evaluate_room(src, snap, ex)
        for m in METHODS:
            agg[m].append(scores[m])
            qtimes[m].append(qt[m])
        rows.append({"seed": seed, "map_s": round(map_s, 1), "gt_coverage": round(link.coverage, 3),
                     **{m: scores[m].to_json(src.class_names) for m in METHODS}})
        print(json.dumps({"seed": seed, **{m: [rows[-1][m]["miou"], rows[-1][m]["macc"]] for m in METHODS}}),
              file=sys.stderr, flush=True)

    def mean_of(m: str) -> dict:
        return {"miou": round(100 * float(np.mean([s.miou for s in agg[m]])), 2),
                "macc": round(100 * float(np.mean([s.macc for s in agg[m]])), 2)}

    out: dict[str, object] = {m: mean_of(m) for m in METHODS}
    out["settings"] = {"seeds": args.seeds, "frames": args.frames, "size": "320x240",
                       "iters_new": args.iters_new, "iters_window": args.iters_window,
                       "note": "reduced optimisation iterations for time; geometry/semantics fusion unchanged"}

    ablation = {}
    if not args.no_ablation and first is not None:
        seed0 = int(args.seeds.split(",")[0])
        for vs in (0.05, 0.10):
            c = dataclasses.replace(cfg, tsdf=TSDFConfig(voxel_size=vs, truncation=0.07 * vs / 0.05))
            src, snap, ex, _ = map_room(seed0, args.frames, c)
            sc, _, _ = evaluate_room(src, snap, ex, ("fixed", "adaptive_offline"))
            ablation[f"{int(round(vs * 100))}cm"] = {m: {"miou": round(100 * sc[m].miou, 2),
                                                         "macc": round(100 * sc[m].macc, 2)} for m in sc}
        out["voxel_ablation"] = ablation

    lat = {f"similarity_ms_{k}_d{d}": round(similarity_latency(n, d), 2)
           for k, n in (("50k", 50_000), ("200k", 200_000), ("1m", 1_000_000)) for d in (384, 512)}
    out.update(lat)
    out["similarity_ms_200k"] = max(lat["similarity_ms_200k_d384"], lat["similarity_ms_200k_d512"])
    out["adaptive_query_s"] = round(float(np.mean(qtimes["adaptive_offline"])), 3)
    out["adaptive_oracle_query_s"] = round(float(np.mean(qtimes["adaptive_oracle"])), 3)
    out["per_seed"] = rows
    f, a, o = (out[m] for m in METHODS)
    out["targets"] = {"offline>=fixed+10": a["miou"] >= f["miou"] + 10,  # type: ignore[index]
                      "oracle>=fixed+15": o["miou"] >= f["miou"] + 15,  # type: ignore[index]
                      "similarity_200k<=20ms": out["similarity_ms_200k"] <= 20,  # type: ignore[operator]
                      "adaptive_query<=3s": out["adaptive_query_s"] <= 3}  # type: ignore[operator]

    print("| method | mIoU | mAcc |\n|---|---|---|")
    for m in METHODS:
        print(f"| {m} | {out[m]['miou']:.2f} | {out[m]['macc']:.2f} |")  # type: ignore[index]
    for k, v in ablation.items():
        print(f"| fixed @{k} | {v['fixed']['miou']:.2f} | {v['fixed']['macc']:.2f} |")
        print(f"| adaptive_offline @{k} | {v['adaptive_offline']['miou']:.2f} | {v['adaptive_offline']['macc']:.2f} |")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
