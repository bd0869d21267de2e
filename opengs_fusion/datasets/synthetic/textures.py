"""Procedural materials and deterministic Lambert shading, evaluated at 3D hit points (vectorised numpy).

A material is a 2D pattern evaluated with box (hard triplanar) mapping in the owning instance's local frame:
the hit point ``q`` (local metres) is projected on the plane orthogonal to the dominant axis of the local normal,
so a pattern sticks to the object and is identical from every viewpoint. Patterns: checker, stripes, wood
planks/grain, fractal value noise and tiles; each mixes two colours and is modulated by fine value noise, so no
surface is flat-coloured. Shading is view-independent Lambert from a point light under the ceiling plus an
ambient term, so a surface point has the same colour in every frame (nothing random per frame).
"""

from __future__ import annotations

import colorsys
import dataclasses

import numpy as np

CHECKER, STRIPES, WOOD, NOISE, TILES = 0, 1, 2, 3, 4
PATTERN_NAMES = ("checker", "stripes", "wood", "noise", "tiles")

AMBIENT = 0.38  # assumption: ambient share of the lighting
DIFFUSE = 0.72  # assumption: diffuse share at unit incidence next to the light


@dataclasses.dataclass
class Material:
    """One procedural material.

    Attributes:
        pattern: one of CHECKER, STRIPES, WOOD, NOISE, TILES.
        color_a, color_b: float [3] linear RGB in [0, 1] mixed by the pattern value (0 -> a, 1 -> b).
        scale: pattern frequency in cycles per metre.
        seed: noise seed (uint32 range).
    """

    pattern: int
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    scale: float
    seed: int


@dataclasses.dataclass
class MaterialTable:
    """Materials as arrays, with the local frame of the instance that owns each material.

    Attributes:
        pattern: int32 [M]; color_a, color_b: float32 [M, 3]; scale: float32 [M]; seed: uint32 [M].
        cos_yaw, sin_yaw: float32 [M] yaw of the owning instance's texture frame about world z; t_w: float32
            [M, 3] its origin in world metres, so the local point is q = Rz(yaw)^T (p - t_w).
        off_u, off_v: float32 [M] per-material noise offsets (lattice units) derived from ``seed``.
    """

    pattern: np.ndarray
    color_a: np.ndarray
    color_b: np.ndarray
    scale: np.ndarray
    seed: np.ndarray
    cos_yaw: np.ndarray
    sin_yaw: np.ndarray
    t_w: np.ndarray
    off_u: np.ndarray
    off_v: np.ndarray

    @staticmethod
    def build(materials: list[Material], frames: list[np.ndarray]) -> MaterialTable:
        """Stack materials with their texture frames ``frames`` (4x4 local->world, rotations about z only)."""
        for T in frames:
            if abs(T[2, 2] - 1.0) > 1e-9:
                raise ValueError("texture frames must be rotations about world z (yaw only)")
        yaw = np.array([np.arctan2(T[1, 0], T[0, 0]) for T in frames])
        t = np.stack([T[:3, 3] for T in frames]).astype(np.float32)
        seed = np.array([m.seed for m in materials], dtype=np.uint32)
        return MaterialTable(
            pattern=np.array([m.pattern for m in materials], dtype=np.int32),
            color_a=np.array([m.color_a for m in materials], dtype=np.float32),
            color_b=np.array([m.color_b for m in materials], dtype=np.float32),
            scale=np.array([m.scale for m in materials], dtype=np.float32),
            seed=seed,
            cos_yaw=np.cos(yaw).astype(np.float32),
            sin_yaw=np.sin(yaw).astype(np.float32),
            t_w=t,
            off_u=(seed % np.uint32(4093)).astype(np.float32) * np.float32(0.731),
            off_v=(seed % np.uint32(3989)).astype(np.float32) * np.float32(0.419),
        )


# ----------------------------------------------------------------------------------------------------------------
# noise: a precomputed periodic fractal value-noise tile sampled bilinearly (cheap per pixel, deterministic)

TILE = 1024  # texels per side
TEXELS_PER_UNIT = 16  # texels per noise lattice unit: the tile repeats every 64 lattice units
_TILE_CACHE: list[np.ndarray] = []


