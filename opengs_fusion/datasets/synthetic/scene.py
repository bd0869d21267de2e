"""The procedural furnished room: classes, instances with 9-DoF boxes, layout without interpenetration, GT points.

World frame: z up, metres, floor at z = 0, room centred on the origin (x in [-Lx/2, Lx/2], y in [-Ly/2, Ly/2]).
Every instance (structure included) has an id 1..N; class ids index :data:`CLASS_NAMES` (0 = "none").
Boxes are oriented 9-DoF boxes in the world frame: ``center`` xyz (m), ``size`` lwh (m, along the box's local x, y,
z), ``rotation_rpy`` (rad) with R = Rz(yaw) @ Ry(pitch) @ Rx(roll); objects only use yaw. Structure planes have a
zero extent across the plane (a wall's local x is its inward normal).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from .config import SyntheticConfig
from .furniture import BUILDERS, local_aabb
from .primitives import Primitive, make_T
from .textures import Material, MaterialTable, class_materials

STRUCTURE_CLASSES = ("wall", "floor", "ceiling")
OBJECT_CLASSES = (
    "sofa", "chair", "table", "bin", "lamp", "bookshelf", "bed", "monitor", "plant", "cabinet", "rug", "picture",
    "stool", "box", "vase",
)  # fmt: skip
CLASS_NAMES: tuple[str, ...] = ("none", *STRUCTURE_CLASSES, *OBJECT_CLASSES)
"""Index = class id. "stool", "box" and "vase" are distractors of "chair", "cabinet" and "bin"."""

CAMERA_CLEARANCE = 0.3  # metres between the camera path and any object that reaches camera height (assumption)


@dataclasses.dataclass
class InstanceBox:
    """Ground truth of one instance.

    Attributes:
        id: instance id (1..N, unique in the room).
        class_id: index into the room's class names.
        class_name: the class name.
        center: float64 [3] box centre, world metres.
        size: float64 [3] box extents (l, w, h) along the box's local x, y, z, metres.
        rotation_rpy: float64 [3] roll, pitch, yaw in radians (R = Rz @ Ry @ Rx), box local -> world.
        is_object: False for structure (wall, floor, ceiling).
    """

    id: int
    class_id: int
    class_name: str
    center: np.ndarray
    size: np.ndarray
    rotation_rpy: np.ndarray
    is_object: bool

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict {"id", "class", "class_id", "center", "size", "rotation_rpy", "is_object"}."""
        return {
            "id": int(self.id),
            "class": self.class_name,
            "class_id": int(self.class_id),
            "center": [float(v) for v in self.center],
            "size": [float(v) for v in self.size],
            "rotation_rpy": [float(v) for v in self.rotation_rpy],
            "is_object": bool(self.is_object),
        }

    @staticmethod
    def from_dict(d: dict[str, Any]) -> InstanceBox:
        """Inverse of :meth:`to_dict` (raises KeyError/ValueError/TypeError on malformed input)."""
        vec = [np.asarray(d[k], dtype=np.float64) for k in ("center", "size", "rotation_rpy")]
        for k, v in zip(("center", "size", "rotation_rpy"), vec):
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{k} must be 3 finite numbers")
        return InstanceBox(int(d["id"]), int(d["class_id"]), str(d["class"]), *vec, bool(d["is_object"]))

    def rotation(self) -> np.ndarray:
        """float64 [3, 3] box local -> world rotation."""
        return rpy_to_matrix(self.rotation_rpy)


@dataclasses.dataclass
class GTPoints:
    """Labelled points sampled uniformly (per area) on the visible-side surfaces of the room's meshes.

    Attributes:
        points: float32 [P, 3] world metres.
        instance_ids: int32 [P] instance id of each point.
        class_ids: int32 [P] class id of each point.
    """

    points: np.ndarray
    instance_ids: np.ndarray
    class_ids: np.ndarray

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclasses.dataclass
class RoomInstance:
    """One instance's geometry: its box, primitives (world frame), materials and local -> world frame."""

    box: InstanceBox
    primitives: list[Primitive]
    materials: list[Material]
    T_wl: np.ndarray


