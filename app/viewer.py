"""The viewer application: one viser server, the mapper thread's controls, streaming, query, objects, exports.

State is global (server-side scene nodes and GUI handles shared by every browser), so several browsers see the
same thing and a reconnecting browser gets the whole scene back. Every request passes ``app.auth.AccessGate``
(Host, Origin, token) before viser sees it, and every user- or model-supplied string is escaped
(``app.markup``) before it reaches Markdown. With an editor token set, the controls that change the server's state
(mapper controls, edits, exports, Save) are per-client GUI of editor clients only, and the server refuses them from
read-only clients (``app.roles``).
"""

from __future__ import annotations

import base64
import dataclasses
import logging
import threading
import time
from pathlib import Path

import viser
from viser.theme import TitlebarButton, TitlebarConfig, TitlebarImage

from app.auth import AccessConfig, AccessGate, start_gated_server
from app.bounded import BoundedList
from app.colormaps import STATIC_DIR
from app.editing import SceneEditor, query_finder
from app.mapping_thread import MappingController, MappingStatus
from app.markup import escape_code, escape_markdown
from app.objects_panel import ObjectsPanel
from app.query_panel import QueryPanel
from app.roles import Roles
from app.scene_stream import SceneStreamer
from opengs_fusion.commands.common import error_line
from opengs_fusion.edit import ObjectRegistry
from opengs_fusion.edit.history import EditHistory
from opengs_fusion.map.hybrid import HybridMap
from opengs_fusion.query import QueryConfig, QueryResult
from opengs_fusion.query.judges.factory import MLLMSettings
from opengs_fusion.semantics.base import TextEncoder

log = logging.getLogger(__name__)

MAX_RECORDS = 1000  # latencies and errors kept (assumption: enough for the benchmarks' percentiles; bounded memory)
LATENCY_RECORDS = 10_000  # ingest latencies kept (assumption: 5 minutes of a 30 Hz camera, 80 kB)


@dataclasses.dataclass
class ViewerConfig:
    """Viewer settings.

    Attributes:
        host: bind address (default 127.0.0.1: local only). port: wanted port (viser takes the next free one;
            0 = any free port).
        chunk_size: edge of the streaming chunks, metres (assumption: 2 m).
        update_hz: scene/stats update rate (assumption: 1 Hz, the low end of the 1-2 Hz in docs/design.md: each
            update costs the mapper CPU on 2 cores).
        mesh_period_s: TSDF mesh refresh period while the mesh toggle is on (assumption: 5 s).
        export_dir: where export buttons write files.
        title: page title.
        up_direction: world up axis for the camera controls (assumption: "+z", the synthetic room's and
            Replica/ScanNet-aligned maps' convention).
        max_download_mb: files up to this size are also sent to the browser as a download (assumption: 64 MiB).
        camera_position, camera_look_at: initial browser camera, world metres (assumption: above and in front of a
            room centred at the origin, as the synthetic room is).
        query: query settings.
        access: token and extra WebSocket origins (default: no token, the page's own origin only; fine on the
            default loopback bind, see ``app.auth.resolve_token`` for other hosts).
        mllm: the MLLM judge offered in the query panel, fixed at start (default None: the offline judge only).
        mapping_controls: show Pause / Resume / Step / Restart (default True; False for ``opengs-fusion view``,
            which shows a saved map without mapping).
    """

    host: str = "127.0.0.1"
    port: int = 8080
    chunk_size: float = 2.0
    update_hz: float = 1.0
    mesh_period_s: float = 5.0
    export_dir: Path = Path("exports")
    title: str = "OpenGS-Fusion"
    up_direction: str = "+z"
    max_download_mb: float = 64.0
    camera_position: tuple[float, float, float] = (0.5, -5.5, 5.0)
    camera_look_at: tuple[float, float, float] = (0.0, 0.0, 0.5)
    query: QueryConfig = dataclasses.field(default_factory=QueryConfig)
    access: AccessConfig = dataclasses.field(default_factory=AccessConfig)
    mllm: MLLMSettings | None = None
    mapping_controls: bool = True


