"""Objects panel: the objects of the last query as scene subtrees, a transform gizmo, scale, delete, undo/redo.

Scene layout per object ``k`` (world frame, metres): ``/objects/k`` is a frame at the box pose (centre, box
rotation), with children ``box`` (wireframe, box size), ``label`` and ``splats`` (the object's Gaussians in the
object's frame; the map chunks hide them). One gizmo ``/gizmo`` sits on the selected object: while it is dragged
only the object's frame pose is updated (a small pose message; its children follow), and on release ("end") the
move is committed to the map as one undoable edit x' = R_new R_old^T (x - c_old) + c_new (see ``app.editing``).
The edit module's ObjectRegistry is the source of truth: after every edit, undo or redo the scene is synced to it.

The object list and the object dropdown are sorted by confidence (``QueryObject.confidence`` in [0, 1], else
``score``) and each 3D label shows it ("#3 chair 0.87"); a query without objects says "no <query> found" (with the
engine's reason) instead of showing boxes. Query, instruction and error text is escaped (``app.markup``) before it
goes into Markdown or a label.

The list, the object dropdown and the status line are shared by every client; the edit controls (scale, delete,
undo, redo, instructions) and the gizmo are built through ``app.roles.Roles``: once for all with one role, per
editor client with an editor token set (a read-only client sees none of them, and its edit events are refused).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from collections.abc import Callable

import numpy as np
import viser

from app.editing import SceneEditor, pose_ops
from app.markup import escape_label, escape_markdown
from app.roles import Roles
from app.scene_stream import ObjectSplats, matrix_from_wxyz, wxyz_from_matrix
from opengs_fusion.commands.common import error_line
from opengs_fusion.edit import EditOp, HistoryEntry
from opengs_fusion.edit.registry import Finder, Grounded, confidence_of
from opengs_fusion.query.engine import QueryResult
from opengs_fusion.query.objects import QueryObject

log = logging.getLogger(__name__)

NONE = "(none)"
NO_OBJECTS = "No objects yet: run a query."


@dataclasses.dataclass
class ViewObject:
    """One object as shown (a copy of its registry entry).

    Attributes:
        id: registry id. query: the query text. ids: int64 [n] stable Gaussian ids.
        center: float64 [3] box centre (world, metres). R: float64 [3, 3] box-to-world rotation.
        size: float64 [3] box extents along R's columns, metres.
        score: mean similarity. threshold: the threshold that selected it. source: how it was chosen.
        confidence: in [0, 1], how sure the query is that this is the object (the list is sorted by it).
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
    confidence: float = 0.0

    @staticmethod
    def of(o: QueryObject) -> ViewObject:
        return ViewObject(
            id=int(o.id), query=o.query, ids=np.asarray(o.gaussian_ids, np.int64).copy(),
            center=np.asarray(o.box.center, np.float64).copy(), R=np.asarray(o.box.rotation, np.float64).copy(),
            size=np.asarray(o.box.size, np.float64).copy(), score=float(o.score), threshold=float(o.threshold),
            source=o.threshold_source, confidence=confidence_of(o),
        )

    @property
    def name(self) -> str:
        return f"/objects/{self.id}"


