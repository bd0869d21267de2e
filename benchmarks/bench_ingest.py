"""Live input benchmark: the ingest endpoint's throughput, and latency / memory / drops against a slower mapper.

1. Endpoint only: a client process sends synthetic-room frames (PNG colour, 16-bit PNG depth, label planes) as
   fast as the endpoint accepts them, 8 messages in flight; a consumer thread empties the queue. Frames per second
   accepted at 320x240 and 640x480 (and 640x480 with JPEG colour, no labels: a camera's usual stream) with the
   endpoint's decode pool (``IngestConfig.decode_threads``: the CPU count up to 4, or ``--decode-threads``) and,
   as the baseline in the same run, with ``decode_threads=0`` (each connection decodes its own frames, one at a
   time: the ``_serial`` keys).
2. Live: ``serve --ingest``'s pieces in this process (its allocator settings, endpoint, bounded queue with its
   defaults, the mapper thread with the default MapperConfig and the label-oracle extractor -- the offline one --
   and a headless viewer at its default 1 Hz); a client process sends 320x240 frames at 30 Hz for 60 s
   (``--quick``: 15 s). The mapper is slower than the camera, so frames are dropped; latency is arrival at the
   endpoint -> the end of the first viewer update that started after the frame was mapped (``mapped_p50_ms`` /
   ``mapped_p95_ms``: arrival -> mapped, the part before the viewer; ``tick_p95_ms``: the viewer update's own
   duration). RSS is sampled every 0.5 s; the map's own arrays are measured 10 s in and at the end.

Prints progress lines, then ONE JSON line last.
Usage: ``python benchmarks/bench_ingest.py [--quick] [--part endpoint|live] [--decode-threads N]``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch is imported (2 shared cores)

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
TOKEN = "bench-ingest-token"


# ----------------------------------------------------------------------------------------------------------------
# Client process
def _frames(size: tuple[int, int], n: int) -> list:
    from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource

    src = SyntheticSource(SyntheticConfig(width=size[0], height=size[1], num_frames=max(n, 2)))
    return [f for _, f in zip(range(n), src)]


def _messages(size: tuple[int, int], n: int, color: str, labels: bool) -> list[bytes]:
    from opengs_fusion.ingest import protocol as P

    return [P.pack(P.encode_frame(f, depth_scale=5000.0, color_format=color, labels=labels, seq=k))
            for k, f in enumerate(_frames(size, n))]


def client_burst(url: str, size: tuple[int, int], n: int, color: str, labels: bool, window: int = 8) -> dict:
    """Send ``n`` messages (a few distinct frames, cycled) with ``window`` in flight; accepted frames / s."""
    from websockets.sync.client import connect

    from opengs_fusion.ingest import protocol as P

    msgs = _messages(size, 4, color, labels)
    conn = connect(url, max_size=2**20, compression=None)
    conn.send(P.pack(P.hello(TOKEN)))
    assert P.unpack(conn.recv(timeout=30))["type"] == "welcome"
    acks = errors = 0
    t0 = time.perf_counter()
    for k in range(n + window):
        if k < n:
            conn.send(msgs[k % len(msgs)])
        if k >= window:
            reply = P.unpack(conn.recv(timeout=60))
            acks += reply["type"] == "ack"
            errors += reply["type"] == "error"
    dt = time.perf_counter() - t0
    conn.close()
    return {"frames": acks, "errors": errors, "seconds": dt, "fps": acks / dt, "bytes": len(msgs[0])}


def client_rate(url: str, seconds: float, rate: float, n_distinct: int) -> dict:
    """Send 320x240 frames at ``rate`` Hz for ``seconds`` (ping-pong over ``n_distinct`` rendered frames, so the
    camera moves smoothly), each one acknowledged before the next slot."""
    from opengs_fusion.ingest.client import IngestClient, IngestRejected

    msgs = _messages((320, 240), n_distinct, "png", True)
    order = list(range(n_distinct)) + list(range(n_distinct - 2, 0, -1))
    sent = refused = late = 0
    with IngestClient(url, TOKEN) as client:
        print("client ready", flush=True)
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < seconds:
            delay = t0 + k / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                late += 1
            try:
                client.send_message(_reseq(msgs[order[k % len(order)]], k))
                sent += 1
            except IngestRejected:
                refused += 1
            k += 1
        dt = time.monotonic() - t0
    return {"sent": sent, "refused": refused, "late": late, "seconds": dt, "rate": sent / dt}


def _reseq(msg: bytes, k: int) -> dict:
    """The pre-encoded message with a fresh timestamp (and seq): the same frames, a monotonic stream."""
    from opengs_fusion.ingest import protocol as P

    m = P.unpack(msg)
    m["seq"], m["timestamp"] = k, k / 30.0
    return m


def _client_main(argv: list[str]) -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--client", choices=("burst", "rate"))
    p.add_argument("--url")
    p.add_argument("--size", default="320x240")
    p.add_argument("--n", type=int, default=300)
    p.add_argument("--color", default="png")
    p.add_argument("--no-labels", action="store_true")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--rate", type=float, default=30.0)
    a = p.parse_args(argv)
    w, h = (int(v) for v in a.size.split("x"))
    if a.client == "burst":
        out = client_burst(a.url, (w, h), a.n, a.color, not a.no_labels)
    else:
        out = client_rate(a.url, a.seconds, a.rate, 30)
    print("RESULT " + json.dumps(out), flush=True)


def _run_client(*args: str, on_line=None, timeout: float = 900.0) -> dict:  # type: ignore[no-untyped-def]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.Popen([sys.executable, __file__, *args], stdout=subprocess.PIPE, text=True, env=env)
    assert p.stdout is not None
    result: dict = {}
    for line in p.stdout:
        if line.startswith("RESULT "):
            result = json.loads(line[7:])
        elif on_line is not None:
            on_line(line.strip())
    p.wait(timeout)
    if p.returncode != 0 or not result:
        raise RuntimeError(f"client {args[:2]} failed with exit code {p.returncode}")
    return result


# ----------------------------------------------------------------------------------------------------------------
# Server side
def endpoint_fps(size: str, n: int, color: str = "png", labels: bool = True,
                 decode_threads: int | None = None) -> dict:
    """Frames / s the endpoint accepts (decode + validate + queue), a consumer emptying the queue;
    ``decode_threads`` None: the endpoint's default, 0: no pool (decoded in the connection's thread)."""
    from opengs_fusion.ingest.queue import FrameQueue, QueueConfig
    from opengs_fusion.ingest.server import IngestConfig, IngestServer

    queue = FrameQueue(QueueConfig(capacity=64))
    cfg = IngestConfig(port=0, token=TOKEN)
    if decode_threads is not None:
        cfg = IngestConfig(port=0, token=TOKEN, decode_threads=decode_threads)
    server = IngestServer(queue, cfg).start()
    stop = threading.Event()

    def consume() -> None:
        while not stop.is_set():
            f = queue.get(0.1)
            if f is not None:
                queue.mapped(f)

    t = threading.Thread(target=consume, daemon=True)
    t.start()
    try:
        extra = [] if labels else ["--no-labels"]
        out = _run_client("--client", "burst", "--url", server.url, "--size", size, "--n", str(n), "--color", color,
                          *extra)
    finally:
        stop.set()
        server.stop()
        t.join(5)
    out["dropped"] = queue.counters().dropped
    out["decode_threads"] = cfg.decode_threads
    print(f"endpoint {size} {color}{'' if labels else ' no labels'}, {cfg.decode_threads} decode threads: "
          f"{out['fps']:.1f} frames/s "
          f"({out['bytes'] / 1e3:.0f} kB per message, {out['errors']} errors)", flush=True)
    return out


def _live_app():  # type: ignore[no-untyped-def]
    from app.mapping_thread import MappingController
    from app.viewer import ViewerApp, ViewerConfig
    from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource
    from opengs_fusion.ingest.queue import FrameQueue
    from opengs_fusion.ingest.server import IngestConfig, IngestServer
    from opengs_fusion.mapping.mapper import Mapper, MapperConfig
    from opengs_fusion.semantics.factory import build_semantics

    names = SyntheticSource(SyntheticConfig(width=32, height=24, num_frames=2)).class_names
    queue = FrameQueue(class_names=names)
    extractor = build_semantics("oracle", names)
    cfg = MapperConfig.for_format("ingest")
    ctl = MappingController(lambda: queue, lambda: Mapper(cfg, extractor), first_source=queue)
    app = ViewerApp(ctl, extractor.text_encoder, ViewerConfig(port=0))
    server = IngestServer(queue, IngestConfig(port=0, token=TOKEN))
    return queue, server, app


def map_mib(hmap) -> dict:  # type: ignore[no-untyped-def]
    """The map's own arrays, MiB: Gaussians (parameters, gradients, Adam moments, ids), keyframe images, semantic
    store, and the TSDF's voxel-block storage (Open3D allocates it by hash-map capacity, not by blocks used)."""
    with hmap.read() as m:
        g = m.gaussians
        ts = [*g.params.values(), *g.exp_avg.values(), *g.exp_avg_sq.values(), g.ids, g.voxel_ids, g.keyframes]
        ts += [t.grad for t in g.params.values() if t.grad is not None]
        gauss = sum(t.numel() * t.element_size() for t in ts)
        kf = sum(a.nbytes for k in m.keyframes for a in (k.rgb, k.depth, k.region_labels, k.region_embeddings,
                                                           k.region_confidences) if a is not None)
        sem = int(getattr(m.semantics, "nbytes", 0))
        tsdf = m.tsdf
        res = tsdf.config.block_resolution
        per_block = res**3 * 4 * (5 if tsdf.config.integrate_color else 2)
        cap = int(tsdf.grid.hashmap().capacity())
    mib = 2.0**20
    return {"gaussians_mib": gauss / mib, "keyframes_mib": kf / mib, "semantics_mib": sem / mib,
            "tsdf_capacity_mib": cap * per_block / mib, "tsdf_blocks": int(tsdf.num_blocks()), "tsdf_capacity": cap}


