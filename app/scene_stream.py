"""Streams the map into the viser scene: splat chunks, object splats, trajectory, camera frustum, TSDF mesh.

Everything here runs in the viewer's update thread; it reads the map only through ``HybridMap.snapshot()`` (and,
when the mesh toggle is on, ``HybridMap.extract_mesh()`` at a low rate).
"""

from __future__ import annotations

import dataclasses
import math
import threading

import numpy as np
import viser
import viser.transforms as vtf

from app.chunks import ChunkTracker, SplatData, splat_data
from app.mapping_thread import CameraPose
from opengs_fusion.map.snapshot import GaussianArrays


def wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    """float64 [4] unit quaternion (w, x, y, z) of a rotation matrix [3, 3]."""
    return np.asarray(vtf.SO3.from_matrix(np.asarray(R, np.float64)).wxyz, np.float64)


def matrix_from_wxyz(wxyz: np.ndarray) -> np.ndarray:
    """float64 [3, 3] rotation matrix of a quaternion (w, x, y, z)."""
    q = np.asarray(wxyz, np.float64)
    return np.asarray(vtf.SO3(q / np.linalg.norm(q)).as_matrix(), np.float64)


@dataclasses.dataclass
class ObjectSplats:
    """One object shown on its own: node ``<name>/splats`` in the object's frame (pose R_wl, t_wl)."""

    name: str
    ids: np.ndarray
    R_wl: np.ndarray
    t_wl: np.ndarray


@dataclasses.dataclass
class StreamStats:
    """Counters of what the streamer sent (tests and the benchmark read them).

    Attributes:
        ticks: updates that looked at a new map version. chunks_sent / chunks_removed / chunks_skipped: per chunk.
        objects_sent: object splat nodes (re)sent. splats_sent: Gaussians sent in total.
    """

    ticks: int = 0
    chunks_sent: int = 0
    chunks_removed: int = 0
    chunks_skipped: int = 0
    objects_sent: int = 0
    splats_sent: int = 0