class ObjectsPanel:
    """GUI and scene state of the objects; all edits go through the edit module (:class:`SceneEditor`).

    Args:
        server: the viser server.
        lock: the app's edit lock (held around every commit and around the streamer's snapshot, so object splats
            are always expressed in the committed object frame).
        editor: returns the scene editor of the current map (None while no map exists).
        on_change: called after any change that should be streamed soon (the map or the objects changed).
        on_forget: called with an object's node name when its subtree is removed from the scene.
        find: looks up an instruction's object phrase that no shown object matches (text -> query result, e.g.
            :func:`app.editing.query_finder`); None: instructions only edit the shown objects.
        roles: who gets the edit controls and the gizmo (None: every client, one role).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        lock: threading.RLock,
        editor: Callable[[], SceneEditor | None],
        on_change: Callable[[], None],
        on_forget: Callable[[str], None],
        find: Finder | None = None,
        roles: Roles | None = None,
    ) -> None:
        self.server = server
        self.roles = roles
        self.find = find
        self._empty_note = NO_OBJECTS
        self.lock = lock
        self._editor = editor
        self._on_change = on_change
        self._on_forget = on_forget
        self.objects: dict[int, ViewObject] = {}
        self.selected: int | None = None
        self._frames: dict[int, viser.FrameHandle] = {}
        self._boxes: dict[int, viser.BoxHandle] = {}
        self._gizmo: viser.TransformControlsHandle | None = None  # the shared gizmo (one role)
        self._client_gizmos: dict[int, viser.TransformControlsHandle] = {}  # per editor client (split roles)
        self.commits = 0
        gui = server.gui
        with gui.add_folder("Objects") as self.folder:
            self.list_md = gui.add_markdown(NO_OBJECTS)
            self.select_dd = gui.add_dropdown("Object", (NONE,), initial_value=NONE)
            self.status_md = gui.add_markdown("")
        self.select_dd.on_update(self._on_select)
        if roles is None:
            self._edit_controls(server.gui, None)
        else:
            roles.editor_controls(self._edit_controls)
            roles.on_editor_connect(self._gizmo_for_client)

    def _edit_controls(self, gui: viser.GuiApi, _client: viser.ClientHandle | None) -> None:
        """Scale, delete, undo, redo and the instruction form, between the object dropdown and the status line."""
        order = self.select_dd.order
        step = iter(range(1, 100))

        def at() -> float:
            return order + next(step) * 1e-3

        with self.folder:
            scale_in = gui.add_vector3("Scale", (1.0, 1.0, 1.0), step=0.05, hint="scale along the box axes",
                                       order=at())
            buttons = {name: gui.add_button(label, color=color, order=at()) for name, label, color in (
                ("scale", "Apply scale", None), ("delete", "Delete object", "red"), ("undo", "Undo", None),
                ("redo", "Redo", None))}
            with gui.add_form("Instruction", order=at()) as form:
                text = gui.add_text("Instruction", "", hint="e.g. move the chair 1 m to the left")
                frame = gui.add_dropdown("Directions", ("world", "my view"), initial_value="world")
                apply_btn = gui.add_button("Apply instruction")
        actions = {"scale": lambda _e: self._scale_selected(scale_in), "delete": lambda _e: self._delete_selected(),
                   "undo": lambda _e: self.undo(), "redo": lambda _e: self.redo()}
        for name, btn in buttons.items():
            btn.on_click(self._edit_callback(f"{name} objects", actions[name]))
        apply_btn.on_click(lambda _e: form.submit())
        form.on_submit(self._edit_callback("edit objects", lambda e: self._instruction_from_form(e, text, frame)))

    def _edit_callback(self, what: str, fn: Callable[[object], object]) -> Callable[[object], None]:
        """``fn(event)`` guarded: refused for a read-only client (``roles``), errors shown in the status line."""
        def run(event: object) -> None:
            self._guard(lambda: fn(event))

        return run if self.roles is None else self.roles.guard(what, run)

    # ------------------------------------------------------------------------------------------------------------
    def _guard(self, fn: Callable[[], object]) -> None:
        try:
            fn()
        except Exception as e:  # shown in the panel, never a dead callback
            msg = error_line(e)
            log.warning("edit failed: %s", msg)
            self.status_md.content = f"**error:** {escape_markdown(msg)}"

    def _ed(self) -> SceneEditor:
        ed = self._editor()
        if ed is None:
            raise ValueError("no map to edit yet")
        return ed

    def set_result(self, result: QueryResult) -> None:
        """Show the objects of a query result (earlier objects go back into the map chunks); a result without
        objects shows "no <query> found" and the engine's reason (``QueryResult.reason``) instead."""
        with self.lock:
            self._empty_note = NO_OBJECTS
            if not result.objects:
                reason = str(getattr(result, "reason", "") or "")
                self._empty_note = f"no **{escape_markdown(result.query, 200)}** found in this map" + (
                    f": {escape_markdown(reason)}" if reason else "")
            self._ed().replace_objects(list(result.objects))
            self.sync()
        self._on_change()

    def clear(self) -> None:
        """Remove every object node (a new map: the registry of the old one is dropped with it)."""
        with self.lock:
            self._detach_gizmo()
            for vo in list(self.objects.values()):
                self._remove_nodes(vo)
            self.objects.clear()
            self.selected = None
            self._refresh_gui()

    def sync(self) -> None:
        """Make the scene show exactly the registry's objects at their current boxes."""
        with self.lock:
            ed = self._editor()
            current = {int(o.id): ViewObject.of(o) for o in (ed.objects() if ed is not None else [])}
            for oid in [k for k in self.objects if k not in current]:
                self._remove_nodes(self.objects.pop(oid))
                if self.selected == oid:
                    self.selected = None
                    self._detach_gizmo()
            for oid, vo in current.items():
                old = self.objects.get(oid)
                self.objects[oid] = vo
                if old is None:
                    self._add_nodes(vo)
                    continue
                if not np.array_equal(old.ids, vo.ids):
                    self._on_forget(vo.name)  # resend its splats
                self._set_pose_nodes(vo, label=not np.allclose(old.size, vo.size))
            if self.selected is not None:
                vo = self.objects[self.selected]
                for g in self._gizmos():
                    g.position, g.wxyz = vo.center, wxyz_from_matrix(vo.R)
            self._refresh_gui()

    def views(self) -> list[ObjectSplats]:
        """The objects' splat groups in their committed frames (call under ``lock``)."""
        return [ObjectSplats(vo.name, vo.ids, vo.R.copy(), vo.center.copy()) for vo in self.objects.values()]

    def live(self) -> list[ViewObject]:
        """The shown objects in registry order (the query result's order)."""
        with self.lock:
            return list(self.objects.values())

    def ranked(self) -> list[ViewObject]:
        """The shown objects as the list shows them: most confident first (ties by id)."""
        with self.lock:
            return sorted(self.objects.values(), key=lambda vo: (-vo.confidence, vo.id))

    # ------------------------------------------------------------------------------------------------------------
    def _label_text(self, vo: ViewObject) -> str:
        return escape_label(f"#{vo.id} {vo.query} {vo.confidence:.2f}")

    def _add_nodes(self, vo: ViewObject) -> None:
        sc = self.server.scene
        self._frames[vo.id] = sc.add_frame(vo.name, show_axes=False, wxyz=wxyz_from_matrix(vo.R), position=vo.center)
        box = sc.add_box(f"{vo.name}/box", dimensions=tuple(float(x) for x in vo.size), wireframe=True,
                         color=(255, 215, 0))
        box.on_click(lambda _e, oid=vo.id: self._guard(lambda: self.select(oid)))
        self._boxes[vo.id] = box
        sc.add_label(f"{vo.name}/label", self._label_text(vo), position=(0.0, 0.0, float(vo.size[2]) / 2 + 0.05))

    def _remove_nodes(self, vo: ViewObject) -> None:
        self.server.scene.remove_by_name(vo.name)
        self._frames.pop(vo.id, None)
        self._boxes.pop(vo.id, None)
        self._on_forget(vo.name)

    def _set_pose_nodes(self, vo: ViewObject, label: bool = False) -> None:
        f = self._frames.get(vo.id)
        with self.server.atomic():
            if f is not None:
                f.wxyz = wxyz_from_matrix(vo.R)
                f.position = vo.center
            b = self._boxes.get(vo.id)
            if b is not None:
                b.dimensions = tuple(float(x) for x in vo.size)
            if label:
                self.server.scene.add_label(f"{vo.name}/label", self._label_text(vo),
                                            position=(0.0, 0.0, float(vo.size[2]) / 2 + 0.05))

    def _refresh_gui(self) -> None:
        live = self.ranked()
        if not live:
            self.list_md.content = self._empty_note
        else:
            rows = ["| id | query | confidence | Gaussians | thr |", "|---|---|---|---|---|"]
            rows += [f"| {vo.id} | {escape_markdown(vo.query, 80)} | {vo.confidence:.2f} | {len(vo.ids)} "
                     f"| {vo.threshold:.2f} |" for vo in live]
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
        """Put the gizmo on object ``oid`` (None: no gizmo): the shared one with one role, else one per editor."""
        with self.lock:
            vo = self.objects.get(oid) if oid is not None else None
            if vo is None:
                oid = None
            self.selected = oid
            self._detach_gizmo()
            if vo is not None and (self.roles is None or not self.roles.split):
                self._gizmo = self._add_gizmo(self.server.scene, vo)
            elif vo is not None:
                for client in self.roles.editor_clients():
                    self._gizmo_for_client(client)
            want = NONE if oid is None else str(oid)
            if want != self.select_dd.value:
                self.select_dd.value = want

    def _add_gizmo(self, scene: viser.SceneApi, vo: ViewObject) -> viser.TransformControlsHandle:
        g = scene.add_transform_controls("/gizmo", scale=max(0.3, float(vo.size.max())), wxyz=wxyz_from_matrix(vo.R),
                                         position=vo.center, depth_test=False)
        g.on_update(self._on_gizmo)
        return g

    def _gizmo_for_client(self, client: viser.ClientHandle) -> None:
        """The selected object's gizmo in one editor client's scene (split roles; on select and on connect)."""
        with self.lock:
            vo = self.objects.get(self.selected) if self.selected is not None else None
            if vo is not None:
                self._client_gizmos[client.client_id] = self._add_gizmo(client.scene, vo)

    def _gizmos(self) -> list[viser.TransformControlsHandle]:
        if self._client_gizmos:  # forget the gizmos of clients that left (their scene is gone with them)
            live = set(self.server.get_clients())
            self._client_gizmos = {cid: g for cid, g in self._client_gizmos.items() if cid in live}
        return ([self._gizmo] if self._gizmo is not None else []) + list(self._client_gizmos.values())

    def _detach_gizmo(self) -> None:
        for g in self._gizmos():
            try:
                g.remove()
            except Exception:  # the client of a per-client gizmo left meanwhile
                log.debug("gizmo removal failed", exc_info=True)
        self._gizmo = None
        self._client_gizmos.clear()

    def _on_gizmo(self, event: viser.TransformControlsEvent) -> None:
        oid = self.selected
        if oid is None:
            return
        if self.roles is not None and not self.roles.is_editor(event.client_id):
            self._guard(lambda: self.roles.require_editor(event.client_id, "move objects"))  # refused, counted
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
    def _obj(self, oid: int | None) -> ViewObject:
        vo = self.objects.get(oid) if oid is not None else None
        if vo is None:
            raise ValueError("select an object first" if oid is None else f"object {oid} does not exist")
        return vo

    def _apply(self, fn: Callable[[SceneEditor], HistoryEntry], what: str) -> HistoryEntry:
        with self.lock:
            entry = fn(self._ed())
            self.commits += 1
            self.sync()
            self.status_md.content = what.format(entry=_Escaped(entry))
        self._on_change()
        return entry

    def commit_pose(self, oid: int, position: np.ndarray, wxyz: np.ndarray) -> HistoryEntry | None:
        """Move object ``oid`` to a new pose (world centre, box rotation as wxyz) and apply it to the map."""
        with self.lock:
            vo = self._obj(oid)
            ops = pose_ops(oid, vo.center, vo.R, np.asarray(position, np.float64), matrix_from_wxyz(wxyz))
            if not ops:
                return None
            return self._apply(lambda ed: ed.apply(ops, f"gizmo: object {oid}"), "{entry.instruction}")

    def scale(self, oid: int, factors: np.ndarray) -> HistoryEntry:
        """Scale object ``oid`` about its box centre by ``factors`` (float [3], along the box axes)."""
        s = np.asarray(factors, np.float64).reshape(3)
        if np.any(s <= 0) or not np.all(np.isfinite(s)):
            raise ValueError(f"scale factors must be finite and > 0, got {s.tolist()}")
        self._obj(oid)
        op = EditOp("scale", f"object {oid}", factors=tuple(s))
        return self._apply(lambda ed: ed.apply([op]), f"scaled object {oid} by {s.tolist()}")

    def _scale_selected(self, scale_in: viser.GuiVector3Handle) -> None:
        self.scale(self._obj(self.selected).id, np.asarray(scale_in.value))
        scale_in.value = (1.0, 1.0, 1.0)

    def delete(self, oid: int) -> HistoryEntry:
        """Remove object ``oid``'s Gaussians from the map and its subtree from the scene."""
        n = len(self._obj(oid).ids)
        op = EditOp("delete", f"object {oid}")
        return self._apply(lambda ed: ed.apply([op]), f"deleted object {oid} ({n} Gaussians)")

    def _delete_selected(self) -> None:
        self.delete(self._obj(self.selected).id)

    def undo(self) -> HistoryEntry:
        return self._apply(lambda ed: ed.undo(), "undid: {entry.instruction}")

    def redo(self) -> HistoryEntry:
        return self._apply(lambda ed: ed.redo(), "redid: {entry.instruction}")

    def apply_instruction(self, text: str, camera_T_wc: np.ndarray | None = None) -> HistoryEntry:
        """A language instruction ("move the chair 1 m to the left", "delete the bins") through the edit
        module's grammar; directions are world axes, or the viewer's own when ``camera_T_wc`` (camera-to-world) is
        given. A phrase no shown object matches is found by a query (``find``); the status line says which objects
        were chosen; "undo" and "redo" step through the history, as the buttons do. Raises (nothing changed) when the
        query finds nothing: "no bins found in this map"."""
        if not (text or "").strip():
            raise ValueError("empty instruction")
        if text.strip().lower() in ("undo", "redo"):  # as ``opengs-fusion edit MAP undo``
            return self.undo() if text.strip().lower() == "undo" else self.redo()
        if self.find is None:
            return self._apply(lambda ed: ed.instruction(text, camera_T_wc), "applied: {entry.instruction}")
        ed = self._ed()
        ops, grounded = ed.ground(text, camera_T_wc, self.find)  # the query runs outside the app's edit lock
        try:
            return self._apply(lambda e: e.apply(ops, text, camera_T_wc),
                               "applied: {entry.instruction}" + _chosen_note(grounded))
        except BaseException:
            ed.discard(grounded)
            raise

    def _instruction_from_form(self, event: object, text: viser.GuiTextHandle,
                               frame: viser.GuiDropdownHandle) -> None:
        T = None
        client = getattr(event, "client", None)
        if frame.value == "my view" and client is not None:
            T = np.eye(4)
            T[:3, :3] = matrix_from_wxyz(np.asarray(client.camera.wxyz))
            T[:3, 3] = np.asarray(client.camera.position)
        self.apply_instruction(text.value, T)


class _Escaped:
    """A history entry whose instruction is escaped (for ``str.format`` into the status Markdown)."""

    def __init__(self, entry: HistoryEntry) -> None:
        self.instruction = escape_markdown(entry.instruction, 200)


def _chosen_note(grounded: list[Grounded]) -> str:
    """Status-line text naming the objects a query chose for an instruction (escaped, braces doubled)."""
    lines = [f"  \nfound {escape_markdown(g.describe(), 400)}" for g in grounded]
    return "".join(lines).replace("{", "{{").replace("}", "}}")