@dataclasses.dataclass
class Room:
    """A generated room.

    Attributes:
        size: (Lx, Ly, H) metres.
        class_names: list of class names, index = class id (0 = "none").
        parts: per-instance geometry, ordered by id (parts[i].box.id == i + 1).
        light: float64 [3] position of the point light (world metres).
    """

    size: tuple[float, float, float]
    class_names: list[str]
    parts: list[RoomInstance]
    light: np.ndarray
    _gt_cache: dict[tuple[float, int], GTPoints] = dataclasses.field(default_factory=dict, repr=False)

    @property
    def instances(self) -> list[InstanceBox]:
        """The instance table (structure first, then objects)."""
        return [p.box for p in self.parts]

    def instance_meshes(self) -> list[dict[str, np.ndarray]]:
        """Merged triangle mesh per instance, in id order.

        Returns:
            one dict per instance with "vertices" float64 [V, 3] (world m), "triangles" int32 [F, 3],
            "normals" float64 [F, 3] (unit, pointing out of the solid / into the room), "primitive" int32 [F]
            (index into the instance's primitives) and "material" int32 [F] (global material index, see
            :meth:`material_table`).
        """
        out = []
        mat_offset = 0
        for part in self.parts:
            vs, fs, ns, prim, mats = [], [], [], [], []
            nv = 0
            for k, p in enumerate(part.primitives):
                v, f = p.mesh()
                vs.append(v)
                fs.append(f + nv)
                ns.append(p.outward_normals(v, f))
                prim.append(np.full(len(f), k, np.int32))
                mats.append(np.full(len(f), mat_offset + p.material, np.int32))
                nv += len(v)
            mat_offset += len(part.materials)
            out.append(
                {
                    "vertices": np.concatenate(vs),
                    "triangles": np.concatenate(fs).astype(np.int32),
                    "normals": np.concatenate(ns),
                    "primitive": np.concatenate(prim),
                    "material": np.concatenate(mats),
                }
            )
        return out

    def material_table(self) -> MaterialTable:
        """All instances' materials, indexed like ``instance_meshes()[i]["material"]``."""
        mats, frames = [], []
        for part in self.parts:
            mats.extend(part.materials)
            # objects: texture in the object frame (yaw only); structure: world frame (walls are axis-aligned)
            frames.extend([part.T_wl if part.box.is_object else np.eye(4)] * len(part.materials))
        return MaterialTable.build(mats, frames)

    def inside_room(self, pts: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """bool [N]: points (float64 [N, 3]) strictly inside the room's interior, shrunk by ``tol`` metres."""
        lx, ly, h = self.size
        return (
            (np.abs(pts[:, 0]) < lx / 2 - tol) & (np.abs(pts[:, 1]) < ly / 2 - tol) & (pts[:, 2] > tol)
            & (pts[:, 2] < h - tol)
        )  # fmt: skip

    def gt_points(self, density: float = 1000.0, seed: int = 0) -> GTPoints:
        """Labelled surface samples: uniform per area over every triangle, minus the hidden ones.

        A sample is hidden (and dropped) when the point 4 mm off the surface along its outward normal is outside
        the room or inside another primitive (contact faces such as a box's bottom on the floor, a leg's top under
        a seat, the floor under a bed, a picture's back against the wall). What remains lies exactly on the
        rendered triangles.

        Args:
            density: samples per square metre of (total) surface before hidden samples are dropped; the default
                gives ~1.5-2.5e5 points for a default room (roughly 3 cm spacing).
            seed: sampling seed (the room's geometry does not depend on it).
        Returns:
            :class:`GTPoints` (float32 points in world metres, int32 instance and class ids).
        """
        if not (density > 0 and math.isfinite(density)):
            raise ValueError(f"density must be a positive number of points per m^2, got {density}")
        key = (float(density), int(seed))
        if key in self._gt_cache:
            return self._gt_cache[key]
        meshes = self.instance_meshes()
        tris, normals, inst, cls, prim_global = [], [], [], [], []
        prims: list[Primitive] = []
        for part, m in zip(self.parts, meshes):
            v, f = m["vertices"], m["triangles"]
            tris.append(np.stack([v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]], axis=1))
            normals.append(m["normals"])
            inst.append(np.full(len(f), part.box.id, np.int32))
            cls.append(np.full(len(f), part.box.class_id, np.int32))
            prim_global.append(m["primitive"] + len(prims))
            prims.extend(part.primitives)
        T = np.concatenate(tris)
        N = np.concatenate(normals)
        inst_t, cls_t, prim_t = np.concatenate(inst), np.concatenate(cls), np.concatenate(prim_global)
        area = 0.5 * np.linalg.norm(np.cross(T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]), axis=1)
        n_total = int(round(density * float(area.sum())))
        rng = np.random.default_rng([int(seed), 0x5EED])
        ti = rng.choice(len(T), size=n_total, p=area / area.sum())
        r1, r2 = rng.random(n_total), rng.random(n_total)
        s1 = np.sqrt(r1)
        w0, w1, w2 = 1.0 - s1, s1 * (1.0 - r2), s1 * r2
        P = w0[:, None] * T[ti, 0] + w1[:, None] * T[ti, 1] + w2[:, None] * T[ti, 2]
        off = P + 0.004 * N[ti]
        visible = self.inside_room(off)
        own = prim_t[ti]
        for k, p in enumerate(prims):
            v, _ = p.mesh()
            lo, hi = v.min(axis=0) - 0.01, v.max(axis=0) + 0.01
            cand = np.flatnonzero(visible & np.all((off > lo) & (off < hi), axis=1) & (own != k))
            if cand.size:
                visible[cand[p.inside(off[cand])]] = False
        out = GTPoints(P[visible].astype(np.float32), inst_t[ti][visible], cls_t[ti][visible])
        self._gt_cache[key] = out
        return out


