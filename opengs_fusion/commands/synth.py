"""`opengs-fusion synth`: render the procedural synthetic room to the documented disk layout.

Usage: ``opengs-fusion synth --seed S --frames N --size WxH [--depth-noise] [--pose-noise] --out DIR``.
Bad arguments raise ValueError with a one-line message (the dispatcher prints "error: ..." and exits 2).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from opengs_fusion.commands.common import parse_size

MIN_SIDE, MAX_SIDE = 8, 8192  # accepted --size range per side, pixels (assumption: sane room renders)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the synth options on ``parser``."""
    parser.add_argument("--seed", type=int, default=0, help="room/trajectory seed (default 0)")
    parser.add_argument("--frames", type=int, default=300, help="number of frames (default 300)")
    parser.add_argument("--size", type=str, default="320x240", help="image size WxH (default 320x240)")
    parser.add_argument("--depth-noise", action="store_true", help="Kinect-like depth noise, edge dropout, 1 mm steps")
    parser.add_argument("--pose-noise", action="store_true", help="perturb the written poses (5 mm / 0.3 deg)")
    parser.add_argument("--out", type=str, required=True, help="output directory (must be empty or absent)")
    parser.add_argument("--force", action="store_true", help="write into a non-empty output directory")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    """Generate the sequence; returns 0. Raises ValueError on bad arguments."""
    from ..datasets.synthetic import SyntheticConfig, SyntheticSource, write_synthetic

    width, height = parse_size(args.size, "--size", MIN_SIDE, MAX_SIDE)
    if args.frames is None or int(args.frames) < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    if args.seed is None or int(args.seed) < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()) and not getattr(args, "force", False):
        raise ValueError(f"--out {out} is not empty (use --force to write into it)")
    cfg = SyntheticConfig(
        seed=int(args.seed),
        num_frames=int(args.frames),
        width=width,
        height=height,
        depth_noise=bool(args.depth_noise),
        pose_noise=bool(args.pose_noise),
    )
    source = SyntheticSource(cfg)
    write_synthetic(source, out, progress=not getattr(args, "no_progress", False))
    n_obj = sum(1 for b in source.instances if b.is_object)
    print(json.dumps({"out": str(out), "frames": len(source), "size": f"{width}x{height}", "objects": n_obj}))
    return 0
