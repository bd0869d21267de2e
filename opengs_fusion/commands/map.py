"""``opengs-fusion map``: fuse a posed RGB-D sequence into a hybrid map and write mesh, checkpoint and summary.

Outputs in ``--out DIR``: ``mesh.ply`` (TSDF mesh), ``map.ckpt`` (the whole hybrid map; ``query``, ``export``,
``edit`` and ``--resume`` read it) and ``summary.json`` (counts, FPS, metrics).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from pathlib import Path

from opengs_fusion.datasets.base import DatasetError, SourceOptions

log = logging.getLogger(__name__)


def parse_size(text: str | None) -> tuple[int, int] | None:
    """'WxH' -> (W, H); None stays None."""
    if text is None:
        return None
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError as e:
        raise ValueError(f"--size/--resize must look like 320x240, got {text!r}") from e
    if w < 1 or h < 1:
        raise ValueError(f"--size/--resize must be positive, got {text!r}")
    return w, h


def add_arguments(p: argparse.ArgumentParser) -> None:
    from opengs_fusion.datasets.registry import FORMATS

    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--format", required=True, choices=FORMATS, help="dataset layout")
    p.add_argument("--out", required=True, help="output folder (mesh.ply, map.ckpt, summary.json)")
    p.add_argument("--stride", type=int, default=1, help="use every N-th frame")
    p.add_argument("--max-frames", type=int, default=None, help="stop after N frames")
    p.add_argument("--resize", default=None, help="resize frames to WxH")
    p.add_argument("--semantics", choices=("oracle", "onnx", "none"), default="none",
                   help="2D language embeddings: oracle (GT masks + MiniLM), onnx (SAM + CLIP folders), none")
    p.add_argument("--clip-dir", default=None, help="CLIP ONNX model folder (--semantics onnx)")
    p.add_argument("--sam-dir", default=None, help="SAM ONNX model folder (--semantics onnx)")
    p.add_argument("--keyframe-every", type=int, default=None, help="keyframe interval (default per format)")
    p.add_argument("--iters", type=int, default=None, help="optimisation iterations per keyframe (new + window)")
    p.add_argument("--refine", type=int, default=0, help="global refinement iterations after the last frame")
    p.add_argument("--no-gating", action="store_true", help="disable TSDF gating of new Gaussians (ablation)")
    p.add_argument("--resume", default=None, help="continue from a checkpoint written by an earlier run")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_semantics(kind: str, source: object, clip_dir: str | None = None, sam_dir: str | None = None):
    """The region extractor for ``--semantics`` (None for "none")."""
    if kind == "none":
        return None
    from opengs_fusion.semantics.factory import build_extractor

    class_names = getattr(source, "class_names", None)
    if kind == "oracle" and not class_names:
        raise ValueError(
            "--semantics oracle needs a source with instance masks and class names (e.g. --format synthetic)"
        )
    return build_extractor(kind, class_names=class_names, clip_dir=clip_dir, sam_dir=sam_dir)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from opengs_fusion.datasets.registry import open_source
    from opengs_fusion.mapping.mapper import Mapper, MapperConfig

    out = Path(args.out)
    opts = SourceOptions(stride=args.stride, max_frames=args.max_frames, resize=parse_size(args.resize))
    source = open_source(args.data, args.format, opts)
    semantics = build_semantics(args.semantics, source, args.clip_dir, args.sam_dir)

    skip = 0
    if args.resume:
        from opengs_fusion.io.checkpoint import load_checkpoint

        ck = load_checkpoint(args.resume)
        cfg = ck.mapper_config or MapperConfig.for_format(args.format)
        mapper = Mapper(cfg, semantics=semantics, hybrid_map=ck.hmap)
        if ck.mapper_state:
            mapper.load_state(ck.mapper_state)
        skip = mapper.frames_seen
        log.info("resuming from %s after %d frames", args.resume, skip)
    else:
        overrides: dict[str, object] = {"refine_iterations": args.refine, "tsdf_gating": not args.no_gating}
        if args.keyframe_every:
            overrides["keyframe_every"] = args.keyframe_every
        if args.iters is not None:
            base = MapperConfig()
            frac = base.iters_new / (base.iters_new + base.iters_window)
            overrides["iters_new"] = max(1, round(args.iters * frac))
            overrides["iters_window"] = max(0, args.iters - int(overrides["iters_new"]))  # type: ignore[arg-type]
        cfg = MapperConfig.for_format(args.format, **overrides)
        mapper = Mapper(cfg, semantics=semantics)

    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    n = 0
    bar = tqdm(total=len(source), desc="mapping", unit="frame", disable=args.no_progress)
    stopped: DatasetError | None = None
    try:
        for i, frame in enumerate(source):
            bar.update(1)
            if i < skip:
                continue
            info = mapper.step(frame)
            n += 1
            if info.keyframe:
                st = mapper.map.stats()
                bar.set_postfix(kf=st["keyframes"], gaussians=st["gaussians"], sem=st["semantic_voxels"])
    except DatasetError as e:
        # a frame that cannot be read mid-sequence: keep what was mapped (saved below, resumable), then report it
        stopped = e
        log.error("stopped after %d frames: %s", skip + n, e)
    bar.close()
    elapsed = time.perf_counter() - t0
    refine_loss = mapper.refine() if args.refine and stopped is None else None

    import open3d as o3d

    mesh = mapper.map.extract_mesh()
    o3d.io.write_triangle_mesh(str(out / "mesh.ply"), mesh)
    from opengs_fusion.io.checkpoint import save_checkpoint

    semantics_info = {"kind": args.semantics, "clip_dir": args.clip_dir, "sam_dir": args.sam_dir,
                      "dim": mapper.map.semantics.dim}
    save_checkpoint(out / "map.ckpt", mapper.map, mapper_config=mapper.config, mapper_state=mapper.state(),
                    extra={"semantics": semantics_info, "format": args.format, "data": str(args.data)})
    st = mapper.map.stats()
    summary = {
        "frames": n,
        "skipped_frames": int(getattr(source, "skipped", 0)),
        "seconds": round(elapsed, 3),
        "fps": round(n / elapsed, 3) if elapsed > 0 else None,
        **st,
        "mesh_triangles": len(mesh.triangles),
        "refine_loss": refine_loss,
        "config": dataclasses.asdict(mapper.config),
        "stopped_early": None if stopped is None else str(stopped),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    print(
        f"mapped {n} frames in {elapsed:.1f} s ({summary['fps']} FPS): {st['keyframes']} keyframes, "
        f"{st['gaussians']} Gaussians, {st['semantic_voxels']} semantic voxels, {len(mesh.triangles)} triangles "
        f"-> {out}"
    )
    if stopped is not None:
        raise DatasetError(f"{stopped}; the {skip + n} frames before it are saved in {out / 'map.ckpt'} "
                           f"(fix the frame, then map again with --resume)")
    return 0


__all__ = ["add_arguments", "run", "parse_size", "build_semantics"]
