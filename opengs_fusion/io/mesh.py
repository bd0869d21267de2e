"""TSDF mesh export: marching cubes on the TSDF, written with Open3D's ``write_triangle_mesh`` to a temporary name
in the target folder and moved into place (:func:`opengs_fusion.io.atomic.atomic_path`)."""

from __future__ import annotations

import os
from pathlib import Path

import open3d as o3d

from opengs_fusion.io.atomic import atomic_path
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
    if path.suffix.lower() == ".stl":  # Open3D's STL writer needs normals (it refuses the mesh without them)
        mesh.compute_triangle_normals()
        mesh.compute_vertex_normals()
    with atomic_path(path) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False):
            raise ValueError(f"{path}: Open3D could not write the mesh (unsupported extension?)")
    return nv, nt
