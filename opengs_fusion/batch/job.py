"""One batch job: map one scene and score it, in its own folder, resumably (``run_scene``).

Folder layout under the batch ``--out DIR``::

    scenes/<name>.partial/   while the job runs: map.ckpt (saved every ``checkpoint_every`` frames), progress.json
                             ({"pid", "frames", "total", "stage"}), job.log; error.json when the job failed
    scenes/<name>/           once complete (the .partial folder renamed, so a scene is either complete or not):
                             map.ckpt, mesh.ply, trajectory.txt, summary.json (as ``map`` writes them),
                             metrics.json (the scene's row of the report), thumbnail.png (the mesh seen from above)

A scene whose ``metrics.json`` holds the same spec is skipped; an interrupted one (its process killed, a Ray worker
lost) resumes from ``.partial/map.ckpt`` through the map command's ``--resume`` path, which gives the map an
uninterrupted run gives. Any error is caught and returned as ``{"status": "failed", "reason": ...}``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import os
import shutil
import time
from collections.abc import Callable, Collection, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from opengs_fusion.batch.spec import SceneSpec

if TYPE_CHECKING:
    from opengs_fusion.datasets.base import Frame, FrameSource
    from opengs_fusion.eval.protocol import LabelledPoints
    from opengs_fusion.mapping.mapper import Mapper

log = logging.getLogger(__name__)

RESULT_NAME = "metrics.json"
PROGRESS_NAME = "progress.json"
ERROR_NAME = "error.json"
THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")


@dataclasses.dataclass(frozen=True)
class JobConfig:
    """How a job runs.

    Attributes:
        threads: torch / OpenMP / BLAS threads of the job (the engine sets jobs x threads <= cores).
        checkpoint_every: at least this many frames between two checkpoints while mapping.
        checkpoint_seconds: and at least this many seconds (assumption: 15 s; a save costs about 0.25 s on the
            small rooms and grows with the map, so this bounds its share of the job to a few percent while a killed
            job loses at most about 15 s of mapping). 0: every ``checkpoint_every`` frames exactly.
    """

    threads: int = 1
    checkpoint_every: int = 20
    checkpoint_seconds: float = 15.0


def scene_dir(out: Path, name: str) -> Path:
    """The complete scene's folder."""
    return Path(out) / "scenes" / name


def partial_dir(out: Path, name: str) -> Path:
    """The folder a running or interrupted scene writes into."""
    return Path(out) / "scenes" / f"{name}.partial"


def set_threads(threads: int) -> None:
    """Limit this process to ``threads`` compute threads: the OpenMP / MKL / BLAS / numba environment (read by the
    libraries when they load, so a worker calls this before its first torch / open3d / numba import), torch's
    intra-op pool and numba's thread count (effective now, also when they were loaded before)."""
    import sys

    n = max(1, threads)
    for key in THREAD_ENV:
        os.environ[key] = str(n)
    if "numba" not in sys.modules:
        os.environ["NUMBA_NUM_THREADS"] = str(min(n, os.cpu_count() or n))  # numba refuses more than the CPUs
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    torch.set_num_threads(n)
    if "numba" in sys.modules:
        # loaded earlier in this process: numba re-reads NUMBA_NUM_THREADS at each compilation and refuses a value
        # other than its launched pool's, so the variable is left alone; use n of the pool's threads
        import numba

        numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))


def warm_up(semantics: Collection[str] = ()) -> float:
    """Import what a job uses (open3d, the map command, the mapper, the evaluation, the thumbnail) and load the text
    model of the ``oracle`` semantics when a scene uses it, so that a worker process that runs several scenes pays
    this once, before its first scene; returns the seconds it took. Call :func:`set_threads` first."""
    t0 = time.perf_counter()
    import open3d  # noqa: F401

    import opengs_fusion.batch.thumbnail  # noqa: F401
    import opengs_fusion.commands.map  # noqa: F401
    import opengs_fusion.eval.metrics  # noqa: F401
    import opengs_fusion.mapping.mapper  # noqa: F401

    if "oracle" in semantics:
        from opengs_fusion.semantics.minilm import load_minilm

        load_minilm()  # cached per process: the oracle extractor and the query encoder reuse it
    return time.perf_counter() - t0


