"""Query panel: text query form, mode / threshold / judge settings, a worker thread, live adaptive stages.

The viser callback only hands the request to :class:`QueryWorker` (one query at a time, in its own thread), so the
page stays responsive; adaptive queries report every stage through ``on_progress`` (stage, iteration, candidate
renders as GUI images, chosen thresholds) and can be cancelled. Results: a Turbo heatmap of the similarity on the
semantic voxels (``/heatmap``), the objects (handed to the objects panel) and a similarity histogram with the
chosen thresholds.

The browser only chooses among the judges configured when the server started (``MLLMSettings``): it sees the MLLM
endpoint read-only (credentials stripped) and can change neither the endpoint, the model nor the key variable.
Every user- or model-supplied string (query text, stage messages, errors) is escaped before it reaches Markdown.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable

import numpy as np
import viser

from app.colormaps import apply_turbo
from app.markup import escape_markdown
from app.memory import release_free_memory
from opengs_fusion.commands.common import error_line
from opengs_fusion.map.hybrid import HybridMap
from opengs_fusion.map.voxels import voxel_centers
from opengs_fusion.query import QueryCancelled, QueryConfig, QueryEngine, QueryProgress, QueryResult
from opengs_fusion.query.engine import MODES
from opengs_fusion.query.judges.base import Judge
from opengs_fusion.query.judges.factory import MLLMSettings, build_configured_judge, judge_choices, redact_text
from opengs_fusion.query.judges.openai import OpenAIJudge
from opengs_fusion.query.lexicon import reading_label
from opengs_fusion.query.native import needs_build
from opengs_fusion.semantics.base import TextEncoder

log = logging.getLogger(__name__)

MAX_IMAGES = 5
HIST_BINS = 40
MAX_QUERY_CHARS = 200  # assumption: an object description, not a document; the text encoder truncates far sooner
NO_SEMANTICS = "this map has no semantics (--semantics none): queries are unavailable"


@dataclasses.dataclass(frozen=True)
class QueryRequest:
    """One query as submitted from the form.

    Attributes:
        text: the query. mode: "adaptive", "fixed" or "topk". threshold: fixed-mode threshold in [0, 1].
        judge: the NAME of one of the server's configured judges ("offline", or "openai" when the server was
            started with an MLLM); endpoint settings are not part of a request.
    """

    text: str
    mode: str = "adaptive"
    threshold: float = 0.6
    judge: str = "offline"


def make_judge(req: QueryRequest, mllm: MLLMSettings | None) -> Judge:
    """The request's judge among those configured at start (through ``query.judges.factory``); ValueError for a
    judge the server does not offer."""
    return build_configured_judge(req.judge, mllm)


def histogram_scales(counts: np.ndarray) -> dict[str, dict[str, object]]:
    """uPlot scales of the similarity plot: x the similarity 0..1 (not uPlot's default time axis), y 0 to a tenth
    above the tallest count. Both fixed: uPlot's automatic range takes the NaN of the threshold markers and then
    draws nothing."""
    top = float(np.max(counts)) if np.size(counts) else 0.0
    return {"x": {"time": False, "auto": False, "range": (0.0, 1.0)},
            "y": {"auto": False, "range": (0.0, 1.1 * top if top > 0 else 1.0)}}


def similarity_histogram(sim: np.ndarray, thresholds: list[float], bins: int = HIST_BINS) -> tuple[np.ndarray, ...]:
    """(bin centres, counts, threshold markers) float64 arrays [bins] for the plot; markers are NaN except at the
    bins holding a chosen threshold, where they equal the tallest count."""
    counts, edges = np.histogram(np.asarray(sim, np.float64), bins=bins, range=(0.0, 1.0))
    centres = 0.5 * (edges[:-1] + edges[1:])
    marks = np.full(bins, np.nan)
    for t in thresholds:
        marks[min(bins - 1, max(0, int(t * bins)))] = float(max(1, counts.max()))
    return centres, counts.astype(np.float64), marks


class QueryWorker:
    """Runs queries one at a time in a background thread.

    Args:
        get_map: the current map (None while none exists).
        text_encoder: query-side text encoder (None without semantics: queries are refused with a message).
        config: query settings.
        on_progress: receives each progress event (worker thread).
        on_done: receives (request, result or None, error message or "") when a query ends (worker thread);
            the error message has credentials stripped from any URL in it.
        mllm: the MLLM judge configured at start (None: only the offline judge).
    """

    def __init__(
        self,
        get_map: Callable[[], HybridMap | None],
        text_encoder: TextEncoder | None,
        config: QueryConfig,
        on_progress: Callable[[QueryProgress], None],
        on_done: Callable[[QueryRequest, QueryResult | None, str], None],
        mllm: MLLMSettings | None = None,
    ) -> None:
        self.get_map = get_map
        self.mllm = mllm
        self.text_encoder = text_encoder
        self.config = config
        self.on_progress = on_progress
        self.on_done = on_done
        self.cancel_event = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.last_result: QueryResult | None = None
        self.last_snapshot = None  # the snapshot the query ran on, only while ``on_done`` shows the result
        self.last_map: HybridMap | None = None
        self.last_error = ""
        self.completed = 0

    @property
    def busy(self) -> bool:
        with self._lock:
            return self._thread is not None and self._thread.is_alive()

    def submit(self, req: QueryRequest) -> bool:
        """Start a query; False (and nothing started) while another one runs."""
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                return False
            self.cancel_event.clear()
            self._thread = threading.Thread(target=self._run, args=(req,), name="query", daemon=True)
            self._thread.start()
            return True

    def cancel(self) -> None:
        self.cancel_event.set()

    def wait(self, timeout: float = 120.0) -> bool:
        """Wait for the running query (True when none is running any more)."""
        t = self._thread
        if t is not None:
            t.join(timeout)
        return not self.busy

    def _run(self, req: QueryRequest) -> None:
        result: QueryResult | None = None
        err = ""
        try:
            if self.text_encoder is None:
                raise ValueError(NO_SEMANTICS)
            hm = self.get_map()
            if hm is None:
                raise ValueError("no map yet")
            snap = hm.snapshot()
            judge = make_judge(req, self.mllm)
            if isinstance(judge, OpenAIJudge):  # Cancel also stops its retries
                judge.cancel = self.cancel_event
            engine = QueryEngine(self.text_encoder, judge, self.config)  # type: ignore[arg-type]
            result = engine.query(snap, req.text, mode=req.mode, threshold=req.threshold,
                                  on_progress=self.on_progress, cancel=self.cancel_event)
            self.last_snapshot = snap
            self.last_map = hm
            self.last_result = result
        except QueryCancelled:
            err = "cancelled"
        except Exception as e:  # JudgeError, ValueError, ...: one line in the panel
            err = redact_text(error_line(e))
            log.warning("query %r failed: %s", req.text[:200], err)
        self.last_error = err
        try:
            self.on_done(req, result, err)
        except Exception:  # a failing GUI update must not hide the end of the query: the log has it
            log.exception("query %r: updating the panel failed", req.text)
        finally:
            # a full copy of the map (Gaussians, semantics, keyframes): holding it until the next query kept one
            # map's worth of memory beyond the map (bench_soak, issue 15)
            self.last_snapshot = None
            release_free_memory()  # the snapshot and the query's temporaries: freed pages back (app.memory)
            self.completed += 1


class QueryPanel:
    """The GUI of the query worker.

    Args:
        server: the viser server.
        worker_factory: builds the worker given (on_progress, on_done).
        on_result: receives each successful result (the objects panel shows its objects).
        mllm: the MLLM judge configured at start (None: the judge list offers "offline" only).
    """

    def __init__(
        self,
        server: viser.ViserServer,
        get_map: Callable[[], HybridMap | None],
        text_encoder: TextEncoder | None,
        config: QueryConfig,
        on_result: Callable[[QueryResult], None],
        mllm: MLLMSettings | None = None,
    ) -> None:
        self.server = server
        self.get_map = get_map
        self.on_result = on_result
        self.mllm = mllm
        self.worker = QueryWorker(get_map, text_encoder, config, self._progress, self._done, mllm)
        self._last_image_t = 0.0
        self.progress_events = 0
        gui = server.gui
        with gui.add_folder("Query"):
            with gui.add_form("Find objects") as self.form:
                self.text = gui.add_text("Query", "", hint="e.g. chair, the bins, couch")
                self.mode = gui.add_dropdown("Mode", MODES, initial_value="adaptive")
                self.threshold = gui.add_slider("Threshold", 0.0, 1.0, 0.01, config.fixed_threshold,
                                                hint="fixed mode only")
                self.judge = gui.add_dropdown("Judge", judge_choices(mllm), initial_value="offline",
                                              hint="judges configured when the server started")
                # read-only: the endpoint is fixed at start (serve --mllm --base-url ...), never set from a browser
                self.judge_md = gui.add_markdown(
                    f"MLLM judge: {escape_markdown(mllm.describe())}" if mllm is not None else "", visible=False)
                self.run_btn = gui.add_button("Run query")
            self.cancel_btn = gui.add_button("Cancel query", disabled=True)
            self.heat_cb = gui.add_checkbox("Show heatmap", True)
            self.status_md = gui.add_markdown("")
            self.stage_md = gui.add_markdown("")
            with gui.add_folder("Candidates", expand_by_default=False):
                blank = np.zeros((24, 32, 3), np.uint8)
                self.images = [gui.add_image(blank, label=f"candidate {i}", visible=False) for i in range(MAX_IMAGES)]
            c, n, m = similarity_histogram(np.zeros(0), [])
            self.plot = gui.add_uplot(
                (c, n, m),
                ({"label": "similarity"}, {"label": "voxels", "stroke": "steelblue", "fill": "rgba(70,130,180,0.3)"},
                 {"label": "threshold", "stroke": "red", "width": 0, "points": {"show": True, "size": 8}}),
                title="Similarity", aspect=1.6, visible=False, scales=histogram_scales(n),  # type: ignore[arg-type]
            )
        self.judge.on_update(self._on_judge)
        self.run_btn.on_click(lambda _e: self.form.submit())
        self.form.on_submit(lambda _e: self.submit_from_form())
        self.cancel_btn.on_click(lambda _e: self.cancel())
        self.heat_cb.on_update(self._on_heat)
        self._heat: viser.PointCloudHandle | None = None
        if text_encoder is None:  # say so before anyone types
            self.status_md.content = NO_SEMANTICS

    @property
    def busy(self) -> bool:
        """True while a query runs."""
        return self.worker.busy

    @property
    def result_map(self) -> HybridMap | None:
        """The map the last successful query ran on (compare with the current map: a restart replaces it)."""
        return self.worker.last_map

    @property
    def heatmap(self) -> viser.PointCloudHandle | None:
        """The similarity heatmap node of the last result (None when cleared)."""
        return self._heat

    def cancel(self) -> None:
        """Ask the running query to stop (adaptive queries stop at the next stage)."""
        self.worker.cancel()

    # ------------------------------------------------------------------------------------------------------------
    def _on_judge(self, _e: object) -> None:
        self.judge_md.visible = self.judge.value == "openai" and self.mllm is not None

    def _on_heat(self, _e: object) -> None:
        if self._heat is not None:
            self._heat.visible = bool(self.heat_cb.value)

    def request_from_form(self) -> QueryRequest:
        return QueryRequest(text=self.text.value, mode=self.mode.value, threshold=float(self.threshold.value),
                            judge=self.judge.value)

    def submit_from_form(self) -> bool:
        return self.submit(self.request_from_form())

    def submit(self, req: QueryRequest) -> bool:
        """Start a query (returns quickly); False when one is already running or the text is empty."""
        if not req.text.strip():
            self.status_md.content = "type a query first"
            return False
        if len(req.text) > MAX_QUERY_CHARS:
            self.status_md.content = f"query too long ({len(req.text)} characters; at most {MAX_QUERY_CHARS})"
            return False
        if self.worker.busy:
            self._notify("a query is already running", "wait for it or press Cancel")
            return False
        # mark the panel running before the worker starts: a query that fails at once then ends in _done
        # (error shown, form given back) instead of being overwritten by "running ..." after it finished
        self.cancel_btn.disabled = True if req.mode != "adaptive" else False
        self.run_btn.disabled = True
        first = " (first query here: building the native similarity kernel, about a minute)" if needs_build() else ""
        self.status_md.content = (f"running **{escape_markdown(req.text, 200)}** ({escape_markdown(req.mode, 40)}, "
                                  f"judge {escape_markdown(req.judge, 40)}) ...{first}")
        self.stage_md.content = ""
        for im in self.images:
            im.visible = False
        if not self.worker.submit(req):  # another submit won the race meanwhile: its _done gives the form back
            self._notify("a query is already running", "wait for it or press Cancel")
            return False
        return True

    def _notify(self, title: str, body: str) -> None:
        for client in self.server.get_clients().values():
            client.add_notification(title, body, auto_close_seconds=4.0)

    # ------------------------------------------------------------------------------------------------------------
    def _progress(self, p: QueryProgress) -> None:
        self.progress_events += 1
        lines = [f"stage {p.stage}" + (f", iteration {p.iteration + 1}" if p.iteration is not None else "")
                 + (f", cluster {p.cluster + 1}/{p.clusters}" if p.cluster is not None else ""),
                 escape_markdown(p.message, 500)]
        if p.thresholds:
            lines.append("thresholds: " + ", ".join(f"{t:.2f}" for t in p.thresholds))
        if p.chosen_threshold is not None:
            lines.append(f"chosen: **{p.chosen_threshold:.2f}**")
        self.stage_md.content = "  \n".join(lines)
        now = time.monotonic()
        if p.images and now - self._last_image_t > 0.25:  # throttle image traffic
            self._last_image_t = now
            for i, im in enumerate(self.images):
                if i < len(p.images):
                    lab = f"t={p.thresholds[i]:.2f}" if p.thresholds and i < len(p.thresholds) else f"candidate {i}"
                    im.image = np.ascontiguousarray(p.images[i], np.uint8)
                    im.label = lab
                    im.visible = True
                else:
                    im.visible = False

    def _done(self, req: QueryRequest, result: QueryResult | None, err: str) -> None:
        self.run_btn.disabled = False
        self.cancel_btn.disabled = True
        self.stage_md.content = ""  # the stage line is live progress: the status line now holds the outcome
        try:
            self._show_result(req, result, err)
        except Exception as e:  # the form is already given back; say what went wrong
            self.status_md.content = (f"**{escape_markdown(req.text, 200)}**: showing the result failed: "
                                      f"{escape_markdown(redact_text(error_line(e)), 500)}")
            raise

    def _show_result(self, req: QueryRequest, result: QueryResult | None, err: str) -> None:
        if result is None:
            self.status_md.content = f"**{escape_markdown(req.text, 200)}**: {escape_markdown(err, 500)}"
            if err != "cancelled":
                self._notify("query failed", err)
            return
        thr = sorted({round(o.threshold, 3) for o in result.objects})
        self.status_md.content = (f"**{escape_markdown(req.text, 200)}**: {len(result.objects)} object(s), thresholds "
                                  f"{', '.join(f'{t:.2f}' for t in thr) or '-'}, "
                                  f"{result.timings.get('total_ms', 0.0) / 1e3:.1f} s, judge calls "
                                  f"{result.judge_calls} ({result.judge_fallbacks} fallbacks)")
        reading = str(getattr(result, "reading", "") or "")
        if reading:  # the encoder did not know the word: say what was queried instead (query.lexicon)
            source = escape_markdown(reading_label(result.reading_source), 40)
            self.status_md.content += f"; read as *{escape_markdown(reading, 200)}* ({source})"
        snap = self.worker.last_snapshot
        if snap is not None and len(result.similarity):
            pts = voxel_centers(snap.semantics.voxel_ids, snap.voxel_size).astype(np.float32)
            self._heat = self.server.scene.add_point_cloud(
                "/heatmap", points=pts, colors=apply_turbo(result.similarity), point_size=snap.voxel_size * 0.6,
                precision="float32", visible=bool(self.heat_cb.value),
            )
        c, n, m = similarity_histogram(result.similarity, thr)
        self.plot.scales = histogram_scales(n)  # type: ignore[assignment]
        self.plot.data = (c, n, m)
        self.plot.visible = True
        self.on_result(result)

    def clear(self) -> None:
        """Remove the heatmap and the last query's stage line (a new map)."""
        self.server.scene.remove_by_name("/heatmap")
        self.stage_md.content = ""
        self._heat = None

    def discard(self, reason: str) -> None:
        """Drop the last result from the scene and say why in the status line."""
        self.status_md.content = escape_markdown(reason)
        self.clear()