# ----------------------------------------------------------------------------------------------------------------
# rotations


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """float64 [3, 3] R = Rz(yaw) @ Ry(pitch) @ Rx(roll) from (roll, pitch, yaw) radians."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def matrix_to_rpy(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rpy_to_matrix` (float64 [3] roll, pitch, yaw; pitch in [-pi/2, pi/2])."""
    pitch = math.asin(float(np.clip(-R[2, 0], -1.0, 1.0)))
    roll = math.atan2(float(R[2, 1]), float(R[2, 2]))
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    return np.array([roll, pitch, yaw])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


# ----------------------------------------------------------------------------------------------------------------
# layout


@dataclasses.dataclass
class _Placed:
    name: str
    parts: list[Primitive]  # object frame
    T: np.ndarray  # object -> world
    lo: np.ndarray  # local aabb
    hi: np.ndarray

    def footprint(self) -> tuple[np.ndarray, np.ndarray, float]:
        """2D oriented rectangle: centre [2] (world), half extents [2], yaw."""
        c_local = (self.lo + self.hi) / 2.0
        c = self.T[:3, :3] @ c_local + self.T[:3, 3]
        yaw = math.atan2(self.T[1, 0], self.T[0, 0])
        return c[:2], (self.hi - self.lo)[:2] / 2.0, yaw

    def z_range(self) -> tuple[float, float]:
        return float(self.T[2, 3] + self.lo[2]), float(self.T[2, 3] + self.hi[2])

    def corners2d(self) -> np.ndarray:
        c, h, yaw = self.footprint()
        R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        sgn = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
        return c + (sgn * h) @ R.T


def _axes(yaw: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])


def obb2d_overlap(
    a: tuple[np.ndarray, np.ndarray, float], b: tuple[np.ndarray, np.ndarray, float], margin: float
) -> bool:
    """Separating-axis test of two 2D oriented rectangles (centre, half extents, yaw) grown by ``margin`` each."""
    ax_a, ax_b = _axes(a[2]), _axes(b[2])
    d = b[0] - a[0]
    for ax in (*ax_a, *ax_b):
        ra = sum((a[1][i] + margin) * abs(float(ax @ v)) for i, v in enumerate(ax_a))
        rb = sum((b[1][i] + margin) * abs(float(ax @ v)) for i, v in enumerate(ax_b))
        if abs(float(ax @ d)) > ra + rb:
            return False
    return True


