"""Query similarity speed: cosine + min-max over V semantic voxels (D dims) and the Gaussian lookup.

Prints one JSON line: median milliseconds per query (after the per-snapshot cache is warm) for the voxel
similarity (matrix-vector product + min-max) and the Gaussian-through-voxel lookup, on the current torch/numpy
thread settings (target: <= 20 ms for 200k voxels x D=512 on 2 cores).

The sweep (``--sweep``, default on) times the current path (float16 rows + native kernel, ``new``) and the former
one (float32 unit-row copy + numpy GEMV, ``old_f32``) side by side at 50k / 200k / 1M voxels and D = 384 / 512,
in alternating blocks of repeats so machine load hits both alike; it also reports the max |cosine error| of each
against float64 and the bytes each path keeps per snapshot.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from opengs_fusion.query import native  # noqa: E402
from opengs_fusion.query.similarity import (  # noqa: E402
    cosine_similarity,
    gaussian_similarity,
    minmax,
    normalized_embeddings,
    voxel_lookup,
)
from opengs_fusion.semantics.base import l2_normalize  # noqa: E402


def _old_f32_unit(emb: np.ndarray) -> np.ndarray:
    """The former per-snapshot matrix: float32 [V, D] unit rows (block-wise, like the old l2_normalize)."""
    out = np.empty(emb.shape, dtype=np.float32)
    for i in range(0, emb.shape[0], 8192):
        out[i : i + 8192] = l2_normalize(emb[i : i + 8192].astype(np.float32), axis=1)
    return out


def sweep(sizes: list[int], dims: list[int], repeats: int, rounds: int = 3) -> dict:
    """{"V_D": {"new_ms", "old_f32_ms", "new_max_err", "old_max_err", "new_mb", "old_mb"}} (medians)."""
    res: dict = {}
    rng = np.random.default_rng(1)
    for d in dims:
        for v in sizes:
            emb = (rng.standard_normal((v, d)) / np.sqrt(d)).astype(np.float16)
            q = rng.standard_normal(d).astype(np.float32)
            new = normalized_embeddings(emb)
            old = _old_f32_unit(emb)
            idx = rng.choice(v, min(v, 20_000), replace=False)
            e64 = emb[idx].astype(np.float64)
            ref = e64 @ q / np.linalg.norm(e64, axis=1) / np.linalg.norm(q)
            err_new = float(np.abs(cosine_similarity(new, q)[idx] - ref).max())
            err_old = float(np.abs(cosine_similarity(old, q)[idx] - ref).max())
            t_new: list[float] = []
            t_old: list[float] = []
            for _ in range(rounds):  # blocks alternate: a call right after the other path's call would also time
                for mat, ts in ((new, t_new), (old, t_old)):  # the other's thread pool (OpenBLAS spins on 2 cores)
                    time.sleep(0.3)  # let the other path's pool threads stop spinning (OpenBLAS spins ~0.1 s)
                    minmax(cosine_similarity(mat, q))  # unrecorded warm-up of this block
                    for _ in range(repeats):
                        t0 = time.perf_counter()
                        minmax(cosine_similarity(mat, q))
                        ts.append((time.perf_counter() - t0) * 1e3)
            res[f"{v // 1000}k_{d}"] = {
                "new_ms": round(float(np.median(t_new)), 2),
                "old_f32_ms": round(float(np.median(t_old)), 2),
                "new_min_ms": round(float(np.min(t_new)), 2),
                "old_f32_min_ms": round(float(np.min(t_old)), 2),
                "new_max_err": float(f"{err_new:.2e}"),
                "old_max_err": float(f"{err_old:.2e}"),
                "new_mb": round(new.inv_norm.nbytes / 2**20, 1),
                "new_mb_if_copied": round(new.nbytes / 2**20, 1),
                "old_mb": round(old.nbytes / 2**20, 1),
            }
            print(json.dumps({f"{v // 1000}k_{d}": res[f"{v // 1000}k_{d}"]}), file=sys.stderr, flush=True)
            del emb, new, old
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--voxels", type=int, default=200_000)
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--gaussians", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--no-sweep", action="store_true", help="only the single --voxels/--dim measurement")
    ap.add_argument("--sweep-sizes", default="50000,200000,1000000")
    ap.add_argument("--sweep-dims", default="384,512")
    ap.add_argument("--sweep-repeats", type=int, default=5, help="per block; 3 blocks per path")
    ap.add_argument("--quick", action="store_true", help="no sweep, 5 repeats (a before/after check)")
    a = ap.parse_args()
    if a.quick:
        a.no_sweep, a.repeats = True, 5
    rng = np.random.default_rng(0)
    vox = np.sort(rng.choice(1 << 40, a.voxels, replace=False)).astype(np.int64)
    emb = rng.standard_normal((a.voxels, a.dim)).astype(np.float16)
    g_vox = rng.choice(vox, a.gaussians)
    t0 = time.perf_counter()
    unit = normalized_embeddings(emb)
    rows = voxel_lookup(vox, g_vox)
    prep_ms = (time.perf_counter() - t0) * 1e3
    q = rng.standard_normal(a.dim).astype(np.float32)
    sim_t, look_t = [], []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        vs = minmax(cosine_similarity(unit, q))
        t1 = time.perf_counter()
        gaussian_similarity(vs, rows)
        t2 = time.perf_counter()
        sim_t.append((t1 - t0) * 1e3)
        look_t.append((t2 - t1) * 1e3)
    sw = {} if a.no_sweep else sweep(
        [int(x) for x in a.sweep_sizes.split(",")], [int(x) for x in a.sweep_dims.split(",")], a.sweep_repeats
    )
    print(
        json.dumps(
            {
                "voxels": a.voxels,
                "dim": a.dim,
                "gaussians": a.gaussians,
                "prepare_ms_once_per_snapshot": round(prep_ms, 2),
                "voxel_similarity_ms_median": round(float(np.median(sim_t)), 2),
                "gaussian_lookup_ms_median": round(float(np.median(look_t)), 2),
                "native_kernel": native.is_available(),
                "torch_threads": torch.get_num_threads(),
                "sweep": sw,
                "cpu_count": os.cpu_count(),
            }
        )
    )


if __name__ == "__main__":
    main()