def _hash2(ix: np.ndarray, iy: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Integer lattice hash -> float32 in [0, 1). Inputs int64 (any sign), seed uint32."""
    h = ix.astype(np.uint32) * np.uint32(0x27D4EB2D)
    h ^= iy.astype(np.uint32) * np.uint32(0x165667B1)
    h ^= seed * np.uint32(0x9E3779B9)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x85EBCA6B)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0xC2B2AE35)
    h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _smooth_upsample(grid: np.ndarray, cell: int) -> np.ndarray:
    """Periodic smoothstep interpolation of an [n, n] grid to [n * cell, n * cell]."""
    n = grid.shape[0]
    x = np.arange(n * cell) / cell
    i0 = np.floor(x).astype(np.int64)
    f = x - i0
    f = f * f * (3 - 2 * f)
    i0 %= n
    i1 = (i0 + 1) % n
    rows = grid[i0] * (1 - f)[:, None] + grid[i1] * f[:, None]
    return rows[:, i0] * (1 - f)[None, :] + rows[:, i1] * f[None, :]


def noise_tile() -> np.ndarray:
    """float32 [TILE, TILE] periodic fractal value noise in [0, 1] (4 octaves, gain 0.5), built once."""
    if not _TILE_CACHE:
        rng = np.random.default_rng(0x0DDBA11)
        tile = np.zeros((TILE, TILE))
        total = 0.0
        for k in range(4):
            cell = TEXELS_PER_UNIT >> k
            amp = 0.5**k
            tile += amp * _smooth_upsample(rng.random((TILE // cell, TILE // cell)), cell)
            total += amp
        tile /= total
        lo, hi = np.percentile(tile, [1, 99])
        _TILE_CACHE.append(np.clip((tile - lo) / (hi - lo), 0.0, 1.0).astype(np.float32).ravel())
    return _TILE_CACHE[0]


def fbm(u: np.ndarray, v: np.ndarray, off_u: np.ndarray | float = 0.0, off_v: np.ndarray | float = 0.0) -> np.ndarray:
    """Fractal value noise in [0, 1] at lattice coordinates u, v (float32 [N]), sampled at (u + off_u, v + off_v):
    different offsets (per material) give unrelated patterns. One lattice unit ~ one feature of the first octave.
    """
    tile = noise_tile()
    x = (u + off_u) * np.float32(TEXELS_PER_UNIT)
    y = (v + off_v) * np.float32(TEXELS_PER_UNIT)
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    ix = x0.astype(np.int64) & (TILE - 1)
    iy = (y0.astype(np.int64) & (TILE - 1)) * TILE
    ix1 = (ix + 1) & (TILE - 1)
    iy1 = (iy + TILE) & (TILE * TILE - 1)
    a, b, c, d = tile[iy + ix], tile[iy + ix1], tile[iy1 + ix], tile[iy1 + ix1]
    top = a + (b - a) * fx
    return top + ((c + (d - c) * fx) - top) * fy


# ----------------------------------------------------------------------------------------------------------------
# shading


def albedo(points_w: np.ndarray, normals_w: np.ndarray, mat: np.ndarray, table: MaterialTable) -> np.ndarray:
    """Surface colour before lighting.

    Args:
        points_w: float32 [N, 3] hit points, world metres.
        normals_w: float32 [N, 3] unit normals, world.
        mat: int [N] material index per point.
        table: the materials.
    Returns:
        float32 [N, 3] linear RGB in [0, 1].
    """
    c, sn = table.cos_yaw[mat], table.sin_yaw[mat]
    d = points_w - table.t_w[mat]
    qx = c * d[:, 0] + sn * d[:, 1]
    qy = c * d[:, 1] - sn * d[:, 0]
    qz = d[:, 2]
    nx = np.abs(c * normals_w[:, 0] + sn * normals_w[:, 1])
    ny = np.abs(c * normals_w[:, 1] - sn * normals_w[:, 0])
    nz = np.abs(normals_w[:, 2])
    # box mapping: drop the dominant axis of the local normal (x -> (y, z), y -> (x, z), z -> (x, y))
    ax_x = (nx >= ny) & (nx >= nz)
    ax_z = ~ax_x & (nz >= ny)
    s = table.scale[mat]
    seed = table.seed[mat]
    ou = table.off_u[mat] + ax_x * np.float32(11.3) + ax_z * np.float32(23.9)
    ov = table.off_v[mat] + ax_x * np.float32(5.7) + ax_z * np.float32(17.1)
    u = np.where(ax_x, qy, qx) * s
    v = np.where(ax_z, qy, qz) * s
    fine = fbm(u * np.float32(6.0), v * np.float32(6.0), ou + np.float32(3.3), ov)
    f = np.empty(len(u), dtype=np.float32)
    pat = table.pattern[mat]
    for kind in np.unique(pat):
        sel = pat == kind
        uu, vv, ss, ff, su, sv = u[sel], v[sel], seed[sel], fine[sel], ou[sel], ov[sel]
        if kind == CHECKER:
            chk = ((np.floor(uu) + np.floor(vv)) % 2.0).astype(np.float32)
            f[sel] = 0.8 * chk + 0.2 * ff
        elif kind == STRIPES:
            st = 0.5 + 0.5 * np.sin(np.float32(2 * np.pi) * uu + np.float32(1.5) * fbm(uu * 0.5, vv * 0.25, su, sv))
            f[sel] = 0.75 * np.clip(1.6 * st - 0.3, 0.0, 1.0) + 0.25 * ff
        elif kind == WOOD:
            plank = np.floor(vv)
            tint = _hash2(plank.astype(np.int64), np.zeros(plank.shape, dtype=np.int64), ss)
            g = (vv - plank) * 6.0 + 2.5 * fbm(uu * 0.6 + tint * 31.0, vv * 3.0, su, sv)
            grain = np.abs(2.0 * (g - np.floor(g)) - 1.0)
            seam = ((vv - plank) < 0.03).astype(np.float32)
            f[sel] = np.clip(0.45 * grain + 0.4 * tint + 0.15 * ff + 0.6 * seam, 0.0, 1.0)
        elif kind == NOISE:
            f[sel] = fbm(uu, vv, su, sv)
        elif kind == TILES:
            fu, fv = uu - np.floor(uu), vv - np.floor(vv)
            grout = ((fu < 0.06) | (fv < 0.06)).astype(np.float32)
            cell = _hash2(np.floor(uu).astype(np.int64), np.floor(vv).astype(np.int64), ss)
            f[sel] = np.maximum(grout, 0.35 * ff + 0.15 * cell)
        else:
            raise ValueError(f"unknown pattern {kind}")
    a, b = table.color_a[mat], table.color_b[mat]
    col = a + (b - a) * f[:, None]
    return col * (0.9 + 0.2 * fine[:, None])


def lambert(points_w: np.ndarray, normals_w: np.ndarray, light_w: np.ndarray) -> np.ndarray:
    """View-independent lighting factor float32 [N]: ambient + diffuse * max(0, n.l) / (1 + 0.03 d^2).

    Args:
        points_w: float32 [N, 3]; normals_w: float32 [N, 3] unit, on the visible side; light_w: [3] world metres.
    """
    d = light_w[None, :].astype(np.float32) - points_w
    dist2 = np.sum(d * d, axis=1)
    cos = np.sum(d * normals_w, axis=1) / np.sqrt(np.maximum(dist2, 1e-12))
    return np.float32(AMBIENT) + np.float32(DIFFUSE) * np.maximum(cos, 0.0) / (1.0 + np.float32(0.03) * dist2)


def shade(
    points_w: np.ndarray, normals_w: np.ndarray, mat: np.ndarray, table: MaterialTable, light_w: np.ndarray
) -> np.ndarray:
    """Final colour uint8 [N, 3] = clip(albedo * lambert) * 255 (see :func:`albedo`, :func:`lambert`)."""
    col = albedo(points_w, normals_w, mat, table) * lambert(points_w, normals_w, light_w)[:, None]
    return np.clip(col * 255.0 + 0.5, 0.0, 255.0).astype(np.uint8)


# ----------------------------------------------------------------------------------------------------------------
# palettes


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    r, g, b = colorsys.hsv_to_rgb(h % 1.0, float(np.clip(s, 0, 1)), float(np.clip(v, 0, 1)))
    return (r, g, b)


# class -> list of (pattern, hue range, saturation, value, contrast, scale in cycles/m) per material slot
_PALETTES: dict[str, list[tuple[int, tuple[float, float], float, float, float, float]]] = {
    "wall": [(NOISE, (0.05, 0.6), 0.18, 0.85, 0.25, 2.0)],
    "floor": [(WOOD, (0.06, 0.1), 0.55, 0.62, 0.45, 5.0)],
    "ceiling": [(NOISE, (0.1, 0.15), 0.05, 0.92, 0.12, 3.0)],
    "sofa": [(NOISE, (0.0, 1.0), 0.5, 0.6, 0.35, 6.0), (CHECKER, (0.0, 1.0), 0.45, 0.7, 0.4, 8.0)],
    "chair": [(WOOD, (0.05, 0.1), 0.6, 0.55, 0.4, 10.0), (STRIPES, (0.05, 0.1), 0.5, 0.3, 0.3, 20.0)],
    "table": [(WOOD, (0.07, 0.11), 0.5, 0.7, 0.4, 6.0), (STRIPES, (0.0, 1.0), 0.2, 0.25, 0.3, 15.0)],
    "bin": [(STRIPES, (0.0, 1.0), 0.7, 0.65, 0.45, 12.0), (NOISE, (0.0, 1.0), 0.1, 0.3, 0.3, 20.0)],
    "lamp": [(STRIPES, (0.1, 0.16), 0.35, 0.95, 0.3, 14.0), (NOISE, (0.0, 1.0), 0.05, 0.25, 0.3, 20.0)],
    "bookshelf": [
        (WOOD, (0.06, 0.1), 0.45, 0.6, 0.4, 7.0),
        (NOISE, (0.06, 0.1), 0.3, 0.4, 0.3, 10.0),
        (STRIPES, (0.0, 1.0), 0.7, 0.7, 0.5, 30.0),
        (CHECKER, (0.0, 1.0), 0.6, 0.5, 0.4, 25.0),
        (NOISE, (0.0, 1.0), 0.7, 0.45, 0.5, 20.0),
        (STRIPES, (0.0, 1.0), 0.5, 0.85, 0.4, 35.0),
    ],
    "bed": [
        (CHECKER, (0.0, 1.0), 0.35, 0.85, 0.35, 5.0),
        (WOOD, (0.05, 0.09), 0.6, 0.45, 0.4, 6.0),
        (NOISE, (0.0, 1.0), 0.1, 0.95, 0.2, 8.0),
    ],
    "monitor": [(TILES, (0.55, 0.65), 0.5, 0.35, 0.5, 12.0), (NOISE, (0.0, 1.0), 0.0, 0.15, 0.3, 20.0)],
    "plant": [
        (NOISE, (0.25, 0.38), 0.7, 0.55, 0.55, 9.0),
        (STRIPES, (0.0, 0.08), 0.6, 0.55, 0.35, 16.0),
        (NOISE, (0.08, 0.12), 0.5, 0.35, 0.3, 20.0),
    ],
    "cabinet": [
        (TILES, (0.0, 1.0), 0.35, 0.75, 0.35, 4.0),
        (WOOD, (0.05, 0.1), 0.5, 0.45, 0.4, 8.0),
        (NOISE, (0.0, 1.0), 0.0, 0.8, 0.2, 30.0),
    ],
    "rug": [(CHECKER, (0.0, 1.0), 0.65, 0.6, 0.6, 5.0)],
    "picture": [(STRIPES, (0.0, 1.0), 0.8, 0.8, 0.7, 6.0), (WOOD, (0.05, 0.1), 0.6, 0.35, 0.4, 20.0)],
    "stool": [(WOOD, (0.05, 0.1), 0.6, 0.6, 0.4, 10.0), (NOISE, (0.0, 1.0), 0.05, 0.3, 0.3, 20.0)],
    "box": [(NOISE, (0.07, 0.1), 0.5, 0.65, 0.3, 8.0), (STRIPES, (0.07, 0.1), 0.5, 0.55, 0.3, 10.0)],
    "vase": [(CHECKER, (0.0, 1.0), 0.6, 0.7, 0.5, 14.0), (NOISE, (0.0, 1.0), 0.2, 0.4, 0.3, 20.0)],
}


def class_materials(class_name: str, rng: np.random.Generator) -> list[Material]:
    """Materials for one instance of ``class_name`` (per-instance hue, contrast colour and noise seed)."""
    if class_name not in _PALETTES:
        raise ValueError(f"no palette for class {class_name!r}")
    out = []
    for pattern, (h0, h1), s, v, contrast, scale in _PALETTES[class_name]:
        h = float(rng.uniform(h0, h1))
        sj, vj = s * float(rng.uniform(0.85, 1.15)), v * float(rng.uniform(0.9, 1.08))
        a = _hsv(h, sj, vj)
        b = _hsv(h + float(rng.uniform(-0.08, 0.08)), sj * 0.8, vj * (1.0 - contrast))
        out.append(Material(pattern, a, b, scale * float(rng.uniform(0.8, 1.25)), int(rng.integers(0, 2**31))))
    return out
