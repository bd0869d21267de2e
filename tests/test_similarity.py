"""Text-to-map similarity: float16 unit rows + native kernel vs a float64 reference, edge cases, fallback."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from opengs_fusion.query import native
from opengs_fusion.query.similarity import UnitEmbeddings, cosine_similarity, minmax, normalized_embeddings


def fused_like(v: int, d: int, classes: int = 18, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Map-like float16 embeddings: weighted means of a few unit class vectors plus noise (as eq. (4) fuses),
    and the class vectors themselves as queries (float32 [classes, D])."""
    rng = np.random.default_rng(seed)
    cls = rng.standard_normal((classes, d))
    cls /= np.linalg.norm(cls, axis=1, keepdims=True)
    lab = rng.integers(0, classes, v)
    other = rng.integers(0, classes, v)
    w = rng.uniform(0.5, 1.0, (v, 1))
    e = w * cls[lab] + (1 - w) * cls[other] + 0.3 * rng.standard_normal((v, d)) / np.sqrt(d)
    e *= rng.uniform(0.3, 1.0, (v, 1))  # fused means are shorter than unit
    return e.astype(np.float16), cls.astype(np.float32)


def reference(emb16: np.ndarray, q: np.ndarray) -> np.ndarray:
    e = emb16.astype(np.float64)
    n = np.linalg.norm(e, axis=1)
    return np.where(n > 0, e @ q.astype(np.float64) / np.maximum(n, 1e-300), 0.0) / np.linalg.norm(q)


@pytest.mark.parametrize("d", [384, pytest.param(512, marks=pytest.mark.slow)])
def test_agrees_with_float64_reference_and_keeps_rankings(d: int) -> None:
    emb, qs = fused_like(20_000, d)
    unit = normalized_embeddings(emb)
    assert isinstance(unit, UnitEmbeddings) and unit.rows.dtype == np.float16 and unit.shape == (20_000, d)
    assert unit.nbytes == 20_000 * (d * 2 + 4)  # float16 rows (shared) + float32 inverse norms
    for q in qs[:6]:
        got = cosine_similarity(unit, q)
        ref = reference(emb, q)
        assert got.dtype == np.float32 and got.shape == (20_000,)
        assert np.abs(got - ref).max() < 1e-5  # float32 accumulation over exact float16 data
        # thresholding after min-max: only voxels within the error of the threshold may flip
        s, r = minmax(got), (ref - ref.min()) / (ref.max() - ref.min())
        flips = (s >= 0.6) != (r >= 0.6)
        assert np.all(np.abs(r[flips] - 0.6) < 1e-5)
        top_got, top_ref = np.argsort(-got)[:100], np.argsort(-ref)[:100]
        assert len(set(top_got) ^ set(top_ref)) <= 2  # near-ties at the 100th rank at most


def test_zero_rows_give_zero_and_odd_dimension_tail() -> None:
    rng = np.random.default_rng(1)
    d = 37  # not a multiple of the SIMD width: exercises the scalar tail
    emb = rng.standard_normal((50, d)).astype(np.float16)
    emb[[0, 7, 49]] = 0
    q = rng.standard_normal(d).astype(np.float32)
    got = cosine_similarity(normalized_embeddings(emb), q)
    assert np.all(got[[0, 7, 49]] == 0)
    np.testing.assert_allclose(got, reference(emb, q), atol=1e-5)
    assert cosine_similarity(normalized_embeddings(np.zeros((0, d), np.float16)), q).shape == (0,)


def test_dimension_mismatch_is_a_clear_error() -> None:
    unit = normalized_embeddings(np.ones((4, 8), np.float16))
    with pytest.raises(ValueError, match="dimension mismatch"):
        cosine_similarity(unit, np.ones(9, np.float32))
    with pytest.raises(ValueError, match="dimension mismatch"):
        cosine_similarity(np.ones((4, 8), np.float32), np.ones(9, np.float32))
    with pytest.raises(ValueError, match=r"\[V, D\]"):
        normalized_embeddings(np.ones(8, np.float16))


def test_float32_arrays_still_accepted() -> None:
    emb, qs = fused_like(1000, 64)
    e32 = emb.astype(np.float32)
    e32 /= np.linalg.norm(e32, axis=1, keepdims=True)
    np.testing.assert_allclose(cosine_similarity(e32, qs[0]), reference(emb, qs[0]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(normalized_embeddings(emb)), e32, atol=1e-6)


def test_fallback_matches_native() -> None:
    emb, qs = fused_like(5000, 384, seed=2)
    fast, slow = normalized_embeddings(emb), normalized_embeddings(emb, use_native=False)
    for q in qs[:3]:
        a, b = cosine_similarity(fast, q), cosine_similarity(slow, q)
        np.testing.assert_allclose(a, b, atol=1e-5)
        assert np.abs(b - reference(emb, q)).max() < 1e-5


@pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None, reason="no C++ compiler")
def test_native_kernel_builds_here() -> None:
    assert native.is_available()


@pytest.mark.slow
def test_fallback_when_no_compiler(tmp_path: Path) -> None:
    """A fresh cache and a compiler that does not exist: the build fails once, queries still answer exactly."""
    code = textwrap.dedent(
        """
        import numpy as np
        from opengs_fusion.query import native
        from opengs_fusion.query.similarity import cosine_similarity, normalized_embeddings
        rng = np.random.default_rng(0)
        e = rng.standard_normal((300, 40)).astype(np.float16)
        q = rng.standard_normal(40).astype(np.float32)
        s = cosine_similarity(normalized_embeddings(e), q)
        assert not native.is_available()
        r = e.astype(np.float64) @ q / np.linalg.norm(e.astype(np.float64), axis=1) / np.linalg.norm(q)
        assert np.abs(s - r).max() < 1e-5, np.abs(s - r).max()
        print("FALLBACK_OK")
        """
    )
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path), "CXX": str(tmp_path / "no-such-compiler"),
           "OMP_WAIT_POLICY": "PASSIVE"}
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "FALLBACK_OK" in res.stdout


def test_float16_input_is_shared_unless_copy_requested() -> None:
    emb, _ = fused_like(100, 32)
    assert np.shares_memory(normalized_embeddings(emb).rows, emb)
    assert not np.shares_memory(normalized_embeddings(emb, copy=True).rows, emb)
    assert normalized_embeddings(emb.astype(np.float32)).rows.dtype == np.float16
