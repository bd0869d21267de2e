"""``serve --ingest``: the ingest endpoint and its queue as the mapper's live source, and the session summary.

The server prints ``ingest: ws://HOST:PORT/ingest`` (what a client passes to ``stream --to``) and, when the token
was generated, the token once. ``summary.json`` next to the checkpoint is written on every save and at exit: the
map's counts, the ingest counters (received = integrated + lost + dropped + queued + in the mapper) and the
end-to-end latency (arrival at the endpoint -> visible in the viewer).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from app.viewer import ViewerApp
    from opengs_fusion.ingest.queue import FrameQueue
    from opengs_fusion.ingest.server import IngestServer


def add_ingest_arguments(p: argparse.ArgumentParser) -> None:
    from opengs_fusion.ingest.queue import QueueConfig
    from opengs_fusion.ingest.server import DEFAULT_DECODE_THREADS, IngestConfig

    g = p.add_argument_group("live input (--ingest)")
    g.add_argument("--ingest", action="store_true", help="accept frames from other processes (opengs-fusion stream, "
                   "opengs_fusion.ingest.client); no --data needed, the map starts empty")
    g.add_argument("--ingest-port", type=int, default=IngestConfig.port,
                   help=f"ingest WebSocket port (default {IngestConfig.port}; 0 = any free port)")
    g.add_argument("--ingest-host", default="127.0.0.1", help="ingest bind address (default 127.0.0.1)")
    g.add_argument("--ingest-decode-threads", type=int, default=DEFAULT_DECODE_THREADS,
                   help="threads decoding the frames of pipelining clients in parallel (default "
                        f"{DEFAULT_DECODE_THREADS}, the CPU count up to 4; 0: each connection decodes its own frames, "
                        "one at a time)")
    g.add_argument("--ingest-token", default=None, help="ingest token (default: env OPENGS_INGEST_TOKEN, else one "
                   "generated and printed)")
    g.add_argument("--queue-frames", type=int, default=QueueConfig.capacity,
                   help=f"frames held between endpoint and mapper (default {QueueConfig.capacity}); the oldest "
                        "non-keyframe frames are dropped first when it is full")
    g.add_argument("--no-hurry", action="store_true", help="never skip keyframe window iterations when behind nor "
                   "integrate frames between a keyframe's iterations (the map then equals an offline run of the same "
                   "frames when nothing is dropped)")
    g.add_argument("--class-names", default=None, help="class names for --semantics oracle on streamed label "
                   "masks: a comma-separated list (index = class id, 0 first) or a JSON file with a list or a "
                   "'class_names' key (a synthetic folder's meta.json)")


def parse_class_names(text: str | None) -> list[str] | None:
    """``--class-names``: a JSON file (list, or dict with "class_names") or a comma-separated list; None if unset."""
    if text is None:
        return None
    p = Path(text)
    if p.is_file():
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"--class-names {text}: not a readable JSON file ({e})") from None
        names = data.get("class_names") if isinstance(data, dict) else data
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise ValueError(f"--class-names {text}: expected a list of strings or a 'class_names' key")
        return names
    names = [n.strip() for n in text.split(",")]
    if len(names) < 2 or not all(names):
        raise ValueError("--class-names must list at least two non-empty names (0 = none first), or name a file")
    return names


def make_ingest(args: argparse.Namespace) -> tuple[FrameQueue, IngestServer, bool]:
    """The queue and the (not yet started) endpoint of the flags: (queue, server, token generated)."""
    from opengs_fusion.ingest.queue import FrameQueue, QueueConfig
    from opengs_fusion.ingest.server import DEFAULT_DECODE_THREADS, IngestConfig, IngestServer, resolve_ingest_token

    if not 0 <= args.ingest_port <= 65535:
        raise ValueError("--ingest-port must be 0..65535")
    threads = getattr(args, "ingest_decode_threads", DEFAULT_DECODE_THREADS)
    if not 0 <= threads <= 64:
        raise ValueError("--ingest-decode-threads must be 0..64")
    qcfg = QueueConfig(capacity=args.queue_frames, hurry_backlog=None if args.no_hurry else QueueConfig.hurry_backlog,
                       interleave=not args.no_hurry, keyframe_every=args.keyframe_every or QueueConfig.keyframe_every)
    queue = FrameQueue(qcfg, class_names=parse_class_names(args.class_names))
    if args.ingest_host not in ("127.0.0.1", "localhost", "::1"):
        print(f"warning: --ingest-host {args.ingest_host} takes frames from the network: only the token guards it "
              "and frames travel unencrypted (put a TLS proxy in front for anything but a trusted LAN)",
              file=sys.stderr, flush=True)
    token, generated = resolve_ingest_token(args.ingest_token)
    cfg = IngestConfig(host=args.ingest_host, port=args.ingest_port, token=token, decode_threads=threads)
    return queue, IngestServer(queue, cfg), generated


def announce(server: IngestServer, generated: bool) -> None:
    """Print the ``ingest: URL`` line (and the generated token once, so a client can be given it)."""
    print(f"ingest: {server.url}", flush=True)
    if generated:
        print(f"ingest token (generated; set OPENGS_INGEST_TOKEN to choose one): {server.config.token}", flush=True)


def session_summary(app: ViewerApp) -> dict:
    """The session's figures: mapping status, map counts, ingest counters and latency (JSON-able)."""
    from app.viewer import latency_percentiles

    st = app.controller.status()
    out: dict = {"state": st.state, "frames": st.frames_done, "keyframes": st.keyframes, "gaussians": st.gaussians,
                 "semantic_voxels": st.semantic_voxels, "lost_frames": st.lost_frames,
                 "mean_fps": round(st.mean_fps, 3), "rss_mb": round(st.rss_mb, 1), "written_at": time.time()}
    live = app.controller.live_source
    if live is not None:
        c = live.counters()  # type: ignore[attr-defined]
        lat = latency_percentiles(app.ingest_latency_ms, window=len(app.ingest_latency_ms) or 1)
        out["ingest"] = {
            "received": c.received, "integrated": c.integrated, "dropped": c.dropped, "lost": c.lost,
            "queued": c.queued, "in_mapper": c.in_mapper, "rejected": c.rejected, "hurried": c.hurried,
            "peak_queued": c.peak_queued, "sequences": list(c.sequences),
            "latency_p50_ms": None if lat is None else round(lat[0], 1),
            "latency_p95_ms": None if lat is None else round(lat[1], 1),
            "latency_frames": len(app.ingest_latency_ms),
        }
    return out


VIEW_SUMMARY_KEYS = ("keyframes", "gaussians", "semantic_voxels", "written_at")


def write_session_summary(app: ViewerApp, path: Path, keep_existing: bool = False) -> Path:
    """Write :func:`session_summary` to ``path`` atomically (errors logged to stderr, not raised).

    ``keep_existing`` (``view``: no mapping in this session): the summary already there, of the session that mapped
    the map, is kept, with only the map's counts (``VIEW_SUMMARY_KEYS``) updated after edits.
    """
    from opengs_fusion.io.atomic import atomic_write_json

    try:
        data = session_summary(app)
        if keep_existing and path.is_file():
            try:
                old = json.loads(path.read_text())
            except (OSError, ValueError):
                old = None
            if isinstance(old, dict):
                data = {**old, **{k: data[k] for k in VIEW_SUMMARY_KEYS}}
        atomic_write_json(path, {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                                 for k, v in data.items()}, indent=2, default=str)
    except Exception as e:  # a summary must never stop the server
        print(f"summary {path} not written: {e}", file=sys.stderr, flush=True)
    return path


__all__ = ["add_ingest_arguments", "parse_class_names", "make_ingest", "announce", "session_summary",
           "write_session_summary"]
