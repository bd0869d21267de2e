"""Query similarity speed: cosine + min-max over V semantic voxels (D dims) and the Gaussian lookup.

Prints one JSON line: median milliseconds per query (after the per-snapshot cache is warm) for the voxel
similarity (matrix-vector product + min-max) and the Gaussian-through-voxel lookup, on the current torch/numpy
thread settings (target: <= 20 ms for 200k voxels x D=512 on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

from opengs_fusion.query.similarity import (  # noqa: E402
    cosine_similarity,
    gaussian_similarity,
    minmax,
    normalized_embeddings,
    voxel_lookup,
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--voxels", type=int, default=200_000)
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--gaussians", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=20)
    a = ap.parse_args()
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
    print(
        json.dumps(
            {
                "voxels": a.voxels,
                "dim": a.dim,
                "gaussians": a.gaussians,
                "prepare_ms_once_per_snapshot": round(prep_ms, 2),
                "voxel_similarity_ms_median": round(float(np.median(sim_t)), 2),
                "gaussian_lookup_ms_median": round(float(np.median(look_t)), 2),
                "cpu_count": os.cpu_count(),
            }
        )
    )


if __name__ == "__main__":
    main()
