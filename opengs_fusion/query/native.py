"""Native float16 similarity kernel: JIT build of ``csrc/similarity.cpp`` (cached), with a pure torch/numpy fallback.

Built at first use with ``torch.utils.cpp_extension.load`` (-O3, OpenMP, -march=native) into
``~/.cache/opengs_fusion/torch_extensions/<key>`` (``$XDG_CACHE_HOME`` respected), like the rasteriser backend
(opengs_fusion/render/cpp_backend.py); the key hashes the source, the compiler flags, the CPU flags of
``/proc/cpuinfo`` and the torch/Python versions. Where no compiler (or ninja) exists the build fails once, the
reason is logged, and :func:`half_matvec` computes the same product without native code of its own
(:func:`half_matvec_fallback`: float16 blocks widened to float32 by torch's vectorised cast, then one BLAS
matrix-vector product per block; numpy's own float16 cast is ~10x slower). Set ``OGSF_NATIVE_SIMILARITY=0`` to
force the fallback.
"""

from __future__ import annotations

import logging
import os
import threading
from pathlib import Path
from types import ModuleType

import numpy as np

from opengs_fusion import native_build

_LOG = logging.getLogger(__name__)
_CSRC = Path(__file__).resolve().parent / "csrc"
_SOURCES = ("similarity.cpp",)
_CFLAGS = ["-O3", "-fopenmp", "-march=native", "-fno-math-errno", "-fno-trapping-math"]
_LDFLAGS = ["-fopenmp"]
MAX_THREADS = 2
"""At most this many threads per product (assumption: the 2-core target machine; more buys nothing once the
memory bus is saturated)."""
FALLBACK_BLOCK_ROWS = 2048
"""Rows widened to float32 at a time on the fallback path (4 MB at D = 512: stays in cache; measured fastest)."""

_lock = threading.Lock()
_module: ModuleType | None = None
_error: str | None = None


def build_key() -> str:
    """Hash of sources + compiler flags + CPU flags + torch/Python versions (16 hex digits)."""
    return native_build.build_key(_CSRC, _SOURCES, _CFLAGS + _LDFLAGS)


def load_extension() -> ModuleType:
    """Build (first use) or load the cached extension. Raises RuntimeError with the reason on failure."""
    global _module, _error
    with _lock:
        if _module is not None:
            return _module
        if _error is not None:
            raise RuntimeError(_error)
        if os.environ.get("OGSF_NATIVE_SIMILARITY", "1") == "0":
            _error = "native similarity disabled by OGSF_NATIVE_SIMILARITY=0"
            raise RuntimeError(_error)
        try:
            from torch.utils import cpp_extension

            key = build_key()
            out = native_build.cache_root() / f"sim_{key}"
            out.mkdir(parents=True, exist_ok=True)
            _module = cpp_extension.load(
                name=f"ogsf_similarity_{key}",
                sources=[str(_CSRC / "similarity.cpp")],
                extra_cflags=list(_CFLAGS),
                extra_ldflags=list(_LDFLAGS),
                build_directory=str(out),
                verbose=False,
            )
        except Exception as exc:  # compiler missing, ninja missing, build error, source missing
            _error = f"native similarity build failed: {type(exc).__name__}: {str(exc).strip().splitlines()[-1:]}"
            _LOG.warning("%s; using the fallback path", _error)
            raise RuntimeError(_error) from exc
        return _module


def is_available() -> bool:
    """True when the native kernel builds (or is already built) on this machine."""
    try:
        load_extension()
    except RuntimeError:
        return False
    return True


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
