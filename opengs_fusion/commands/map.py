"""``opengs-fusion map``: fuse an RGB-D sequence into a hybrid map and write mesh, checkpoint, trajectory, summary.

Outputs in ``--out DIR``: ``mesh.ply`` (TSDF mesh), ``map.ckpt`` (the whole hybrid map; ``query``, ``export``,
``edit`` and ``--resume`` read it), ``trajectory.txt`` (TUM format, camera-to-world of every mapped frame; lost
frames left out) and ``summary.json`` (counts, FPS, lost frames, metrics). ``--poses track`` estimates the poses
with the tracking stage instead of reading them.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from opengs_fusion.commands.common import parse_size
from opengs_fusion.commands.signals import StopSignals
from opengs_fusion.datasets.base import DatasetError, FrameSource, SourceOptions

if TYPE_CHECKING:
    from opengs_fusion.mapping.mapper import Mapper, StepInfo
    from opengs_fusion.semantics.base import RegionExtractor

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from opengs_fusion.datasets.registry import FORMATS

    p.add_argument("--data", required=True,
                   help="dataset folder; a recording file for --format rosbag (.bag, .mcap, .db3 or a ROS 2 bag "
                        "folder) and r3d (.r3d); the camera for realsense (a serial number or 'any')")
    p.add_argument("--format", required=True, choices=FORMATS, help="dataset layout")
    p.add_argument("--out", required=True, help="output folder (mesh.ply, map.ckpt, summary.json)")
    p.add_argument("--stride", type=int, default=1, help="use every N-th frame")
    p.add_argument("--max-frames", type=int, default=None, help="stop after N frames")
    p.add_argument("--resize", default=None, help="resize frames to WxH")
    p.add_argument("--semantics", choices=("oracle", "onnx", "none"), default="none",
                   help="2D language embeddings: oracle (GT masks + MiniLM), onnx (SAM + CLIP folders), none")
    p.add_argument("--clip-dir", default=None, help="CLIP ONNX model folder (--semantics onnx)")
    p.add_argument("--sam-dir", default=None, help="SAM ONNX model folder (--semantics onnx)")
    p.add_argument("--keyframe-every", type=int, default=None, help="keyframe interval (default per format)")
    p.add_argument("--iters", type=int, default=None, help="optimisation iterations per keyframe (new + window)")
    p.add_argument("--refine", type=int, default=0, help="global refinement iterations after the last frame")
    p.add_argument("--no-gating", action="store_true", help="disable TSDF gating of new Gaussians (ablation)")
    p.add_argument("--resume", default=None, help="continue from an earlier run: its --out folder or its map.ckpt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_poses_argument(p)
    add_format_arguments(p)


POSE_MODES: tuple[str, ...] = ("dataset", "track")


def add_poses_argument(p: argparse.ArgumentParser) -> None:
    """``--poses {dataset,track}`` (shared by ``map`` and ``serve``)."""
    p.add_argument("--poses", choices=POSE_MODES, default=None,
                   help="camera poses: the dataset's, or estimated by tracking against the map (default: dataset "
                        "when the source has poses, track when it has none, e.g. --format folder)")


FORMAT_FLAGS: dict[str, tuple[str, tuple[str, ...]]] = {
    "color_topic": ("--color-topic", ("rosbag",)),
    "depth_topic": ("--depth-topic", ("rosbag",)),
    "info_topic": ("--info-topic", ("rosbag",)),
    "pose_topic": ("--pose-topic", ("rosbag",)),
    "fixed_frame": ("--fixed-frame", ("rosbag",)),
    "sync_tolerance": ("--sync-tolerance", ("rosbag",)),
    "intrinsics": ("--intrinsics", ("rosbag", "folder", "tum", "7scenes", "replica")),
    "depth_scale": ("--depth-scale", ("folder", "tum", "7scenes", "replica", "scannet")),
    "match": ("--r3d-size", ("r3d",)),
    "min_confidence": ("--min-confidence", ("r3d",)),
}
"""Format-specific flags: ``open_source`` keyword -> (flag, the formats that take it)."""


def add_format_arguments(p: argparse.ArgumentParser) -> None:
    """The format-specific flags of :data:`FORMAT_FLAGS` (shared by the commands that open a source)."""
    from opengs_fusion.datasets.r3d import MIN_CONFIDENCE
    from opengs_fusion.datasets.rosbag import SYNC_TOLERANCE

    g = p.add_argument_group("recording options (rosbag, r3d; --intrinsics and --depth-scale also folder, tum, "
                             "7scenes, replica, scannet)")
    g.add_argument("--color-topic", default=None, help="rosbag: colour Image/CompressedImage topic (default: the "
                                                         "only one)")
    g.add_argument("--depth-topic", default=None, help="rosbag: depth Image topic, 16UC1 mm or 32FC1 m (default: "
                                                         "the only one)")
    g.add_argument("--info-topic", default=None, help="rosbag: CameraInfo topic (default: the only one, or the one "
                                                        "next to the depth topic)")
    g.add_argument("--pose-topic", default=None, help="rosbag: PoseStamped topic of the camera pose (default: /tf)")
    g.add_argument("--fixed-frame", default=None, help="rosbag: tf frame the poses are in (default: the root of the "
                                                         "tf tree, e.g. map or odom)")
    g.add_argument("--sync-tolerance", type=float, default=None,
                   help=f"rosbag: max seconds between colour and depth stamps (default {SYNC_TOLERANCE:g})")
    g.add_argument("--intrinsics", default=None, help="FX,FY,CX,CY in pixels, instead of the recording's")
    g.add_argument("--depth-scale", type=float, default=None,
                   help="raw depth units per metre of the depth images (default: the format's; folder, 7scenes, "
                        "scannet 1000 = millimetres; tum 5000; replica 6553.5)")
    g.add_argument("--r3d-size", choices=("depth", "color"), default=None,
                   help="r3d: map at the depth size (default; colour resized) or the colour size (depth resized)")
    g.add_argument("--min-confidence", type=int, choices=(0, 1, 2), default=None,
                   help=f"r3d: lowest ARKit depth confidence kept (default {MIN_CONFIDENCE}; 0 keeps all)")


def parse_intrinsics(text: str) -> tuple[float, float, float, float]:
    """"FX,FY,CX,CY" (commas or spaces) -> 4 floats; ValueError naming ``--intrinsics`` otherwise."""
    parts = text.replace(",", " ").split()
    try:
        vals = tuple(float(v) for v in parts)
    except ValueError:
        vals = ()
    if len(vals) != 4:
        raise ValueError(f"--intrinsics must be FX,FY,CX,CY (4 numbers, pixels), got {text!r}")
    return vals  # type: ignore[return-value]


def format_kwargs(args: argparse.Namespace) -> dict[str, object]:
    """The ``open_source`` keywords of the format-specific flags that were given; a flag the format does not take
    is a ValueError naming it (attributes the namespace lacks count as not given)."""
    fmt = str(args.format).lower()
    out: dict[str, object] = {}
    for key, (flag, formats) in FORMAT_FLAGS.items():
        value = getattr(args, flag.lstrip("-").replace("-", "_"), None)
        if value is None:
            continue
        if fmt not in formats:
            raise ValueError(f"{flag} is not used by --format {fmt} (only {', '.join(formats)})")
        out[key] = parse_intrinsics(value) if key == "intrinsics" else value
    return out


def resolve_poses(args: argparse.Namespace) -> str:
    """The pose mode: ``--poses``, else "track" for a source without poses (a ``folder`` recording, a live
    ``realsense`` camera, a bag without /tf or pose topic, an ``.r3d`` without poses, a 7-Scenes folder without
    ``frame-*.pose.txt``, a TUM folder without ``groundtruth.txt``), else "dataset".

    Raises:
        ValueError: ``--poses dataset`` on a source that has no poses (it would be tracked all the same).
    """
    poses = getattr(args, "poses", None)
    if poses == "track":
        return "track"  # no probe (a bag's is a read of the bag)
    has_poses = source_has_poses(args)
    if poses == "dataset":
        present = Path(args.data).exists() or str(args.format).lower() == "realsense"  # else the loader names it
        if present and not has_poses:
            raise ValueError(f"{args.data}: --poses dataset, but this {args.format} source has no camera poses: use "
                             "--poses track (or leave --poses out) to estimate them")
        return "dataset"
    return "dataset" if has_poses else "track"


def source_has_poses(args: argparse.Namespace) -> bool:
    """Whether ``--data``/``--format`` carries camera poses (a cheap probe; the loaders check the files)."""
    root = Path(args.data)
    fmt = str(args.format).lower()
    if fmt in ("folder", "realsense"):
        return False
    if fmt == "rosbag" and root.exists():
        from opengs_fusion.datasets.rosbag import probe_poses

        return bool(probe_poses(root, **format_kwargs(args)))
    if fmt == "r3d" and root.is_file():
        from opengs_fusion.datasets.r3d import R3DSource

        return bool(R3DSource(root).has_poses)
    if fmt == "7scenes" and root.is_dir() and not any(root.glob("frame-*.pose.txt")):
        return False
    if fmt == "tum" and root.is_dir() and not (root / "groundtruth.txt").is_file():
        return False
    return True


class MappingInterrupted(Exception):
    """Ctrl-C / SIGTERM stopped the mapping loop (between frames); what was mapped is saved like after a bad
    frame."""


@dataclasses.dataclass
class MappingRun:
    """What :func:`map_frames` did: ``frames`` stepped in this run (after the ``skipped`` frames a resumed map had
    already seen), wall ``seconds`` of the stepping, and the read error or interruption that ``stopped`` it early
    (None: the whole source was mapped)."""

    frames: int
    skipped: int
    seconds: float
    stopped: DatasetError | MappingInterrupted | None


def open_frames(args: argparse.Namespace) -> FrameSource:
    """The frame source of ``--data``/``--format`` with ``--stride``, ``--max-frames`` and ``--resize``."""
    from opengs_fusion.datasets.registry import open_source

    resize = None if args.resize is None else parse_size(args.resize, "--resize")
    opts = SourceOptions(stride=args.stride, max_frames=args.max_frames, resize=resize,
                         poses=resolve_poses(args) == "dataset")
    return open_source(args.data, args.format, opts, **format_kwargs(args))


def config_overrides(args: argparse.Namespace) -> dict[str, object]:
    """``MapperConfig`` fields set by the flags; ``--iters N`` is split between new-keyframe and window iterations
    in the ratio of the defaults."""
    from opengs_fusion.mapping.mapper import MapperConfig

    overrides: dict[str, object] = {"refine_iterations": args.refine, "tsdf_gating": not args.no_gating,
                                    "poses": resolve_poses(args)}
    if args.keyframe_every:
        overrides["keyframe_every"] = args.keyframe_every
    if args.iters is not None:
        base = MapperConfig()
        frac = base.iters_new / (base.iters_new + base.iters_window)
        iters_new = max(1, round(args.iters * frac))
        overrides["iters_new"] = iters_new
        overrides["iters_window"] = max(0, args.iters - iters_new)
    return overrides


def build_mapper(args: argparse.Namespace, semantics: RegionExtractor | None) -> Mapper:
    """A new mapper configured by the flags, or (``--resume``) the checkpoint's mapper with its map and state."""
    from opengs_fusion.mapping.mapper import Mapper, MapperConfig

    if not args.resume:
        return Mapper(MapperConfig.for_format(args.format, **config_overrides(args)), semantics=semantics)
    from opengs_fusion.commands.common import load_map

    _, ck = load_map(args.resume)
    cfg = ck.mapper_config or MapperConfig.for_format(args.format)
    mapper = Mapper(cfg, semantics=semantics, hybrid_map=ck.hmap)
    if ck.mapper_state:
        mapper.load_state(ck.mapper_state)
    log.info("resuming from %s after %d frames", args.resume, mapper.frames_seen)
    return mapper


