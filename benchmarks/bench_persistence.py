"""Persistence figures: checkpoint save/load of a 300-frame-sized map and 3DGS PLY export/import of 300k Gaussians.

The map is built by hand at the size the 300-frame synthetic room produces (mapping it with optimisation would
take far longer than the persistence it measures): a box room 6 x 5 x 3 m TSDF-fused from 300 analytically
rendered 320x240 depth frames, 30 keyframes with rgb / depth / region labels / 384-D region embeddings, ~100k
Gaussians with Adam moments, ~50k semantic voxels at D = 384. Prints one JSON line last.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from opengs_fusion.io.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from opengs_fusion.io.ply import read_splats_ply, write_splats_ply  # noqa: E402
from opengs_fusion.map.gaussians import PARAMS  # noqa: E402
from opengs_fusion.map.hybrid import HybridMap  # noqa: E402
from opengs_fusion.map.snapshot import GaussianArrays, KeyframeInfo  # noqa: E402
from opengs_fusion.mapping.mapper import Mapper, MapperConfig  # noqa: E402

W, H, FRAMES, KEYFRAMES, N_GAUSS, D = 320, 240, 300, 30, 100_000, 384
ROOM = np.array([6.0, 5.0, 3.0])
K = np.array([[250.0, 0, W / 2 - 0.5], [0, 250.0, H / 2 - 0.5], [0, 0, 1]])


def pose(i: int) -> np.ndarray:
    """Camera-to-world on a circle in the room, looking outwards-ish, slowly turning (OpenCV axes)."""
    a = 2 * np.pi * i / FRAMES
    c = ROOM / 2 + np.array([1.2 * np.cos(a), 1.0 * np.sin(a), -0.2])
    yaw = a + 0.6
    fwd = np.array([np.cos(yaw), np.sin(yaw), -0.1])
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, fwd], 1)
    T[:3, 3] = c
    return T


def render_depth(T: np.ndarray) -> np.ndarray:
    """Depth (z along the optical axis, metres) of the inside of the room box from T_wc."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    d = rays_c @ T[:3, :3].T
    o = T[:3, 3]
    with np.errstate(divide="ignore"):
        t_hi = np.where(d > 0, (ROOM - o) / d, np.inf)
        t_lo = np.where(d < 0, (0 - o) / d, np.inf)
    t = np.minimum(t_hi, t_lo).min(-1)  # ray parameter = z depth since rays_c has z = 1
    return t.astype(np.float32)


def surface_points(n: int, rng: np.random.Generator) -> np.ndarray:
    """Uniform points on the room's six faces."""
    areas = np.array([ROOM[1] * ROOM[2]] * 2 + [ROOM[0] * ROOM[2]] * 2 + [ROOM[0] * ROOM[1]] * 2)
    face = rng.choice(6, n, p=areas / areas.sum())
    p = rng.uniform(0, 1, (n, 3)) * ROOM
    axis = face // 2
    p[np.arange(n), axis] = np.where(face % 2 == 0, 0.0, ROOM[axis])
    return p.astype(np.float32)


def build() -> tuple[HybridMap, Mapper, float]:
    rng = np.random.default_rng(0)
    cfg = MapperConfig()
    mapper = Mapper(cfg)
    h = mapper.map
    t0 = time.perf_counter()
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    for i in range(FRAMES):
        T = pose(i)
        depth = render_depth(T)
        h.integrate(depth, K, T, rgb)
        if i % (FRAMES // KEYFRAMES) == 0:
            h.add_keyframe(KeyframeInfo(
                frame_index=i, T_wc=T, K=K.copy(), width=W, height=H, depth=depth,
                region_labels=rng.integers(0, 21, (H, W)).astype(np.int32),
                region_embeddings=rng.normal(size=(20, D)).astype(np.float16),
                region_confidences=rng.uniform(0.5, 1, 20).astype(np.float32), rgb=rgb.copy()))
    build_tsdf_s = time.perf_counter() - t0
    m = surface_points(N_GAUSS, rng)
    q = rng.normal(size=(N_GAUSS, 4)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    with h.mutate():
        h.add_gaussians(m, q, rng.uniform(0.01, 0.05, (N_GAUSS, 3)), np.full(N_GAUSS, 0.5),
                        rng.uniform(0, 1, (N_GAUSS, 3)), h.voxel_ids(m),
                        rng.integers(0, KEYFRAMES, N_GAUSS).astype(np.int32))
        # Adam moments of a map that has been optimised for a while (the checkpoint stores them)
        state = h.gaussians.export_state()
        for k in PARAMS:
            state["exp_avg"][k] = rng.standard_normal(state["params"][k].shape).astype(np.float32)
            state["exp_avg_sq"][k] = rng.uniform(0, 1, state["params"][k].shape).astype(np.float32)
        state["adam_steps"] = 600
        h.gaussians.import_state(state)
    sp = surface_points(200_000, rng)
    h.fuse_semantics(h.voxel_ids(sp), rng.normal(size=(len(sp), D)).astype(np.float16), np.ones(len(sp)))
    mapper.frames_seen = FRAMES
    return h, mapper, build_tsdf_s


def main() -> int:
    torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))
    h, mapper, build_tsdf_s = build()
    stats = h.stats()
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "room.ogsf"
        save_checkpoint(p, h, mapper_config=mapper.config, mapper_state=mapper.state())  # warm-up (page cache)
        t = time.perf_counter()
        nbytes = save_checkpoint(p, h, mapper_config=mapper.config, mapper_state=mapper.state())
        save_s = time.perf_counter() - t
        t = time.perf_counter()
        ck = load_checkpoint(p)
        load_s = time.perf_counter() - t
        assert ck.hmap.stats()["gaussians"] == stats["gaussians"]
        rng = np.random.default_rng(1)
        n = 300_000
        qq = rng.normal(size=(n, 4)).astype(np.float32)
        qq /= np.linalg.norm(qq, axis=1, keepdims=True)
        g = GaussianArrays(
            ids=np.arange(n, dtype=np.int64), means=surface_points(n, rng), quats=qq,
            scales=rng.uniform(0.01, 0.05, (n, 3)).astype(np.float32),
            opacities=rng.uniform(0.05, 0.95, n).astype(np.float32),
            colors=rng.uniform(0, 1, (n, 3)).astype(np.float32), voxel_ids=np.zeros(n, np.int64),
            keyframes=np.zeros(n, np.int32))
        ply = Path(d) / "splats.ply"
        t = time.perf_counter()
        write_splats_ply(ply, g)
        export_s = time.perf_counter() - t
        t = time.perf_counter()
        back = read_splats_ply(ply)
        import_s = time.perf_counter() - t
        err = float(np.abs(back.means - g.means).max())
        ply_bytes = ply.stat().st_size
    out = {
        "map": "hand-built (box room, 300 analytic depth frames; not the mapper on SyntheticSource)",
        "frames": FRAMES, "resolution": [W, H], "keyframes": stats["keyframes"], "gaussians": stats["gaussians"],
        "semantic_voxels": stats["semantic_voxels"], "embedding_dim": D, "tsdf_blocks": stats["tsdf_blocks"],
        "build_tsdf_s": round(build_tsdf_s, 2), "save_s": round(save_s, 3), "load_s": round(load_s, 3),
        "checkpoint_bytes": nbytes, "export_300k_s": round(export_s, 3), "import_300k_s": round(import_s, 3),
        "ply_300k_bytes": ply_bytes, "ply_roundtrip_max_err": err,
        "targets": {"save_s": 2.0, "load_s": 2.0, "export_300k_s": 1.0},
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