def write_progress(folder: Path, frames: int, total: int, stage: str) -> None:
    """``progress.json`` of a running job (pid, frames, total, stage, time): written to a temporary file and
    renamed, without fsync: it is rewritten after every frame and only feeds the progress bars and tests, so a
    power cut may lose it but a reader never sees half a file."""
    path = folder / PROGRESS_NAME
    tmp = folder / f".{PROGRESS_NAME}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps({"pid": os.getpid(), "frames": frames, "total": total, "stage": stage,
                               "time": time.time()}))
    os.replace(tmp, path)


def read_result(folder: Path) -> dict[str, Any] | None:
    """The ``metrics.json`` of a scene folder, None when absent or unreadable."""
    try:
        data = json.loads((folder / RESULT_NAME).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def complete_result(out: Path, scene: SceneSpec) -> dict[str, Any] | None:
    """The stored result when the scene is complete for this same spec, else None."""
    res = read_result(scene_dir(out, scene.name))
    if res is None or res.get("status") != "ok" or res.get("spec") != scene.to_json():
        return None
    return res


def resolve_steps(scene: SceneSpec) -> tuple[str, ...]:
    """The scene's steps: ``scene.run``, else map + metrics, plus segmentation when the scene has semantics and
    3D ground truth (a synthetic room, or a ScanNet scan with a labelled mesh)."""
    if scene.run is not None:
        return tuple(dict.fromkeys(("map", *scene.run)))
    steps: tuple[str, ...] = ("map", "metrics")
    if scene.semantics != "none" and has_ground_truth(scene):
        steps += ("segmentation",)
    return steps


def has_ground_truth(scene: SceneSpec) -> bool:
    """Whether the scene has 3D segmentation ground truth the protocol reads."""
    from opengs_fusion.eval.scannet_labels import LABELS_SUFFIX

    if scene.format == "synthetic":
        return (scene.data / "gt_points.ply").is_file()
    if scene.format == "scannet":
        return scene.gt_mesh is not None or any(scene.data.glob(f"*{LABELS_SUFFIX}"))
    return False


def map_args(scene: SceneSpec, folder: Path, resume: Path | None) -> argparse.Namespace:
    """The ``opengs-fusion map`` arguments of the scene (the library functions of commands/map.py read them)."""
    return argparse.Namespace(
        data=str(scene.data), format=scene.format, out=str(folder), stride=scene.stride, max_frames=scene.max_frames,
        resize=scene.resize, semantics=scene.semantics, clip_dir=scene.clip_dir, sam_dir=scene.sam_dir,
        keyframe_every=scene.keyframe_every, iters=scene.iters, refine=scene.refine, no_gating=False,
        resume=None if resume is None else str(resume), no_progress=True, poses=scene.poses,
    )  # fmt: skip


class ObservedSource:
    """A frame source that calls ``after(frames_done)`` once the consumer asks for the next frame, i.e. after the
    mapper has stepped the previous one (a consistent point to save a checkpoint); other attributes delegate."""

    def __init__(self, source: FrameSource, after: Callable[[int], None]) -> None:
        self._source = source
        self._after = after

    def __len__(self) -> int:
        return len(self._source)

    def __iter__(self) -> Iterator[Frame]:
        for i, frame in enumerate(self._source):
            yield frame
            self._after(i + 1)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._source, name)


class _Progress:
    """Writes ``progress.json`` and saves the periodic checkpoint (``after`` of :class:`ObservedSource`)."""

    def __init__(self, folder: Path, total: int, save: Callable[[], None], every: int, start: int,
                 seconds: float = 0.0) -> None:
        self.folder, self.total, self.save, self.every, self.seconds = folder, total, save, max(1, every), seconds
        self.last_saved, self.saved_at = start, time.monotonic()
        self.write(start, "mapping")

    def write(self, frames: int, stage: str) -> None:
        write_progress(self.folder, frames, self.total, stage)

    def __call__(self, frames: int) -> None:
        if (frames - self.last_saved >= self.every and frames < self.total
                and time.monotonic() - self.saved_at >= self.seconds):
            self.save()
            self.last_saved, self.saved_at = frames, time.monotonic()
        self.write(frames, "mapping")


def _save_checkpoint(args: argparse.Namespace, mapper: Mapper, path: Path) -> None:
    """The map and mapper state, with the same ``extra`` as ``map``'s checkpoint (atomic)."""
    from opengs_fusion.io.checkpoint import save_checkpoint

    semantics_info = {"kind": args.semantics, "clip_dir": args.clip_dir, "sam_dir": args.sam_dir,
                      "dim": mapper.map.semantics.dim}
    save_checkpoint(path, mapper.map, mapper_config=mapper.config, mapper_state=mapper.state(),
                    extra={"semantics": semantics_info, "format": args.format, "data": str(args.data)})


