"""Edit history (undo / redo) and the editor that applies a list of ops as one undoable step.

An instruction ("move the chair 1 m left and delete the bins") becomes one :class:`HistoryEntry` holding one
:class:`~opengs_fusion.edit.operations.AppliedEdit` per (op, object); undo reverts the whole instruction. All
targets are resolved before anything changes, so an unknown or ambiguous object leaves the map untouched; if an
apply fails midway, the edits already made are undone before the error propagates.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from opengs_fusion.edit.operations import AppliedEdit, EditError, EditOp, apply_to_object, redo_edit, undo_edit
from opengs_fusion.edit.registry import ObjectRegistry
from opengs_fusion.map.hybrid import HybridMap


@dataclasses.dataclass
class HistoryEntry:
    """One undoable step: the instruction text and the per-object edits in application order."""

    instruction: str
    edits: list[AppliedEdit]


@dataclasses.dataclass
class EditHistory:
    """Undo/redo stack. ``entries[:cursor]`` are applied; ``entries[cursor:]`` can be redone.

    Attributes:
        entries: the steps.
        cursor: number of applied steps.
        max_entries: oldest steps are dropped beyond this (assumption: 50; each step stores the touched Gaussian
            rows and semantic voxels).
    """

    entries: list[HistoryEntry] = dataclasses.field(default_factory=list)
    cursor: int = 0
    max_entries: int = 50

    @property
    def can_undo(self) -> bool:
        return self.cursor > 0

    @property
    def can_redo(self) -> bool:
        return self.cursor < len(self.entries)

    def push(self, entry: HistoryEntry) -> None:
        """Record a new step (drops the redo tail)."""
        del self.entries[self.cursor :]
        self.entries.append(entry)
        if len(self.entries) > self.max_entries:
            del self.entries[: len(self.entries) - self.max_entries]
        self.cursor = len(self.entries)


def _undo_entry(hmap: HybridMap, registry: ObjectRegistry, entry: HistoryEntry) -> None:
    for e in reversed(entry.edits):
        registry.put(undo_edit(hmap, e))


class Editor:
    """Applies edit ops to a map and its object registry, with undo/redo.

    Takes no lock of its own: a caller with other threads (the viewer) serialises ``apply`` / ``undo`` / ``redo``
    under its edit lock, and every map change happens inside ``HybridMap.mutate()`` (lock order: app edit lock ->
    editor -> map lock).

    Args:
        hmap: the map (all changes go through its lock).
        registry: the scene's objects.
        history: the undo stack (a new one if None).
    """

    def __init__(self, hmap: HybridMap, registry: ObjectRegistry, history: EditHistory | None = None) -> None:
        self.map = hmap
        self.registry = registry
        self.history = history if history is not None else EditHistory()

    def apply(
        self, ops: list[EditOp], instruction: str = "", camera_T_wc: np.ndarray | None = None
    ) -> HistoryEntry:
        """Apply ops as one undoable step; returns it.

        Raises:
            EditError: an unknown/ambiguous target, an op on an object deleted earlier in the same list, or a
                camera-frame op without ``camera_T_wc``; the map and registry are unchanged.
        """
        if not ops:
            raise EditError("no edit operations")
        plan: list[tuple[EditOp, list[int]]] = []
        deleted: set[int] = set()
        for op in ops:
            ids = [o.id for o in self.registry.resolve(op.target)]
            gone = deleted.intersection(ids)
            if gone:
                raise EditError(f"{op.target!r} was deleted earlier in the same instruction")
            if op.kind == "delete":
                deleted.update(ids)
            if op.frame == "camera" and camera_T_wc is None and op.kind in ("translate", "rotate"):
                raise EditError("camera-frame edits need the viewer camera pose")
            plan.append((op, ids))
        entry = HistoryEntry(instruction=instruction or "; ".join(op.describe() for op in ops), edits=[])
        try:
            for op, ids in plan:
                for oid in ids:
                    edit = apply_to_object(self.map, self.registry.get(oid), op, camera_T_wc)
                    entry.edits.append(edit)
                    if edit.after is None:
                        self.registry.remove(oid)
                    else:
                        self.registry.put(edit.after)
        except BaseException:
            _undo_entry(self.map, self.registry, entry)
            raise
        self.history.push(entry)
        return entry

    def undo(self) -> HistoryEntry:
        """Revert the last applied step exactly. Raises EditError when there is nothing to undo."""
        if not self.history.can_undo:
            raise EditError("nothing to undo")
        self.history.cursor -= 1
        entry = self.history.entries[self.history.cursor]
        _undo_entry(self.map, self.registry, entry)
        return entry

    def redo(self) -> HistoryEntry:
        """Re-apply the next undone step. Raises EditError when there is nothing to redo."""
        if not self.history.can_redo:
            raise EditError("nothing to redo")
        entry = self.history.entries[self.history.cursor]
        for e in entry.edits:
            after = redo_edit(self.map, e)
            if after is None:
                self.registry.remove(e.object_id)
            else:
                self.registry.put(after)
        self.history.cursor += 1
        return entry
