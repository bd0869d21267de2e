"""Edit operations on objects: translate, rotate, scale, delete -- applied to the object's Gaussians and its box.

Direction frames (the vector and axis components of an :class:`EditOp` are (right, forward, up)):

- ``"world"``: right = +x, forward = +y, up = +z (the map is z-up). So "left" = -x, "back" = -y, "down" = -z.
- ``"camera"``: for the current viewer camera T_wc (camera-to-world, OpenCV axes: x right, y down, z forward):
  right = the camera's x axis projected onto the horizontal plane (normalised), forward = the camera's z axis
  projected likewise, up = world +z. "left" = -right. (For a rolled camera right and forward need not be exactly
  orthogonal; both stay horizontal.)

Rotations are right-handed about the axis through the object's box centre: a positive angle about up (+z) is
counterclockwise seen from above. Scaling is per box axis (l, w, h = the box rotation's columns 0, 1, 2) about the
box centre: the Gaussians get x' = c + R diag(f) R^T (x - c).

Every applied edit records the exact pre-edit state it touches (the raw parameter rows and Adam moments of the
object's Gaussians, the semantic voxels involved, the object boxes), so undo restores the map bit-for-bit. This is
deliberate rather than applying a numerically inverted transform: the Gaussian update re-factorises each covariance
by an SVD (which re-orders the scale axes) and semantic voxels are re-keyed by rounding, so an inverse transform
restores the geometry only up to float error and voxel quantisation. Redo re-applies the recorded world transform.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from opengs_fusion.map.gaussians import GaussianRows
from opengs_fusion.map.hybrid import HybridMap
from opengs_fusion.map.semantic_store import SemanticPatch
from opengs_fusion.query.objects import OrientedBox, QueryObject, rpy_from_rotation

KINDS = ("translate", "rotate", "scale", "delete")
FRAMES = ("world", "camera")


class EditError(ValueError):
    """An edit cannot be made (unknown or ambiguous object, bad instruction, invalid LLM answer); map unchanged."""


def _vec3(v: object, name: str) -> tuple[float, float, float]:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise EditError(f"{name} must be 3 finite numbers, got {v!r}")
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclasses.dataclass(frozen=True)
class EditOp:
    """One structured edit.

    Attributes:
        kind: "translate", "rotate", "scale" or "delete".
        target: the object phrase as written ("the chair", "all bins", "object 3"), resolved by the registry.
        vector: translate: displacement in metres, components (right, forward, up) of ``frame``.
        angle_deg: rotate: angle in degrees, right-handed about ``axis`` (positive about up = counterclockwise).
        axis: rotate: axis components (right, forward, up) of ``frame``; default up.
        factors: scale: factors along the object's box axes (l, w, h), each > 0.
        frame: "world" or "camera" (see the module docstring).
    """

    kind: str
    target: str
    vector: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angle_deg: float = 0.0
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    factors: tuple[float, float, float] = (1.0, 1.0, 1.0)
    frame: str = "world"

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise EditError(f"unknown edit kind {self.kind!r} (expected one of {', '.join(KINDS)})")
        if self.frame not in FRAMES:
            raise EditError(f"unknown frame {self.frame!r} (expected 'world' or 'camera')")
        if not isinstance(self.target, str) or not self.target.strip():
            raise EditError("edit target must be a non-empty object name")
        object.__setattr__(self, "vector", _vec3(self.vector, "vector"))
        object.__setattr__(self, "axis", _vec3(self.axis, "axis"))
        object.__setattr__(self, "factors", _vec3(self.factors, "factors"))
        if not math.isfinite(float(self.angle_deg)):
            raise EditError("angle_deg must be finite")
        object.__setattr__(self, "angle_deg", float(self.angle_deg))
        if self.kind == "rotate" and np.linalg.norm(self.axis) < 1e-9:
            raise EditError("rotation axis must be non-zero")
        if self.kind == "scale" and min(self.factors) <= 0:
            raise EditError(f"scale factors must be > 0, got {self.factors}")

    def describe(self) -> str:
        if self.kind == "translate":
            return f"translate {self.target} by {self.vector} m ({self.frame})"
        if self.kind == "rotate":
            return f"rotate {self.target} by {self.angle_deg:g} deg about {self.axis} ({self.frame})"
        if self.kind == "scale":
            return f"scale {self.target} by {self.factors}"
        return f"delete {self.target}"


def frame_basis(frame: str, camera_T_wc: np.ndarray | None = None) -> np.ndarray:
    """float64 [3, 3] whose columns are the world directions of (right, forward, up) for ``frame``.

    Raises:
        EditError: camera frame without a camera pose, or a camera looking straight up/down with no usable x axis.
    """
    if frame == "world":
        return np.eye(3)
    if frame != "camera":
        raise EditError(f"unknown frame {frame!r}")
    if camera_T_wc is None:
        raise EditError("the camera frame needs the viewer camera pose (T_wc)")
    R = np.asarray(camera_T_wc, np.float64)[:3, :3]

    def horiz(v: np.ndarray, name: str) -> np.ndarray:
        h = np.array([v[0], v[1], 0.0])
        n = np.linalg.norm(h)
        if n < 1e-6:
            raise EditError(f"camera {name} axis is vertical: 'camera' directions are undefined for this view")
        return h / n

    right = horiz(R[:, 0], "x")
    try:
        forward = horiz(R[:, 2], "z")
    except EditError:  # looking straight down/up: forward = up x right... i.e. perpendicular to right
        forward = np.cross(np.array([0.0, 0.0, 1.0]), right)
    return np.stack([right, forward, np.array([0.0, 0.0, 1.0])], axis=1)


def axis_angle_matrix(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rodrigues: float64 [3, 3] right-handed rotation about the (normalised) axis."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle_rad) * K + (1 - math.cos(angle_rad)) * (K @ K)


def world_transform(op: EditOp, box: OrientedBox, camera_T_wc: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """(A [3, 3], t [3], pivot [3]) in the world frame for a transform op on an object with this box."""
    B = frame_basis(op.frame, camera_T_wc)
    c = np.asarray(box.center, np.float64)
    if op.kind == "translate":
        return np.eye(3), B @ np.asarray(op.vector), c
    if op.kind == "rotate":
        return axis_angle_matrix(B @ np.asarray(op.axis), math.radians(op.angle_deg)), np.zeros(3), c
    if op.kind == "scale":
        R = np.asarray(box.rotation, np.float64)
        return R @ np.diag(op.factors) @ R.T, np.zeros(3), c
    raise EditError(f"{op.kind} is not a transform")


def transform_box(box: OrientedBox, op: EditOp, A: np.ndarray, t: np.ndarray) -> OrientedBox:
    """The object's box after the op (the pivot is the box centre)."""
    c = np.asarray(box.center, np.float64)
    if op.kind == "translate":
        return OrientedBox(center=c + t, size=np.array(box.size, np.float64), rotation=np.array(box.rotation),
                           rotation_rpy=np.array(box.rotation_rpy))
    if op.kind == "rotate":
        R = A @ np.asarray(box.rotation, np.float64)
        return OrientedBox(center=c.copy(), size=np.array(box.size, np.float64), rotation=R,
                           rotation_rpy=rpy_from_rotation(R))
    return OrientedBox(center=c.copy(), size=np.asarray(box.size, np.float64) * np.asarray(op.factors),
                       rotation=np.array(box.rotation), rotation_rpy=np.array(box.rotation_rpy))


