"""Raycast rendering of the room with ``open3d.t.geometry.RaycastingScene`` (built once, one geometry per instance).

Rays go through pixel centres (u + 0.5, v + 0.5) with camera-frame direction ((u + 0.5 - cx) / fx,
(v + 0.5 - cy) / fy, 1), so the hit distance Open3D returns (in units of the direction's length) is the z-depth
along the optical axis, not the ray length.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d

from .scene import Room
from .textures import shade


@dataclasses.dataclass
class RenderResult:
    """One rendered view.

    Attributes:
        rgb: uint8 [H, W, 3] (black where nothing is hit).
        depth: float32 [H, W] z-depth in metres; 0 where nothing is hit or the hit is beyond ``depth_max``.
        instance: int32 [H, W] instance id of the first hit (0 = none), also beyond ``depth_max``.
        class_: int32 [H, W] class id of the first hit (0 = none).
    """

    rgb: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    class_: np.ndarray


def camera_directions(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """float32 [H, W, 3] camera-frame ray directions through pixel centres, z component 1."""
    u = (np.arange(width, dtype=np.float64) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(height, dtype=np.float64) + 0.5 - K[1, 2]) / K[1, 1]
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv, np.ones_like(uu)], axis=-1).astype(np.float32)


class RoomRenderer:
    """Renders RGB, z-depth and instance/class masks of a :class:`~.scene.Room` from any pinhole camera.

    The scene, the per-triangle normals/materials and the material table are built once in the constructor;
    :meth:`render` is deterministic (same pose and intrinsics -> bit-identical outputs).
    """

    def __init__(self, room: Room, nthreads: int = 0) -> None:
        self.room = room
        self.nthreads = nthreads
        self.scene = o3d.t.geometry.RaycastingScene()
        meshes = room.instance_meshes()
        geom_to_inst: dict[int, int] = {}
        offsets: dict[int, int] = {}
        normals, materials = [], []
        n_tri = 0
        for part, m in zip(room.parts, meshes):
            gid = self.scene.add_triangles(
                o3d.core.Tensor(m["vertices"].astype(np.float32)), o3d.core.Tensor(m["triangles"].astype(np.uint32))
            )
            geom_to_inst[int(gid)] = part.box.id
            offsets[int(gid)] = n_tri
            n_tri += len(m["triangles"])
            normals.append(m["normals"])
            materials.append(m["material"])
        n_geom = max(geom_to_inst) + 1
        self._inst_of_geom = np.zeros(n_geom + 1, np.int32)  # last slot: misses
        self._tri_offset = np.zeros(n_geom + 1, np.int64)
        for g, i in geom_to_inst.items():
            self._inst_of_geom[g] = i
            self._tri_offset[g] = offsets[g]
        self._class_of_inst = np.zeros(len(room.parts) + 1, np.int32)
        for part in room.parts:
            self._class_of_inst[part.box.id] = part.box.class_id
        self._normals = np.concatenate(normals).astype(np.float32)
        self._materials = np.concatenate(materials).astype(np.int32)
        self._table = room.material_table()
        self._light = room.light.astype(np.float32)
        self._dir_cache: dict[tuple, np.ndarray] = {}

    def _dirs(self, K: np.ndarray, width: int, height: int) -> np.ndarray:
        key = (width, height, *np.round(K.ravel(), 9).tolist())
        if key not in self._dir_cache:
            self._dir_cache = {key: camera_directions(K, width, height)}
        return self._dir_cache[key]

    def cast(self, K: np.ndarray, T_wc: np.ndarray, width: int, height: int) -> dict[str, np.ndarray]:
        """Raw hits: "t" float32 [H, W] z-depth (inf on miss), "geom" int64 [H, W] (n_geom on miss),
        "prim" int64 [H, W] triangle index within the geometry, "dirs" float32 [H, W, 3] world directions."""
        dc = self._dirs(K, width, height)
        R = T_wc[:3, :3].astype(np.float32)
        dw = dc @ R.T
        org = np.broadcast_to(T_wc[:3, 3].astype(np.float32), dw.shape)
        rays = np.ascontiguousarray(np.concatenate([org, dw], axis=-1))
        ans = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.nthreads)
        t = ans["t_hit"].numpy()
        geom = ans["geometry_ids"].numpy().astype(np.int64)
        miss = ~np.isfinite(t) | (geom >= len(self._inst_of_geom) - 1)
        geom[miss] = len(self._inst_of_geom) - 1
        return {"t": t, "geom": geom, "prim": ans["primitive_ids"].numpy().astype(np.int64), "dirs": dw, "miss": miss}

    def render_labels(self, K: np.ndarray, T_wc: np.ndarray, width: int, height: int) -> np.ndarray:
        """Instance ids only (int32 [H, W], 0 = none): the cheap path for visibility statistics."""
        hits = self.cast(K, T_wc, width, height)
        return self._inst_of_geom[hits["geom"]]

    def render(self, K: np.ndarray, T_wc: np.ndarray, width: int, height: int, depth_max: float) -> RenderResult:
        """Render one view.

        Args:
            K: float64 [3, 3] intrinsics (pixels, centres at +0.5); T_wc: float64 [4, 4] camera-to-world
            (OpenCV axes); width, height: image size; depth_max: metres beyond which depth is reported as 0.
        """
        hits = self.cast(K, T_wc, width, height)
        t, geom, miss = hits["t"], hits["geom"], hits["miss"]
        inst = self._inst_of_geom[geom]
        cls = self._class_of_inst[inst]
        depth = np.where(miss | (t > depth_max), 0.0, t).astype(np.float32)
        rgb = np.zeros((height, width, 3), np.uint8)
        hit = ~miss
        if np.any(hit):
            tri = self._tri_offset[geom[hit]] + hits["prim"][hit]
            d = hits["dirs"][hit]
            p = T_wc[:3, 3].astype(np.float32) + d * t[hit][:, None]
            n = self._normals[tri]
            n = np.where((np.sum(n * d, axis=1) > 0)[:, None], -n, n)  # face the camera
            rgb[hit] = shade(p, n, self._materials[tri], self._table, self._light)
        return RenderResult(rgb, depth, inst, cls)
