"""TSDF + semantic integration vs bare Open3D VoxelBlockGrid integration, on the same frames in the same run.

"ours" = HybridMap.integrate on every frame (Open3D integration + weight cap on the touched blocks) plus, on every
10th frame (a keyframe), back-projection of the downsampled depth, the TSDF gate lookup and the eq. (4) fusion of
each point's region embedding into the semantic store (regions precomputed by the oracle extractor, so extraction
time is not counted: it is a property of the extractor, reported by bench_semantics). "open3d" = the same
VoxelBlockGrid configuration (tsdf, weight, colour), `compute_unique_block_coordinates` + `integrate` only.

Prints one JSON line last: ours_ms_per_frame, open3d_ms_per_frame, ratio (synthetic 320x240), and the same for the
7-Scenes sample at 640x480 when ../shared/data is present, plus frames/s, semantic voxels and peak RSS.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import open3d as o3d  # noqa: E402
import open3d.core as o3c  # noqa: E402

from opengs_fusion.eval.resources import peak_rss_mb  # noqa: E402
from opengs_fusion.map.hybrid import HybridMap  # noqa: E402
from opengs_fusion.map.tsdf import TSDFConfig  # noqa: E402
from opengs_fusion.mapping.densify import backproject  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SEVEN = REPO.parent / "shared" / "data" / "7scenes_redkitchen"
KEYFRAME_EVERY = 10
DOWNSAMPLE = 8


def bare_open3d(frames, cfg: TSDFConfig) -> float:
    """Seconds per frame of plain VoxelBlockGrid integration."""
    dev = o3c.Device(cfg.device)
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=cfg.voxel_size,
        block_resolution=cfg.block_resolution,
        block_count=cfg.initial_blocks,
        device=dev,
    )
    mult = cfg.truncation / cfg.voxel_size
    t0 = time.perf_counter()
    for f in frames:
        depth = o3d.t.geometry.Image(o3c.Tensor(f.depth))
        col = o3d.t.geometry.Image(o3c.Tensor(f.rgb.astype(np.float32) / 255.0))
        intr = o3c.Tensor(f.K)
        extr = o3c.Tensor(np.linalg.inv(f.T_wc))
        blocks = vbg.compute_unique_block_coordinates(depth, intr, extr, 1.0, cfg.depth_max, mult)
        vbg.integrate(blocks, depth, col, intr, intr, extr, 1.0, cfg.depth_max, mult)
    return (time.perf_counter() - t0) / len(frames)


def ours(frames, regions, cfg: TSDFConfig) -> tuple[float, int]:
    """Seconds per frame of our TSDF + semantic integration; also the number of semantic voxels."""
    m = HybridMap(cfg)
    gamma = 0.5 * cfg.truncation
    t0 = time.perf_counter()
    for i, f in enumerate(frames):
        m.integrate(f.depth, f.K, f.T_wc, f.rgb)
        if i % KEYFRAME_EVERY == 0 and regions is not None:
            pts = backproject(f.depth, f.rgb, f.K, f.T_wc, DOWNSAMPLE)
            look = m.lookup(pts.points)
            gate = (np.abs(look.tsdf) <= gamma) & (look.weight >= 1)
            ok, rows = regions[i].pixel_regions(pts.v[gate], pts.u[gate])
            m.fuse_region_semantics(m.voxel_ids(pts.points[gate][ok]), rows, regions[i].confidences[rows],
                                    regions[i].embeddings)
    return (time.perf_counter() - t0) / len(frames), len(m.semantics)


def constant_regions(frames, dim: int = 512):
    """One region per frame covering every pixel, a random unit embedding (for data without labels)."""
    from opengs_fusion.semantics.base import RegionSet

    rng = np.random.default_rng(0)
    out = {}
    for i, f in enumerate(frames):
        if i % KEYFRAME_EVERY:
            continue
        e = rng.normal(size=(1, dim)).astype(np.float32)
        e /= np.linalg.norm(e)
        out[i] = RegionSet(np.ones(f.depth.shape, np.int32), e.astype(np.float16), np.ones(1, np.float32))
    return out


def measure(frames, regions, cfg, repeats: int = 3) -> dict:
    # interleave and take the best of a few runs: the machine is shared
    o3d_s, ours_s, nsem = [], [], 0
    for _ in range(repeats):
        o3d_s.append(bare_open3d(frames, cfg))
        s, nsem = ours(frames, regions, cfg)
        ours_s.append(s)
    o, b = min(ours_s), min(o3d_s)
    return {
        "ours_ms_per_frame": round(o * 1000, 3),
        "open3d_ms_per_frame": round(b * 1000, 3),
        "ratio": round(o / b, 3),
        "ours_fps": round(1 / o, 1),
        "semantic_voxels": nsem,
        "frames": len(frames),
    }


def main() -> int:
    from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource
    from opengs_fusion.semantics.oracle import OracleExtractor

    cfg = TSDFConfig()
    quick = "--quick" in sys.argv  # 100 frames (a before/after check)
    src = SyntheticSource(SyntheticConfig(num_frames=100 if quick else 300, width=320, height=240))
    frames = list(src)
    oracle = OracleExtractor(src.class_names)
    regions = {i: oracle.extract(f) for i, f in enumerate(frames) if i % KEYFRAME_EVERY == 0}
    out: dict = {"synthetic": measure(frames, regions, cfg)}
    out.update({k: out["synthetic"][k] for k in ("ours_ms_per_frame", "open3d_ms_per_frame", "ratio")})
    if SEVEN.is_dir() and not quick:
        from opengs_fusion.datasets.sevenscenes import SevenScenesSource

        seven = list(SevenScenesSource(SEVEN))
        out["7scenes"] = measure(seven, constant_regions(seven), cfg, repeats=2)
    else:
        out["7scenes"] = f"skipped: {SEVEN} not present"
    out["peak_rss_mb"] = round(peak_rss_mb(), 1)
    out["target_ratio"] = 1.3
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
