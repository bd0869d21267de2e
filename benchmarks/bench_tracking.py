"""Tracking benchmark (issue 16): ATE / RPE of frame-to-model tracking, lost frames, tracking time, a frame-to-frame
odometry baseline, and mapping with tracked vs dataset poses.

Per sequence (320x240):
- ``7scenes``: the 7-Scenes RedKitchen sample (../shared/data/7scenes_redkitchen, 300 real Kinect frames), its GT
  poses used only for scoring;
- ``synthetic``: the synthetic room (300 frames) with Kinect-like depth noise;
- ``fast_turn``: the synthetic room of seed 7 (300 frames, depth noise), whose camera turns 4-5 degrees a frame
  around frame 120: mapping with tracked poses only, for the lost frames and where the track comes back.

Runs: (1) mapping with tracked poses (the tracker registers each frame against the map being built; lost frames are
not mapped), giving the trajectory, ``tracking_ms_per_frame`` and the mapping FPS including tracking; (2) mapping
with the dataset poses (both ``--repeats`` times, interleaved; the FPS of each is its best run); (3) plain
frame-to-frame Open3D RGB-D odometry (``rgbd_odometry_multi_scale``, hybrid, Open3D's default criteria, full
320x240) chained over the sequence, the baseline. ATE RMSE after Umeyama alignment (SE(3)) and RPE (consecutive
frames) with evo. PSNR on each run's keyframes, rendered at that run's keyframe poses.

Prints one JSON line last with keys 7scenes, synthetic (each: ate_rmse_cm, rpe_trans_cm, lost_frames,
tracking_ms_per_frame, baseline_ate_rmse_cm, psnr_tracked, psnr_dataset, fps_tracked, fps_dataset, ...), fast_turn
(lost_frames, lost_runs, ate_rmse_cm), targets and peak_rss_mb.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from opengs_fusion.datasets.base import Frame, SourceOptions  # noqa: E402
from opengs_fusion.eval.metrics import evaluate_views  # noqa: E402
from opengs_fusion.eval.resources import peak_rss_mb  # noqa: E402
from opengs_fusion.map.raycast import quiet_open3d  # noqa: E402
from opengs_fusion.mapping.mapper import Mapper, MapperConfig  # noqa: E402
from opengs_fusion.render.api import RasterSettings  # noqa: E402
from opengs_fusion.tracking.tracker import TrackerConfig, rgbd_odometry  # noqa: E402
from opengs_fusion.tracking.trajectory import Trajectory, evaluate  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
# ../shared next to the checkout (a worktree under wt/ finds it one level further up)
SEVEN = next((p / "shared/data/7scenes_redkitchen" for p in (REPO.parent, REPO.parent.parent)
              if (p / "shared/data/7scenes_redkitchen").is_dir()), REPO.parent / "shared/data/7scenes_redkitchen")
TARGETS = {"synthetic_ate_rmse_cm": 2.0, "7scenes_ate_rmse_cm": 4.0, "baseline_ratio_max": 0.5,
           "tracking_ms_per_frame": 30.0, "psnr_gap_db": 1.0, "fps_ratio_min": 0.85}


def _psnr(mapper: Mapper, config: MapperConfig) -> float:
    views = [(k.rgb, k.depth, k.K, k.T_wc) for k in mapper.map.keyframes]
    return round(evaluate_views(mapper.map, views, settings=RasterSettings(depth_mode=config.depth_mode)).psnr, 2)


def map_tracked(frames: list[Frame], config: MapperConfig) -> dict:
    """Map with poses from the tracker (``MapperConfig.poses="track"``, the format's ``config.tracker``); trajectory
    figures, timings (wall time of ``Tracker.track``), PSNR."""
    mapper = Mapper(dataclasses.replace(config, poses="track"))
    ms = []
    t0 = time.perf_counter()
    for f in frames:
        info = mapper.step(f)
        ms.append(info.tracking.ms)
    elapsed = time.perf_counter() - t0
    gt = {f.timestamp: f.T_wc for f in frames}
    est = Trajectory.from_lists(*mapper.trajectory_estimate())
    ref = Trajectory.from_lists(list(est.timestamps), [gt[t] for t in est.timestamps])
    e = evaluate(est, ref)
    return {
        "ate_rmse_cm": round(100 * e.ate_rmse_m, 2),
        "rpe_trans_cm": round(100 * e.rpe_trans_m, 2),
        "rpe_rot_deg": round(e.rpe_rot_deg, 3),
        "lost_frames": mapper.lost_frames,
        "lost_reasons": dict(mapper.lost_reasons),
        "tracking_ms_per_frame": round(float(np.mean(ms)), 1),
        "tracking_ms_median": round(float(np.median(ms)), 1),
        "fps_tracked": round(len(frames) / elapsed, 2),
        "psnr_tracked": _psnr(mapper, config),
    }


def map_dataset(frames: list[Frame], config: MapperConfig) -> dict:
    mapper = Mapper(config)
    t0 = time.perf_counter()
    for f in frames:
        mapper.step(f)
    elapsed = time.perf_counter() - t0
    return {"fps_dataset": round(len(frames) / elapsed, 2), "psnr_dataset": _psnr(mapper, config)}


def frame_to_frame(frames: list[Frame]) -> float:
    """ATE RMSE (cm) of chained frame-to-frame Open3D RGB-D odometry (hybrid, Open3D's default criteria)."""
    # Open3D's defaults ([10, 5, 3] coarsest first; ours are listed finest first), no early exit before 1e-6
    cfg = TrackerConfig(scale=1, method="hybrid", iterations=(3, 5, 10), relative_change=1e-6)
    poses = [np.eye(4)]
    for a, b in zip(frames, frames[1:], strict=False):
        K = a.K.copy()
        K[:2, 2] -= 0.5  # Open3D's pixel convention
        T = rgbd_odometry(b.depth, b.rgb.astype(np.float32) / 255, a.depth, a.rgb.astype(np.float32) / 255, K,
                          np.eye(4), cfg)
        poses.append(poses[-1] @ (np.eye(4) if T is None else T))
    ts = [f.timestamp for f in frames]
    e = evaluate(Trajectory.from_lists(ts, poses), Trajectory.from_lists(ts, [f.T_wc for f in frames]))
    return round(100 * e.ate_rmse_m, 2)


def warm_up(frame: Frame) -> None:
    """A tracker registering the first frame to itself on a one-frame TSDF: numba compiles (or loads from its
    cache) the ray-march and tracker kernels on the first call in a process, a one-off cost that is not part of
    any frame's tracking time."""
    from opengs_fusion.map.raycast import raycast_tsdf
    from opengs_fusion.map.tsdf import TSDFConfig, TSDFVolume
    from opengs_fusion.tracking.tracker import Tracker

    tsdf = TSDFVolume(TSDFConfig())
    tsdf.integrate(frame.depth, frame.K, frame.T_wc, frame.rgb)
    tracker = Tracker(TrackerConfig(model_warmup=0))
    for _ in range(2):
        tracker.track(frame, lambda K, T, w, h: raycast_tsdf(tsdf, K, T, w, h))


def run(frames: list[Frame], fmt: str, photometric: int | None = None, baseline: bool = True,
        repeats: int = 2) -> dict:
    """Both mapping runs ``repeats`` times, interleaved (tracked, dataset, tracked, ...): the FPS of each mode is
    its best run (the optimiser's time moves by about 10 % between identical runs on a shared machine, which a
    single pair turns into +-0.15 on the ratio); trajectory and PSNR figures are the first tracked run's."""
    config = MapperConfig.for_format(fmt)
    if photometric is not None:
        tracker = dataclasses.replace(config.tracker, photometric=dataclasses.replace(
            config.tracker.photometric, iterations=photometric))
        config = dataclasses.replace(config, tracker=tracker)
    out = {"tracker": dataclasses.asdict(config.tracker)}
    warm_up(frames[0])
    out.update(map_tracked(frames, config))
    out["frames"] = len(frames)
    if not baseline:
        return out
    fps = {"fps_tracked": [out["fps_tracked"]], "fps_dataset": []}
    for i in range(max(1, repeats)):
        if i > 0:
            fps["fps_tracked"].append(map_tracked(frames, config)["fps_tracked"])
        d = map_dataset(frames, config)
        fps["fps_dataset"].append(d["fps_dataset"])
        out.setdefault("psnr_dataset", d["psnr_dataset"])
    out["fps_runs"] = fps
    out["fps_tracked"], out["fps_dataset"] = max(fps["fps_tracked"]), max(fps["fps_dataset"])
    out["baseline_ate_rmse_cm"] = frame_to_frame(frames)
    out["psnr_gap_db"] = round(out["psnr_dataset"] - out["psnr_tracked"], 2)
    out["fps_ratio"] = round(out["fps_tracked"] / out["fps_dataset"], 3)
    return out


def lost_runs(ok: list[bool]) -> list[list[int]]:
    """The runs of lost frames, each [first, last] frame index (inclusive)."""
    runs: list[list[int]] = []
    for i, good in enumerate(ok):
        if good:
            continue
        if runs and runs[-1][1] == i - 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return runs


def fast_turn(frames: list[Frame]) -> dict:
    """Mapping with tracked poses on a sequence with a fast turn (4-5 degrees and 6 cm a frame): how many frames
    are lost, where the track goes and where it comes back, and the ATE of the frames that were placed."""
    config = MapperConfig.for_format("synthetic")
    mapper = Mapper(dataclasses.replace(config, poses="track"))
    ok = [mapper.step(f).tracking.ok for f in frames]
    gt = {f.timestamp: f.T_wc for f in frames}
    est = Trajectory.from_lists(*mapper.trajectory_estimate())
    e = evaluate(est, Trajectory.from_lists(list(est.timestamps), [gt[t] for t in est.timestamps]))
    return {"frames": len(frames), "lost_frames": mapper.lost_frames, "lost_runs": lost_runs(ok),
            "lost_reasons": dict(mapper.lost_reasons), "ate_rmse_cm": round(100 * e.ate_rmse_m, 2)}


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return f"{line.split(':', 1)[1].strip()} x {os.cpu_count()}"
    except OSError:
        pass
    return f"{os.cpu_count()} cores"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--quick", action="store_true", help="60 frames per sequence (a before/after check)")
    ap.add_argument("--only", choices=("7scenes", "synthetic", "fast_turn"), default=None)
    ap.add_argument("--photometric", type=int, default=None, metavar="N",
                    help="photometric refinement steps per frame (TrackerConfig.photometric.iterations; default: "
                         "the format's config, off)")
    ap.add_argument("--repeats", type=int, default=2, help="mapping runs per pose mode, interleaved; FPS = best")
    ap.add_argument("--no-baseline", action="store_true", help="skip the dataset-pose mapping run and the "
                    "frame-to-frame baseline (a tracker variant against an earlier full run)")
    args = ap.parse_args()
    if args.quick:
        args.frames = 60
    torch.set_num_threads(2)
    quiet_open3d()
    from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource

    res: dict = {"threads": torch.get_num_threads(), "cpu": _cpu_name(), "loadavg_start": os.getloadavg()[0]}
    if args.only in (None, "7scenes"):
        if SEVEN.is_dir():
            from opengs_fusion.datasets.sevenscenes import SevenScenesSource

            seven = list(SevenScenesSource(SEVEN, SourceOptions(max_frames=args.frames, resize=(320, 240))))
            res["7scenes"] = run(seven, "7scenes", args.photometric, not args.no_baseline, args.repeats)
            del seven
        else:
            res["7scenes"] = f"skipped: {SEVEN} not present"
    if args.only in (None, "synthetic"):
        # the trajectory is always the 300-frame one (fewer frames would mean larger steps); --frames cuts it
        syn_cfg = SyntheticConfig(num_frames=300, width=320, height=240, depth_noise=True)
        syn = list(SyntheticSource(syn_cfg, SourceOptions(max_frames=args.frames)))
        res["synthetic"] = run(syn, "synthetic", args.photometric, not args.no_baseline, args.repeats)
        del syn
    if args.only in (None, "fast_turn"):
        fast_cfg = SyntheticConfig(seed=7, num_frames=300, width=320, height=240, depth_noise=True)
        res["fast_turn"] = fast_turn(list(SyntheticSource(fast_cfg, SourceOptions(max_frames=args.frames))))
    res["loadavg_end"] = os.getloadavg()[0]  # the machine is shared: timings scale with the load
    res["peak_rss_mb"] = round(peak_rss_mb(), 1)
    res["targets"] = TARGETS
    print(json.dumps(res, default=lambda o: o.tolist() if isinstance(o, np.ndarray) else str(o)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
