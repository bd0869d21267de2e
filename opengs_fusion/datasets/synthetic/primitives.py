"""Convex solid primitives (box, cylinder, sphere, cone) as triangle meshes plus exact inside tests.

Every primitive lives in its own local frame and is placed by a rigid 4x4 ``T`` (local -> parent). Meshes come
from Open3D's ``TriangleMesh.create_*`` and are returned as numpy arrays so that they can be merged per instance
and handed to ``open3d.t.geometry.RaycastingScene``. The analytic ``inside`` tests are used to discard ground-truth
surface samples that are hidden inside another solid (e.g. a chair leg's top under the seat).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d

KINDS = ("box", "cylinder", "sphere", "cone", "quad")


@dataclasses.dataclass
class Primitive:
    """One solid part of an object.

    Attributes:
        kind: "box" (``size`` = full extents lx, ly, lz, centred on the origin), "cylinder" (``size`` = radius,
            radius, height; axis z, centred), "sphere" (``size[0]`` = radius), "cone" (``size`` = radius, radius,
            height; base disc at z = 0, apex at z = height) or "quad" (``size`` = lx, ly, 0: a one-sided rectangle
            in the z = 0 plane whose solid side is z < 0, used for walls, floor and ceiling).
        size: float64 [3] parameters in metres (see ``kind``).
        T: float64 [4, 4] local -> parent rigid transform.
        material: index into the owning instance's material list (0 = primary, 1 = secondary, ...).
    """

    kind: str
    size: np.ndarray
    T: np.ndarray
    material: int = 0

    def transformed(self, T_parent: np.ndarray) -> Primitive:
        """The same primitive expressed in the frame that ``T_parent`` maps its parent frame into."""
        return dataclasses.replace(self, T=T_parent @ self.T)

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """Triangle mesh in the parent frame.

        Returns:
            vertices float64 [V, 3] (metres), triangles int32 [F, 3].
        """
        sx, sy, sz = (float(v) for v in self.size)
        if self.kind == "box":
            m = o3d.geometry.TriangleMesh.create_box(sx, sy, sz)
            v = np.asarray(m.vertices) - np.array([sx, sy, sz]) / 2.0
            f = np.asarray(m.triangles)
        elif self.kind == "cylinder":
            m = o3d.geometry.TriangleMesh.create_cylinder(sx, sz, resolution=24, split=1)
            v, f = np.asarray(m.vertices), np.asarray(m.triangles)
        elif self.kind == "sphere":
            m = o3d.geometry.TriangleMesh.create_sphere(sx, resolution=10)
            v, f = np.asarray(m.vertices), np.asarray(m.triangles)
        elif self.kind == "cone":
            m = o3d.geometry.TriangleMesh.create_cone(sx, sz, resolution=24, split=1)
            v, f = np.asarray(m.vertices), np.asarray(m.triangles)
        elif self.kind == "quad":
            hx, hy = sx / 2, sy / 2
            v = np.array([[-hx, -hy, 0.0], [hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0]])
            f = np.array([[0, 1, 2], [0, 2, 3]])
        else:
            raise ValueError(f"unknown primitive kind {self.kind!r}; expected one of {KINDS}")
        vw = v @ self.T[:3, :3].T + self.T[:3, 3]
        return vw.astype(np.float64), f.astype(np.int32)

    def outward_normals(self, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
        """Unit face normals pointing out of the solid (all primitives are convex).

        Args:
            vertices: float64 [V, 3] from :meth:`mesh`; triangles: int32 [F, 3].
        Returns:
            float64 [F, 3] unit normals, parent frame. For a quad: its local +z (the free side).
        """
        a, b, c = (vertices[triangles[:, i]] for i in range(3))
        n = np.cross(b - a, c - a)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        if self.kind == "quad":
            ref = np.broadcast_to(self.T[:3, 2], n.shape)
        else:
            local_c = np.array([0.0, 0.0, float(self.size[2]) / 4.0 if self.kind == "cone" else 0.0])
            ref = (a + b + c) / 3.0 - (self.T[:3, :3] @ local_c + self.T[:3, 3])
        flip = np.sum(n * ref, axis=1) < 0
        n[flip] *= -1.0
        return n

    def inside(self, points: np.ndarray) -> np.ndarray:
        """Whether points (float64 [N, 3], parent frame) are strictly inside the solid. bool [N]."""
        R, t = self.T[:3, :3], self.T[:3, 3]
        q = (points - t) @ R  # parent -> local
        sx, sy, sz = (float(v) for v in self.size)
        if self.kind == "box":
            return np.all(np.abs(q) < np.array([sx, sy, sz]) / 2.0, axis=1)
        if self.kind == "cylinder":
            return (q[:, 0] ** 2 + q[:, 1] ** 2 < sx**2) & (np.abs(q[:, 2]) < sz / 2.0)
        if self.kind == "sphere":
            return np.sum(q**2, axis=1) < sx**2
        if self.kind == "cone":
            r = np.sqrt(q[:, 0] ** 2 + q[:, 1] ** 2)
            return (q[:, 2] > 0) & (q[:, 2] < sz) & (r < sx * (1.0 - q[:, 2] / sz))
        if self.kind == "quad":
            return np.zeros(len(points), dtype=bool)
        raise ValueError(f"unknown primitive kind {self.kind!r}")


def make_T(xyz: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0), yaw: float = 0.0, R=None) -> np.ndarray:
    """Rigid 4x4 (float64) with translation ``xyz`` and rotation ``R`` (3x3) or a yaw about z (radians)."""
    T = np.eye(4)
    if R is None:
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T[:3, :3] = R
    T[:3, 3] = np.asarray(xyz, dtype=np.float64)
    return T


def box(center, size, material: int = 0, yaw: float = 0.0) -> Primitive:
    """Axis-aligned (in the object frame, optionally yawed) box with full extents ``size`` centred at ``center``."""
    return Primitive("box", np.asarray(size, float), make_T(center, yaw), material)


def box_from_bottom(x: float, y: float, z0: float, size, material: int = 0) -> Primitive:
    """Box whose bottom face centre is at (x, y, z0)."""
    s = np.asarray(size, float)
    return box((x, y, z0 + s[2] / 2.0), s, material)


def cylinder_from_bottom(x: float, y: float, z0: float, radius: float, height: float, material: int = 0) -> Primitive:
    """Vertical cylinder standing on (x, y, z0)."""
    return Primitive("cylinder", np.array([radius, radius, height]), make_T((x, y, z0 + height / 2.0)), material)


def sphere(center, radius: float, material: int = 0) -> Primitive:
    """Sphere of ``radius`` metres centred at ``center``."""
    return Primitive("sphere", np.array([radius, radius, radius]), make_T(center), material)


def cone_from_bottom(x: float, y: float, z0: float, radius: float, height: float, material: int = 0) -> Primitive:
    """Upright cone with its base disc on (x, y, z0)."""
    return Primitive("cone", np.array([radius, radius, height]), make_T((x, y, z0)), material)
