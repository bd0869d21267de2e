"""``opengs-fusion stream SOURCE --to URL``: read any dataset the project reads and push its frames into a running
``serve --ingest`` (the way a robot would), paced at ``--rate`` frames per second.

SOURCE is opened through the dataset registry (``opengs_fusion.datasets.registry.open_source``) with ``--format``
(guessed for a synthetic folder). The token comes from ``--token`` or ``$OPENGS_INGEST_TOKEN``. A frame the server
refuses is reported on stderr and skipped; a lost connection ends the command with ``error: <reason>`` (exit 2).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from opengs_fusion.commands.common import parse_size
from opengs_fusion.datasets.base import SourceOptions


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", metavar="SOURCE", help="dataset folder or recording (any --format the project reads)")
    p.add_argument("--to", required=True, metavar="URL", help="the server's 'ingest: ws://...' address")
    p.add_argument("--token", default=None, help="the server's ingest token (default: env OPENGS_INGEST_TOKEN)")
    p.add_argument("--format", default=None, help="dataset format (default: guessed; synthetic folders only)")
    p.add_argument("--rate", type=float, default=30.0, help="frames per second (default 30; 0 = as fast as the "
                   "server acknowledges)")
    p.add_argument("--stride", type=int, default=1, help="send every N-th frame")
    p.add_argument("--max-frames", type=int, default=None, help="send at most N frames")
    p.add_argument("--resize", default=None, help="resize frames to WxH before sending")
    p.add_argument("--depth-scale", type=float, default=None, help="raw depth units per metre on the wire "
                   "(default: the dataset's own, else 1000 = millimetres)")
    p.add_argument("--color-format", choices=("png", "jpeg"), default="png", help="colour encoding (default png)")
    p.add_argument("--depth-format", choices=("png", "raw16"), default="png", help="depth encoding (default png)")
    p.add_argument("--no-poses", action="store_true", help="send no poses (the server tracks the camera)")
    p.add_argument("--no-labels", action="store_true", help="do not send instance / class masks")
    p.add_argument("--sequence", default=None, help="sequence name sent with every frame (default: SOURCE's name)")


# recordings told by their suffix, once the registry reads them (issue 17 part 2: rosbag, r3d)
SUFFIX_FORMATS = {".bag": "rosbag", ".mcap": "rosbag", ".db3": "rosbag", ".r3d": "r3d"}


def guess_format(source: Path) -> str:
    """The registry format of SOURCE when it can be told from its files: a synthetic folder's meta.json, or a
    recording's suffix (:data:`SUFFIX_FORMATS`) when the registry knows that format."""
    from opengs_fusion.datasets.registry import FORMATS

    by_suffix = SUFFIX_FORMATS.get(source.suffix.lower())
    if by_suffix in FORMATS:
        return by_suffix  # type: ignore[return-value]
    meta = source / "meta.json"
    if meta.is_file():
        try:
            if json.loads(meta.read_text(encoding="utf-8")).get("format") == "opengs-fusion-synthetic":
                return "synthetic"
        except (OSError, UnicodeDecodeError, ValueError, AttributeError):
            pass
    raise ValueError(f"{source}: cannot guess the dataset format: pass --format")


def _pace(t0: float, k: int, rate: float) -> None:
    """Sleep until frame ``k``'s slot (``t0 + k / rate``; no catch-up burst beyond one frame)."""
    if rate <= 0:
        return
    delay = t0 + k / rate - time.monotonic()
    if delay > 0:
        time.sleep(delay)


def run(args: argparse.Namespace) -> int:
    from opengs_fusion.datasets.registry import open_source
    from opengs_fusion.ingest.client import IngestClient, IngestError, IngestRejected

    if args.rate < 0:
        raise ValueError("--rate must be >= 0")
    src_path = Path(args.source)
    fmt = args.format or guess_format(src_path)
    resize = None if args.resize is None else parse_size(args.resize, "--resize")
    source = open_source(src_path, fmt, SourceOptions(stride=args.stride, max_frames=args.max_frames, resize=resize,
                                                      poses=not args.no_poses))
    scale = args.depth_scale or float(getattr(source, "depth_scale", 1000.0))
    sent = refused = 0
    t0 = time.monotonic()
    try:
        with IngestClient(args.to, args.token, depth_scale=scale, color_format=args.color_format,
                          depth_format=args.depth_format, sequence=args.sequence or src_path.name,
                          name=f"opengs-fusion stream {src_path.name}"[:80]) as client:
            for k, frame in enumerate(source):
                _pace(t0, k, args.rate)
                if args.no_labels:
                    frame.instance_mask = frame.class_mask = None
                try:
                    client.send(frame)
                    sent += 1
                except IngestRejected as e:
                    refused += 1
                    print(f"warning: {e}", file=sys.stderr, flush=True)
    except IngestError as e:
        hint = " (pass --token or set OPENGS_INGEST_TOKEN)" if "no ingest token" in str(e) else ""
        after = f"after {sent} frames" if sent or refused else "no frame sent"
        print(f"error: {e}{hint} ({after})", file=sys.stderr, flush=True)
        return 2
    dt = time.monotonic() - t0
    fps = sent / dt if dt > 0 else 0.0
    print(f"streamed {sent} frames ({refused} refused) in {dt:.1f} s ({fps:.1f} frames/s) to {args.to}", flush=True)
    if args.rate > 0 and sent > 1 and fps < 0.9 * args.rate:
        print(f"warning: {fps:.1f} frames/s, short of --rate {args.rate:g}: reading and encoding the frames or the "
              "server's replies are slower (--color-format jpeg, --resize or --no-labels send less)",
              file=sys.stderr, flush=True)
    return 0 if refused == 0 else 1


__all__ = ["add_arguments", "run", "guess_format"]