def placed_overlap(a: _Placed, b: _Placed, margin: float = 0.03) -> bool:
    """Whether two placed objects' oriented boxes (grown by ``margin`` in xy) intersect in 3D."""
    za, zb = a.z_range(), b.z_range()
    if za[1] <= zb[0] + 1e-6 or zb[1] <= za[0] + 1e-6:
        return False
    return obb2d_overlap(a.footprint(), b.footprint(), margin)


class _Layout:
    """Rejection-sampling placement of the furniture in a room of size (lx, ly)."""

    def __init__(self, lx: float, ly: float, rng: np.random.Generator) -> None:
        self.lx, self.ly, self.rng = lx, ly, rng
        self.placed: list[_Placed] = []
        self.failed: list[str] = []
        # walls: (inward normal yaw, point on wall, along-wall unit vector, length)
        self.walls = [
            (0.0, np.array([-lx / 2, 0.0]), np.array([0.0, 1.0]), ly),
            (math.pi, np.array([lx / 2, 0.0]), np.array([0.0, -1.0]), ly),
            (math.pi / 2, np.array([0.0, -ly / 2]), np.array([-1.0, 0.0]), lx),
            (-math.pi / 2, np.array([0.0, ly / 2]), np.array([1.0, 0.0]), lx),
        ]

    def add(self, obj: _Placed | None, name: str) -> _Placed | None:
        """Keep ``obj``, or record that placing ``name`` failed."""
        if obj is None:
            self.failed.append(name)
        else:
            self.placed.append(obj)
        return obj

    def make(self, name: str, T: np.ndarray, parts: list[Primitive]) -> _Placed:
        lo, hi = local_aabb(parts)
        return _Placed(name, parts, T, lo, hi)

    def fits(
        self, obj: _Placed, ignore: tuple[_Placed, ...] = (), margin: float = 0.03, wall_gap: float = 0.005
    ) -> bool:
        c = obj.corners2d()
        if np.any(np.abs(c[:, 0]) > self.lx / 2 - wall_gap) or np.any(np.abs(c[:, 1]) > self.ly / 2 - wall_gap):
            return False
        return not any(placed_overlap(obj, o, margin) for o in self.placed if o not in ignore)

    def on_wall(self, name: str, parts: list[Primitive], *, jitter: float = 0.06, corner: bool = False,
                z0: float = 0.0, walls: list[int] | None = None, tries: int = 300) -> _Placed | None:  # fmt: skip
        lo, hi = local_aabb(parts)
        half_w = (hi[1] - lo[1]) / 2.0
        for _ in range(tries):
            k = int(self.rng.integers(0, 4)) if walls is None else int(self.rng.choice(walls))
            yaw_n, p0, along, length = self.walls[k]
            j = float(self.rng.uniform(-jitter, jitter))
            room = length / 2 - half_w - 0.05
            if room <= 0:
                continue
            t = (
                float(self.rng.uniform(0.75, 1.0) * room * self.rng.choice([-1, 1]))
                if corner
                else float(self.rng.uniform(-room, room))
            )
            gap = 0.01 + half_w * abs(math.sin(j)) + 0.5 * (hi[0] - lo[0]) * (1 - math.cos(j))
            n = np.array([math.cos(yaw_n), math.sin(yaw_n)])
            xy = p0 + along * t + n * (-lo[0] + gap)
            obj = self.make(name, make_T((xy[0], xy[1], z0), yaw_n + j), parts)
            if self.fits(obj):
                return obj
        return None

    def free(self, name: str, parts: list[Primitive], *, near: np.ndarray | None = None, radius: float = 1.5,
             tries: int = 300) -> _Placed | None:  # fmt: skip
        for _ in range(tries):
            if near is None:
                xy = self.rng.uniform([-self.lx / 2 + 0.4, -self.ly / 2 + 0.4], [self.lx / 2 - 0.4, self.ly / 2 - 0.4])
            else:
                a, r = self.rng.uniform(0, 2 * math.pi), self.rng.uniform(0.3, radius)
                xy = near + r * np.array([math.cos(a), math.sin(a)])
            obj = self.make(name, make_T((xy[0], xy[1], 0.0), float(self.rng.uniform(-math.pi, math.pi))), parts)
            if self.fits(obj):
                return obj
        return None

    def table_group(self, tries: int = 300) -> list[_Placed] | None:
        rng = self.rng
        tparts = BUILDERS["table"](rng)
        chairs = [BUILDERS["chair"](rng) for _ in range(4)]
        tlo, thi = local_aabb(tparts)
        for _ in range(tries):
            xy = rng.uniform([-self.lx / 4, -self.ly / 4], [self.lx / 4, self.ly / 4])
            tyaw = float(rng.uniform(-math.pi, math.pi))
            T_t = make_T((xy[0], xy[1], 0.0), tyaw)
            group = [self.make("table", T_t, tparts)]
            for k, cp in enumerate(chairs):
                side = 1 if k < 2 else -1
                clo, chi = local_aabb(cp)
                x_local = (-1 if k % 2 == 0 else 1) * (thi[0] - tlo[0]) / 4 + float(rng.uniform(-0.06, 0.06))
                y_local = side * (thi[1] + 0.08 - clo[0] + float(rng.uniform(0.0, 0.12)))
                pos = T_t[:3, :3] @ np.array([x_local, y_local, 0.0]) + T_t[:3, 3]
                cyaw = tyaw - side * math.pi / 2 + float(rng.uniform(-0.25, 0.25))
                group.append(self.make("chair", make_T(pos, cyaw), cp))
            ok = all(self.fits(g) for g in group) and not any(
                placed_overlap(a, b) for i, a in enumerate(group) for b in group[i + 1 :]
            )
            if ok:
                return group
        return None

    def on_top(self, name: str, parts: list[Primitive], support: _Placed, tries: int = 200) -> _Placed | None:
        lo, hi = local_aabb(parts)
        top = support.z_range()[1]
        slo, shi = support.lo, support.hi
        for _ in range(tries):
            rng_xy = self.rng.uniform(slo[:2] * 0.6, shi[:2] * 0.6)
            pos = support.T[:3, :3] @ np.array([rng_xy[0], rng_xy[1], 0.0]) + support.T[:3, 3]
            yaw = math.atan2(support.T[1, 0], support.T[0, 0]) + float(self.rng.uniform(-0.6, 0.6))
            obj = self.make(name, make_T((pos[0], pos[1], top), yaw), parts)
            # the footprint must stay on the support's top
            inv = np.linalg.inv(support.T)
            c = obj.corners2d()
            cl = (np.c_[c, np.full(4, top), np.ones(4)] @ inv.T)[:, :2]
            if np.all(cl > slo[:2] + 0.01) and np.all(cl < shi[:2] - 0.01) and self.fits(obj, ignore=(support,)):
                return obj
        return None

    def picture(self, parts: list[Primitive], tries: int = 300) -> _Placed | None:
        lo, hi = local_aabb(parts)
        half_w = (hi[1] - lo[1]) / 2.0
        for _ in range(tries):
            yaw_n, p0, along, length = self.walls[int(self.rng.integers(0, 4))]
            room = length / 2 - half_w - 0.2
            t = float(self.rng.uniform(-room, room))
            n = np.array([math.cos(yaw_n), math.sin(yaw_n)])
            xy = p0 + along * t + n * 0.001
            obj = self.make("picture", make_T((xy[0], xy[1], float(self.rng.uniform(1.05, 1.3))), yaw_n), parts)
            if self.fits(obj, margin=0.05, wall_gap=0.0):
                return obj
        return None


