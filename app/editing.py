"""Edits from the viewer, through the edit module (``opengs_fusion.edit``): one Editor + ObjectRegistry per map.

A gizmo release becomes ``rotate`` (about the box centre) + ``translate`` ops on ``object <id>`` applied as one
undoable step, so x' = R_d (x - c_old) + c_old + (c_new - c_old) with R_d = R_new R_old^T; scale, delete and
language instructions are ops too. Undo / redo restore the map exactly (the edit module records the rows).
"""

from __future__ import annotations

import math
import threading

import numpy as np
from scipy.spatial.transform import Rotation

from opengs_fusion.edit import EditOp, Editor, HistoryEntry, ObjectRegistry, parse_instruction
from opengs_fusion.map.hybrid import HybridMap
from opengs_fusion.query.objects import QueryObject


def pose_ops(oid: int, c_old: np.ndarray, R_old: np.ndarray, c_new: np.ndarray, R_new: np.ndarray,
             eps_m: float = 1e-6, eps_rad: float = 1e-7) -> list[EditOp]:
    """Ops moving object ``oid`` from pose (c_old, R_old) to (c_new, R_new) (world, metres, box-to-world)."""
    target = f"object {int(oid)}"
    ops: list[EditOp] = []
    R_d = np.asarray(R_new, np.float64) @ np.asarray(R_old, np.float64).T
    rv = Rotation.from_matrix(R_d).as_rotvec()
    ang = float(np.linalg.norm(rv))
    if ang > eps_rad:
        ops.append(EditOp("rotate", target, angle_deg=math.degrees(ang), axis=tuple(rv / ang)))
    t = np.asarray(c_new, np.float64) - np.asarray(c_old, np.float64)
    if float(np.linalg.norm(t)) > eps_m:
        ops.append(EditOp("translate", target, vector=tuple(t)))
    return ops


class SceneEditor:
    """The objects of one map and their edit history (thread-safe).

    Args:
        hybrid_map: the map to edit.
    """

    def __init__(self, hybrid_map: HybridMap) -> None:
        self.map = hybrid_map
        self.registry = ObjectRegistry()
        self.editor = Editor(hybrid_map, self.registry)
        self._lock = threading.RLock()

    def objects(self) -> list[QueryObject]:
        with self._lock:
            return list(self.registry)

    def replace_objects(self, objects: list[QueryObject]) -> list[int]:
        """Show exactly these objects from now on (a new query result); returns their registry ids."""
        with self._lock:
            for o in list(self.registry):
                self.registry.remove(o.id)
            return [self.registry.add(o) for o in objects]

    def apply(self, ops: list[EditOp], instruction: str = "", camera_T_wc: np.ndarray | None = None) -> HistoryEntry:
        with self._lock:
            return self.editor.apply(ops, instruction, camera_T_wc)

    def instruction(self, text: str, camera_T_wc: np.ndarray | None = None) -> HistoryEntry:
        """Parse with the built-in grammar (camera-frame directions when a viewer pose is given) and apply."""
        ops = parse_instruction(text, "camera" if camera_T_wc is not None else "world")
        return self.apply(ops, text, camera_T_wc)

    def undo(self) -> HistoryEntry:
        with self._lock:
            return self.editor.undo()

    def redo(self) -> HistoryEntry:
        with self._lock:
            return self.editor.redo()
