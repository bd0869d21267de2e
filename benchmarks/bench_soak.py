"""Soak benchmark: a long ``serve`` run with two browsers' worth of clients, queries and edits; memory and errors.

The app as ``serve`` runs it (``app.memory.configure_allocator``, MappingController + ViewerApp + Autosaver,
loopback only) maps the synthetic room while two websocket clients (viser's subprotocol, no rendering; they receive
every scene and GUI message a browser would) stay connected, and a driver thread issues top-k queries and edits (a
move of the first object found, undone the next time) spread over the run.
Prints one JSON line last:

- ``rss_start_mb`` / ``rss_end_mb``: resident memory after the first frame and a warm-up query, and after the last
  frame, MiB.
- ``rss_end_trimmed_mb``: the end figure after ``malloc_trim`` (the server trims after keyframes, queries and
  checkpoints; what a trim gives back is freed memory the allocator still held, not growth), and
  ``growth_beyond_map_and_view_trimmed_per_100_frames_mb`` computed from it (the start figure is trimmed too).
- ``map_start_mb`` / ``map_end_mb``: what the map's state holds in memory (``HybridMap.resident_bytes``: TSDF
  blocks, the semantic store with its spare capacity, Gaussians with gradients and Adam moments, keyframe images
  and regions), MiB, and ``map_end_parts_mb`` by part; ``viewer_scene_start_mb`` / ``viewer_scene_end_mb``: the
  splat arrays the viewer keeps for the scene it shows (the streamer's copies, viser's node props and the messages
  it keeps to replay to a new client). Both grow with the map.
- ``growth_per_100_frames_mb``: RSS growth per 100 frames; ``growth_beyond_map_per_100_frames_mb``: the same minus
  the map's growth; ``growth_beyond_map_and_view_per_100_frames_mb`` (and ``..._trimmed_...``): minus the viewer's
  scene as well. These include a one-off step that the first 100 frames pay (the first queries, edits and
  scene messages with clients connected; see docs/decisions.md).
- ``beyond_map_and_view_mb_by_frames``: RSS (after a trim) minus map minus viewer scene at ten points of the run,
  sampled between queries (a running query holds its own copy of the map), and
  ``growth_beyond_map_and_view_after_warmup_per_100_frames_mb``, its Theil-Sen slope from frame 300 on (the warm-up
  measured levels off by then; the second half of a shorter run). Target: at most 0.5 MiB / 100 frames
  (assumption: about a tenth of the map's own growth), i.e. what keeps growing is the map and its display.
- ``mapping_alone``: the same map built in a fresh process with no viewer, client, query or edit: its growth
  beyond the map (the mapper's own share; about 0).
- ``errors``: the app's errors, failed queries and failed edits (target: 0), with ``error_samples``.
- ``query_p95_s`` / ``query_max_s``: wall time of the queries, submit to result.
- ``frames``, ``queries``, ``edits``, ``seconds``.

``--trace``: also trace Python allocations (tracemalloc, numpy arrays included) from the start figure on and print
the 15 source lines whose live allocations grew most (stderr), to say where growth beyond the map lives.
``--frames N``: map N frames, with N / 20 queries and N / 20 edits (default 1000: 50 and 50); ``--quick``: 60
frames, 3 queries, 3 edits (a check that it runs).
Every wait has a timeout, so a stuck run ends with an error count instead of hanging. Timings come from a shared
2-core machine: rough.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import dataclasses  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import psutil  # noqa: E402
from viewer_clients import hold_client  # noqa: E402

from app.autosave import AutosaveConfig, Autosaver  # noqa: E402
from app.mapping_thread import MappingController  # noqa: E402
from app.memory import configure_allocator, release_free_memory  # noqa: E402
from app.query_panel import QueryRequest  # noqa: E402
from app.sources import SourceSpec, open_frames, source_factory  # noqa: E402
from app.viewer import ViewerApp, ViewerConfig  # noqa: E402
from opengs_fusion.edit import EditOp  # noqa: E402
from opengs_fusion.map.hybrid import HybridMap  # noqa: E402
from opengs_fusion.mapping.mapper import Mapper, MapperConfig  # noqa: E402
from opengs_fusion.semantics.factory import build_semantics, class_names_of  # noqa: E402


def map_bytes(hm: HybridMap) -> int:
    """Bytes the map's state holds in memory (:meth:`HybridMap.resident_bytes`: TSDF blocks, semantic store with its
    capacity, Gaussians with gradients and Adam moments, keyframes)."""
    return hm.resident_bytes()["total"]


def viewer_scene_bytes(app: ViewerApp) -> int:
    """Bytes of the splat arrays the viewer holds for the scene it shows: the streamer's copies
    (:meth:`SceneStreamer.held_bytes`) and the arrays of the messages viser keeps to replay to a new client (its
    persistent broadcast buffer, private: read here only to measure it)."""
    buf = app.server._websock_server._broadcast_buffer
    with buf.buffer_lock:
        messages = list(buf.message_from_id.values())
    return app.streamer.held_bytes() + sum(_array_bytes(m) for m in messages)


def _array_bytes(v: object, depth: int = 0) -> int:
    """Bytes of the numpy arrays in a message: its fields, its props and an update's dict, a few levels deep."""
    if isinstance(v, np.ndarray):
        return int(v.nbytes)
    if depth > 3:
        return 0
    if isinstance(v, dict):
        return sum(_array_bytes(x, depth + 1) for x in v.values())
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return sum(_array_bytes(getattr(v, f.name), depth + 1) for f in dataclasses.fields(v))
    return 0