def _camera_path_clear(placed: list[_Placed], lx: float, ly: float, cam_z: float) -> bool:
    """No object that reaches up to the camera band comes within CAMERA_CLEARANCE of the trajectory's ellipse."""
    from .trajectory import ellipse_axes

    a, b = ellipse_axes(lx, ly)
    phi = np.linspace(0, 2 * np.pi, 256, endpoint=False)
    path = np.stack([a * np.cos(phi), b * np.sin(phi)], axis=1)
    for o in placed:
        if o.z_range()[1] < cam_z - 0.12 - CAMERA_CLEARANCE:
            continue
        c, h, yaw = o.footprint()
        R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        q = np.abs((path - c) @ R)  # into the box frame
        d = np.linalg.norm(np.maximum(q - h, 0.0), axis=1)
        if np.any(d < CAMERA_CLEARANCE):
            return False
    return True


def _layout_objects(lx: float, ly: float, cam_z: float, rng: np.random.Generator) -> list[_Placed]:
    for _attempt in range(50):
        L = _Layout(lx, ly, rng)
        L.add(L.on_wall("bed", BUILDERS["bed"](rng), jitter=0.03), "bed")
        L.add(L.on_wall("sofa", BUILDERS["sofa"](rng), jitter=0.05), "sofa")
        L.add(L.on_wall("bookshelf", BUILDERS["bookshelf"](rng), jitter=0.03), "bookshelf")
        cab = L.add(L.on_wall("cabinet", BUILDERS["cabinet"](rng), jitter=0.05), "cabinet")
        L.add(L.on_wall("plant", BUILDERS["plant"](rng), corner=True, jitter=0.5), "plant")
        if L.failed or cab is None:
            continue
        group = L.table_group()
        if group is None:
            continue
        L.placed.extend(group)
        L.add(L.on_top("monitor", BUILDERS["monitor"](rng), group[0]), "monitor")
        L.add(L.on_top("lamp", BUILDERS["lamp"](rng), cab), "lamp")
        L.add(L.free("stool", BUILDERS["stool"](rng), near=group[0].T[:2, 3], radius=1.6), "stool")
        L.add(L.on_wall("box", BUILDERS["box"](rng), jitter=0.4), "box")
        L.add(L.on_wall("bin", BUILDERS["bin"](rng), jitter=0.5), "bin")
        L.add(L.free("bin", BUILDERS["bin"](rng)), "bin")
        L.add(L.free("vase", BUILDERS["vase"](rng)), "vase")
        L.add(L.free("rug", BUILDERS["rug"](rng)), "rug")
        L.add(L.picture(BUILDERS["picture"](rng)), "picture")
        L.add(L.picture(BUILDERS["picture"](rng)), "picture")
        if not L.failed and _camera_path_clear(L.placed, lx, ly, cam_z):
            return L.placed
    raise RuntimeError(f"could not lay out the furniture in a {lx:.2f} x {ly:.2f} m room after 50 attempts")