class SceneStreamer:
    """Owns the ``/map`` chunk nodes, object splat nodes, ``/trajectory``, ``/camera`` and ``/mesh``.

    Args:
        server: the viser server.
        chunk_size: spatial chunk edge in metres (assumption: 2 m).
    """

    def __init__(self, server: viser.ViserServer, chunk_size: float = 2.0) -> None:
        self.server = server
        self.tracker = ChunkTracker(chunk_size, "/map")
        self.stats = StreamStats()
        self._chunk_handles: dict[str, viser.GaussianSplatHandle] = {}
        self._object_digests: dict[str, str] = {}
        self._object_handles: dict[str, viser.GaussianSplatHandle] = {}
        self._frustum: viser.CameraFrustumHandle | None = None
        self._traj_len = -1
        self._lost_shown = 0  # lost-frame markers sent
        self._lock = threading.Lock()
        self.map_visible = True
        self.mesh_triangles = 0

    def set_map_visible(self, visible: bool) -> None:
        """Show or hide every map chunk (object splats stay)."""
        with self._lock:
            self.map_visible = bool(visible)
            for h in self._chunk_handles.values():
                h.visible = self.map_visible

    # ------------------------------------------------------------------------------------------------------------
    def push_map(self, g: GaussianArrays, objects: list[ObjectSplats]) -> None:
        """Send the chunks that changed (map minus the objects' Gaussians) and the objects' own splats."""
        with self._lock:
            hidden = np.concatenate([o.ids for o in objects]) if objects else np.zeros(0, np.int64)
            diff = self.tracker.update(g, hidden)
            obj_data: dict[str, SplatData] = {}
            for o in objects:
                sel = np.isin(g.ids, o.ids)
                data = splat_data(g.select(sel), o.R_wl, o.t_wl)
                node = f"{o.name}/splats"
                d = data.digest()
                if self._object_digests.get(node) != d:
                    obj_data[node] = data
                    self._object_digests[node] = d
            self.stats.ticks += 1
            self.stats.chunks_skipped += diff.unchanged
            with self.server.atomic():
                for name, data in diff.changed.items():
                    self._set_splats(self._chunk_handles, name, data)
                    self.stats.chunks_sent += 1
                    self.stats.splats_sent += len(data)
                for name in diff.removed:
                    h = self._chunk_handles.pop(name, None)
                    if h is not None:
                        h.remove()
                    self.stats.chunks_removed += 1
                for name, data in obj_data.items():
                    self._set_splats(self._object_handles, name, data)
                    self.stats.objects_sent += 1
                    self.stats.splats_sent += len(data)

    def _set_splats(self, handles: dict[str, viser.GaussianSplatHandle], name: str, data: SplatData) -> None:
        h = handles.get(name)
        if h is not None and h._impl.removed and not name.startswith("/map/"):
            # the objects panel removed this object (a new result) between the tick's read of the objects and
            # now: it is gone, do not resurrect it (found by benchmarks/bench_soak.py)
            handles.pop(name, None)
            self._object_digests.pop(name, None)
            return
        if len(data) == 0:
            if h is not None:
                h.remove()
                handles.pop(name, None)
            return
        if h is not None:
            try:
                h.set_gaussians(data.centers, data.covariances, data.rgbs, data.opacities)
            except RuntimeError:
                if not h._impl.removed or name.startswith("/map/"):
                    raise
                # removed by the objects panel after the check above (it does not hold this lock): same as above
                handles.pop(name, None)
                self._object_digests.pop(name, None)
        else:
            handles[name] = self.server.scene.add_gaussian_splats(
                name, centers=data.centers, covariances=data.covariances, rgbs=data.rgbs, opacities=data.opacities,
                visible=self.map_visible or not name.startswith("/map/"),
            )

    def forget_object(self, name: str) -> None:
        """The object's subtree was removed from the scene: drop its splat handle and digest."""
        with self._lock:
            self._object_handles.pop(f"{name}/splats", None)
            self._object_digests.pop(f"{name}/splats", None)

    def held_bytes(self) -> int:
        """Bytes of the splat arrays the viewer keeps for what it shows: the tracker's copy of every sent chunk and
        the arrays of each splat node's props in viser (one copy per node). Grows with the map it displays."""
        with self._lock:
            sent = sum(_array_bytes(vars(d)) for d in self.tracker.sent.values())
            props = sum(_array_bytes(vars(h._impl.props))
                        for h in (*self._chunk_handles.values(), *self._object_handles.values()))
        return int(sent + props)

    def chunk_names(self) -> list[str]:
        with self._lock:
            return sorted(self._chunk_handles)

    # ------------------------------------------------------------------------------------------------------------
    def push_camera(self, trajectory: np.ndarray, camera: CameraPose | None, lost: np.ndarray | None = None) -> None:
        """Trajectory (float [T, 3] camera centres) as line segments, the frames the tracker lost (bool [T]) as red
        points (at their dead-reckoned pose, else the last good pose), and the latest camera as a frustum."""
        if len(trajectory) >= 2 and len(trajectory) != self._traj_len:
            self._traj_len = len(trajectory)
            seg = np.stack([trajectory[:-1], trajectory[1:]], axis=1).astype(np.float32)
            self.server.scene.add_line_segments(
                "/trajectory", points=seg, colors=(255, 140, 0), thickness=2.0, thickness_units="screen"
            )
            self._push_lost(trajectory, lost)
        if camera is None:
            return
        fy = float(camera.K[1, 1])
        fov = 2.0 * math.atan(camera.height / (2.0 * fy))
        wxyz = wxyz_from_matrix(camera.T_wc[:3, :3])
        pos = camera.T_wc[:3, 3]
        if self._frustum is None:
            self._frustum = self.server.scene.add_camera_frustum(
                "/camera", fov=fov, aspect=camera.width / camera.height, scale=0.2, color=(255, 80, 0),
                wxyz=wxyz, position=pos,
            )
        else:
            self._frustum.wxyz = wxyz
            self._frustum.position = pos

    def _push_lost(self, trajectory: np.ndarray, lost: np.ndarray | None) -> None:
        """Red points where the tracker lost frames (``/trajectory_lost``; removed when there are none)."""
        n_lost = 0 if lost is None or len(lost) != len(trajectory) else int(lost.sum())
        if n_lost == 0:
            if self._lost_shown:
                self.server.scene.remove_by_name("/trajectory_lost")
                self._lost_shown = 0
            return
        if n_lost == self._lost_shown:
            return
        pts = np.asarray(trajectory, np.float32)[np.asarray(lost, bool)]
        self.server.scene.add_point_cloud("/trajectory_lost", points=pts,
                                          colors=np.tile(np.array([[230, 20, 20]], np.uint8), (len(pts), 1)),
                                          point_size=0.05, point_shape="circle")
        self._lost_shown = n_lost

    def push_mesh(self, mesh: object | None, visible: bool) -> int:
        """Show an Open3D TriangleMesh as ``/mesh`` (or remove it); returns its triangle count."""
        if mesh is None or not visible:
            self.server.scene.remove_by_name("/mesh")
            self.mesh_triangles = 0
            return 0
        v = np.asarray(mesh.vertices, np.float32)  # type: ignore[attr-defined]
        f = np.asarray(mesh.triangles, np.uint32)  # type: ignore[attr-defined]
        if len(f) == 0:
            self.server.scene.remove_by_name("/mesh")
            self.mesh_triangles = 0
            return 0
        self.server.scene.add_mesh_simple("/mesh", vertices=v, faces=f, color=(180, 180, 190), side="double")
        self.mesh_triangles = int(len(f))  # set once, after the node exists (the update thread reads it)
        return self.mesh_triangles

    def clear(self) -> None:
        """Remove everything this streamer sent (a restart starts a new, empty map)."""
        with self._lock:
            with self.server.atomic():
                for name in list(self._chunk_handles):
                    self._chunk_handles.pop(name).remove()
                for name in ("/trajectory", "/trajectory_lost", "/camera", "/mesh"):
                    self.server.scene.remove_by_name(name)
            self._object_handles.clear()
            self._object_digests.clear()
            self.tracker.reset()
            self._frustum = None
            self._traj_len = -1
            self._lost_shown = 0


def _array_bytes(fields: dict[str, object]) -> int:
    return sum(int(v.nbytes) for v in fields.values() if isinstance(v, np.ndarray))
