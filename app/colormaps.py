"""Colour maps for the viewer (viser has no colormap argument: we bring lookup tables).

``turbo`` is Google's Turbo map (Mikhailov 2019) from its published degree-6 polynomial approximation, sampled at
256 levels; ``static/turbo_lut.npy`` holds the same table (``python -m app.colormaps`` rewrites it).
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
TURBO_LUT_PATH = STATIC_DIR / "turbo_lut.npy"

# Polynomial coefficients (constant term first) of the Turbo approximation, per channel.
_TURBO_R = (0.13572138, 4.61539260, -42.66032258, 132.13108234, -152.94239396, 59.28637943)
_TURBO_G = (0.09140261, 2.19418839, 4.84296658, -14.18503333, 4.27729857, 2.82956604)
_TURBO_B = (0.10667330, 12.64194608, -60.58204836, 110.36276771, -89.90310912, 27.34824973)


def turbo_table(levels: int = 256) -> np.ndarray:
    """float32 [levels, 3] Turbo RGB in [0, 1] for values 0..1 (polynomial approximation)."""
    x = np.linspace(0.0, 1.0, levels)
    powers = np.stack([x**k for k in range(6)], axis=1)
    rgb = np.stack([powers @ np.asarray(c) for c in (_TURBO_R, _TURBO_G, _TURBO_B)], axis=1)
    return np.clip(rgb, 0.0, 1.0).astype(np.float32)


@lru_cache(maxsize=1)
def turbo_lut() -> np.ndarray:
    """float32 [256, 3]: the table from ``static/turbo_lut.npy`` when present and valid, else generated."""
    if TURBO_LUT_PATH.is_file():
        lut = np.load(TURBO_LUT_PATH)
        if lut.shape == (256, 3):
            return lut.astype(np.float32)
    return turbo_table(256)


def apply_turbo(values: np.ndarray, lo: float = 0.0, hi: float = 1.0) -> np.ndarray:
    """uint8 [N, 3] Turbo colours of values (float [N]) mapped linearly from [lo, hi] (clipped) to the table."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    span = hi - lo if hi > lo else 1.0
    t = np.clip((v - lo) / span, 0.0, 1.0)
    t = np.nan_to_num(t, nan=0.0)
    lut = turbo_lut()
    idx = np.rint(t * (lut.shape[0] - 1)).astype(np.int64)
    return (lut[idx] * 255.0 + 0.5).astype(np.uint8)


if __name__ == "__main__":
    STATIC_DIR.mkdir(parents=True, exist_ok=True)
    np.save(TURBO_LUT_PATH, turbo_table(256))
    print(TURBO_LUT_PATH)
