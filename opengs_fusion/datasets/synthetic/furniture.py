"""Procedural furniture: one builder per class, each returning primitives in the object frame.

Object frame (metres): origin on the floor (or on the supporting surface / wall) under the footprint centre,
z up, the object's front faces local +x (so a wall-standing object with yaw ``theta`` faces (cos, sin)).
Material indices: 0 = primary (the instance's main material), 1 = secondary (legs, frame, cushions),
2 = tertiary (small accents); each class maps them to textures in :mod:`.textures`.
Pictures are the exception: their origin is on the wall plane, back face at x = 0, bottom at z = 0.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .primitives import (
    Primitive,
    box,
    box_from_bottom,
    cone_from_bottom,
    cylinder_from_bottom,
    sphere,
)

Builder = Callable[[np.random.Generator], list[Primitive]]


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def sofa(rng: np.random.Generator) -> list[Primitive]:
    d, w = _u(rng, 0.85, 0.95), _u(rng, 1.8, 2.2)
    base_h, arm_w, back_d = 0.42, 0.18, 0.2
    parts = [
        box_from_bottom(0.0, 0.0, 0.0, (d, w, base_h), 0),
        box_from_bottom(-d / 2 + back_d / 2, 0.0, base_h, (back_d, w, _u(rng, 0.38, 0.45)), 0),
        box_from_bottom(0.0, -w / 2 + arm_w / 2, base_h, (d, arm_w, 0.2), 0),
        box_from_bottom(0.0, w / 2 - arm_w / 2, base_h, (d, arm_w, 0.2), 0),
    ]
    inner = w - 2 * arm_w
    cd = d - back_d - 0.04
    for k in range(2):  # two seat cushions
        cy = -inner / 4 + k * inner / 2
        parts.append(box_from_bottom(back_d / 2 + 0.0, cy, base_h, (cd, inner / 2 - 0.02, 0.1), 1))
    return parts


def chair(rng: np.random.Generator) -> list[Primitive]:
    s, seat_h = _u(rng, 0.42, 0.48), _u(rng, 0.43, 0.47)
    back_h = _u(rng, 0.4, 0.5)
    r = 0.02
    parts = [box_from_bottom(0.0, 0.0, seat_h - 0.05, (s, s, 0.05), 0)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(cylinder_from_bottom(sx * (s / 2 - 0.04), sy * (s / 2 - 0.04), 0.0, r, seat_h - 0.05, 1))
    parts.append(box_from_bottom(-s / 2 + 0.025, 0.0, seat_h, (0.04, s, back_h), 0))
    return parts


def stool(rng: np.random.Generator) -> list[Primitive]:
    r, h = _u(rng, 0.16, 0.19), _u(rng, 0.44, 0.5)
    parts = [cylinder_from_bottom(0.0, 0.0, h - 0.04, r, 0.04, 0)]
    for k in range(3):
        a = 2 * np.pi * k / 3
        parts.append(cylinder_from_bottom(0.65 * r * np.cos(a), 0.65 * r * np.sin(a), 0.0, 0.018, h - 0.04, 1))
    parts.append(cylinder_from_bottom(0.0, 0.0, 0.18, 0.55 * r, 0.02, 1))  # foot ring (a flat disc)
    return parts


def table(rng: np.random.Generator) -> list[Primitive]:
    l, w, h = _u(rng, 1.3, 1.6), _u(rng, 0.8, 0.9), _u(rng, 0.72, 0.76)
    parts = [box_from_bottom(0.0, 0.0, h - 0.04, (l, w, 0.04), 0)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(box_from_bottom(sx * (l / 2 - 0.06), sy * (w / 2 - 0.06), 0.0, (0.05, 0.05, h - 0.04), 1))
    return parts


def bin_(rng: np.random.Generator) -> list[Primitive]:
    r, h = _u(rng, 0.13, 0.17), _u(rng, 0.32, 0.4)
    return [cylinder_from_bottom(0.0, 0.0, 0.0, r, h, 0), cylinder_from_bottom(0.0, 0.0, h, r + 0.01, 0.025, 1)]


def vase(rng: np.random.Generator) -> list[Primitive]:
    """Distractor for the bin: similar size, round, but a bulb with a neck."""
    r, h = _u(rng, 0.12, 0.15), _u(rng, 0.36, 0.44)
    return [
        cylinder_from_bottom(0.0, 0.0, 0.0, 0.7 * r, 0.05, 1),
        sphere((0.0, 0.0, 0.05 + r * 0.9), r, 0),
        cylinder_from_bottom(0.0, 0.0, 0.05 + 1.6 * r, 0.45 * r, h - 0.05 - 1.6 * r, 0),
    ]


def lamp(rng: np.random.Generator) -> list[Primitive]:
    pole = _u(rng, 0.3, 0.38)
    sr = _u(rng, 0.12, 0.15)
    return [
        cylinder_from_bottom(0.0, 0.0, 0.0, 0.08, 0.025, 1),
        cylinder_from_bottom(0.0, 0.0, 0.025, 0.012, pole, 1),
        cone_from_bottom(0.0, 0.0, 0.025 + pole - 0.06, sr, 0.24, 0),
    ]


def bookshelf(rng: np.random.Generator) -> list[Primitive]:
    d, w, h = _u(rng, 0.32, 0.36), _u(rng, 0.8, 1.0), _u(rng, 1.7, 1.9)
    t = 0.025
    parts = [
        box_from_bottom(0.0, -w / 2 + t / 2, 0.0, (d, t, h), 0),
        box_from_bottom(0.0, w / 2 - t / 2, 0.0, (d, t, h), 0),
        box_from_bottom(-d / 2 + 0.005, 0.0, 0.0, (0.01, w - 2 * t, h), 1),
    ]
    n_shelves = 5
    gap = (h - t) / n_shelves
    for k in range(n_shelves + 1):
        parts.append(box_from_bottom(0.005, 0.0, k * gap, (d - 0.01, w - 2 * t, t), 0))
    for k in range(n_shelves):  # books: one row of boxes of random width/height on each shelf
        y = -w / 2 + t + 0.02
        z0 = k * gap + t
        while True:
            bw = _u(rng, 0.025, 0.06)
            if y + bw > w / 2 - t - 0.02:
                break
            bh = _u(rng, 0.55, 0.85) * (gap - t)
            bd = _u(rng, 0.6, 0.85) * (d - 0.02)
            if rng.uniform() < 0.85:
                parts.append(
                    box_from_bottom(-d / 2 + 0.012 + bd / 2, y + bw / 2, z0, (bd, bw, bh), 2 + int(rng.integers(0, 4)))
                )
            y += bw + 0.004
    return parts


def bed(rng: np.random.Generator) -> list[Primitive]:
    l, w = _u(rng, 1.95, 2.1), _u(rng, 1.4, 1.6)
    fh, mh = 0.28, 0.2
    parts = [
        box_from_bottom(0.0, 0.0, 0.0, (l, w, fh), 1),
        box_from_bottom(0.02, 0.0, fh, (l - 0.1, w - 0.06, mh), 0),
        box_from_bottom(-l / 2 + 0.03, 0.0, 0.0, (0.06, w, _u(rng, 0.85, 1.0)), 1),
    ]
    for sy in (-1, 1):
        parts.append(box_from_bottom(-l / 2 + 0.3, sy * w / 4, fh + mh, (0.35, w / 2 - 0.12, 0.1), 2))
    return parts


def monitor(rng: np.random.Generator) -> list[Primitive]:
    sw, sh = _u(rng, 0.5, 0.62), _u(rng, 0.3, 0.36)
    return [
        box_from_bottom(-0.02, 0.0, 0.0, (0.18, 0.22, 0.015), 1),
        box_from_bottom(-0.05, 0.0, 0.015, (0.03, 0.05, 0.14), 1),
        box_from_bottom(-0.02, 0.0, 0.1, (0.03, sw, sh), 0),
    ]


def plant(rng: np.random.Generator) -> list[Primitive]:
    pr, ph = _u(rng, 0.14, 0.17), _u(rng, 0.28, 0.34)
    stem = _u(rng, 0.35, 0.5)
    parts = [
        cylinder_from_bottom(0.0, 0.0, 0.0, pr, ph, 1),
        cylinder_from_bottom(0.0, 0.0, ph, 0.02, stem, 2),
    ]
    top = ph + stem
    for k in range(4):
        a = 2 * np.pi * k / 4 + rng.uniform(-0.3, 0.3)
        rr = _u(rng, 0.14, 0.2)
        off = 0.12
        parts.append(sphere((off * np.cos(a), off * np.sin(a), top - 0.05 + _u(rng, -0.08, 0.08)), rr, 0))
    parts.append(sphere((0.0, 0.0, top + 0.08), _u(rng, 0.15, 0.2), 0))
    return parts


def cabinet(rng: np.random.Generator) -> list[Primitive]:
    d, w, h = _u(rng, 0.42, 0.5), _u(rng, 0.8, 1.0), _u(rng, 0.8, 0.9)
    parts = [
        box_from_bottom(0.0, 0.0, 0.0, (d - 0.04, w - 0.04, 0.08), 1),
        box_from_bottom(0.0, 0.0, 0.08, (d, w, h - 0.11), 0),
        box_from_bottom(0.0, 0.0, h - 0.03, (d + 0.02, w + 0.02, 0.03), 1),
    ]
    for sy in (-1, 1):  # two door handles
        parts.append(box_from_bottom(d / 2 + 0.01, sy * 0.06, h * 0.55, (0.02, 0.02, 0.12), 2))
    return parts


def storage_box(rng: np.random.Generator) -> list[Primitive]:
    """Distractor for the cabinet: a plain cardboard-like box with a lid."""
    d, w, h = _u(rng, 0.38, 0.48), _u(rng, 0.45, 0.6), _u(rng, 0.38, 0.5)
    return [
        box_from_bottom(0.0, 0.0, 0.0, (d, w, h - 0.03), 0),
        box_from_bottom(0.0, 0.0, h - 0.03, (d + 0.02, w + 0.02, 0.03), 1),
    ]


def rug(rng: np.random.Generator) -> list[Primitive]:
    return [box_from_bottom(0.0, 0.0, 0.0, (_u(rng, 1.4, 1.9), _u(rng, 1.0, 1.3), 0.012), 0)]


def picture(rng: np.random.Generator) -> list[Primitive]:
    w, h = _u(rng, 0.55, 0.9), _u(rng, 0.4, 0.65)
    return [box((0.015, 0.0, h / 2), (0.03, w, h), 1), box((0.0175, 0.0, h / 2), (0.035, w - 0.08, h - 0.08), 0)]


BUILDERS: dict[str, Builder] = {
    "sofa": sofa,
    "chair": chair,
    "table": table,
    "bin": bin_,
    "lamp": lamp,
    "bookshelf": bookshelf,
    "bed": bed,
    "monitor": monitor,
    "plant": plant,
    "cabinet": cabinet,
    "rug": rug,
    "picture": picture,
    "stool": stool,
    "box": storage_box,
    "vase": vase,
}


def local_aabb(parts: list[Primitive]) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds (float64 [3] min, [3] max) of the primitives' meshes in the object frame."""
    v = np.concatenate([p.mesh()[0] for p in parts])
    return v.min(axis=0), v.max(axis=0)