@dataclasses.dataclass
class Driver:
    """Issues ``queries`` queries and ``edits`` edits while the mapper runs, one of each every ``every`` frames."""

    app: ViewerApp
    queries: int
    edits: int
    every: int
    query_s: list[float] = dataclasses.field(default_factory=list)
    errors: list[str] = dataclasses.field(default_factory=list)
    done_edits: int = 0
    skipped_edits: int = 0
    _applied: bool = False
    stop: threading.Event = dataclasses.field(default_factory=threading.Event)

    def run(self) -> None:
        ctl = self.app.controller
        next_frame = self.every
        end = time.monotonic() + 3600
        while not self.stop.is_set() and time.monotonic() < end and (
            len(self.query_s) < self.queries or self.done_edits < self.edits
        ):
            st = ctl.status()
            if st.frames_done < next_frame and st.state not in ("done", "error"):
                time.sleep(0.05)
                continue
            next_frame = st.frames_done + self.every
            if len(self.query_s) < self.queries:
                self._query()
            if self.done_edits < self.edits:
                self._edit()

    def _query(self) -> None:
        q = self.app.query
        n = q.worker.completed
        t0 = time.perf_counter()
        if not q.submit(QueryRequest("chair", mode="topk")):  # top-k: objects at any stage of the map
            self.errors.append("query refused")
            return
        if not q.worker.wait(300) or q.worker.completed != n + 1:
            self.errors.append("query did not finish in 300 s")
            return
        self.query_s.append(time.perf_counter() - t0)
        if q.worker.last_error:
            self.errors.append(f"query: {q.worker.last_error}")

    def _edit(self) -> None:
        """Move the first object 5 cm up, or undo the previous move; no object yet (an early map): skipped."""
        ed = self.app.editor()
        try:
            if ed is not None and self._applied:
                ed.undo()
                self._applied = False
            elif ed is not None and ed.objects():
                ed.apply([EditOp("translate", f"object {ed.objects()[0].id}", vector=(0.0, 0.0, 0.05))])
                self._applied = True
            else:
                self.skipped_edits += 1
                return
            self.app.request_update()
        except Exception as e:  # counted, the run goes on
            self.errors.append(f"edit: {type(e).__name__}: {e}")
        self.done_edits += 1