def map_scene(scene: SceneSpec, folder: Path, config: JobConfig) -> tuple[Mapper, dict[str, Any]]:
    """Map the scene into ``folder`` (resuming from its checkpoint when there is one) with commands/map.py's
    open_frames / build_mapper / map_frames / save_outputs; returns the mapper and map's summary.

    Raises:
        DatasetError: a frame could not be read (what was mapped is saved, so a rerun resumes).
    """
    from opengs_fusion.commands.map import build_mapper, map_frames, open_frames, save_outputs
    from opengs_fusion.datasets.base import DatasetError
    from opengs_fusion.semantics.factory import build_semantics, class_names_of

    ckpt = folder / "map.ckpt"
    args = map_args(scene, folder, ckpt if ckpt.is_file() else None)
    source = open_frames(args)
    semantics = build_semantics(args.semantics, class_names_of(source), clip_dir=args.clip_dir,
                                sam_dir=args.sam_dir)
    mapper = build_mapper(args, semantics)
    progress = _Progress(folder, len(source), lambda: _save_checkpoint(args, mapper, ckpt), config.checkpoint_every,
                         mapper.frames_seen, config.checkpoint_seconds)
    mapped = map_frames(mapper, ObservedSource(source, progress), progress=False)
    progress.write(mapped.skipped + mapped.frames, "refining" if scene.refine else "saving")
    refine_loss = mapper.refine() if scene.refine and mapped.stopped is None else None
    summary = save_outputs(args, mapper, source, mapped, refine_loss)
    if mapped.stopped is not None:
        raise DatasetError(str(mapped.stopped))
    summary["resumed_after"] = mapped.skipped  # frames mapped before an interruption (FPS counts this run's only)
    return mapper, summary


def view_figures(mapper: Mapper) -> dict[str, Any]:
    """PSNR (dB), SSIM and depth L1 (cm) on the keyframes (training views, paper Sec. IV-B), rendered with the
    depth mode the map was trained for."""
    from opengs_fusion.eval.metrics import evaluate_views
    from opengs_fusion.render.api import RasterSettings

    views = [(k.rgb, k.depth, k.K, k.T_wc) for k in mapper.map.keyframes if k.rgb is not None and k.depth is not None]
    if not views:
        return {"psnr": None, "ssim": None, "depth_l1_cm": None, "views": 0}
    m = evaluate_views(mapper.map, views, settings=RasterSettings(depth_mode=mapper.config.depth_mode))
    return {"psnr": round(m.psnr, 3), "ssim": round(m.ssim, 4), "depth_l1_cm": round(m.depth_l1_cm, 3),
            "views": m.views}


def ate_figures(scene: SceneSpec, mapper: Mapper) -> dict[str, Any]:
    """ATE / RPE (cm, deg) of the tracked trajectory against the dataset's poses when tracking ran ({} when the
    dataset poses were used; ``ate_note`` when the dataset has no poses to compare with)."""
    if mapper.config.poses != "track":
        return {}
    from opengs_fusion.commands.common import parse_size
    from opengs_fusion.datasets.base import DatasetError, SourceOptions
    from opengs_fusion.datasets.registry import open_source
    from opengs_fusion.tracking.trajectory import Trajectory, evaluate

    resize = None if scene.resize is None else parse_size(scene.resize, "resize")
    try:
        gt = open_source(scene.data, scene.format, SourceOptions(stride=scene.stride, max_frames=scene.max_frames,
                                                                 resize=resize, poses=True))
        ref = [(f.timestamp, f.T_wc) for f in gt if f.T_wc is not None]
        if not ref:
            return {"ate_rmse_cm": None, "ate_note": "the dataset has no ground-truth poses"}
        est = Trajectory.from_lists(*mapper.trajectory_estimate())
        e = evaluate(est, Trajectory.from_lists([t for t, _ in ref], [T for _, T in ref]))
    except (DatasetError, ValueError, ImportError) as e:
        return {"ate_rmse_cm": None, "ate_note": str(e).splitlines()[0][:200]}
    return {"ate_rmse_cm": round(100 * e.ate_rmse_m, 3), "rpe_trans_cm": round(100 * e.rpe_trans_m, 3),
            "rpe_rot_deg": round(e.rpe_rot_deg, 4)}