def map_frames(mapper: Mapper, source: FrameSource, progress: bool = True,
               stop: StopSignals | None = None) -> MappingRun:
    """Step the mapper over the source (skipping the frames a resumed mapper has seen) with a progress bar.

    A frame that cannot be read mid-sequence, a signal caught by ``stop`` (checked after each frame) or a
    KeyboardInterrupt stops the loop; the reason is returned (not raised) so the frames mapped before it can still
    be saved.
    """
    from tqdm import tqdm

    skip = mapper.frames_seen
    t0 = time.perf_counter()
    n = 0
    bar = tqdm(total=len(source), desc="mapping", unit="frame", disable=not progress)
    stopped: DatasetError | None = None
    try:
        for i, frame in enumerate(source):
            bar.update(1)
            if i < skip:
                continue
            info = mapper.step(frame)
            n += 1
            if info.keyframe or info.lost:
                bar.set_postfix(progress_fields(mapper, info))
            if stop is not None and stop.received is not None:
                raise MappingInterrupted(f"interrupted by {stop.name}")
    except KeyboardInterrupt:  # no handler installed (not the main thread) or a second Ctrl-C mid-frame
        stopped = MappingInterrupted("interrupted")
        log.error("interrupted after %d frames", skip + n)
    except (DatasetError, MappingInterrupted) as e:
        # a frame that cannot be read mid-sequence or a stop request: keep what was mapped (saved, resumable)
        stopped = e
        log.error("stopped after %d frames: %s", skip + n, e)
    bar.close()
    return MappingRun(frames=n, skipped=skip, seconds=time.perf_counter() - t0, stopped=stopped)