def _logo_url() -> str | None:
    p = STATIC_DIR / "logo.svg"
    if not p.is_file():
        return None
    return "data:image/svg+xml;base64," + base64.b64encode(p.read_bytes()).decode("ascii")


def _help_text() -> str:
    p = STATIC_DIR / "help.md"
    return p.read_text(encoding="utf-8") if p.is_file() else "See the README."


class ViewerApp:
    """The live viewer.

    Args:
        controller: the mapper thread (started by :meth:`start` if it is not running yet).
        text_encoder: the query-side encoder of the map's semantics (None: no semantics, queries disabled).
        config: viewer settings.
    """

    def __init__(
        self, controller: MappingController, text_encoder: TextEncoder | None, config: ViewerConfig | None = None
    ) -> None:
        self.config = config or ViewerConfig()
        self.controller = controller
        self.text_encoder = text_encoder
        self.lock = threading.RLock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="viewer", daemon=True)
        self._shown_map: HybridMap | None = None  # the map the scene shows (a restart replaces it)
        self._map_version = -1
        self._editor: SceneEditor | None = None
        self._saved_objects: tuple[ObjectRegistry, EditHistory] | None = None
        self._mesh_t = 0.0
        self._mesh_version = -1
        self.tick_count = 0
        self.callback_latency_ms: BoundedList[float] = BoundedList(MAX_RECORDS)
        self.errors: BoundedList[str] = BoundedList(MAX_RECORDS)
        self._export_lock = threading.Lock()  # one export at a time
        self._notified = ""  # the last error notified (a failure repeating every tick is notified once)
        # live input: arrival -> visible in the viewer (the first tick after the frame was mapped), milliseconds
        self.ingest_latency_ms: BoundedList[float] = BoundedList(LATENCY_RECORDS)
        self._latency_cursor = 0

        self.gate = AccessGate(self.config.access, self.config.host)
        self.server = start_gated_server(self.gate, host=self.config.host, port=self.config.port, verbose=False)
        self.roles = Roles(self.server, self.gate)
        self.server.scene.set_up_direction(self.config.up_direction)
        self.server.initial_camera.position = self.config.camera_position
        self.server.initial_camera.look_at = self.config.camera_look_at
        self._theme()
        self.streamer = SceneStreamer(self.server, self.config.chunk_size)
        self._build_mapping_panel()
        self.query = QueryPanel(self.server, self.current_map, text_encoder, self.config.query, self._on_result,
                                self.config.mllm)
        self.objects = ObjectsPanel(self.server, self.lock, self.editor, self.request_update,
                                    self.streamer.forget_object,
                                    query_finder(self.current_map, text_encoder, self.config.query,
                                                 self.query.request_from_form, self.config.mllm), self.roles)
        self._build_export_panel()
        with self.server.gui.add_folder("Help", expand_by_default=False):
            self.server.gui.add_markdown(_help_text())

    # ------------------------------------------------------------------------------------------------------------
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        host = self.config.host if self.config.host not in ("0.0.0.0", "::") else "localhost"
        return f"http://{host}:{self.port}"

    def start(self) -> ViewerApp:
        if not self.controller.running and self.controller.status().state == "starting":
            self.controller.start()
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the update thread, the mapper thread and the server."""
        self._stop.set()
        self._wake.set()
        self.query.cancel()
        if self._thread.is_alive():
            self._thread.join(10.0)
        self.controller.stop()
        self.server.stop()

    def current_map(self) -> HybridMap | None:
        return self.controller.hybrid_map

    def editor(self) -> SceneEditor | None:
        """The objects and edit history of the current map (a new map gets a new editor; the first map's starts
        from :meth:`load_objects`)."""
        with self.lock:
            if self._editor is None or not self.controller.is_current(self._editor.map):
                hm = self.current_map()
                saved, self._saved_objects = self._saved_objects, None
                self._editor = None if hm is None else SceneEditor(hm, *(saved or ()))
            return self._editor

    def load_objects(self, registry: ObjectRegistry, history: EditHistory) -> None:
        """Objects and edit history saved with the map this session starts from (``view MAP``, ``serve --resume``):
        the first map's editor starts from them and the scene shows them (a restart drops them, as it drops every
        object). Call before :meth:`start`."""
        with self.lock:
            self._saved_objects = (registry, history) if self._editor is None else None

    def wait_shown(self, timeout_s: float = 30.0) -> bool:
        """Wait until the scene shows the current map at its current version (the update thread has run a tick
        since the last write); False on timeout. Objects put into the registry before then would be cleared by
        that tick when it sees the map for the first time."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            hm = self.current_map()
            if hm is not None and self.controller.is_current(self._shown_map) \
                    and self._map_version == hm.stats()["version"]:
                return True
            self._wake.set()
            time.sleep(0.02)
        return False

    def request_update(self) -> None:
        """Ask the update thread to stream now (after an edit), without waiting for the next period."""
        self._map_version = -1
        self._wake.set()

    # ------------------------------------------------------------------------------------------------------------
    def _theme(self) -> None:
        logo = _logo_url()
        image = TitlebarImage(image_url_light=logo, image_url_dark=logo, image_alt=self.config.title, href=None) \
            if logo else None
        buttons = (TitlebarButton(text=self.config.title, icon="Description", href=None),)
        self.server.gui.configure_theme(
            titlebar_content=TitlebarConfig(buttons=buttons, image=image), control_width="medium",
            brand_color=(230, 120, 30), show_share_button=False,
        )

    def _timed(self, fn, *a: object) -> None:  # type: ignore[no-untyped-def]
        """Run a GUI action and record its latency (the benchmark's responsiveness figure)."""
        t0 = time.perf_counter()
        try:
            fn(*a)
        except Exception as e:
            self.report_error("action failed", e)
        self.callback_latency_ms.append((time.perf_counter() - t0) * 1e3)

    def report_error(self, what: str, e: BaseException) -> str:
        """An exception in a GUI callback or the update loop: kept in ``errors`` (bounded), logged with its
        traceback, shown as a notification in every browser; returns the one-line message."""
        msg = error_line(e)
        self.errors.append(f"{what}: {msg}")
        log.error("%s: %s", what, msg, exc_info=e)
        self._notify_error(what, msg)
        return msg

    def _notify_error(self, what: str, msg: str) -> None:
        if f"{what}: {msg}" == self._notified:
            return
        self._notified = f"{what}: {msg}"
        try:
            for client in self.server.get_clients().values():
                client.add_notification(what, msg, auto_close_seconds=8.0, color="red")
        except Exception:  # a client that left meanwhile: the log has it
            log.debug("notification failed", exc_info=True)

    def _build_mapping_panel(self) -> None:
        gui = self.server.gui
        with gui.add_folder("Mapping") as self.mapping_folder:
            self.progress = gui.add_progress_bar(0.0, animated=True)
            self.stats_md = gui.add_markdown("starting ...")
            self.mesh_cb = gui.add_checkbox("TSDF mesh", False)
            self.splats_cb = gui.add_checkbox("Show splats", True)
        self.mesh_cb.on_update(lambda _e: self._timed(self._on_mesh_toggle))
        self.splats_cb.on_update(lambda _e: self._timed(self._on_splats_toggle))
        self.roles.editor_controls(self._mapper_controls)

    def _mapper_controls(self, gui: viser.GuiApi, _client: viser.ClientHandle | None) -> None:
        """Pause / Resume / Step / Restart (editors only; none for a saved map without mapping), between the
        statistics and the view toggles."""
        if not self.config.mapping_controls:
            return
        order = self.stats_md.order
        with self.mapping_folder:
            for i, (label, fn) in enumerate((("Pause", self.controller.pause), ("Resume", self.controller.resume),
                                             ("Step", lambda: self.controller.step(1)),
                                             ("Restart", self.controller.restart))):
                btn = gui.add_button(label, order=order + (i + 1) * 1e-3)
                btn.on_click(self.roles.guard(f"{label.lower()} the mapper", lambda _e, f=fn: self._timed(f)))

    def _on_mesh_toggle(self) -> None:
        self._mesh_t = 0.0
        self._mesh_version = -1
        self._wake.set()

    def _on_splats_toggle(self) -> None:
        self.streamer.set_map_visible(bool(self.splats_cb.value))

    def _build_export_panel(self) -> None:
        self.roles.editor_controls(self._export_controls)

    def _export_controls(self, gui: viser.GuiApi, _client: viser.ClientHandle | None) -> None:
        """The Export folder (editors only): one button per export and the folder's status line."""
        with gui.add_folder("Export", expand_by_default=False, order=self.objects.folder.order + 0.5):
            buttons = [(gui.add_button(label), what) for label, what in (
                ("Map splats (PLY)", "map"), ("Objects splats (PLY)", "objects"), ("TSDF mesh (PLY)", "mesh"),
                ("Objects (JSON)", "json"))]
            md = gui.add_markdown(f"files go to {escape_code(self.config.export_dir)}")
        for btn, what in buttons:
            btn.on_click(self.roles.guard("export", lambda e, w=what, m=md: self._export_clicked(e, w, m)))

    def _export_clicked(self, event: viser.GuiEvent, what: str, md: viser.GuiMarkdownHandle) -> None:
        if not self._export_lock.acquire(blocking=False):
            md.content = "an export is running: wait for it"
            return
        try:
            paths = self.export(what)
        except Exception as e:
            msg = error_line(e)
            md.content = f"**export failed:** {escape_markdown(msg, 500)}"
            return
        finally:
            self._export_lock.release()
        md.content = "wrote " + ", ".join(escape_code(p) for p in paths)
        client = event.client
        if client is None:
            return
        for p in paths:
            if p.stat().st_size <= self.config.max_download_mb * 2**20:
                client.send_file_download(p.name, p.read_bytes())

    def export(self, what: str) -> list[Path]:
        """Write ``what`` ("map", "objects", "mesh", "json") to the export folder; returns the files written."""
        from opengs_fusion.io.mesh import export_mesh
        from opengs_fusion.io.objects_json import write_objects_json
        from opengs_fusion.io.ply import write_object_ply, write_splats_ply

        hm = self.current_map()
        if hm is None:
            raise ValueError("no map yet")
        out = Path(self.config.export_dir)
        out.mkdir(parents=True, exist_ok=True)
        live = self.objects.live()
        if what == "map":
            p = out / "map_splats.ply"
            write_splats_ply(p, hm.snapshot(semantics=False, keyframes=False).gaussians)
            return [p]
        if what == "mesh":
            p = out / "tsdf_mesh.ply"
            export_mesh(p, hm)
            return [p]
        if not live:
            raise ValueError("no objects: run a query first")
        if what == "objects":
            g = hm.snapshot(semantics=False, keyframes=False).gaussians
            for old in out.glob("object_*.ply"):  # replace the last object export, do not pile files up
                old.unlink(missing_ok=True)
            paths = []
            for vo in live:
                p = out / f"object_{vo.id}_{_slug(vo.query)}.ply"
                write_object_ply(p, g, vo.ids)
                paths.append(p)
            return paths
        if what == "json":
            p = out / "objects.json"
            ed = self.editor()
            write_objects_json(p, ed.objects() if ed is not None else [], {"source": "opengs-fusion viewer"})
            return [p]
        raise ValueError(f"unknown export {what!r}")

    # ------------------------------------------------------------------------------------------------------------
    def _on_result(self, result: QueryResult) -> None:
        if not self.controller.is_current(self.query.result_map):
            self.query.discard("the map was restarted during the query: run it again")
            return
        self.objects.set_result(result)

    def tick(self) -> None:
        """One update: new map (restart) -> clear; new map version -> stream; stats; mesh at its lower rate."""
        live = self.controller.live_source
        mapped = live.mapped_since(self._latency_cursor) if live is not None else None  # before the snapshot
        st = self.controller.status()
        if not self.controller.is_current(self._shown_map):
            restarted = self._shown_map is not None  # the first map replaces nothing: its objects are kept
            self._shown_map = self.current_map()
            self._map_version = -1
            if restarted:
                self.objects.clear()
                self.query.clear()
            self.streamer.clear()
            if not restarted and self.current_map() is not None:
                self.objects.sync()  # the objects saved with a loaded map (load_objects)
        hm = self.current_map()
        if hm is not None:
            version = hm.stats()["version"]
            if version != self._map_version:
                with self.lock:
                    snap = hm.snapshot(semantics=False, keyframes=False)
                    views = self.objects.views()
                self.streamer.push_map(snap.gaussians, views)
                self._map_version = snap.version
            self.streamer.push_camera(self.controller.trajectory(), self.controller.camera(),
                                      self.controller.lost_mask())
            now = time.monotonic()
            if self.mesh_cb.value and now - self._mesh_t >= self.config.mesh_period_s and version != self._mesh_version:
                self._mesh_t, self._mesh_version = now, version
                self.streamer.push_mesh(hm.extract_mesh(), True)
            elif not self.mesh_cb.value and self.streamer.mesh_triangles:
                self._mesh_version = -1
                self.streamer.push_mesh(None, False)
        if live is not None and mapped is not None:
            self._latency_cursor, done = mapped
            now = time.monotonic()
            for arrival, _mapped_t in done:
                self.ingest_latency_ms.append((now - arrival) * 1e3)
        self.progress.value = float(st.progress)
        err = f"  \n**error:** {escape_markdown(st.error, 500)}" if st.error else ""
        if st.state == "error":
            self._notify_error("mapping stopped", st.error)
        if self.errors:
            err += f"  \n**last app error:** {escape_markdown(self.errors[-1], 500)}"
        head = (f"**{escape_markdown(st.state)}**{' for frames' if st.state == 'waiting' else ''} "
                f"frame {st.frames_done}/{st.total} · {st.fps:.2f} FPS  \n")
        if not self.config.mapping_controls and st.state != "error":  # `view MAP`: nothing is mapped
            head = "**saved map** (viewing, no mapping)  \n"
        self.stats_md.content = (
            f"{head}"
            f"keyframes {st.keyframes} · Gaussians {st.gaussians:,} · semantic voxels {st.semantic_voxels:,}  \n"
            f"{tracking_line(st)}{ingest_line(live, self.ingest_latency_ms)}"
            f"RSS {st.rss_mb:,.0f} MiB · chunks {len(self.streamer.tracker.sent)}{err}"
        )
        self.tick_count += 1

    def _loop(self) -> None:
        period = 1.0 / max(0.1, self.config.update_hz)
        while not self._stop.is_set():
            t0 = time.monotonic()
            try:
                self.tick()
            except Exception as e:  # keep streaming; the error is in the log, in self.errors and in the GUI
                self.report_error("viewer update failed", e)
            self._wake.wait(max(0.0, period - (time.monotonic() - t0)))
            self._wake.clear()


