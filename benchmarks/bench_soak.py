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
  ``growth_beyond_map_trimmed_per_100_frames_mb`` computed from it (the start figure is trimmed too).
- ``map_start_mb`` / ``map_end_mb``: the map's own arrays (Gaussians with Adam moments, TSDF blocks, semantic
  voxels, keyframe images), MiB.
- ``growth_per_100_frames_mb``: RSS growth per 100 frames; ``growth_beyond_map_per_100_frames_mb``: the same minus
  the map's own growth (target: about 0, i.e. growth explained by the map alone; allocator slack makes it noisy:
  repeated runs differ by a few MB / 100 frames). Where the rest went: docs/decisions.md (Viewer and commands).
- ``errors``: the app's errors, failed queries and failed edits (target: 0), with ``error_samples``.
- ``query_p95_s`` / ``query_max_s``: wall time of the queries, submit to result.
- ``frames``, ``queries``, ``edits``, ``seconds``.

``--trace``: also trace Python allocations (tracemalloc, numpy arrays included) from the start figure on and print
the 15 source lines whose live allocations grew most (stderr), to say where growth beyond the map lives.
``--quick``: 60 frames, 5 queries, 5 edits (a check that it runs); default 1000 frames, 50 queries, 50 edits.
Every wait has a timeout, so a stuck run ends with an error count instead of hanging. Timings come from a shared
2-core machine: rough.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import dataclasses  # noqa: E402
import json  # noqa: E402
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
    """Bytes of the numpy arrays of the map's state (``HybridMap.export_state``, keyframe images included)."""

    def walk(v: object) -> int:
        if isinstance(v, np.ndarray):
            return int(v.nbytes)
        if isinstance(v, dict):
            return sum(walk(x) for x in v.values())
        if isinstance(v, (list, tuple)):
            return sum(walk(x) for x in v)
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return sum(walk(getattr(v, f.name)) for f in dataclasses.fields(v))
        return 0

    return walk(hm.export_state())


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


def main() -> None:
    quick = "--quick" in sys.argv
    trace = "--trace" in sys.argv
    configure_allocator()  # as serve does (app/commands.py)
    n_frames, n_q, n_e = (60, 5, 5) if quick else (1000, 50, 50)
    spec = SourceSpec(synthetic=dict(width=96, height=72, num_frames=n_frames))
    src = open_frames(spec)
    ext = build_semantics("oracle", class_names_of(src))
    cfg = MapperConfig(keyframe_every=10, keyframe_translation=100.0, keyframe_rotation_deg=360.0, iters_new=3,
                       iters_window=2)  # fmt: skip
    ctl = MappingController(source_factory(spec), lambda: Mapper(cfg, ext), first_source=src, refine_at_end=False,
                            start_paused=True)  # fmt: skip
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
    t0 = time.perf_counter()
    try:
        ctl.step(1)
        ctl.wait_for(lambda s: s.frames_done >= 1 or s.state == "error", 600)
        driver._query()  # warm-up (render buffers, encoder caches) on the paused map: before the start figures
        driver.query_s.clear()
        release_free_memory()
        rss0, map0, f0 = proc.memory_info().rss, map_bytes(ctl.hybrid_map), ctl.status().frames_done
        if trace:
            tracemalloc.start(1)
            snap0 = tracemalloc.take_snapshot()
        ctl.resume()
        dthread = threading.Thread(target=driver.run, daemon=True)
        dthread.start()
        st = wait_done(ctl, driver, 6 * 3600)
        dthread.join(900)
        saver.tick()
        rss1, map1 = proc.memory_info().rss, map_bytes(ctl.hybrid_map)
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
        stop.set()
        for c in clients:
            c.join(5)
        app.stop()
    errors = list(app.errors) + driver.errors + ([st.error] if st.error else [])
    frames = max(1, st.frames_done - f0)
    mb = 2.0**20
    qs = np.asarray(driver.query_s) if driver.query_s else np.zeros(1)
    print(json.dumps({
        "frames": st.frames_done, "queries": len(driver.query_s), "edits": driver.done_edits,
        "edit_slots_without_objects": driver.skipped_edits,
        "seconds": round(time.perf_counter() - t0, 1),
        "rss_start_mb": round(rss0 / mb, 1), "rss_end_mb": round(rss1 / mb, 1),
        "rss_end_trimmed_mb": round(rss1t / mb, 1),
        "map_start_mb": round(map0 / mb, 1), "map_end_mb": round(map1 / mb, 1),
        "growth_per_100_frames_mb": round((rss1 - rss0) / mb / frames * 100, 2),
        "growth_beyond_map_per_100_frames_mb": round(((rss1 - rss0) - (map1 - map0)) / mb / frames * 100, 2),
        "growth_beyond_map_trimmed_per_100_frames_mb": round(((rss1t - rss0) - (map1 - map0)) / mb / frames * 100,
                                                             2),
        "errors": len(errors), "error_samples": errors[:5],
        "query_p95_s": round(float(np.percentile(qs, 95)), 3), "query_max_s": round(float(qs.max()), 3),
        "gaussians": st.gaussians, "autosaves": saver.saves,
    }))


if __name__ == "__main__":
    main()
