"""Edits from the viewer, applied to the map with undo/redo.

Every edit is an exact operation on the map owner: ``HybridMap.transform_gaussians`` (affine x' = A (x - p) + p + t
on means, rotations and scales, semantics carried along) and ``HybridMap.remove_gaussians``. Undo of a transform
applies the exact inverse affine map; undo of a delete re-adds the removed Gaussians with their stable ids (the
semantic voxels that only they linked to are restored with them from a copy taken before the delete).
"""

from __future__ import annotations

import dataclasses
import threading

import numpy as np

from opengs_fusion.map.hybrid import HybridMap
from opengs_fusion.map.snapshot import GaussianArrays


@dataclasses.dataclass
class EditRecord:
    """One undoable edit.

    Attributes:
        kind: "transform" or "delete".
        object_id: the viewer object it acted on (-1 for none).
        ids: int64 [n] Gaussian ids.
        A, t, pivot: the affine map (transform).
        removed: the removed Gaussians (delete).
        semantics: (voxel_ids, embeddings, confidences) of the semantic voxels the delete removed.
        before, after: opaque viewer state (pose, size) to restore on undo / redo.
    """

    kind: str
    object_id: int
    ids: np.ndarray
    A: np.ndarray | None = None
    t: np.ndarray | None = None
    pivot: np.ndarray | None = None
    removed: GaussianArrays | None = None
    semantics: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    before: object = None
    after: object = None


def inverse_affine(A: np.ndarray, t: np.ndarray, pivot: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A', t', p') with A' (x' - p') + p' + t' = x for x' = A (x - p) + p + t."""
    A_inv = np.linalg.inv(np.asarray(A, np.float64))
    p2 = np.asarray(pivot, np.float64) + np.asarray(t, np.float64)
    return A_inv, -np.asarray(t, np.float64), p2


class EditHistory:
    """Applies edits to a map and keeps undo / redo stacks (thread-safe).

    Args:
        hybrid_map: the map to edit.
        max_depth: undo depth (assumption: 100 edits).
    """

    def __init__(self, hybrid_map: HybridMap, max_depth: int = 100) -> None:
        self.map = hybrid_map
        self.max_depth = max_depth
        self.undo_stack: list[EditRecord] = []
        self.redo_stack: list[EditRecord] = []
        self._lock = threading.RLock()

    def transform(
        self, object_id: int, ids: np.ndarray, A: np.ndarray, t: np.ndarray, pivot: np.ndarray,
        before: object = None, after: object = None,
    ) -> EditRecord:
        """x' = A (x - pivot) + pivot + t on the Gaussians ``ids`` (world metres)."""
        A = np.asarray(A, np.float64)
        if A.shape != (3, 3) or abs(np.linalg.det(A)) < 1e-9:
            raise ValueError(f"edit matrix must be an invertible 3x3, got shape {A.shape}")
        rec = EditRecord("transform", object_id, np.asarray(ids, np.int64), A, np.asarray(t, np.float64),
                         np.asarray(pivot, np.float64), before=before, after=after)
        with self._lock:
            self._apply(rec)
            self._push(rec)
        return rec

    def delete(self, object_id: int, ids: np.ndarray, before: object = None) -> EditRecord:
        """Remove the Gaussians ``ids`` (and the semantic voxels only they link to)."""
        rec = EditRecord("delete", object_id, np.asarray(ids, np.int64), before=before)
        with self._lock:
            self._apply(rec)
            self._push(rec)
        return rec

    def _push(self, rec: EditRecord) -> None:
        self.undo_stack.append(rec)
        del self.undo_stack[: max(0, len(self.undo_stack) - self.max_depth)]
        self.redo_stack.clear()

    def _apply(self, rec: EditRecord) -> None:
        m = self.map
        if rec.kind == "transform":
            m.transform_gaussians(rec.ids, rec.A, rec.t, rec.pivot)
            return
        with m.mutate():
            snap_vox = m.gaussians.voxel_ids[m.gaussians.rows_of(rec.ids)].cpu().numpy()
            uniq = np.unique(snap_vox)
            found, emb, conf = m.semantics.get(uniq)
            vox, emb, conf = uniq[found], emb[found], conf[found]
            rec.removed = m.remove_gaussians(rec.ids)
            still, _, _ = m.semantics.get(vox)
            gone = ~still
            rec.semantics = (vox[gone], emb[gone], conf[gone])

    def _revert(self, rec: EditRecord) -> None:
        m = self.map
        if rec.kind == "transform":
            A, t, p = inverse_affine(rec.A, rec.t, rec.pivot)  # type: ignore[arg-type]
            m.transform_gaussians(rec.ids, A, t, p)
            return
        g = rec.removed
        if g is None or len(g) == 0:
            return
        with m.mutate():
            m.gaussians.add(means=g.means, quats=g.quats, scales=g.scales, opacities=g.opacities, colors=g.colors,
                            voxel_ids=g.voxel_ids, keyframe=g.keyframes, ids=g.ids)
            if rec.semantics is not None and len(rec.semantics[0]):
                m.semantics.fuse(*rec.semantics)

    def undo(self) -> EditRecord | None:
        """Revert the last edit; returns it (None when there is nothing to undo)."""
        with self._lock:
            if not self.undo_stack:
                return None
            rec = self.undo_stack.pop()
            self._revert(rec)
            self.redo_stack.append(rec)
            return rec

    def redo(self) -> EditRecord | None:
        """Re-apply the last undone edit; returns it (None when there is nothing to redo)."""
        with self._lock:
            if not self.redo_stack:
                return None
            rec = self.redo_stack.pop()
            self._apply(rec)
            self.undo_stack.append(rec)
            return rec