def progress_fields(mapper: Mapper, info: StepInfo) -> dict[str, object]:
    """Progress-bar fields: keyframes, Gaussians, semantic voxels, the lost-frame count when tracking or when a
    frame was skipped, and when tracking the last tracking state ("tracked", or the reason of a loss)."""
    st = mapper.map.stats()
    fields: dict[str, object] = {"kf": st["keyframes"], "gaussians": st["gaussians"], "sem": st["semantic_voxels"]}
    if mapper.tracker is not None or mapper.lost_frames:
        fields["lost"] = mapper.lost_frames
    if mapper.tracker is not None:
        fields["track"] = info.tracking.reason if info.tracking is not None else "-"
    return fields


def write_trajectory(mapper: Mapper, path: Path) -> Path:
    """The mapped frames' camera-to-world poses (dataset or tracked, with the keyframe-pose refinement's
    corrections: ``Mapper.trajectory_estimate``; lost frames left out) as a TUM file."""
    from opengs_fusion.io.atomic import atomic_path
    from opengs_fusion.tracking.trajectory import Trajectory, write_tum

    traj = Trajectory.from_lists(*mapper.trajectory_estimate())
    with atomic_path(path) as tmp:
        write_tum(tmp, traj)
    return path


def save_outputs(args: argparse.Namespace, mapper: Mapper, source: FrameSource, mapped: MappingRun,
                 refine_loss: float | None) -> dict:
    """Write ``mesh.ply``, ``map.ckpt``, ``trajectory.txt`` and ``summary.json`` into ``--out``; returns the
    summary."""
    import open3d as o3d

    from opengs_fusion.io.atomic import atomic_path, atomic_write_json
    from opengs_fusion.io.checkpoint import save_checkpoint

    out = Path(args.out)
    mesh = mapper.map.extract_mesh()
    if len(mesh.triangles):
        with atomic_path(out / "mesh.ply") as tmp:
            o3d.io.write_triangle_mesh(str(tmp), mesh)
    else:  # Open3D writes no file for an empty mesh; the rest (checkpoint, trajectory, summary) is still saved
        log.warning("%s: not written: the map has no TSDF surface (%d frames integrated, %d lost)",
                    out / "mesh.ply", mapper.map.tsdf.frames_integrated, mapper.lost_frames)
    semantics_info = {"kind": args.semantics, "clip_dir": args.clip_dir, "sam_dir": args.sam_dir,
                      "dim": mapper.map.semantics.dim}
    save_checkpoint(out / "map.ckpt", mapper.map, mapper_config=mapper.config, mapper_state=mapper.state(),
                    extra={"semantics": semantics_info, "format": args.format, "data": str(args.data)})
    write_trajectory(mapper, out / "trajectory.txt")
    n, elapsed = mapped.frames, mapped.seconds
    summary = {
        "frames": n,
        "skipped_frames": int(getattr(source, "skipped", 0)),
        "seconds": round(elapsed, 3),
        "fps": round(n / elapsed, 3) if elapsed > 0 else None,
        **mapper.map.stats(),
        "mesh_triangles": len(mesh.triangles),
        "poses": mapper.config.poses,
        "lost_frames": mapper.lost_frames,
        "lost_reasons": dict(mapper.lost_reasons),
        "trajectory_frames": len(mapper.trajectory),
        "refine_loss": refine_loss,
        "config": dataclasses.asdict(mapper.config),
        "stopped_early": None if mapped.stopped is None else str(mapped.stopped),
    }
    atomic_write_json(out / "summary.json", _finite_or_none(summary), indent=2, default=str)
    return summary