def _structure(lx: float, ly: float, h: float) -> list[tuple[str, Primitive, InstanceBox]]:
    """Floor, ceiling and four walls as one-sided quads facing into the room, with their boxes."""
    out = []
    floor = Primitive("quad", np.array([lx, ly, 0.0]), make_T((0.0, 0.0, 0.0)))
    out.append(("floor", floor, (np.zeros(3), np.array([lx, ly, 0.0]), np.zeros(3))))
    ceil = Primitive("quad", np.array([lx, ly, 0.0]), make_T((0.0, 0.0, h), R=np.diag([1.0, -1.0, -1.0])))
    out.append(("ceiling", ceil, (np.array([0.0, 0.0, h]), np.array([lx, ly, 0.0]), np.array([math.pi, 0.0, 0.0]))))
    for yaw, cx, cy, length in (
        (0.0, -lx / 2, 0.0, ly),
        (math.pi, lx / 2, 0.0, ly),
        (math.pi / 2, 0.0, -ly / 2, lx),
        (-math.pi / 2, 0.0, ly / 2, lx),
    ):
        zl = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        yl = np.array([0.0, 0.0, 1.0])
        R = np.stack([np.cross(yl, zl), yl, zl], axis=1)
        q = Primitive("quad", np.array([length, h, 0.0]), make_T((cx, cy, h / 2), R=R))
        out.append(("wall", q, (np.array([cx, cy, h / 2]), np.array([0.0, length, h]), np.array([0.0, 0.0, yaw]))))
    return [(n, p, b) for n, p, b in out]  # type: ignore[misc]


