"""Nothing lost in ``serve``: the map as a checkpoint (atomic), every ``period_s`` seconds, on Ctrl-C / SIGTERM and from
a Save button.

The checkpoint is the one ``opengs-fusion map`` writes (``query``, ``export``, ``edit`` and ``map --resume`` read
it). Edits made in the browser are changes of the map's Gaussians and semantic voxels (through ``HybridMap``), so the
checkpoint holds them; with an ``editor`` it also holds the objects shown and the edit history (undo / redo), which
``view`` and ``serve --resume`` show again and ``opengs-fusion edit MAP undo`` can step back. A save runs between two
mapper frames (:meth:`MappingController.between_frames`), so the map and the mapper's frame count agree; saves are
serialised (one at a time, a Save click during an autosave waits for it).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import viser

from app.mapping_thread import MappingController
from app.memory import release_free_memory
from app.roles import Roles
from opengs_fusion.commands.common import error_line
from opengs_fusion.edit import ObjectRegistry
from opengs_fusion.edit.history import EditHistory

if TYPE_CHECKING:
    from app.editing import SceneEditor
    from opengs_fusion.map.hybrid import HybridMap

log = logging.getLogger(__name__)


@dataclasses.dataclass
class AutosaveConfig:
    """Autosave settings.

    Attributes:
        path: the checkpoint file (replaced atomically on every save).
        period_s: seconds between periodic saves; 0 = only on exit and from the button (assumption: 60 s, a lost
            minute of mapping is cheap, a save of a room-sized map takes about a second on 2 cores).
        extra: JSON-able metadata stored with the checkpoint (format, data folder, semantics).
        after_save: called with the checkpoint path after each save (e.g. the live session's summary.json);
            None = nothing.
    """

    path: Path
    period_s: float = 60.0
    extra: dict = dataclasses.field(default_factory=dict)
    after_save: Callable[[Path], None] | None = None


class Autosaver:
    """Saves the controller's current map.

    Args:
        controller: the mapper thread (its current map and mapper state are saved).
        config: where and how often.
    """

    def __init__(self, controller: MappingController, config: AutosaveConfig,
                 editor: Callable[[], SceneEditor | None] | None = None) -> None:
        self.controller = controller
        self.config = config
        self.editor = editor  # the viewer's objects and edit history of the current map (ViewerApp.editor)
        self._lock = threading.Lock()
        self._saved_key: tuple | None = None  # _key of the last save: (id of the map, its version, objects key)
        self._last_t = time.monotonic()
        self.saves = 0
        self.last_error = ""
        self._md: viser.GuiMarkdownHandle | None = None

    @staticmethod
    def _key(hmap: HybridMap, objects: tuple | None = None) -> tuple:
        """What identifies a map's content between saves: (id of the map, its version, ``objects_key`` of its
        objects and edit history or None)."""
        return id(hmap), hmap.stats()["version"], objects

    def mark_saved(self, hmap: HybridMap, registry: ObjectRegistry | None = None,
                   history: EditHistory | None = None) -> None:
        """Count ``hmap`` as it is now as saved (a map loaded from a checkpoint, with the objects and history read
        with it): an exit without edits writes nothing."""
        from app.editing import objects_key

        obj = objects_key(registry if registry is not None else ObjectRegistry(),
                          history if history is not None else EditHistory())
        self._saved_key = self._key(hmap, obj if self.editor is not None else None)

    def _current_editor(self, hmap: HybridMap) -> SceneEditor | None:
        ed = self.editor() if self.editor is not None else None
        return ed if ed is not None and ed.map is hmap else None

    def save(self, reason: str = "manual", force: bool = False) -> Path | None:
        """Write the checkpoint now (unless the map is unchanged since the last save and not ``force``); returns
        the path, or None when there was nothing (new) to save. Raises what the writer raises."""
        from opengs_fusion.io.checkpoint import save_checkpoint

        with self._lock:
            self._last_t = time.monotonic()
            with self.controller.between_frames() as mapper:
                if mapper is None:
                    return None
                ed = self._current_editor(mapper.map)
                with ed.locked() if ed is not None else contextlib.nullcontext():
                    key = self._key(mapper.map, ed.state_key() if ed is not None else None)
                    if key == self._saved_key and not force:
                        return None
                    t0 = time.perf_counter()
                    save_checkpoint(self.config.path, mapper.map, mapper_config=mapper.config,
                                    mapper_state=mapper.state(), extra=dict(self.config.extra),
                                    objects=None if ed is None else ed.registry,
                                    history=None if ed is None else ed.history)
            release_free_memory()  # the serialised checkpoint's buffers: freed pages back (app.memory)
            self._saved_key = key
            self.saves += 1
            st = self.controller.status()
            msg = (f"saved `{self.config.path.name}` ({reason}, frame {st.frames_done}, "
                   f"{time.perf_counter() - t0:.1f} s)")
            log.info("checkpoint %s: %s", self.config.path, msg)
            self._show(msg)
            if self.config.after_save is not None:
                self.config.after_save(self.config.path)
            return self.config.path

    def tick(self) -> None:
        """A periodic save when ``period_s`` has passed (call often; errors are logged and shown, not raised)."""
        if self.config.period_s <= 0 or time.monotonic() - self._last_t < self.config.period_s:
            return
        self.save_logged("autosave")

    def save_logged(self, reason: str) -> Path | None:
        """:meth:`save`, with a failure logged (traceback) and shown instead of raised."""
        try:
            return self.save(reason)
        except Exception as e:
            self.last_error = error_line(e)
            log.error("checkpoint %s failed: %s", self.config.path, self.last_error, exc_info=e)
            self._show(f"**save failed:** {self.last_error}")
            return None

    # ------------------------------------------------------------------------------------------------------------
    def add_gui(self, server: viser.ViserServer, roles: Roles | None = None) -> None:
        """A "Checkpoint" folder with the last save's line (every client) and a Save button (with ``roles``: for
        editor clients only, see ``app.roles``; None: for every client)."""
        with server.gui.add_folder("Checkpoint", expand_by_default=False) as folder:
            self._md = server.gui.add_markdown(f"autosave every {self.config.period_s:g} s to "
                                               f"`{self.config.path.name}`" if self.config.period_s > 0 else
                                               f"saved on exit to `{self.config.path.name}`")
        order = self._md.order

        def build(gui: viser.GuiApi, _client: viser.ClientHandle | None) -> None:
            with folder:
                btn = gui.add_button("Save map now", order=order - 0.5)
            def cb(_e: object) -> None:
                self.save_logged("Save button")

            btn.on_click(cb if roles is None else roles.guard("save the map", cb))

        if roles is None:
            build(server.gui, None)
        else:
            roles.editor_controls(build)

    def _show(self, text: str) -> None:
        if self._md is not None:
            self._md.content = text