def _finite_or_none(value: object) -> object:
    """``value`` with every NaN / inf float replaced by None (JSON has no such numbers)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v) for v in value]
    return value


def summary_line(summary: dict, seconds: float, out: Path) -> str:
    """The one line printed after a run (``seconds``: the mapping wall time)."""
    lost = f", {summary['lost_frames']} lost" if summary.get("lost_frames") else ""
    return (f"mapped {summary['frames']} frames{lost} in {seconds:.1f} s ({summary['fps']} FPS): "
            f"{summary['keyframes']} keyframes, {summary['gaussians']} Gaussians, {summary['semantic_voxels']} "
            f"semantic voxels, {summary['mesh_triangles']} triangles -> {out}")


def run(args: argparse.Namespace) -> int:
    """Open the frames, build extractor and mapper, map the frames, refine, save; a read error mid-sequence is
    raised after the frames before it are saved. Ctrl-C / SIGTERM while mapping saves the same way and exits 130."""
    from opengs_fusion.semantics.factory import build_semantics, class_names_of

    source = open_frames(args)
    if not getattr(args, "poses", None) and resolve_poses(args) == "track":
        print(f"{args.data}: the source has no camera poses: estimating them online (--poses track; lost frames "
              "are counted in summary.json)", file=sys.stderr, flush=True)
    semantics = build_semantics(args.semantics, class_names_of(source), clip_dir=args.clip_dir,
                                sam_dir=args.sam_dir)
    mapper = build_mapper(args, semantics)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with StopSignals() as stop:
        mapped = map_frames(mapper, source, progress=not args.no_progress, stop=stop)
        refine_loss = mapper.refine() if args.refine and mapped.stopped is None else None
        summary = save_outputs(args, mapper, source, mapped, refine_loss)
    print(summary_line(summary, mapped.seconds, out))
    if isinstance(mapped.stopped, MappingInterrupted):
        print(f"{mapped.stopped}: the {mapped.skipped + mapped.frames} frames mapped are saved in "
              f"{out / 'map.ckpt'} (continue with --resume)", flush=True)
        return 130
    if mapped.stopped is not None and mapped.skipped + mapped.frames == 0:
        raise DatasetError(f"{mapped.stopped} (at the first frame: nothing was mapped)")
    if mapped.stopped is not None:
        raise DatasetError(f"{mapped.stopped}; the {mapped.skipped + mapped.frames} frames before it are saved in "
                           f"{out / 'map.ckpt'} (fix the frame, then map again with --resume)")
    if mapped.frames + mapped.skipped == 0:
        raise DatasetError(f"{args.data}: no frame could be mapped (every frame was skipped, see the warnings above)")
    if mapper.map.tsdf.frames_integrated == 0:
        reasons = ", ".join(f"{n} {r}" for r, n in sorted(mapper.lost_reasons.items()))
        raise DatasetError(f"{args.data}: no frame was fused, all {mapper.lost_frames} lost ({reasons}); \"no depth\" "
                           "with depth present means its units are wrong (see the warnings above)")
    return 0


__all__ = ["add_arguments", "run", "open_frames", "config_overrides", "build_mapper", "map_frames", "save_outputs",
           "summary_line", "MappingRun", "MappingInterrupted", "POSE_MODES", "add_poses_argument", "resolve_poses",
           "source_has_poses", "progress_fields", "write_trajectory", "FORMAT_FLAGS", "add_format_arguments",
           "format_kwargs", "parse_intrinsics"]
