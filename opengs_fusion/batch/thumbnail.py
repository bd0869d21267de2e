"""A scene's mesh thumbnail drawn without a GPU: the TSDF mesh projected and painted with Pillow.

The camera looks down at the mesh's centre from above and to the side (45 degrees elevation, 30 degrees azimuth),
orthographic; triangles are painted back to front (painter's algorithm) in their vertex colours, shaded by the
angle between their normal and the view direction so that walls and floor stay apart. Pillow's polygon fill (no
anti-aliasing) draws a room's 60 000 triangles in about a third of a second on one core, and a batch worker need not
import matplotlib.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

MAX_TRIANGLES = 60_000  # assumption: enough for a room at thumbnail size; larger
# meshes are simplified by vertex clustering (a grid of 1/160 of the mesh's extent, about 4 cm in a 6 m room)


def view_rotation(elevation_deg: float = 45.0, azimuth_deg: float = 30.0) -> np.ndarray:
    """float64 [3, 3] world-to-view rotation (rows: screen right, screen up, towards the viewer), world z up."""
    el, az = np.radians(elevation_deg), np.radians(azimuth_deg)
    toward = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])  # from the centre to the eye
    right = np.cross([0.0, 0.0, 1.0], toward)
    right /= np.linalg.norm(right)
    up = np.cross(toward, right)
    return np.stack([right, up, toward])


def _up_axis(vertices: np.ndarray) -> int:
    """The axis the room is thinnest along (its height), as the up axis: the synthetic room is z-up, ScanNet
    meshes are z-up, other layouts may be y-up."""
    return int(np.argmin(np.ptp(vertices, axis=0)))


def draw_mesh(vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray | None, path: Path,
              size: tuple[int, int] = (320, 240), margin: float = 0.03) -> Path:
    """Draw a triangle mesh to a PNG (white background, the mesh fitted with equal axes and ``margin`` around).

    Args:
        vertices: float [V, 3] world metres. triangles: int [F, 3]. colors: float [V, 3] in [0, 1] or None (grey).
        path: the PNG to write. size: (width, height) pixels. margin: fraction of the mesh's extent left free.
    """
    from PIL import Image, ImageDraw

    v = np.asarray(vertices, np.float64)
    f = np.asarray(triangles, np.int64).reshape(-1, 3)
    if f.shape[0] > MAX_TRIANGLES:
        f = f[np.random.default_rng(0).choice(f.shape[0], MAX_TRIANGLES, replace=False)]
    image = Image.new("RGB", size, "white")
    if f.shape[0] and len(v):
        up = _up_axis(v)
        perm = [a for a in range(3) if a != up] + [up]
        p = (v[:, perm] - v.mean(0)[perm]) @ view_rotation().T
        tri = p[f]  # [F, 3, 3] view coordinates
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        shade = np.abs(n[:, 2]) / np.maximum(np.linalg.norm(n, axis=1), 1e-12)
        base = colors[f].mean(1) if colors is not None and len(colors) == len(v) else np.full((f.shape[0], 3), 0.7)
        rgb = np.clip(255 * base * (0.35 + 0.65 * shade[:, None]) + 0.5, 0, 255).astype(np.uint8)
        lo, hi = p[:, :2].min(0), p[:, :2].max(0)
        span = np.maximum((hi - lo) * (1 + 2 * margin), 1e-9)
        scale = min(size[0] / span[0], size[1] / span[1])  # equal axes
        centre = (lo + hi) / 2
        xy = np.empty(tri.shape[:2] + (2,))
        xy[..., 0] = size[0] / 2 + (tri[..., 0] - centre[0]) * scale
        xy[..., 1] = size[1] / 2 - (tri[..., 1] - centre[1]) * scale  # image rows grow downwards
        order = np.argsort(tri[:, :, 2].mean(1))  # far first
        draw = ImageDraw.Draw(image)
        for pts, c in zip(xy[order].reshape(-1, 6).tolist(), map(tuple, rgb[order].tolist())):
            draw.polygon(pts, fill=c, outline=c)  # the outline closes the seams between triangles
    path.parent.mkdir(parents=True, exist_ok=True)
    image.save(path)
    return path


def write_thumbnail(mesh_path: Path, png_path: Path, size: tuple[int, int] = (320, 240)) -> Path:
    """Draw the mesh file (PLY, read with open3d) to ``png_path``; a missing file (a map with no surface, for which
    ``map`` writes no mesh) draws an empty picture."""
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(mesh_path)) if Path(mesh_path).is_file() else o3d.geometry.TriangleMesh()
    if len(mesh.triangles) > MAX_TRIANGLES:  # merge vertices on a coarser grid: fewer triangles, no holes
        extent = float(np.max(mesh.get_max_bound() - mesh.get_min_bound()))
        mesh = mesh.simplify_vertex_clustering(voxel_size=extent / 160)
    colors = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else None
    return draw_mesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), colors, png_path, size)


__all__ = ["MAX_TRIANGLES", "view_rotation", "draw_mesh", "write_thumbnail"]
