"""Native float16 similarity kernel: JIT build of ``csrc/similarity.cpp`` (cached), with a pure torch/numpy fallback.

Built at first use by the JIT loader shared with the rasteriser backend (opengs_fusion/native_build.py; -O3,
OpenMP, -march=native) into ``~/.cache/opengs_fusion/torch_extensions/sim_<key>`` (``$XDG_CACHE_HOME`` respected);
the key hashes the source, the compiler flags, the CPU flags of ``/proc/cpuinfo`` and the torch/Python versions.
Where no compiler (or ninja) exists the build fails once, the reason is logged, and :func:`half_matvec` computes the
same product without native code of its own (:func:`half_matvec_fallback`: float16 blocks widened to float32 by
torch's vectorised cast, then one BLAS matrix-vector product per block; numpy's own float16 cast is ~10x slower).
Set ``OGSF_NATIVE_SIMILARITY=0`` to force the fallback.
"""

from __future__ import annotations

import logging
from pathlib import Path
from types import ModuleType

import numpy as np

from opengs_fusion import native_build

_LOG = logging.getLogger(__name__)
MAX_THREADS = 2
"""At most this many threads per product (assumption: the 2-core target machine; more buys nothing once the
memory bus is saturated)."""
FALLBACK_BLOCK_ROWS = 2048
"""Rows widened to float32 at a time on the fallback path (4 MB at D = 512: stays in cache; measured fastest)."""

EXTENSION = native_build.JitExtension(
    label="native similarity",
    module_name="ogsf_similarity",
    dir_prefix="sim_",
    csrc=Path(__file__).resolve().parent / "csrc",
    sources=("similarity.cpp",),
    cflags=("-O3", "-fopenmp", "-march=native", "-fno-math-errno", "-fno-trapping-math"),
    ldflags=("-fopenmp",),
    disable_env="OGSF_NATIVE_SIMILARITY",
    warn_to=_LOG,
    fallback_note="using the fallback path",
)
"""The similarity kernel's loader (cache folder ``sim_<key>``; a failed build is logged once, then the fallback)."""


def load_extension() -> ModuleType:
    """The similarity kernel module, built at first use. Raises RuntimeError with the reason on failure."""
    return EXTENSION.load()


def needs_build() -> bool:
    """True when the next query will first compile the similarity kernel (about a minute, once per machine)."""
    return EXTENSION.needs_build()


def is_available() -> bool:
    """True when the similarity kernel builds (or is already built) here and is not disabled."""
    return EXTENSION.is_available()


def half_matvec_fallback(rows: np.ndarray, scale: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Fallback: scale * (float16 [V, D] @ float32 [D]) -> float32 [V], float32 accumulation, in row blocks."""
    import torch

    v = rows.shape[0]
    out = torch.empty(v, dtype=torch.float32)
    t_rows, t_q = torch.from_numpy(rows), torch.from_numpy(q)
    for i in range(0, v, FALLBACK_BLOCK_ROWS):
        torch.mv(t_rows[i : i + FALLBACK_BLOCK_ROWS].float(), t_q, out=out[i : i + FALLBACK_BLOCK_ROWS])
    res = out.numpy()
    res *= scale
    return res


def half_matvec(rows: np.ndarray, scale: np.ndarray, q: np.ndarray, use_native: bool = True) -> np.ndarray:
    """Per-row scaled product ``scale * (rows @ q)`` with float32 accumulation.

    Args:
        rows: float16 [V, D] C-contiguous.
        scale: float32 [V] per-row factor (1 / norm for a cosine).
        q: float [D].
        use_native: use the C++ kernel (at most :data:`MAX_THREADS` threads, fewer if torch is set to fewer) when
            it builds; otherwise, or when False, :func:`half_matvec_fallback`. Both read each element once.
    Returns:
        float32 [V].
    """
    if rows.dtype != np.float16 or rows.ndim != 2 or not rows.flags.c_contiguous:
        raise ValueError(f"rows must be C-contiguous float16 [V, D], got {rows.dtype} {rows.shape}")
    scale = np.ascontiguousarray(scale, dtype=np.float32).reshape(-1)
    if scale.shape[0] != rows.shape[0]:
        raise ValueError(f"scale has {scale.shape[0]} entries for {rows.shape[0]} rows")
    q = np.ascontiguousarray(q, dtype=np.float32).reshape(-1)
    if q.shape[0] != rows.shape[1]:
        raise ValueError(f"dimension mismatch: rows have D={rows.shape[1]}, query has D={q.shape[0]}")
    if rows.shape[0] == 0:
        return np.zeros(0, dtype=np.float32)
    if use_native:
        try:
            ext = load_extension()
        except RuntimeError:
            ext = None
        if ext is not None:
            import torch

            nt = max(1, min(MAX_THREADS, torch.get_num_threads()))
            return ext.half_matvec(torch.from_numpy(rows), torch.from_numpy(scale), torch.from_numpy(q), nt).numpy()
    return half_matvec_fallback(rows, scale, q)
