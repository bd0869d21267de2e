"""TSDF mesh export: marching cubes on the TSDF, written with Open3D's ``write_triangle_mesh``."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import open3d as o3d

from opengs_fusion.map.hybrid import HybridMap


def export_mesh(path: str | os.PathLike, hmap: HybridMap, weight_threshold: float = 1.0) -> tuple[int, int]:
    """Extract the TSDF mesh (world frame, metres, vertex colours when fused) and write it atomically.

    Args:
        path: output file; the extension picks the format (``.ply`` binary, ``.obj``, ``.glb``, ...).
        hmap: the map.
        weight_threshold: voxels with a smaller TSDF weight are ignored by marching cubes.
    Returns:
        (vertices, triangles) written.
    Raises:
        ValueError: the map has no surface yet, or Open3D could not write the file.
    """
    path = Path(path)
    mesh = hmap.extract_mesh(weight_threshold)
    nv, nt = len(mesh.vertices), len(mesh.triangles)
    if nt == 0:
        raise ValueError(f"{path}: the map has no TSDF surface to mesh (integrate frames first)")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise ValueError(f"{path}: folder {folder} does not exist")
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.stem}.", suffix=path.suffix or ".ply")
    os.close(fd)
    try:
        ok = o3d.io.write_triangle_mesh(tmp, mesh, write_ascii=False, compressed=False)
        if not ok:
            raise ValueError(f"{path}: Open3D could not write the mesh (unsupported extension?)")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return nv, nt