@dataclasses.dataclass
class Sampler:
    """Every ``every`` frames, between queries (a running query holds its own copy of the map): frames done, RSS
    after a trim, the map's resident bytes and the viewer's scene bytes (MiB)."""

    app: ViewerApp
    every: int = 100
    rows: list[tuple[int, float, float, float]] = dataclasses.field(default_factory=list)
    stop: threading.Event = dataclasses.field(default_factory=threading.Event)

    def run(self) -> None:
        ctl, proc, mb = self.app.controller, psutil.Process(), 2.0**20
        next_frame = self.every
        while not self.stop.is_set():
            st = ctl.status()
            if st.frames_done >= next_frame and not self.app.query.worker.busy:  # a query holds a map copy
                next_frame = (st.frames_done // self.every + 1) * self.every
                release_free_memory()  # as the start and end figures: free memory the allocator holds is not growth
                self.rows.append((st.frames_done, proc.memory_info().rss / mb, map_bytes(ctl.hybrid_map) / mb,
                                  viewer_scene_bytes(self.app) / mb))
            if st.state in ("done", "error"):
                return
            time.sleep(0.05)

    def beyond_slope(self, after_frame: int) -> float | None:
        """Slope of RSS minus map minus viewer scene over the samples from ``after_frame`` on, MiB / 100 frames
        (Theil-Sen: the median of the pairwise slopes, so one sample taken during a burst of temporaries does not
        decide it); about 0 when what grows is the map and its display. None with fewer than 3 samples."""
        rows = np.asarray([r for r in self.rows if r[0] >= after_frame], np.float64).reshape(-1, 4)
        if len(rows) < 3:
            return None
        y = rows[:, 1] - rows[:, 2] - rows[:, 3]
        i, j = np.triu_indices(len(rows), 1)
        return round(float(np.median((y[j] - y[i]) / (rows[j, 0] - rows[i, 0]))) * 100, 2)


def wait_done(ctl: MappingController, driver: Driver, timeout: float):  # type: ignore[no-untyped-def]
    """Wait for the mapper to finish, with a progress line on stderr every 30 s."""
    end = time.monotonic() + timeout
    while True:
        try:
            return ctl.wait_for(lambda s: s.state in ("done", "error"), min(30.0, max(0.1, end - time.monotonic())))
        except TimeoutError:
            if time.monotonic() >= end:
                raise
            st = ctl.status()
            print(f"soak: frame {st.frames_done}/{st.total}, {len(driver.query_s)} queries, {driver.done_edits} "
                  f"edits, {len(driver.errors)} errors", file=sys.stderr, flush=True)


def build(n_frames: int) -> tuple[MappingController, object]:
    """The mapping controller ``serve`` would run on the synthetic room, paused, and its (oracle) semantics."""
    spec = SourceSpec(synthetic=dict(width=96, height=72, num_frames=n_frames))
    src = open_frames(spec)
    ext = build_semantics("oracle", class_names_of(src))
    cfg = MapperConfig(keyframe_every=10, keyframe_translation=100.0, keyframe_rotation_deg=360.0, iters_new=3,
                       iters_window=2)  # fmt: skip
    ctl = MappingController(source_factory(spec), lambda: Mapper(cfg, ext), first_source=src, refine_at_end=False,
                            start_paused=True)  # fmt: skip
    return ctl, ext


WARMUP_FRAMES = 300  # measured: what serving costs beyond the map levels off within the first 300 frames


def per_100(nbytes: float, frames: int) -> float:
    return round(nbytes / 2.0**20 / frames * 100, 2)


def mapping_alone(n_frames: int) -> dict:
    """The same map built with no viewer, client, query or edit: RSS growth against the map's own growth."""
    configure_allocator()
    ctl = build(n_frames)[0].start()
    proc = psutil.Process()
    ctl.step(1)
    ctl.wait_for(lambda s: s.frames_done >= 1 or s.state == "error", 600)
    release_free_memory()
    rss0, map0, f0 = proc.memory_info().rss, map_bytes(ctl.hybrid_map), ctl.status().frames_done
    ctl.resume()
    st = ctl.wait_for(lambda s: s.state in ("done", "error"), 6 * 3600)
    release_free_memory()
    rss1, map1 = proc.memory_info().rss, map_bytes(ctl.hybrid_map)
    ctl.stop()
    frames = max(1, st.frames_done - f0)
    return {"frames": st.frames_done, "error": st.error, "rss_start_mb": round(rss0 / 2**20, 1),
            "rss_end_mb": round(rss1 / 2**20, 1), "map_end_mb": round(map1 / 2**20, 1),
            "growth_per_100_frames_mb": per_100(rss1 - rss0, frames),
            "growth_beyond_map_per_100_frames_mb": per_100((rss1 - rss0) - (map1 - map0), frames)}


def run_mapping_alone() -> dict:
    """:func:`mapping_alone` in a fresh process (the soak's own process has the viewer's imports warm)."""
    cmd = [sys.executable, __file__, "--mapping-alone", *sys.argv[1:]]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=6 * 3600, check=False)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
    if out.returncode != 0 or not lines:
        return {"error": f"exit {out.returncode}: {out.stderr.strip()[-300:]}"}
    return json.loads(lines[-1])


def _arg(name: str, default: str) -> str:
    return sys.argv[sys.argv.index(name) + 1] if name in sys.argv else default


