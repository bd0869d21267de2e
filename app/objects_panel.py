"""Objects panel: the objects of the last query as scene subtrees, a transform gizmo, scale, delete, undo/redo.

Scene layout per object ``k`` (world frame, metres): ``/objects/k`` is a frame at the box pose (centre, box
rotation), with children ``box`` (wireframe, box size), ``label`` and ``splats`` (the object's Gaussians in the
object's frame; the map chunks hide them). One gizmo ``/gizmo`` sits on the selected object: while it is dragged
only the object's frame pose is updated (a small pose message; its children follow), and on release ("end") the
move is committed to the map as one affine edit x' = R_new R_old^T (x - c_old) + c_new.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from collections.abc import Callable

import numpy as np
import viser

from app.editing import EditHistory, EditRecord
from app.scene_stream import ObjectSplats, matrix_from_wxyz, wxyz_from_matrix
from opengs_fusion.query.engine import QueryResult

log = logging.getLogger(__name__)

NONE = "(none)"


@dataclasses.dataclass
class ViewObject:
    """One object in the viewer.

    Attributes:
        id: object id (its index in the query result). query: the query text.
        ids: int64 [n] stable Gaussian ids.
        center: float64 [3] committed box centre (world, metres). R: float64 [3, 3] committed box-to-world rotation.
        size: float64 [3] box extents along R's columns, metres.
        score: mean similarity. threshold: the threshold that selected it. source: how it was chosen.
        deleted: removed from the map (undo brings it back).
    """

    id: int
    query: str
    ids: np.ndarray
    center: np.ndarray
    R: np.ndarray
    size: np.ndarray
    score: float
    threshold: float
    source: str
    deleted: bool = False

    @property
    def name(self) -> str:
        return f"/objects/{self.id}"

    def pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.center.copy(), self.R.copy(), self.size.copy()

    def to_json(self) -> dict:
        from opengs_fusion.query.objects import rpy_from_rotation

        return {
            "id": int(self.id),
            "query": self.query,
            "center": [float(x) for x in self.center],
            "size": [float(x) for x in self.size],
            "rotation_rpy": [float(x) for x in rpy_from_rotation(self.R)],
            "num_gaussians": int(len(self.ids)),
            "threshold": float(self.threshold),
            "threshold_source": self.source,
            "score": float(self.score),
        }


class ObjectsPanel:
    """GUI and scene state of the objects; all edits go through :class:`EditHistory`.

    Args:
        server: the viser server.
        lock: the app's edit lock (held around every commit and around the streamer's snapshot, so object splats
            are always expressed in the committed object frame).
        history: returns the edit history of the current map (None while no map exists).
        on_change: called after any change that should be streamed soon (the map or the objects changed).
        on_forget: called with an object's node name when its subtree is removed from the scene.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        lock: threading.RLock,
        history: Callable[[], EditHistory | None],
        on_change: Callable[[], None],
        on_forget: Callable[[str], None],
    ) -> None:
        self.server = server
        self.lock = lock
        self._history = history
        self._on_change = on_change
        self._on_forget = on_forget
        self.objects: dict[int, ViewObject] = {}
        self.selected: int | None = None
        self._frames: dict[int, viser.FrameHandle] = {}
        self._boxes: dict[int, viser.BoxHandle] = {}
        self._gizmo: viser.TransformControlsHandle | None = None
        self.commits = 0
        gui = server.gui
        with gui.add_folder("Objects"):
            self.list_md = gui.add_markdown("No objects yet: run a query.")
            self.select_dd = gui.add_dropdown("Object", (NONE,), initial_value=NONE)
            self.scale_in = gui.add_vector3("Scale", (1.0, 1.0, 1.0), step=0.05, hint="scale along the box axes")
            self.scale_btn = gui.add_button("Apply scale")
            self.delete_btn = gui.add_button("Delete object", color="red")
            self.undo_btn = gui.add_button("Undo")
            self.redo_btn = gui.add_button("Redo")
            with gui.add_form("Instruction") as self.instr_form:
                self.instr_text = gui.add_text("Instruction", "", hint="e.g. move the chair 1 m to the left")
                self.instr_btn = gui.add_button("Apply instruction")
            self.status_md = gui.add_markdown("")
        self.select_dd.on_update(self._on_select)
        self.scale_btn.on_click(lambda _e: self._guard(self._scale_selected))
        self.delete_btn.on_click(lambda _e: self._guard(self._delete_selected))
        self.undo_btn.on_click(lambda _e: self._guard(self.undo))
        self.redo_btn.on_click(lambda _e: self._guard(self.redo))
        self.instr_btn.on_click(lambda _e: self.instr_form.submit())
        self.instr_form.on_submit(lambda _e: self._guard(lambda: self.apply_instruction(self.instr_text.value)))

    # ------------------------------------------------------------------------------------------------------------
    def _guard(self, fn: Callable[[], object]) -> None:
        try:
            fn()
        except Exception as e:  # shown in the panel, never a dead callback
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            log.warning("edit failed: %s", msg)
            self.status_md.content = f"**error:** {msg}"

    def set_result(self, result: QueryResult) -> None:
        """Replace the objects by those of a query result (the previous objects go back into the map chunks)."""
        with self.lock:
            self.clear()
            for o in result.objects:
                vo = ViewObject(
                    id=int(o.id), query=o.query, ids=np.asarray(o.gaussian_ids, np.int64).copy(),
                    center=np.asarray(o.box.center, np.float64).copy(), R=np.asarray(o.box.rotation, np.float64).copy(),
                    size=np.asarray(o.box.size, np.float64).copy(), score=float(o.score), threshold=float(o.threshold),
                    source=o.threshold_source,
                )
                self.objects[vo.id] = vo
                self._add_nodes(vo)
            self._refresh_gui()
        self._on_change()

    def clear(self) -> None:
        """Remove every object node (the map keeps its Gaussians)."""
        with self.lock:
            self._detach_gizmo()
            for vo in list(self.objects.values()):
                self._remove_nodes(vo)
            self.objects.clear()
            self.selected = None
            self._refresh_gui()

    def views(self) -> list[ObjectSplats]:
        """The live objects' splat groups in their committed frames (call under ``lock``)."""
        return [ObjectSplats(vo.name, vo.ids, vo.R.copy(), vo.center.copy())
                for vo in self.objects.values() if not vo.deleted]

    def live(self) -> list[ViewObject]:
        with self.lock:
            return [vo for vo in self.objects.values() if not vo.deleted]

    # ------------------------------------------------------------------------------------------------------------
    def _add_nodes(self, vo: ViewObject) -> None:
        sc = self.server.scene
        self._frames[vo.id] = sc.add_frame(vo.name, show_axes=False, wxyz=wxyz_from_matrix(vo.R), position=vo.center)
        box = sc.add_box(f"{vo.name}/box", dimensions=tuple(float(x) for x in vo.size), wireframe=True,
                         color=(255, 215, 0))
        box.on_click(lambda _e, oid=vo.id: self.select(oid))
        self._boxes[vo.id] = box
        sc.add_label(f"{vo.name}/label", f"{vo.id}: {vo.query} ({vo.score:.2f})",
                     position=(0.0, 0.0, float(vo.size[2]) / 2 + 0.05))

    def _remove_nodes(self, vo: ViewObject) -> None:
        self.server.scene.remove_by_name(vo.name)
        self._frames.pop(vo.id, None)
        self._boxes.pop(vo.id, None)
        self._on_forget(vo.name)

    def _set_pose_nodes(self, vo: ViewObject) -> None:
        f = self._frames.get(vo.id)
        if f is not None:
            with self.server.atomic():
                f.wxyz = wxyz_from_matrix(vo.R)
                f.position = vo.center
        b = self._boxes.get(vo.id)
        if b is not None:
            b.dimensions = tuple(float(x) for x in vo.size)

    def _refresh_gui(self) -> None:
        live = [vo for vo in self.objects.values() if not vo.deleted]
        if not live:
            self.list_md.content = "No objects yet: run a query."
        else:
            rows = ["| id | query | Gaussians | score | thr |", "|---|---|---|---|---|"]
            rows += [f"| {vo.id} | {vo.query} | {len(vo.ids)} | {vo.score:.2f} | {vo.threshold:.2f} |" for vo in live]
            self.list_md.content = "\n".join(rows)
        opts = (NONE, *[str(vo.id) for vo in live])
        sel = str(self.selected) if self.selected is not None and str(self.selected) in opts else NONE
        self.select_dd.options = opts
        if self.select_dd.value != sel:
            self.select_dd.value = sel

    # ------------------------------------------------------------------------------------------------------------
    def _on_select(self, _event: object) -> None:
        v = self.select_dd.value
        oid = None if v == NONE else int(v)
        if oid != self.selected:
            self.select(oid)

    def select(self, oid: int | None) -> None:
        """Put the gizmo on object ``oid`` (None: no gizmo)."""
        with self.lock:
            vo = self.objects.get(oid) if oid is not None else None
            if vo is None or vo.deleted:
                oid, vo = None, None
            self.selected = oid
            self._detach_gizmo()
            if vo is not None:
                g = self.server.scene.add_transform_controls(
                    "/gizmo", scale=max(0.3, float(vo.size.max())), wxyz=wxyz_from_matrix(vo.R), position=vo.center,
                    depth_test=False,
                )
                g.on_update(self._on_gizmo)
                self._gizmo = g
            if str(oid if oid is not None else NONE) != self.select_dd.value:
                self.select_dd.value = NONE if oid is None else str(oid)

    def _detach_gizmo(self) -> None:
        if self._gizmo is not None:
            self._gizmo.remove()
            self._gizmo = None

    def _on_gizmo(self, event: viser.TransformControlsEvent) -> None:
        oid = self.selected
        if oid is None:
            return
        pos = np.asarray(event.target.position, np.float64)
        wxyz = np.asarray(event.target.wxyz, np.float64)
        if event.phase == "end":
            self._guard(lambda: self.commit_pose(oid, pos, wxyz))
            return
        f = self._frames.get(oid)  # preview: move the object's frame only (cheap pose message)
        if f is not None:
            with self.server.atomic():
                f.position = pos
                f.wxyz = wxyz

    # ------------------------------------------------------------------------------------------------------------
    def _hist(self) -> EditHistory:
        h = self._history()
        if h is None:
            raise ValueError("no map to edit yet")
        return h

    def _obj(self, oid: int | None) -> ViewObject:
        vo = self.objects.get(oid) if oid is not None else None
        if vo is None or vo.deleted:
            raise ValueError("select an object first" if oid is None else f"object {oid} does not exist")
        return vo

    def commit_pose(self, oid: int, position: np.ndarray, wxyz: np.ndarray) -> EditRecord | None:
        """Move object ``oid`` to a new pose (world centre, box rotation as wxyz) and apply it to the map."""
        with self.lock:
            vo = self._obj(oid)
            R_new = matrix_from_wxyz(wxyz)
            c_new = np.asarray(position, np.float64)
            if np.allclose(c_new, vo.center, atol=1e-6) and np.allclose(R_new, vo.R, atol=1e-7):
                return None
            before = vo.pose()
            A = R_new @ vo.R.T
            rec = self._hist().transform(vo.id, vo.ids, A, c_new - vo.center, vo.center, before=before,
                                         after=(c_new, R_new, vo.size.copy()))
            vo.center, vo.R = c_new, R_new
            self._set_pose_nodes(vo)
            if self._gizmo is not None and self.selected == oid:
                self._gizmo.position, self._gizmo.wxyz = c_new, wxyz_from_matrix(R_new)
            self.commits += 1
            self.status_md.content = f"moved object {oid} by {np.round(c_new - before[0], 3).tolist()} m"
        self._on_change()
        return rec

    def scale(self, oid: int, factors: np.ndarray) -> EditRecord:
        """Scale object ``oid`` about its box centre by ``factors`` (float [3], along the box axes)."""
        s = np.asarray(factors, np.float64).reshape(3)
        if np.any(s <= 0) or not np.all(np.isfinite(s)):
            raise ValueError(f"scale factors must be finite and > 0, got {s.tolist()}")
        with self.lock:
            vo = self._obj(oid)
            A = vo.R @ np.diag(s) @ vo.R.T
            before = vo.pose()
            rec = self._hist().transform(vo.id, vo.ids, A, np.zeros(3), vo.center, before=before,
                                         after=(vo.center.copy(), vo.R.copy(), vo.size * s))
            vo.size = vo.size * s
            self._set_pose_nodes(vo)
            self.server.scene.add_label(f"{vo.name}/label", f"{vo.id}: {vo.query} ({vo.score:.2f})",
                                        position=(0.0, 0.0, float(vo.size[2]) / 2 + 0.05))
            self.status_md.content = f"scaled object {oid} by {s.tolist()}"
        self._on_change()
        return rec

    def _scale_selected(self) -> None:
        self.scale(self._obj(self.selected).id, np.asarray(self.scale_in.value))
        self.scale_in.value = (1.0, 1.0, 1.0)

    def delete(self, oid: int) -> EditRecord:
        """Remove object ``oid``'s Gaussians from the map and its subtree from the scene."""
        with self.lock:
            vo = self._obj(oid)
            rec = self._hist().delete(vo.id, vo.ids, before=vo.pose())
            vo.deleted = True
            if self.selected == oid:
                self.selected = None
                self._detach_gizmo()
            self._remove_nodes(vo)
            self._refresh_gui()
            self.status_md.content = f"deleted object {oid} ({len(vo.ids)} Gaussians)"
        self._on_change()
        return rec

    def _delete_selected(self) -> None:
        self.delete(self._obj(self.selected).id)

    def _restore(self, rec: EditRecord, state: object) -> None:
        vo = self.objects.get(rec.object_id)
        if vo is None:
            return
        if rec.kind == "delete":
            vo.deleted = not vo.deleted
            if vo.deleted:
                self._remove_nodes(vo)
            else:
                self._add_nodes(vo)
            self._refresh_gui()
            return
        c, R, size = state  # type: ignore[misc]
        vo.center, vo.R, vo.size = np.asarray(c).copy(), np.asarray(R).copy(), np.asarray(size).copy()
        if not vo.deleted:
            self._set_pose_nodes(vo)
            if self._gizmo is not None and self.selected == vo.id:
                self._gizmo.position, self._gizmo.wxyz = vo.center, wxyz_from_matrix(vo.R)

    def undo(self) -> EditRecord | None:
        with self.lock:
            rec = self._hist().undo()
            if rec is not None:
                self._restore(rec, rec.before)
            self.status_md.content = "nothing to undo" if rec is None else f"undid {rec.kind} of object {rec.object_id}"
        self._on_change()
        return rec

    def redo(self) -> EditRecord | None:
        with self.lock:
            rec = self._hist().redo()
            if rec is not None:
                self._restore(rec, rec.after)
            self.status_md.content = "nothing to redo" if rec is None else f"redid {rec.kind} of object {rec.object_id}"
        self._on_change()
        return rec

    # ------------------------------------------------------------------------------------------------------------
    def apply_instruction(self, text: str) -> list[EditRecord]:
        """A language instruction ("move the chair 1 m to the left") through the edit module's grammar."""
        text = (text or "").strip()
        if not text:
            raise ValueError("empty instruction")
        try:
            from opengs_fusion.edit import parse_instruction  # type: ignore[attr-defined]
        except ImportError as e:
            raise ValueError("the instruction grammar (opengs_fusion.edit) is not available in this build") from e
        ops = parse_instruction(text)
        return self._apply_ops(ops)

    def _apply_ops(self, ops: object) -> list[EditRecord]:  # filled in when the edit module lands
        raise ValueError(f"cannot apply edit operations {ops!r}")
