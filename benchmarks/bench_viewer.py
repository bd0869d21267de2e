"""Viewer benchmark: new-client load time for 300k splats, mapping FPS with the viewer streaming, query latency.

Prints one JSON line last:
- ``new_client_300k_s``: 300k random Gaussians (a 6 x 5 x 3 m room volume) are added as 2 m chunks through the
  app's SceneStreamer; then a Python websocket client (``websockets``, loopback, no rendering) connects with viser's
  subprotocol and we time from the connection opening to the last byte of the initial scene state (the stream is
  considered complete when no message arrives for 1 s and at least 300k x 32 bytes came in; the idle second is not
  counted). ``add_300k_chunked_s`` is the server-side time of that chunked add + flush.
- ``app_fps_ratio``: frames / wall time of the Mapper inside the app (MappingController + ViewerApp streaming at
  2 Hz to one connected websocket client) divided by frames / wall time of a plain headless loop over the same
  frames (synthetic room 320x240, 100 frames, the default MapperConfig, oracle semantics). Target >= 0.8. (A light
  mapper config on a tiny room finishes in under a second, where a couple of 2 Hz scene updates dominate; that
  measures the update cost, not the mapping slowdown a user sees: ``--light`` still runs it.)
- ``query_loop_latency_max_ms`` / ``_p95_ms``: while an adaptive query (offline judge) runs in the worker thread, a
  no-op coroutine is scheduled on viser's event loop (which serves every message and GUI event) every 20 ms; the
  figures are the delays until it ran. ``idle_loop_latency_max_ms`` is the same without a query.
Timings come from a shared 2-core machine: rough.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import asyncio  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import viser  # noqa: E402
import websockets  # noqa: E402
from viewer_clients import hold_client  # noqa: E402

from app.mapping_thread import MappingController  # noqa: E402
from app.query_panel import QueryRequest  # noqa: E402
from app.scene_stream import SceneStreamer  # noqa: E402
from app.sources import SourceSpec, open_frames, source_factory
from app.viewer import ViewerApp, ViewerConfig  # noqa: E402
from opengs_fusion.map.snapshot import GaussianArrays  # noqa: E402
from opengs_fusion.mapping.mapper import Mapper, MapperConfig  # noqa: E402
from opengs_fusion.semantics.factory import build_semantics, class_names_of  # noqa: E402

N_SPLATS = 300_000


def random_room(n: int, seed: int = 0) -> GaussianArrays:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    lo, hi = np.array([-3.0, -2.5, 0.0]), np.array([3.0, 2.5, 3.0])
    return GaussianArrays(
        ids=np.arange(n, dtype=np.int64), means=rng.uniform(lo, hi, (n, 3)).astype(np.float32), quats=q,
        scales=rng.uniform(0.01, 0.04, (n, 3)).astype(np.float32),
        opacities=rng.uniform(0.2, 0.9, n).astype(np.float32),
        colors=rng.uniform(0, 1, (n, 3)).astype(np.float32), voxel_ids=np.zeros(n, np.int64),
        keyframes=np.zeros(n, np.int32),
    )


async def _receive_all(port: int, min_bytes: int, idle_s: float = 1.0) -> tuple[float, int]:
    """(seconds from open to the last byte of the initial state, bytes received)."""
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],
                                  max_size=None) as ws:
        t0 = time.perf_counter()
        total, t_last = 0, t0
        while True:
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=idle_s)
            except asyncio.TimeoutError:
                if total >= min_bytes:
                    break
                if time.perf_counter() - t0 > 120:
                    break
                continue
            total += len(msg)
            t_last = time.perf_counter()
        return t_last - t0, total


def bench_new_client() -> dict:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        g = random_room(N_SPLATS)
        streamer = SceneStreamer(server, 2.0)
        t0 = time.perf_counter()
        streamer.push_map(g, [])
        server.flush()
        add_s = time.perf_counter() - t0
        secs, nbytes = asyncio.run(_receive_all(server.get_port(), N_SPLATS * 32))
        return {"new_client_300k_s": round(secs, 3), "add_300k_chunked_s": round(add_s, 3),
                "new_client_bytes": nbytes, "chunks": len(streamer.chunk_names())}
    finally:
        server.stop()


def fast_config() -> MapperConfig:
    return MapperConfig(keyframe_every=4, keyframe_translation=100.0, keyframe_rotation_deg=360.0, iters_new=2,
                        iters_window=1, downsample=4)


def loop_latencies(server: viser.ViserServer, while_fn, period: float = 0.02) -> list[float]:  # type: ignore[no-untyped-def]
    loop = server.get_event_loop()
    out: list[float] = []

    async def noop() -> float:
        return time.perf_counter()

    while while_fn():
        t0 = time.perf_counter()
        fut = asyncio.run_coroutine_threadsafe(noop(), loop)
        t_ran = fut.result(timeout=30)
        out.append((t_ran - t0) * 1e3)
        time.sleep(period)
    return out


def bench_app(light: bool = False) -> dict:
    if light:
        spec = SourceSpec(synthetic=dict(width=160, height=120, num_frames=40))
    else:
        spec = SourceSpec(synthetic=dict(width=320, height=240, num_frames=100))
    src = open_frames(spec)
    frames = list(src)
    ext = build_semantics("oracle", class_names_of(src))
    cfg = fast_config() if light else MapperConfig()
    mapper = Mapper(cfg, ext)
    mapper.step(frames[0])  # warm-up (model load, kernel compile) outside the timing, for both runs
    mapper = Mapper(cfg, ext)
    t0 = time.perf_counter()
    for f in frames:
        mapper.step(f)
    headless_fps = len(frames) / (time.perf_counter() - t0)

    ctl = MappingController(source_factory(spec), lambda: Mapper(cfg, ext), start_paused=True)
    app = ViewerApp(ctl, ext.text_encoder, ViewerConfig(port=0)).start()
    stop = threading.Event()
    th = threading.Thread(target=hold_client, args=(app.port, stop), daemon=True)
    th.start()
    try:
        ctl.wait_for(lambda s: s.state == "paused", 60)
        time.sleep(1.0)
        t0 = time.perf_counter()
        ctl.resume()
        st = ctl.wait_for(lambda s: s.state == "done", 600)
        app_fps = st.frames_done / (time.perf_counter() - t0)
        time.sleep(1.0)
        t_end = time.monotonic() + 2.0
        idle = loop_latencies(app.server, lambda: time.monotonic() < t_end)
        app.query.submit(QueryRequest("chair", mode="adaptive"))
        busy = loop_latencies(app.server, lambda: app.query.worker.busy)
        app.query.worker.wait(300)
        res = app.query.worker.last_result
        return {
            "headless_fps": round(headless_fps, 3), "app_fps": round(app_fps, 3),
            "app_fps_ratio": round(app_fps / headless_fps, 3), "gaussians": st.gaussians,
            "chunks_sent": app.streamer.stats.chunks_sent, "chunks_skipped": app.streamer.stats.chunks_skipped,
            "query_s": round(res.timings["total_ms"] / 1e3, 3) if res else None,
            "query_objects": len(res.objects) if res else 0,
            "query_loop_latency_max_ms": round(max(busy), 2) if busy else None,
            "query_loop_latency_p95_ms": round(float(np.percentile(busy, 95)), 2) if busy else None,
            "query_loop_samples": len(busy),
            "idle_loop_latency_max_ms": round(max(idle), 2) if idle else None,
        }
    finally:
        stop.set()
        th.join(5)
        app.stop()


def main() -> None:
    out = {"device": "cpu"}
    light = "--light" in sys.argv or "--quick" in sys.argv
    out.update(bench_new_client())
    out.update(bench_app(light))
    out["app_config"] = "light (160x120, 40 frames)" if light else "default MapperConfig (320x240, 100 frames)"
    print(json.dumps(out))


if __name__ == "__main__":
    main()