def main() -> None:
    quick = "--quick" in sys.argv
    trace = "--trace" in sys.argv
    n_frames = 60 if quick else int(_arg("--frames", "1000"))
    n_q = n_e = max(1, n_frames // 20)  # 50 queries and 50 edits per 1000 frames
    if "--mapping-alone" in sys.argv:
        print(json.dumps(mapping_alone(n_frames)), flush=True)
        return
    alone = run_mapping_alone()
    configure_allocator()  # as serve does (app/commands.py)
    ctl, ext = build(n_frames)
    tmp = Path(tempfile.mkdtemp(prefix="soak_"))
    app = ViewerApp(ctl, ext.text_encoder, ViewerConfig(host="127.0.0.1", port=0, update_hz=2.0, export_dir=tmp))
    saver = Autosaver(ctl, AutosaveConfig(path=tmp / "map.ckpt", period_s=30.0))
    saver.add_gui(app.server, app.roles)
    app.start()
    stop = threading.Event()
    clients = [threading.Thread(target=hold_client, args=(app.port, stop), daemon=True) for _ in range(2)]
    for c in clients:
        c.start()
    proc = psutil.Process()
    driver = Driver(app, n_q, n_e, every=max(1, n_frames // max(n_q, n_e)))
    sampler = Sampler(app, every=max(1, n_frames // 10))
    t0 = time.perf_counter()
    try:
        ctl.step(1)
        ctl.wait_for(lambda s: s.frames_done >= 1 or s.state == "error", 600)
        driver._query()  # warm-up (render buffers, encoder caches) on the paused map: before the start figures
        driver.query_s.clear()
        release_free_memory()
        rss0, f0 = proc.memory_info().rss, ctl.status().frames_done
        map0, view0 = map_bytes(ctl.hybrid_map), viewer_scene_bytes(app)
        if trace:
            tracemalloc.start(1)
            snap0 = tracemalloc.take_snapshot()
        ctl.resume()
        dthread = threading.Thread(target=driver.run, daemon=True)
        dthread.start()
        sthread = threading.Thread(target=sampler.run, daemon=True)
        sthread.start()
        st = wait_done(ctl, driver, 6 * 3600)
        dthread.join(900)
        sthread.join(60)
        saver.tick()
        rss1, map1, view1 = proc.memory_info().rss, map_bytes(ctl.hybrid_map), viewer_scene_bytes(app)
        parts1 = ctl.hybrid_map.resident_bytes()
        release_free_memory()
        rss1t = proc.memory_info().rss
        if trace:
            top = tracemalloc.take_snapshot().compare_to(snap0, "lineno")[:15]
            own = tracemalloc.get_tracemalloc_memory() / 2**20
            print(f"tracemalloc: its own bookkeeping {own:.1f} MiB (in the RSS)", file=sys.stderr)
            tracemalloc.stop()
            for d in top:
                print(f"tracemalloc: {d.size_diff / 2**20:+8.2f} MiB {d.count_diff:+7d} blocks  {d.traceback}",
                      file=sys.stderr)
    finally:
        driver.stop.set()
        sampler.stop.set()
        stop.set()
        for c in clients:
            c.join(5)
        app.stop()
    errors = list(app.errors) + driver.errors + ([st.error] if st.error else [])
    frames = max(1, st.frames_done - f0)
    mb = 2.0**20
    qs = np.asarray(driver.query_s) if driver.query_s else np.zeros(1)
    shown = (map1 - map0) + (view1 - view0)
    slope = sampler.beyond_slope(WARMUP_FRAMES if n_frames >= 2 * WARMUP_FRAMES else n_frames // 2)
    print(json.dumps({
        "frames": st.frames_done, "queries": len(driver.query_s), "edits": driver.done_edits,
        "edit_slots_without_objects": driver.skipped_edits,
        "seconds": round(time.perf_counter() - t0, 1),
        "rss_start_mb": round(rss0 / mb, 1), "rss_end_mb": round(rss1 / mb, 1),
        "rss_end_trimmed_mb": round(rss1t / mb, 1),
        "map_start_mb": round(map0 / mb, 1), "map_end_mb": round(map1 / mb, 1),
        "map_end_parts_mb": {k: round(v / mb, 1) for k, v in parts1.items() if k != "total"},
        "viewer_scene_start_mb": round(view0 / mb, 1), "viewer_scene_end_mb": round(view1 / mb, 1),
        "growth_per_100_frames_mb": per_100(rss1 - rss0, frames),
        "growth_beyond_map_per_100_frames_mb": per_100((rss1 - rss0) - (map1 - map0), frames),
        "growth_beyond_map_and_view_per_100_frames_mb": per_100((rss1 - rss0) - shown, frames),
        "growth_beyond_map_and_view_trimmed_per_100_frames_mb": per_100((rss1t - rss0) - shown, frames),
        "growth_beyond_map_and_view_after_warmup_per_100_frames_mb": slope,
        "beyond_map_and_view_mb_by_frames": {int(f): round(r - m - v, 1) for f, r, m, v in sampler.rows},
        "mapping_alone": alone,
        "errors": len(errors), "error_samples": errors[:5],
        "query_p95_s": round(float(np.percentile(qs, 95)), 3), "query_max_s": round(float(qs.max()), 3),
        "gaussians": st.gaussians, "autosaves": saver.saves,
        "targets": {"errors==0": not errors, "beyond_after_warmup<=0.5": slope is not None and slope <= 0.5},
    }))


if __name__ == "__main__":
    main()