def ground_truth(scene: SceneSpec) -> LabelledPoints:
    """The scene's 3D segmentation ground truth: a synthetic room's ``gt_points.ply`` (with the room regenerated
    from ``meta.json`` to render instance masks for the oracle judge), or a ScanNet labelled mesh."""
    from opengs_fusion.eval.protocol import LabelledPoints

    if scene.format == "scannet":
        from opengs_fusion.eval.scannet_labels import scannet_ground_truth

        return scannet_ground_truth(scene.gt_mesh or scene.data, scene.labels, scene.class_names)
    if scene.format != "synthetic":
        raise ValueError(f"{scene.data}: no 3D ground truth for format {scene.format!r} (synthetic or scannet)")
    from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource, load_gt

    gt = load_gt(scene.data)
    meta = json.loads((scene.data / "meta.json").read_text())
    rooms: list[SyntheticSource] = []

    def render(K: Any, T_wc: Any, w: int, h: int) -> Any:
        if not rooms:  # the room is regenerated (deterministic from its config) only when the oracle asks
            rooms.append(SyntheticSource(SyntheticConfig(**meta["config"])))
        return rooms[0].render_view(K, T_wc, w, h).instance

    pts = gt.points
    return LabelledPoints(pts.points, pts.class_ids, gt.class_names, pts.instance_ids, render)


def segmentation_figures(scene: SceneSpec, mapper: Mapper) -> dict[str, Any]:
    """Fixed / adaptive (offline judge) / adaptive (oracle judge, synthetic only) mIoU and mAcc in percent, with the
    library protocol (``eval.protocol``), and the voxel-level mIoU-vs-threshold curve."""
    from opengs_fusion.commands.query import build_query_encoder
    from opengs_fusion.eval.protocol import score_methods, threshold_curve

    gt = ground_truth(scene)
    snap = mapper.map.snapshot()
    encoder = build_query_encoder({"kind": scene.semantics, "clip_dir": scene.clip_dir})
    res = score_methods(snap, encoder, gt, names=scene.queries)
    out: dict[str, Any] = {"classes": [gt.class_names[c] for c in res.classes],
                           "gt_coverage": round(res.link.coverage, 4)}
    short = {"fixed": "fixed", "adaptive_offline": "adaptive", "adaptive_oracle": "oracle"}
    for method, sc in res.scores.items():
        out[f"{short[method]}_miou"] = round(100 * sc.miou, 2)
        out[f"{short[method]}_macc"] = round(100 * sc.macc, 2)
        out[f"{short[method]}_per_class_iou"] = sc.to_json(list(gt.class_names))["per_class_iou"]
    out["threshold_curve"] = threshold_curve(snap, encoder, gt, res.classes)
    return out


def _finish(folder: Path, final: Path, result: dict[str, Any]) -> None:
    """Write ``metrics.json`` and move the partial folder into place (a stale complete folder is replaced)."""
    from opengs_fusion.io.atomic import atomic_write_json

    (folder / PROGRESS_NAME).unlink(missing_ok=True)
    atomic_write_json(folder / RESULT_NAME, result, indent=2, default=str)
    if final.exists():
        stale = final.with_name(f"{final.name}.stale")
        shutil.rmtree(stale, ignore_errors=True)
        os.replace(final, stale)
        shutil.rmtree(stale, ignore_errors=True)
    os.replace(folder, final)


def _prepare(folder: Path, scene: SceneSpec) -> None:
    """Create the partial folder; one left by a different spec of the scene is started afresh."""
    spec_file = folder / "spec.json"
    if folder.is_dir():
        try:
            same = json.loads(spec_file.read_text()) == scene.to_json()
        except (OSError, ValueError):
            same = False
        if not same:
            shutil.rmtree(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / ERROR_NAME).unlink(missing_ok=True)
    spec_file.write_text(json.dumps(scene.to_json(), indent=2))


