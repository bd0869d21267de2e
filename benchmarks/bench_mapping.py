"""End-to-end mapping benchmark (issue 3): FPS, PSNR, SSIM, depth L1, Gaussian count, peak RSS.

Runs, with the default MapperConfig for each format (no semantics):
- the synthetic room (300 frames, 320x240);
- the 7-Scenes RedKitchen sample (../shared/data, 300 real Kinect frames), when present, resized to 320x240 (the
  native 640x480 is supported; the resize keeps the run inside the benchmark's time budget on 2 cores);
- the TSDF-gating ablation on the synthetic room with Kinect-like depth noise (axial noise, dropped and flying pixels
  along edges): gating on vs off, scored on the keyframes and on 30 held-out frames that are not mapped;
- the optional global refinement (after the last frame), reported separately from the online figures.
Metrics are computed on the keyframes (training views) with depth > 0, after mapping. LPIPS is skipped (no local
weights; none can be downloaded here).

Prints one JSON line last with keys synthetic, 7scenes (each with fps, psnr, ssim, depth_l1_cm, gaussians), gating
(on/off with psnr and gaussians), refined and peak_rss_mb.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import torch  # noqa: E402

from opengs_fusion.datasets.base import SourceOptions  # noqa: E402
from opengs_fusion.eval.metrics import evaluate_views  # noqa: E402
from opengs_fusion.eval.resources import peak_rss_mb  # noqa: E402
from opengs_fusion.mapping.mapper import Mapper, MapperConfig  # noqa: E402
from opengs_fusion.render.api import RasterSettings  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SEVEN = REPO.parent / "shared" / "data" / "7scenes_redkitchen"


def run(frames, config: MapperConfig, refine: int = 0, heldout: list | None = None) -> dict:
    """Map ``frames`` and score the keyframes (training views); ``heldout`` frames (not mapped) are scored too."""
    mapper = Mapper(config)
    t0 = time.perf_counter()
    for f in frames:
        mapper.step(f)
    elapsed = time.perf_counter() - t0
    views = [(k.rgb, k.depth, k.K, k.T_wc) for k in mapper.map.keyframes]
    settings = RasterSettings(depth_mode=config.depth_mode)  # score the depth the map was trained for
    m = evaluate_views(mapper.map, views, settings=settings)
    out = {
        "fps": round(len(frames) / elapsed, 2),
        "psnr": round(m.psnr, 2),
        "ssim": round(m.ssim, 4),
        "depth_l1_cm": round(m.depth_l1_cm, 2),
        "depth_l1_cm_normalized": round(m.depth_l1_cm_normalized, 2),
        "alpha_mean": round(m.alpha_mean, 4),
        "gaussians": len(mapper.map.gaussians),
        "keyframes": len(mapper.map.keyframes),
        "frames": len(frames),
        "seconds": round(elapsed, 1),
        "lpips": m.note,
    }
    if heldout:
        h = evaluate_views(mapper.map, [(f.rgb, f.depth, f.K, f.T_wc) for f in heldout], settings=settings)
        out["heldout"] = {"views": len(heldout), "psnr": round(h.psnr, 2), "depth_l1_cm": round(h.depth_l1_cm, 2)}
    if refine:
        t1 = time.perf_counter()
        mapper.refine(refine)
        r = evaluate_views(mapper.map, views, settings=settings)
        out["refined"] = {"iterations": refine, "seconds": round(time.perf_counter() - t1, 1),
                          "psnr": round(r.psnr, 2), "ssim": round(r.ssim, 4), "depth_l1_cm": round(r.depth_l1_cm, 2),
                          "depth_l1_cm_normalized": round(r.depth_l1_cm_normalized, 2)}
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--refine", type=int, default=300, help="global refinement iterations (0 = skip)")
    ap.add_argument("--skip-ablation", action="store_true")
    ap.add_argument("--quick", action="store_true", help="60 frames, no refinement, no ablation (a before/after check)")
    args = ap.parse_args()
    if args.quick:
        args.frames, args.refine, args.skip_ablation = 60, 0, True
    torch.set_num_threads(2)
    from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource

    res: dict = {"threads": torch.get_num_threads()}
    syn = list(SyntheticSource(SyntheticConfig(num_frames=args.frames, width=320, height=240)))
    res["synthetic"] = run(syn, MapperConfig.for_format("synthetic"), refine=args.refine)
    del syn
    if SEVEN.is_dir():
        from opengs_fusion.datasets.sevenscenes import SevenScenesSource

        seven = list(SevenScenesSource(SEVEN, SourceOptions(max_frames=args.frames, resize=(320, 240))))
        res["7scenes"] = run(seven, MapperConfig.for_format("7scenes"))
        res["7scenes"]["resized_to"] = [320, 240]
        del seven
    else:
        res["7scenes"] = f"skipped: {SEVEN} not present"
    if not args.skip_ablation:
        noisy = list(SyntheticSource(SyntheticConfig(num_frames=args.frames, width=320, height=240, depth_noise=True)))
        # held-out views: every 10th frame, offset 5 (between keyframes), left out of the mapping; floaters from
        # flying pixels sit on their own pixel's ray in the keyframe that created them, other views show them
        held = set(range(5, len(noisy), 10))
        mapped = [f for i, f in enumerate(noisy) if i not in held]
        heldout = [noisy[i] for i in sorted(held)]
        base = MapperConfig.for_format("synthetic")
        g = {}
        for name, cfg in (("on", base), ("off", dataclasses.replace(base, tsdf_gating=False))):
            r = run(mapped, cfg, heldout=heldout)
            g[name] = {"psnr": r["psnr"], "gaussians": r["gaussians"], "depth_l1_cm": r["depth_l1_cm"],
                       "heldout_psnr": r["heldout"]["psnr"], "heldout_depth_l1_cm": r["heldout"]["depth_l1_cm"]}
        res["gating"] = {**g, "depth_noise": True, "heldout_views": len(heldout)}
    res["peak_rss_mb"] = round(peak_rss_mb(), 1)
    res["targets"] = {"synthetic_fps": 5, "synthetic_psnr": 32, "synthetic_depth_l1_cm": 1.0, "7scenes_psnr": 23}
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