def tracking_line(st: MappingStatus) -> str:
    """The stats panel's tracking line ("tracking: tracked · lost 3") or "" with dataset poses."""
    if not st.tracking and not st.lost_frames:
        return ""
    state = escape_markdown(st.tracking or "-")
    return f"tracking: **{state}** · lost {st.lost_frames}  \n"


def latency_percentiles(latency_ms: list[float], window: int = 300) -> tuple[float, float] | None:
    """(p50, p95) in ms of the last ``window`` latencies (assumption: 300, ten seconds at 30 Hz), or None."""
    if not latency_ms:
        return None
    import numpy as np

    recent = np.asarray(latency_ms[-window:], np.float64)
    return float(np.percentile(recent, 50)), float(np.percentile(recent, 95))


def ingest_line(live: object | None, latency_ms: list[float]) -> str:
    """The stats panel's live-input line ("ingest: received 120 · integrated 100 · dropped 18 ...") or ""."""
    if live is None:
        return ""
    c = live.counters()  # type: ignore[attr-defined]
    lat = latency_percentiles(latency_ms)
    lat_s = "" if lat is None else f" · latency p50 {lat[0]:,.0f} ms · p95 {lat[1]:,.0f} ms"
    return (f"ingest: received {c.received} · integrated {c.integrated} · dropped {c.dropped} · lost {c.lost} · "
            f"queued {c.queued} · rejected {c.rejected} · clients {c.clients}{lat_s}  \n")


def _slug(text: str) -> str:
    s = "".join(c if c.isalnum() else "_" for c in text.strip().lower())
    return s.strip("_")[:40] or "object"