def _job_log(folder: Path) -> logging.Handler:
    handler = logging.FileHandler(folder / "job.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    logging.getLogger().addHandler(handler)
    logging.getLogger().setLevel(logging.INFO)
    return handler


def run_steps(scene: SceneSpec, folder: Path, config: JobConfig) -> dict[str, Any]:
    """Map, then the scene's metrics and segmentation steps, then the mesh thumbnail; the scene's result row."""
    from opengs_fusion.batch.thumbnail import write_thumbnail

    steps = resolve_steps(scene)
    t0 = time.perf_counter()
    mapper, summary = map_scene(scene, folder, config)
    seconds = {"map": round(time.perf_counter() - t0, 2)}
    log.info("%s: mapped %d frames in %.1f s", scene.name, mapper.frames_seen, seconds["map"])
    result: dict[str, Any] = {
        "name": scene.name, "status": "ok", "steps": list(steps), "frames": mapper.frames_seen,
        "fps": summary["fps"], "gaussians": summary["gaussians"], "keyframes": summary["keyframes"],
        "semantic_voxels": summary["semantic_voxels"], "mesh_triangles": summary["mesh_triangles"],
        "poses": summary["poses"], "lost_frames": summary["lost_frames"], "map_seconds": summary["seconds"],
        "resumed_after": summary["resumed_after"], "threads": config.threads,
    }  # fmt: skip
    if "metrics" in steps:
        with _timed(seconds, "metrics", scene.name):
            _stage(folder, mapper.frames_seen, "metrics")
            result.update(view_figures(mapper))
            result.update(ate_figures(scene, mapper))
    if "segmentation" in steps:
        with _timed(seconds, "segmentation", scene.name):
            _stage(folder, mapper.frames_seen, "segmentation")
            result.update(segmentation_figures(scene, mapper))
    with _timed(seconds, "thumbnail", scene.name):
        write_thumbnail(folder / "mesh.ply", folder / "thumbnail.png")
    result["job_seconds"] = round(time.perf_counter() - t0, 2)
    result["step_seconds"] = seconds
    result["spec"] = scene.to_json()
    return result


@contextlib.contextmanager
def _timed(seconds: dict[str, float], step: str, name: str) -> Iterator[None]:
    """Record the block's wall seconds as ``seconds[step]`` and in the job log."""
    t0 = time.perf_counter()
    yield
    seconds[step] = round(time.perf_counter() - t0, 2)
    log.info("%s: %s in %.1f s", name, step, seconds[step])


def _stage(folder: Path, n: int, stage: str) -> None:
    """progress.json after mapping: all ``n`` frames seen, now at ``stage``."""
    write_progress(folder, n, n, stage)


def run_scene(scene: SceneSpec, out: Path | str, config: JobConfig | None = None) -> dict[str, Any]:
    """Run one scene's job (the function both engines call in their workers).

    Returns:
        the scene's result row (``metrics.json``): ``{"name", "status": "ok", "psnr", ...}``, the stored one with
        ``"skipped": True`` when the scene was already complete, or ``{"name", "status": "failed", "reason"}``
        (also written to ``.partial/error.json``). Never raises for a scene's own error.
    """
    import open3d as o3d

    from opengs_fusion.commands.common import error_line
    from opengs_fusion.io.atomic import atomic_write_json

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)  # no per-frame raycast notes in the logs
    config = config or JobConfig()
    out = Path(out)
    done = complete_result(out, scene)
    if done is not None:
        return {**done, "skipped": True}
    set_threads(config.threads)
    folder = partial_dir(out, scene.name)
    try:
        _prepare(folder, scene)
    except OSError as e:
        return {"name": scene.name, "status": "failed", "reason": f"{folder}: {error_line(e)}"}
    handler = _job_log(folder)
    try:
        result = run_steps(scene, folder, config)
        _finish(folder, scene_dir(out, scene.name), result)
        return result
    except Exception as e:  # noqa: BLE001 - a scene's failure is reported, the other scenes go on
        log.exception("scene %s failed", scene.name)
        failed = {"name": scene.name, "status": "failed", "reason": error_line(e), "error_type": type(e).__name__}
        atomic_write_json(folder / ERROR_NAME, failed)
        return failed
    finally:
        logging.getLogger().removeHandler(handler)
        handler.close()


__all__ = ["RESULT_NAME", "PROGRESS_NAME", "ERROR_NAME", "THREAD_ENV", "JobConfig", "scene_dir", "partial_dir",
           "set_threads", "warm_up", "write_progress", "read_result", "complete_result", "resolve_steps",
           "has_ground_truth", "map_args", "ObservedSource", "map_scene", "view_figures", "ate_figures",
           "ground_truth", "segmentation_figures", "run_steps", "run_scene"]
