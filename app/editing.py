"""Edits from the viewer, through the edit module (``opengs_fusion.edit``): one Editor + ObjectRegistry per map.

A gizmo release becomes ``rotate`` (about the box centre) + ``translate`` ops on ``object <id>`` applied as one
undoable step, so x' = R_d (x - c_old) + c_old + (c_new - c_old) with R_d = R_new R_old^T; scale, delete and
language instructions are ops too. Undo / redo restore the map exactly (the edit module records the rows).

An instruction's object phrase that no shown object matches ("delete the bins" before any query) is found by a
query (:func:`query_finder`: the query panel's current mode, threshold and judge, as the ``query`` command would
run it); a plural phrase edits every object found, a singular one the most confident
(``opengs_fusion.edit.registry.ground_targets``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
from collections.abc import Callable, Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from app.query_panel import QueryRequest, make_judge
from opengs_fusion.edit import EditOp, Editor, HistoryEntry, ObjectRegistry, parse_instruction
from opengs_fusion.edit.history import EditHistory
from opengs_fusion.edit.registry import Finder, Grounded, ground_targets, target_query
from opengs_fusion.map.hybrid import HybridMap
from opengs_fusion.query.engine import QueryConfig, QueryEngine, QueryResult
from opengs_fusion.query.judges.factory import MLLMSettings
from opengs_fusion.query.objects import QueryObject
from opengs_fusion.semantics.base import TextEncoder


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


def query_finder(
    get_map: Callable[[], HybridMap | None],
    text_encoder: TextEncoder | None,
    config: QueryConfig,
    request: Callable[[], QueryRequest],
    mllm: MLLMSettings | None = None,
) -> Finder:
    """A finder for :func:`~opengs_fusion.edit.registry.ground_targets`: text -> the query's result on the current
    map, with the mode, threshold and judge of ``request()`` (an ``app.query_panel.QueryRequest``, e.g. the
    query form's current values; ``mllm``: the server's configured MLLM judge, as the query panel has it)."""
    def find(text: str) -> QueryResult:
        if text_encoder is None:
            raise ValueError("this map has no semantics (--semantics none): objects cannot be found by name")
        hm = get_map()
        if hm is None:
            raise ValueError("no map yet")
        req = dataclasses.replace(request(), text=text)
        judge = make_judge(req, mllm) if req.mode == "adaptive" else None
        return QueryEngine(text_encoder, judge, config).query(hm.snapshot(), text, mode=req.mode,
                                                              threshold=req.threshold)

    return find


def objects_key(registry: ObjectRegistry, history: EditHistory) -> tuple:
    """What identifies the objects and the edit history between two saves (ids, names, boxes, Gaussian counts;
    history length and cursor), so that a new query result is saved although the map itself did not change."""
    objs = tuple((int(o.id), o.query, len(o.gaussian_ids),
                  *(np.asarray(a, np.float64).round(6).tobytes() for a in (o.box.center, o.box.size, o.box.rotation)))
                 for o in registry)
    return objs, len(history.entries), history.cursor


class SceneEditor:
    """The objects of one map and their edit history (thread-safe).

    Args:
        hybrid_map: the map to edit.
        registry, history: the objects and edit history to start from (a map loaded from a checkpoint: what was
            saved with it); None = none.
    """

    def __init__(self, hybrid_map: HybridMap, registry: ObjectRegistry | None = None,
                 history: EditHistory | None = None) -> None:
        self.map = hybrid_map
        self.registry = registry if registry is not None else ObjectRegistry()
        self.editor = Editor(hybrid_map, self.registry, history)
        self._lock = threading.RLock()

    @property
    def history(self) -> EditHistory:
        return self.editor.history

    @contextlib.contextmanager
    def locked(self) -> Iterator[SceneEditor]:
        """Hold off every edit, query result and undo while the block runs (a checkpoint save)."""
        with self._lock:
            yield self

    def state_key(self) -> tuple:
        """:func:`objects_key` of the current objects and history."""
        with self._lock:
            return objects_key(self.registry, self.history)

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

    def ground(self, text: str, camera_T_wc: np.ndarray | None, find: Finder) -> tuple[list[EditOp], list[Grounded]]:
        """Parse an instruction and find the objects no stored one matches by a query (``find``; added to the
        registry). Returns (ops ready for :meth:`apply`, what each query chose); roll back with :meth:`discard`.
        The queries run before this editor's lock is taken (and never under the app's edit lock)."""
        ops = parse_instruction(text, "camera" if camera_T_wc is not None else "world")
        with self._lock:
            specs = [target_query(op.target) for op in ops if not self.registry.find(op.target)[0]]
        answers = {spec[1]: find(spec[1]) for spec in specs if spec is not None}
        with self._lock:
            return ground_targets(self.registry, ops, lambda q: answers[q] if q in answers else find(q))

    def discard(self, grounded: list[Grounded]) -> None:
        """Drop the objects :meth:`ground` added (the edit using them failed)."""
        with self._lock:
            self.registry.discard(o.id for g in grounded for o in g.objects)

    def undo(self) -> HistoryEntry:
        with self._lock:
            return self.editor.undo()

    def redo(self) -> HistoryEntry:
        with self._lock:
            return self.editor.redo()
