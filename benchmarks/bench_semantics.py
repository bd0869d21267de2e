"""Semantics benchmark: extraction cost, semantic-mapping FPS, bytes per semantic voxel, threshold headroom.

Figures (one JSON line last):

- ``oracle_ms_per_frame``: OracleExtractor.extract at 320x240 on synthetic frames (default OracleConfig).
- ``onnx_ms_per_frame``: SAM + CLIP ONNX path (SegmentClipExtractor) with the tiny generated models of
  tests/tiny_models.py (random weights: measures the pipeline's own overhead, not a real ViT).
- ``semantic_mapping_fps``: Mapper.step over the synthetic room (``--frames`` frames, 320x240, oracle extractor;
  ``mapper_iters`` in the JSON says which iterations were used: the MapperConfig defaults unless overridden).
- ``bytes_per_semantic_voxel``: SemanticVoxelStore.nbytes / len after mapping (D = 384, MiniLM), and
  ``bytes_per_semantic_voxel_d512`` on a synthetic 100k-voxel fill at D = 512 (target <= 1200).
- headroom (eval.segmentation.headroom): on the mapped room's semantic voxels with GT labels transferred within one
  voxel, mIoU of the best single global threshold vs each class's own best threshold (grid step 0.01, one
  class-name query per class with >= 20 labelled voxels): ``miou_global_best``, ``miou_per_class_best`` (percent),
  target per-class >= global + 10 at the default OracleConfig.

Usage: ``python benchmarks/bench_semantics.py [--frames 300] [--seeds 0,1,2] [--iters-new N --iters-window M]``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource  # noqa: E402
from opengs_fusion.eval.segmentation import headroom, voxel_labels  # noqa: E402
from opengs_fusion.map.semantic_store import SemanticVoxelStore  # noqa: E402
from opengs_fusion.map.snapshot import MapSnapshot  # noqa: E402
from opengs_fusion.map.voxels import voxel_centers  # noqa: E402
from opengs_fusion.mapping.mapper import Mapper, MapperConfig  # noqa: E402
from opengs_fusion.query.similarity import cosine_similarity, minmax, normalized_embeddings  # noqa: E402
from opengs_fusion.semantics.base import TextEncoder  # noqa: E402
from opengs_fusion.semantics.oracle import OracleConfig, OracleExtractor  # noqa: E402


def map_headroom(snap: MapSnapshot, source: SyntheticSource, encoder: TextEncoder, min_voxels: int = 20) -> dict:
    """Threshold headroom of class-name queries on a mapped synthetic room (fractions -> percent in the dict)."""
    gt = source.gt_points()
    vs = float(snap.voxel_size)
    lab = voxel_labels(voxel_centers(snap.semantics.voxel_ids, vs), gt.points, gt.class_ids, vs)
    unit = normalized_embeddings(snap.semantics.embeddings)
    classes = [int(c) for c in np.unique(lab[lab > 0]) if int((lab == c).sum()) >= min_voxels]
    names = [source.class_names[c] for c in classes]
    q = encoder.encode_text(names)
    sims = {c: minmax(cosine_similarity(unit, q[i])) for i, c in enumerate(classes)}
    h = headroom(sims, lab)
    return {
        "miou_global_best": round(100 * h.miou_global_best, 2),
        "global_threshold": round(h.global_threshold, 2),
        "miou_per_class_best": round(100 * h.miou_per_class_best, 2),
        "gap": round(100 * h.gap, 2),
        "miou_at_0.6": round(100 * h.miou_at[0.6], 2),
        "labelled_voxels": int((lab >= 0).sum()),
        "classes": len(classes),
    }


def bench_oracle(n: int = 20) -> float:
    src = SyntheticSource(SyntheticConfig(seed=0, num_frames=300))
    frames = [src.frame(i) for i in range(0, 300, 300 // n)][:n]
    ex = OracleExtractor(src.class_names)
    ex.extract(frames[0])  # warm-up: class embeddings
    t = time.perf_counter()
    for f in frames:
        ex.extract(f)
    return (time.perf_counter() - t) / len(frames) * 1e3


def bench_onnx(n: int = 5) -> float | None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    try:
        from tiny_models import build_tiny_clip, build_tiny_sam  # type: ignore[import-not-found]
    except Exception as e:  # noqa: BLE001 - report, don't crash the benchmark
        print(f"onnx path skipped: {type(e).__name__}: {e}", file=sys.stderr)
        return None
    from opengs_fusion.semantics.factory import build_extractor

    src = SyntheticSource(SyntheticConfig(seed=0, num_frames=300))
    frames = [src.frame(i) for i in range(0, 300, 300 // n)][:n]
    with tempfile.TemporaryDirectory() as d:
        clip = build_tiny_clip(Path(d) / "clip", dim=64)
        sam = build_tiny_sam(Path(d) / "sam")
        ex = build_extractor("onnx", clip_dir=clip, sam_dir=sam)
        ex.extract(frames[0])
        t = time.perf_counter()
        for f in frames:
            ex.extract(f)
        return (time.perf_counter() - t) / len(frames) * 1e3


def bytes_d512(n: int = 100_000) -> float:
    rng = np.random.default_rng(0)
    store = SemanticVoxelStore(dim=512)
    ids = np.arange(n, dtype=np.int64) * 7 + 11
    for chunk in np.array_split(np.arange(n), 10):
        emb = rng.standard_normal((chunk.size, 512)).astype(np.float16)
        store.fuse(ids[chunk], emb, np.ones(chunk.size, np.float32))
    return store.nbytes / len(store)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seeds", default="0,1,2", help="comma-separated room seeds for the headroom figure (mean)")
    ap.add_argument("--iters-new", type=int, default=None)
    ap.add_argument("--iters-window", type=int, default=None)
    ap.add_argument("--quick", action="store_true", help="room 0 only, 100 frames (a before/after check)")
    args = ap.parse_args()
    if args.quick:
        args.seeds, args.frames = "0", 100

    out: dict[str, object] = {"oracle_config": dataclasses.asdict(OracleConfig())}
    out["oracle_ms_per_frame"] = round(bench_oracle(), 2)
    onnx = bench_onnx()
    out["onnx_ms_per_frame"] = None if onnx is None else round(onnx, 2)
    out["onnx_model"] = "tests/tiny_models.py tiny CLIP (D=64, 32 px) + tiny SAM (64 px), random weights"

    overrides = {k: v for k, v in (("iters_new", args.iters_new), ("iters_window", args.iters_window)) if v is not None}
    cfg = dataclasses.replace(MapperConfig(), **overrides)
    out["mapper_iters"] = {"iters_new": cfg.iters_new, "iters_window": cfg.iters_window}
    per_seed = []
    fps = []
    bytes_per = None
    for seed in [int(s) for s in args.seeds.split(",")]:
        src = SyntheticSource(SyntheticConfig(seed=seed, num_frames=args.frames))
        ex = OracleExtractor(src.class_names, OracleConfig(seed=seed))
        mapper = Mapper(cfg, semantics=ex)
        t = time.perf_counter()
        for f in src:
            mapper.step(f)
        dt = time.perf_counter() - t
        fps.append(len(src) / dt)
        store = mapper.map.semantics
        if bytes_per is None:
            bytes_per = store.nbytes / max(len(store), 1)
        snap = mapper.map.snapshot()
        h = map_headroom(snap, src, ex.text_encoder)
        per_seed.append({"seed": seed, "fps": round(len(src) / dt, 2), "semantic_voxels": len(snap.semantics), **h})
        print(json.dumps(per_seed[-1]), file=sys.stderr, flush=True)
    out["frames"] = args.frames
    out["semantic_mapping_fps"] = round(float(np.mean(fps)), 2)
    out["bytes_per_semantic_voxel"] = round(float(bytes_per or 0.0), 1)
    out["bytes_per_semantic_voxel_d512"] = round(bytes_d512(), 1)
    out["miou_global_best"] = round(float(np.mean([p["miou_global_best"] for p in per_seed])), 2)
    out["miou_per_class_best"] = round(float(np.mean([p["miou_per_class_best"] for p in per_seed])), 2)
    out["headroom_gap"] = round(out["miou_per_class_best"] - out["miou_global_best"], 2)  # type: ignore[operator]
    out["per_seed"] = per_seed
    out["targets"] = {"semantic_mapping_fps>=4": out["semantic_mapping_fps"] >= 4,  # type: ignore[operator]
                      "bytes_d512<=1200": out["bytes_per_semantic_voxel_d512"] <= 1200,  # type: ignore[operator]
                      "gap>=10": out["headroom_gap"] >= 10}  # type: ignore[operator]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