COVERAGE_SAMPLES = 100  # trajectory samples used by the layout's visibility check
COVERAGE_MIN_FRACTION = 0.07  # each object must cover >= 100 px (at 320x240) in this share of the samples


def coverage(room: Room, config: SyntheticConfig, samples: int = COVERAGE_SAMPLES, width: int = 160) -> np.ndarray:
    """Per-instance share of trajectory samples in which the instance covers >= 100 pixels at 320x240.

    Rendered at ``width`` pixels wide (same field of view and aspect as ``config``), with the pixel threshold
    scaled by the area ratio. Returns float64 [N + 1] indexed by instance id (index 0 = misses).
    """
    from .render import RoomRenderer
    from .trajectory import make_trajectory

    height = max(8, int(round(width * config.height / config.width)))
    cfg = dataclasses.replace(config, width=width, height=height)
    K = cfg.intrinsics()
    thr = 100.0 * (width * height) / (320.0 * 240.0)
    renderer = RoomRenderer(room)
    poses = make_trajectory(samples, room.size, config.camera_height, config.seed)
    hits = np.zeros(len(room.parts) + 1)
    for T in poses:
        counts = np.bincount(renderer.render_labels(K, T, width, height).ravel(), minlength=len(room.parts) + 1)
        hits += counts >= thr
    return hits / samples


def generate_room(config: SyntheticConfig) -> Room:
    """Build the furnished room for ``config`` (deterministic in ``config.seed``, the room ranges, camera height
    and field of view).

    Layouts are drawn until every object passes the visibility check of :func:`coverage` (at least
    ``COVERAGE_MIN_FRACTION`` of the trajectory samples with >= 100 px at 320x240); after 40 draws the best one is
    kept.
    """
    best: tuple[float, Room] | None = None
    ss = np.random.SeedSequence([int(config.seed), 0x0C0FFEE])
    rng_room, rng_layout, rng_mat = (np.random.default_rng(s) for s in ss.spawn(3))
    lx = float(rng_room.uniform(*config.room_x_range))
    ly = float(rng_room.uniform(*config.room_y_range))
    h = float(rng_room.uniform(*config.room_height_range))
    for _ in range(40):
        room = _generate_layout(lx, ly, h, config, rng_layout, rng_mat)
        cov = coverage(room, config)
        worst = min(float(cov[b.id]) for b in room.instances if b.is_object)
        if best is None or worst > best[0]:
            best = (worst, room)
        if worst >= COVERAGE_MIN_FRACTION:
            break
    assert best is not None
    return best[1]


def _generate_layout(
    lx: float,
    ly: float,
    h: float,
    config: SyntheticConfig,
    rng_layout: np.random.Generator,
    rng_mat: np.random.Generator,
) -> Room:
    class_id = {n: i for i, n in enumerate(CLASS_NAMES)}
    parts: list[RoomInstance] = []
    wall_mats = class_materials("wall", rng_mat)
    for name, prim, (c, s, rpy) in _structure(lx, ly, h):
        mats = wall_mats if name == "wall" else class_materials(name, rng_mat)
        box = InstanceBox(len(parts) + 1, class_id[name], name, c, s, rpy, False)
        parts.append(RoomInstance(box, [prim], mats, prim.T.copy()))
    for obj in _layout_objects(lx, ly, config.camera_height, rng_layout):
        prims = [p.transformed(obj.T) for p in obj.parts]
        c_local = (obj.lo + obj.hi) / 2.0
        center = obj.T[:3, :3] @ c_local + obj.T[:3, 3]
        yaw = _wrap(math.atan2(obj.T[1, 0], obj.T[0, 0]))
        box = InstanceBox(len(parts) + 1, class_id[obj.name], obj.name, center, obj.hi - obj.lo,
                          np.array([0.0, 0.0, yaw]), True)  # fmt: skip
        parts.append(RoomInstance(box, prims, class_materials(obj.name, rng_mat), obj.T.copy()))
    return Room((lx, ly, h), list(CLASS_NAMES), parts, np.array([0.0, 0.0, h - 0.25]))