# ----------------------------------------------------------------------------------------------------------------
# Recorded state


@dataclasses.dataclass
class AppliedEdit:
    """One op applied to one object, with what undo and redo need.

    Attributes:
        op: the op. object_id: the registry id. A, t, pivot: the world transform applied (identity for delete).
        before: the object before. after: the object after (None for delete).
        gaussians: raw rows before the edit. semantics: semantic voxels before the edit.
    """

    op: EditOp
    object_id: int
    A: np.ndarray
    t: np.ndarray
    pivot: np.ndarray
    before: QueryObject
    after: QueryObject | None
    gaussians: GaussianRows
    semantics: SemanticPatch


# ----------------------------------------------------------------------------------------------------------------
# Apply / undo / redo one object edit


def apply_to_object(
    hmap: HybridMap, obj: QueryObject, op: EditOp, camera_T_wc: np.ndarray | None = None
) -> AppliedEdit:
    """Apply ``op`` to one object (its Gaussians through HybridMap, its box); returns the undo/redo record."""
    with hmap.mutate():
        saved = hmap.capture_rows(obj.gaussian_ids)
        vox = np.unique(saved.voxel_ids)
        if op.kind == "delete":
            A, t, pivot = np.eye(3), np.zeros(3), np.asarray(obj.box.center, np.float64)
            patch = hmap.capture_semantics(vox)
            hmap.remove_gaussians(saved.ids)
            return AppliedEdit(op, obj.id, A, t, pivot, obj, None, saved, patch)
        A, t, pivot = world_transform(op, obj.box, camera_T_wc)
        patch = hmap.capture_semantics(np.concatenate([vox, hmap.rekey_voxels(vox, A, t, pivot)]))
        links = hmap.transform_gaussians(saved.ids, A, t, pivot)
        after = dataclasses.replace(
            obj, box=transform_box(obj.box, op, A, t), voxel_ids=np.unique(links), gaussian_index=np.zeros(0, np.int64)
        )
        return AppliedEdit(op, obj.id, A, t, pivot, obj, after, saved, patch)


def undo_edit(hmap: HybridMap, edit: AppliedEdit) -> QueryObject:
    """Restore the map state recorded by ``edit``; returns the object as it was before."""
    hmap.restore(edit.gaussians, edit.semantics)
    return edit.before


def redo_edit(hmap: HybridMap, edit: AppliedEdit) -> QueryObject | None:
    """Re-apply ``edit``'s recorded world transform (or delete); returns the object after (None if deleted)."""
    with hmap.mutate():
        if edit.op.kind == "delete":
            hmap.remove_gaussians(edit.gaussians.ids)
            return None
        hmap.transform_gaussians(edit.gaussians.ids, edit.A, edit.t, edit.pivot)
    return edit.after