def live_run(seconds: float, rate: float) -> dict:
    """Latency, memory and drops while a client sends 320x240 at ``rate`` Hz to the slower mapper."""
    import numpy as np
    import psutil

    from app.memory import configure_allocator

    configure_allocator()  # as ``serve`` does (app/commands.py): big freed blocks go back to the system
    queue, server, app = _live_app()
    ticks: list[float] = []
    tick = app.tick

    def timed_tick() -> None:  # the viewer loop calls app.tick: time each update
        t = time.perf_counter()
        try:
            tick()
        finally:
            ticks.append((time.perf_counter() - t) * 1e3)

    app.tick = timed_tick  # type: ignore[method-assign]
    app.start()
    server.start()
    proc = psutil.Process()
    rss: list[tuple[float, float]] = []
    sending = threading.Event()
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            if sending.is_set():
                rss.append((time.monotonic(), proc.memory_info().rss / 2**20))
            time.sleep(0.5)

    threading.Thread(target=sample, daemon=True).start()
    map_start: dict = {}

    def first_map() -> None:  # the map's arrays 10 s into the stream, to compare with the end
        while not done.is_set():
            if sending.is_set() and rss and rss[-1][0] - rss[0][0] >= 10.0 and app.controller.hybrid_map:
                map_start.update(map_mib(app.controller.hybrid_map))
                return
            time.sleep(0.5)

    threading.Thread(target=first_map, daemon=True).start()
    try:
        client = _run_client("--client", "rate", "--url", server.url, "--seconds", str(seconds), "--rate", str(rate),
                             on_line=lambda line: sending.set() if line == "client ready" else None)
        time.sleep(2.5)  # the last frames reach the viewer
    finally:
        done.set()
        c = queue.counters()
        lat = np.asarray(app.ingest_latency_ms, np.float64)
        mapped = np.asarray([(m - a) * 1e3 for a, m in queue.mapped_since(0)[1]], np.float64)
        st = app.controller.status()
        map_end = map_mib(app.controller.hybrid_map) if app.controller.hybrid_map is not None else {}
        server.stop()
        app.stop()
    t0 = rss[0][0] if rss else 0.0
    first = [m for t, m in rss if t - t0 < 10.0]
    last = [m for t, m in rss if t - t0 > rss[-1][0] - t0 - 10.0] if rss else []
    out = {
        "client": client, "received": c.received, "integrated": c.integrated, "dropped": c.dropped, "lost": c.lost,
        "hurried": c.hurried, "peak_queued": c.peak_queued, "keyframes": st.keyframes, "gaussians": st.gaussians,
        "latency_p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
        "latency_p95_ms": float(np.percentile(lat, 95)) if lat.size else None,
        "mapped_p50_ms": float(np.percentile(mapped, 50)) if mapped.size else None,
        "mapped_p95_ms": float(np.percentile(mapped, 95)) if mapped.size else None,
        "tick_p95_ms": float(np.percentile(ticks, 95)) if ticks else None,
        "rss_first10s_mb": max(first) if first else None, "rss_last10s_mb": max(last) if last else None,
        "peak_rss_mb": max(m for _, m in rss) if rss else None,
        "drop_ratio": c.dropped / c.received if c.received else None,
        "balanced": c.received == c.integrated + c.lost + c.dropped + c.queued + c.in_mapper,
        "map_at10s": map_start, "map_end": map_end,
    }
    print(f"live 320x240 at {rate:g} Hz for {seconds:g} s: received {c.received}, integrated {c.integrated}, "
          f"dropped {c.dropped} ({100 * (out['drop_ratio'] or 0):.0f} %), keyframes {st.keyframes}, latency p50 "
          f"{out['latency_p50_ms']} ms p95 {out['latency_p95_ms']} ms (arrival -> mapped p50 {out['mapped_p50_ms']}"
          f" p95 {out['mapped_p95_ms']} ms; viewer update p95 {out['tick_p95_ms']} ms), RSS "
          f"{out['rss_first10s_mb']} -> {out['rss_last10s_mb']} MiB (peak {out['peak_rss_mb']})", flush=True)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer frames, 15 s live run")
    p.add_argument("--seconds", type=float, default=None, help="live run length (default 60; --quick 15)")
    p.add_argument("--rate", type=float, default=30.0, help="live camera rate, Hz (default 30)")
    p.add_argument("--decode-threads", type=int, default=None,
                   help="the endpoint's decode threads (default: IngestConfig's, the CPU count up to 4); the "
                        "baseline runs with 0")
    p.add_argument("--repeats", type=int, default=1, help="endpoint runs per case and decode setting (median)")
    p.add_argument("--part", choices=("all", "endpoint", "live"), default="all",
                   help="only the endpoint figures, or only the live run (default: both)")
    a = p.parse_args()
    from opengs_fusion.ingest.server import IngestConfig

    load_start = os.getloadavg()[0]
    threads = IngestConfig(token=TOKEN).decode_threads if a.decode_threads is None else a.decode_threads

    n = 60 if a.quick else 300
    seconds = a.seconds if a.seconds is not None else (15.0 if a.quick else 60.0)
    cases = {"fps_320x240": ("320x240", "png", True), "fps_640x480": ("640x480", "png", True),
             "fps_640x480_jpeg_nolabels": ("640x480", "jpeg", False)}
    runs: dict[str, list[float]] = {}
    for key, (size, color, labels) in cases.items() if a.part != "live" else ():
        for _ in range(a.repeats):  # baseline and pool alternate, so a change of machine load hits both alike
            for k, suffix in ((0, "_serial"), (threads, "")):
                runs.setdefault(key + suffix, []).append(endpoint_fps(size, n, color, labels, k)["fps"])
    fps = {k: float(statistics.median(v)) for k, v in runs.items()}
    if a.part == "endpoint":
        print(json.dumps({"bench": "ingest", "cpus": os.cpu_count(), "loadavg_1m_start": round(load_start, 1),
                          "loadavg_1m": round(os.getloadavg()[0], 1), "decode_threads": threads,
                          **{k: round(v, 1) for k, v in fps.items()}}), flush=True)
        return
    live = live_run(seconds, a.rate)
    r = lambda v, d=1: None if v is None else round(float(v), d)  # noqa: E731
    print(json.dumps({
        "bench": "ingest", "quick": a.quick, "cpus": os.cpu_count(), "loadavg_1m_start": round(load_start, 1),
        "loadavg_1m": round(os.getloadavg()[0], 1), **{k: r(v) for k, v in fps.items()}, "decode_threads": threads,
        "latency_p50_ms": r(live["latency_p50_ms"], 0), "latency_p95_ms": r(live["latency_p95_ms"], 0),
        "mapped_p50_ms": r(live["mapped_p50_ms"], 0), "mapped_p95_ms": r(live["mapped_p95_ms"], 0),
        "tick_p95_ms": r(live["tick_p95_ms"], 0),
        "peak_rss_mb": r(live["peak_rss_mb"]), "rss_first10s_mb": r(live["rss_first10s_mb"]),
        "rss_last10s_mb": r(live["rss_last10s_mb"]), "drop_ratio": r(live["drop_ratio"], 3),
        "live_seconds": seconds, "sent_rate_hz": r(live["client"]["rate"]), "received": live["received"],
        "integrated": live["integrated"], "dropped": live["dropped"], "hurried": live["hurried"],
        "keyframes": live["keyframes"], "gaussians": live["gaussians"], "peak_queued": live["peak_queued"],
        "counters_balanced": live["balanced"],
        "map_mib_at10s": {k: r(v) for k, v in live["map_at10s"].items()},
        "map_mib_end": {k: r(v) for k, v in live["map_end"].items()},
    }), flush=True)


if __name__ == "__main__":
    if "--client" in sys.argv:
        _client_main(sys.argv[1:])
    else:
        main()
