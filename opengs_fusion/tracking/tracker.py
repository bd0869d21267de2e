"""Frame-to-model camera tracking: ``Tracker.track(frame, raycast) -> TrackResult``.

Per frame (like kiss-icp's ``register_frame``, in named steps):

1. predict the pose with a constant-velocity model from the reference frame: the last good frame, or during a
   loss the last dead-reckoned one;
2. ray-cast the map at the predicted pose (:class:`ModelRaycast`, e.g. ``HybridMap.raycast``);
3. register the frame to that model view with Open3D's multi-scale RGB-D odometry
   (``o3d.t.pipelines.odometry.rgbd_odometry_multi_scale``; point-to-plane or hybrid photometric + geometric),
   source = the new frame, target = the model view, so the estimated source-to-target transform ``T`` gives
   ``T_wc = T_wc_predicted @ T``; before it, the frame is registered to the reference frame (point-to-plane, then
   hybrid for the directions point-to-plane leaves weak, e.g. the slide along a wall-and-floor corner, or for all of
   them where the hybrid result fits the depth better), and the
   model correction is kept only in the directions the model view constrains (:func:`constrained_part`);
4. check the result against the model (inlier fraction, residual, size of the correction, colour) and report a
   lost frame with its reason instead of a pose when a check fails;
5. through a loss, dead-reckon: a lost frame that registers to the reference frame becomes the next reference, so
   the prediction follows the camera; nothing is integrated until the model checks pass again, from a wider
   registration to the model (``TrackerConfig.recover_method``) or, after repeated losses, from the poses of
   older keyframes (relocalisation against the model).

The first frame with depth defines the world frame (identity, or ``TrackerConfig.initial_pose``). The tracker is
stateful (last poses, velocity, keyframe poses) and does not touch the map: the caller integrates a frame only
when ``TrackResult.ok``.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Sequence
from typing import Protocol

import numpy as np
import open3d as o3d
import open3d.core as o3c
from scipy.spatial.transform import Rotation

from opengs_fusion.datasets.base import Frame, invert_pose
from opengs_fusion.map.raycast import ModelView
from opengs_fusion.tracking.kernels import fit_kernel, information_kernel
from opengs_fusion.tracking.photometric import PhotometricConfig

_OD = o3d.t.pipelines.odometry


class ModelRaycast(Protocol):
    """What the tracker needs from the map: its surface seen from a camera (``HybridMap.raycast``).

    ``K``: float64 [3, 3] intrinsics in pixels for a ``width`` x ``height`` image, in the project's convention
    (pixel (u, v) covers [u, u+1) x [v, v+1), as ``Frame.K``); ``T_wc``: float64 [4, 4] camera-to-world (OpenCV
    axes, metres).
    """

    def __call__(self, K: np.ndarray, T_wc: np.ndarray, width: int, height: int) -> ModelView: ...


class PoseRefiner(Protocol):
    """A last step on a registered pose: ``(frame, T_wc float64 [4, 4] camera-to-world) -> T_wc``."""

    def __call__(self, frame: Frame, T_wc: np.ndarray) -> np.ndarray: ...

# reasons of a TrackResult
INIT = "init"
TRACKED = "tracked"
RELOCALISED = "relocalised"
NO_DEPTH = "no depth"
EMPTY_MODEL = "empty model"
LOW_FITNESS = "low fitness"
LARGE_RESIDUAL = "large residual"
MOTION_JUMP = "motion jump"
COLOUR_MISMATCH = "colour mismatch"
LOST_REASONS: tuple[str, ...] = (NO_DEPTH, EMPTY_MODEL, LOW_FITNESS, LARGE_RESIDUAL, MOTION_JUMP, COLOUR_MISMATCH)
"""The reasons a frame is reported lost."""


@dataclasses.dataclass
class TrackerConfig:
    """Tracking settings.

    Attributes:
        scale: track at 1 / scale of the frame resolution (every scale-th pixel; assumption: 2, i.e. 160x120 for
            320x240 input: at 5 cm voxels the model holds no finer detail, and the ray-cast and odometry cost
            drop about fourfold).
        model_scale: the model stage (ray-cast model view, registration to it, and the checks) runs at a further
            1 / model_scale of the tracking resolution (assumption: 2, i.e. 80x60 for 320x240 input; the frame stage
            stays at the tracking resolution and gives the fine alignment, the model stage removes its drift;
            ``Tracker.track(fine=True)``, which the mapper asks for on frames due as keyframes, runs it at 1).
            Measured, tracker alone, 300 frames, 2 AMD EPYC cores (docs/decisions.md "The model stage at half the
            tracking resolution"): the ray-cast is half of a tracked frame at 1, and 2 took the synthetic room from
            29-37 to 20-23 ms a frame (ATE 1.25-1.30 -> 1.08-1.19 cm) and 7-Scenes from 19.3 to 9.8 ms (ATE 3.10 ->
            3.29 cm; 2.02 -> 1.86 cm with the mapper's keyframe refinement).
        method: Open3D odometry loss, "point_to_plane" or "hybrid" (photometric + geometric) (assumption:
            "point_to_plane"; measured in the bench, see docs/decisions.md).
        iterations: Gauss-Newton iterations per pyramid level, finest level first (the levels run coarsest
            first; assumption: (10, 5), two levels: 10 at 160x120 and 5 at 80x60 at the default scale; Open3D's
            criteria list is coarsest first and the code passes it reversed, docs/decisions.md "Iterations per
            pyramid level"; a third level at 40x30 made the point-to-plane solve
            singular or diverge on the synthetic room within two frames).
        relative_change: a pyramid level stops early once an iteration changes both the inlier fitness and the
            inlier RMSE by less than this fraction (Open3D's ``OdometryConvergenceCriteria`` relative_fitness and
            relative_rmse; its default 1e-6 lets almost every call run all its iterations). Assumption: 1e-3; on
            both benchmark sequences (tracker alone, 300 frames) it cut the odometry's time by 25-30 % and moved
            ATE by less than 0.05 cm, within the run-to-run spread (docs/decisions.md).
        frame_iterations: iterations per level of a first registration to the last good *frame* (finest first;
            () = off, register to the model only; assumption: (10, 5)). The model view is then ray-cast at that
            estimate and the frame registered to it (``iterations``), which removes the frame-to-frame drift. On
            its own, frame-to-model at 5 cm voxels was the weaker stage: a one-frame TSDF is a coarse surface
            (1.3 cm error on the synthetic room's first step vs 0.1 cm frame-to-frame), and where the view holds
            only a wall and the floor, point-to-plane against the model slid along them and diverged.
        frame_method: loss of that first registration, as ``method`` (assumption: "point_to_plane"; hybrid from
            6 cm / 5 degrees away converged into a wrong minimum on the synthetic room's textures).
        frame_refine_iterations: iterations per level of a hybrid (photometric + geometric) registration to the
            last frame, started from the point-to-plane result; its change is kept only in the directions that
            point-to-plane leaves weak (``constrained_ratio``) (() = off; assumption: (5, 5)). Where the view holds
            only planes that leave a direction free (a wall and the floor: the slide along their corner line) only
            the texture fixes it: on the synthetic room point-to-plane slid 3-30 cm there in two frames (the 58.8 cm
            ATE of the first full benchmark run). Not the whole hybrid result as a rule: Open3D's hybrid (and
            intensity-only) odometry is biased on the synthetic room, 0.5-0.9 cm off a noise-free 1.5 cm step from the
            true pose, where point-to-plane is 0.04 cm off. But the whole result where it fits the depth better
            (truncated squared depth residual against the last frame): in fast turns point-to-plane stops short
            (0.3-0.6 degrees a frame at 4-5 degrees a frame on the synthetic room of seed 7, where hybrid is 0.01-0.03
            degrees off and fits the depth better; docs/decisions.md, "Losing the track and coming back").
        constrained_ratio: a direction (eigenvector of the point-to-plane information,
            :func:`point_to_plane_information`) counts as constrained when its eigenvalue is at least this fraction
            of the largest (assumption: 0.1; 0 = all directions constrained: no colour, whole model correction).
            The frame stage takes the weak directions from the hybrid registration; the model stage keeps its
            correction only in the directions the model view constrains (in the others the solve follows noise,
            and would undo the colour). Synthetic room, tracker alone, hybrid result kept whole: ATE 2.2 cm with 0,
            1.4 / 1.1 / 1.5 cm at 0.05 / 0.1 / 0.2 (docs/decisions.md).
        depth_max: source pixels farther than this are ignored, metres (assumption: 8.0, as ``TSDFConfig``).
        depth_outlier_trunc: a source pixel whose depth differs more than this from the model at its projection
            is not a correspondence, metres (assumption: 0.07 = the TSDF truncation, Open3D's default too).
        depth_huber_delta: Huber threshold of the depth residual, metres (Open3D default 0.05).
        intensity_huber_delta: Huber threshold of the intensity residual (hybrid only; Open3D default 0.1).
        min_valid_depth: a frame with fewer valid depth pixels nearer than ``depth_max`` (fraction) is lost with
            reason "no depth" (assumption: 0.05; RGB-D frames of a room have 80-95 %, and below 5 % the pose is
            not constrained).
        min_model_fraction: the model view must cover this fraction of the image, else "empty model"
            (assumption: 0.05, as above).
        min_fitness: lost ("low fitness") when fewer than this fraction of the frame's valid pixels end within
            ``inlier_distance`` of the model (assumption: 0.25; tracked frames of both benchmark sequences have
            0.5-0.95, a frame of noise below 0.1).
        inlier_distance: depth difference of an inlier for that check, metres (assumption: 0.03, 3 x the model's
            depth error after refinement plus Kinect noise at 2 m).
        max_rmse: lost ("large residual") when the RMS depth difference of the inliers exceeds this, metres
            (assumption: 0.02; tracked frames have 0.5-1.2 cm).
        max_correction_m: lost ("motion jump") when the registration moved the camera more than this from the
            prediction, metres (assumption: 0.25; handheld motion at 30 Hz deviates from constant velocity by a
            few cm per frame, and odometry cannot converge from farther).
        max_correction_deg: ... or turned it more than this, degrees (assumption: 20).
        min_colour_ncc: lost ("colour mismatch") when the normalised cross-correlation of the frame's intensity and
            the model's fused colour, where the frame sees the model, is below this (0 = off). Depth alone cannot
            see a pose that slid along a wall or the floor: there the frame still fits the model's planes.
            Assumption: 0.8; tracked frames of both benchmark sequences have 0.87-0.99; a synthetic room moving
            11 cm a frame, tracked 33-79 cm off after sliding along a wall, had 0.69-0.72 (fitness 0.66-0.70, RMS
            0.5-0.9 cm: it passed the depth checks). Not checked (no evidence) where the model has no colour or
            the view is uniform.
        model_warmup: for the first this many tracked frames the pose comes from the frame-to-frame registration
            alone; the model view only checks it (assumption: 5). A TSDF of one or two frames at 5 cm voxels pulls
            the pose: on the synthetic room (a known 1.5 cm / 0.6 degree step) the model stage added 0.3 cm of error
            per step over the first frames, error that then stays in the map.
        recover_method: during a loss the frame is registered to the model from a dead-reckoned pose (the frames
            since the last good one chained frame to frame), which is farther off than a prediction in tracking:
            a first, wider registration uses this loss (assumption: "hybrid": the colour pulls where the
            depth residuals are cut), then the normal one (``method``, ``iterations``) starts from its result and
            the whole correction is kept. Assumption, measured on the synthetic room of seed 7 (a fast turn; tracker
            alone): without it the track, once lost at frame 122, never came back (178 of 300 frames lost); with
            it 116-119, back at frame 203 (docs/decisions.md, "Losing the track and coming back").
        recover_iterations: iterations per level of that registration, finest first (assumption: (20, 10)).
        recover_outlier_trunc: its ``depth_outlier_trunc``, metres (assumption: 0.15: a dead-reckoned pose 5 cm
            and 5 degrees off moves surfaces at 2 m by up to 20 cm, which the tracking value 0.07 cuts away).
        relocalise_after: after this many consecutive lost frames, also try the poses of older keyframes
            (assumption: 2).
        relocalise_candidates: how many keyframe poses (most recent first) to try (assumption: 5).
        keyframe_every: keep the pose of every n-th tracked frame as a relocalisation candidate (assumption: 10,
            the mapper's keyframe spacing).
        max_keyframes: relocalisation candidates kept (oldest dropped; assumption: 200).
        initial_pose: float64 [4, 4] camera-to-world of the first frame (None = identity; e.g. a gravity-aligned
            start when the source gives one).
        photometric: the optional refinement against the Gaussians after a successful registration
            (:class:`~opengs_fusion.tracking.photometric.PhotometricConfig`; off by default).
    """

    scale: int = 2
    model_scale: int = 2
    method: str = "point_to_plane"
    iterations: tuple[int, ...] = (10, 5)
    relative_change: float = 1e-3
    frame_iterations: tuple[int, ...] = (10, 5)
    frame_method: str = "point_to_plane"
    frame_refine_iterations: tuple[int, ...] = (5, 5)
    constrained_ratio: float = 0.1
    depth_max: float = 8.0
    depth_outlier_trunc: float = 0.07
    depth_huber_delta: float = 0.05
    intensity_huber_delta: float = 0.1
    min_valid_depth: float = 0.05
    min_model_fraction: float = 0.05
    min_fitness: float = 0.25
    inlier_distance: float = 0.03
    max_rmse: float = 0.02
    max_correction_m: float = 0.25
    max_correction_deg: float = 20.0
    min_colour_ncc: float = 0.8
    model_warmup: int = 5
    recover_method: str = "hybrid"
    recover_iterations: tuple[int, ...] = (20, 10)
    recover_outlier_trunc: float = 0.15
    relocalise_after: int = 2
    relocalise_candidates: int = 5
    keyframe_every: int = 10
    max_keyframes: int = 200
    initial_pose: np.ndarray | None = None
    photometric: PhotometricConfig = dataclasses.field(default_factory=PhotometricConfig)

    def __post_init__(self) -> None:
        for name in ("scale", "model_scale"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("method", "frame_method"):
            if getattr(self, name) not in ("point_to_plane", "hybrid"):
                raise ValueError(f"{name} must be 'point_to_plane' or 'hybrid', got {getattr(self, name)!r}")
        if not 0.0 <= self.relative_change < 1.0:
            raise ValueError(f"relative_change must be in [0, 1), got {self.relative_change}")
        if self.recover_method not in ("point_to_plane", "hybrid"):
            raise ValueError(f"recover_method must be 'point_to_plane' or 'hybrid', got {self.recover_method!r}")
        for name in ("iterations", "recover_iterations"):
            its = getattr(self, name)
            if not its or min(its) < 1:
                raise ValueError(f"{name} must be positive per level, got {its}")


@dataclasses.dataclass
class TrackResult:
    """Outcome of :meth:`Tracker.track` for one frame.

    Attributes:
        T_wc: float64 [4, 4] camera-to-world: the estimate when ``ok``, else the last good pose (identity before
            the first good frame).
        ok: the pose is usable (integrate the frame); False = a lost frame.
        reason: "init", "tracked" or "relocalised" when ok, else one of :data:`LOST_REASONS`.
        fitness: fraction of the frame's valid (subsampled) pixels within ``inlier_distance`` of the model
            (1.0 for "init", 0.0 when not registered).
        rmse: RMS depth difference of those inliers, metres (0.0 when not registered).
        ms: wall time of the call, milliseconds.
        T_wc_reckoned: a lost frame's dead-reckoned pose, float64 [4, 4] camera-to-world: its registration to the
            reference frame, where the camera probably was (None when that registration failed, and for good
            frames). Not checked against the model and never integrated: for display and diagnosis only.
    """

    T_wc: np.ndarray
    ok: bool
    reason: str
    fitness: float = 0.0
    rmse: float = 0.0
    ms: float = 0.0
    T_wc_reckoned: np.ndarray | None = None


@dataclasses.dataclass
class _Registration:
    """One registration attempt: the pose it gives and how well the frame fits the model there."""

    T_wc: np.ndarray
    fitness: float
    rmse: float
    correction_m: float
    correction_deg: float
    T_frame: np.ndarray | None = None  # the pose after the frame stage (None: not registered to a frame)


@dataclasses.dataclass
class _Input:
    """The frame at tracking resolution: depth float32 [h, w] metres, colour float32 [h, w, 3] in [0, 1],
    K float64 [3, 3] for that size in Open3D's convention (pixel (u, v) at position (u, v), as its odometry
    back-projects)."""

    depth: np.ndarray
    color: np.ndarray
    K: np.ndarray

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @functools.cached_property
    def scale_m(self) -> float:
        """Median valid depth, metres (the translation unit of :attr:`information`)."""
        valid = self.depth[self.depth > 0]
        return float(np.median(valid)) if valid.size else 1.0

    @functools.cached_property
    def information(self) -> np.ndarray:
        """float64 [6, 6] point-to-plane information of this frame's depth (:func:`point_to_plane_information`)."""
        return point_to_plane_information(self.depth, self.K, self.scale_m)

    def at_scale(self, k: int) -> _Input:
        """This input at 1 / k of its size (every k-th pixel; Open3D's convention keeps K / k exact); k = 1: self."""
        if k <= 1:
            return self
        K = self.K.copy()
        K[:2] /= k
        return _Input(depth=np.ascontiguousarray(self.depth[::k, ::k]),
                      color=np.ascontiguousarray(self.color[::k, ::k]), K=K)

    @property
    def K_project(self) -> np.ndarray:
        """K in the project's convention (pixel centres at +0.5), for :class:`ModelRaycast`."""
        K = self.K.copy()
        K[0, 2] += 0.5
        K[1, 2] += 0.5
        return K


def rotation_deg(R: np.ndarray) -> float:
    """Rotation angle of a 3x3 rotation matrix, degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def rigid(T: np.ndarray) -> np.ndarray:
    """The nearest rigid transform to a 4x4 (rotation projected onto SO(3) by SVD, last row 0 0 0 1).

    Poses are products of many estimates; without this the rounding in ``T_last^-1 T`` (which assumes a rigid
    ``T_last``) grew geometrically in the constant-velocity recursion: on 7-Scenes the predicted rotation was 25 %
    off orthonormal after 40 frames, and the model views ray-cast from it lost half their surface.
    """
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = T[:3, 3]
    return out


def _per_frame(T: np.ndarray, frames: int) -> np.ndarray:
    """The constant per-frame motion (float64 [4, 4]) that composes to ``T`` over ``frames`` frames (its rotation
    vector and translation divided by ``frames``, the screw-free approximation the prediction needs)."""
    if frames <= 1:
        return rigid(T)
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(Rotation.from_matrix(rigid(T)[:3, :3]).as_rotvec() / frames).as_matrix()
    out[:3, 3] = T[:3, 3] / frames
    return out


def _rgbd(depth: np.ndarray, color: np.ndarray) -> o3d.t.geometry.RGBDImage:
    return o3d.t.geometry.RGBDImage(
        o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(color, dtype=np.float32))),
        o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth, dtype=np.float32))),
    )


def rgbd_odometry(source_depth: np.ndarray, source_color: np.ndarray, target_depth: np.ndarray,
                  target_color: np.ndarray, K: np.ndarray, init: np.ndarray, config: TrackerConfig,
                  method: str | None = None, iterations: Sequence[int] | None = None) -> np.ndarray | None:
    """Open3D multi-scale RGB-D odometry between two same-size views.

    Args:
        source_depth, target_depth: float32 [h, w] metres (0 = invalid). source_color, target_color: float32
            [h, w, 3] in [0, 1]. K: float64 [3, 3] for that size. init: float64 [4, 4] initial source-to-target.
        config: thresholds (and the default method and iterations).
        method: "point_to_plane" or "hybrid" (None = ``config.method``).
        iterations: per pyramid level, finest (the given size) first (None = ``config.iterations``).
    Returns:
        float64 [4, 4] source-to-target transform (maps source-camera points into the target camera), or None when
        Open3D reports a singular system (too few correspondences at some pyramid level).
    """
    m = _OD.Method.Hybrid if (method or config.method) == "hybrid" else _OD.Method.PointToPlane
    # Open3D lists the criteria coarsest level first; ours are finest first
    rel = float(config.relative_change)
    criteria = [_OD.OdometryConvergenceCriteria(int(n), rel, rel)
                for n in reversed(tuple(iterations or config.iterations))]
    params = _OD.OdometryLossParams(config.depth_outlier_trunc, config.depth_huber_delta, config.intensity_huber_delta)
    try:
        res = _OD.rgbd_odometry_multi_scale(
            _rgbd(source_depth, source_color), _rgbd(target_depth, target_color),
            o3c.Tensor(np.asarray(K, np.float64)), o3c.Tensor(np.asarray(init, np.float64)), 1.0, config.depth_max,
            criteria, m, params,
        )
    except RuntimeError as e:  # "Singular 6x6 linear system detected, tracking failed."
        if "ingular" not in str(e):
            raise
        return None
    return res.transformation.cpu().numpy().astype(np.float64)


def model_fit(inp: _Input, T_model_src: np.ndarray, view: ModelView, inlier_distance: float,
              depth_max: float) -> tuple[float, float, float]:
    """How well the frame fits the model view after registration.

    Args:
        inp: the frame at tracking resolution. T_model_src: float64 [4, 4] frame-camera to model-camera.
        view: the model view (same K and size). inlier_distance, depth_max: metres.
    Returns:
        (fitness, rmse, ncc): fraction of the frame's valid pixels that project into the model view within
        ``inlier_distance`` of its depth, the RMS depth difference of those (metres; 0 when none), and the
        normalised cross-correlation of the frame's intensity and the model's colour at every pixel that sees the
        model (1.0 when it cannot be told: fewer than 100 such pixels, no model colour, or a uniform view).
    """
    s = fit_kernel(inp.depth, inp.color, view.depth, view.color, inp.K, np.asarray(T_model_src, np.float64),
                   float(inlier_distance), float(depth_max))
    n, k = s[0], s[1]
    if n == 0:
        return 0.0, 0.0, 1.0
    rmse = float(np.sqrt(s[2] / k)) if k else 0.0
    # every pixel that sees the model, not only the depth inliers: a slide keeps those
    return float(k / n), rmse, _ncc_from_sums(*s[3:])


def _ncc_from_sums(m: float, sa: float, sb: float, saa: float, sbb: float, sab: float,
                   min_pixels: int = 100) -> float:
    """NCC of two intensity samples from their count and sums (see :func:`colour_ncc`)."""
    if m < min_pixels:
        return 1.0
    va = max(saa - sa * sa / m, 0.0)
    vb = max(sbb - sb * sb / m, 0.0)
    den = float(np.sqrt(va * vb))
    if den < 1e-6 * m:
        return 1.0
    return float(np.clip((sab - sa * sb / m) / den, -1.0, 1.0))


def colour_ncc(frame_rgb: np.ndarray, model_rgb: np.ndarray, min_pixels: int = 100) -> float:
    """Normalised cross-correlation of two float [N, 3] colour samples' intensities (mean of the channels), in
    [-1, 1]; 1.0 when it says nothing: fewer than ``min_pixels``, or either side uniform (e.g. a model without
    colour, all 0)."""
    a = frame_rgb.mean(1, dtype=np.float64)
    b = model_rgb.mean(1, dtype=np.float64)
    return _ncc_from_sums(len(a), a.sum(), b.sum(), (a * a).sum(), (b * b).sum(), (a * b).sum(), min_pixels)


def point_to_plane_information(depth: np.ndarray, K: np.ndarray, scale_m: float,
                               max_jump: float = 0.1) -> np.ndarray:
    """Information matrix of point-to-plane registration against a depth view (its Gauss-Newton J^T J per point).

    Args:
        depth: float32 [h, w] z-depth, metres (0 = none), e.g. a model view. K: float64 [3, 3] for that size in
            Open3D's convention (pixel (u, v) at position (u, v)). scale_m: s below, metres (e.g. the median
            depth). max_jump: a pixel whose neighbours differ more
            than this in depth (metres) has no normal (a silhouette).
    Returns:
        float64 [6, 6] mean of J^T J over the pixels with a normal, J = [(p x n)^T, s n^T] for the camera-frame
        point p (metres) and its unit normal n (central differences): the twist is
        (rotation in radians, translation in units of s), so both blocks measure motion at the surface and their
        eigenvalues compare. Zero when no pixel has a normal.
    """
    acc = information_kernel(np.ascontiguousarray(depth, np.float64), float(K[0, 0]), float(K[1, 1]),
                             float(K[0, 2]), float(K[1, 2]), float(scale_m), float(max_jump))
    count = acc[6, 0]
    return acc[:6] / count if count > 0 else np.zeros((6, 6))


def constrained_part(T: np.ndarray, info: np.ndarray, ratio: float, scale_m: float, weak: bool = False) -> np.ndarray:
    """The part of a small rigid correction that a registration problem constrains (or, ``weak``, the rest).

    Args:
        T: float64 [4, 4] correction (e.g. the model stage's source-to-target). info: float64 [6, 6] information
            matrix of that problem (:func:`point_to_plane_information`, twist = rotation vector, translation /
            ``scale_m``). ratio: keep the eigen-directions of ``info`` whose eigenvalue is at least ``ratio`` x the
            largest (``weak``: the others; 0 = return ``T``, or the identity when ``weak``). scale_m: that
            translation unit, metres.
    Returns:
        float64 [4, 4]: the twist of ``T`` projected onto those directions, as a rigid transform (the identity
        when ``info`` is zero).
    """
    if ratio <= 0:
        return np.eye(4) if weak else T
    w, V = np.linalg.eigh(info)
    if w[-1] <= 0:
        return T if weak else np.eye(4)
    keep = V[:, (w < ratio * w[-1]) if weak else (w >= ratio * w[-1])]
    xi = np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3] / scale_m])
    xi = keep @ (keep.T @ xi)
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(xi[:3]).as_matrix()
    out[:3, 3] = xi[3:] * scale_m
    return out


class Tracker:
    """Frame-to-model tracker (see the module docstring).

    Args:
        config: tracking settings.
    Attributes:
        lost_frames: frames reported lost so far.
        lost_reasons: count per lost reason.
        consecutive_lost: lost frames since the last good one.
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        self._last: np.ndarray | None = None  # last good T_wc
        self._ref: np.ndarray | None = None  # T_wc of the frame the next one is registered to (dead reckoning)
        self._ref_input: _Input | None = None  # that frame at tracking resolution
        self._ref_gap = 1  # frames from the reference to the next frame
        self._velocity = np.eye(4)  # per-frame motion T_prev^-1 T_ref of the last two references (camera frame)
        self._keyframes: list[np.ndarray] = []
        self._since_keyframe = 0
        self._tracked = 0  # frames accepted so far
        self.consecutive_lost = 0
        self.lost_frames = 0
        self.lost_reasons: dict[str, int] = {}

    @property
    def initialised(self) -> bool:
        """A first frame has defined the world frame."""
        return self._last is not None

    @property
    def last_pose(self) -> np.ndarray:
        """float64 [4, 4] camera-to-world of the last good frame (identity before the first)."""
        return np.eye(4) if self._last is None else self._last.copy()

    def resume(self, T_wc: np.ndarray) -> None:
        """Go on from a known pose (e.g. the last mapped pose of a checkpoint): the next frame is registered to the
        model from ``T_wc`` (no velocity, no previous frame)."""
        self._last = rigid(np.asarray(T_wc, np.float64))
        self._ref, self._ref_input, self._ref_gap = self._last.copy(), None, 1
        self._velocity = np.eye(4)
        self._keyframes = [self._last.copy()]
        self._since_keyframe = 0
        self._tracked = max(self._tracked, self.config.model_warmup)

    # ------------------------------------------------------------------------------------------------------------
    def track(self, frame: Frame, raycast: ModelRaycast, refine: PoseRefiner | None = None, *,
              fine: bool = False) -> TrackResult:
        """Estimate the pose of ``frame`` against the model (``frame.T_wc`` is ignored).

        Args:
            frame: the new RGB-D frame (rgb, depth, K used).
            raycast: the map's model view (see :class:`ModelRaycast`).
            refine: a last step on a registered pose, ``refine(frame, T_wc) -> T_wc`` (the mapper's photometric
                refinement against its Gaussians); None keeps the geometric pose.
            fine: run the model stage at the tracking resolution for this frame, not at 1 / ``model_scale`` of it
                (the mapper asks for it on frames due as keyframes: the Gaussians are trained from their poses).
        Returns:
            :class:`TrackResult`; the tracker's state is updated (last pose, velocity, keyframe poses, loss counts).
        """
        t0 = time.perf_counter()
        inp = self._prepare(frame)
        if float(((inp.depth > 0) & (inp.depth < self.config.depth_max)).mean()) < self.config.min_valid_depth:
            if self._last is not None:
                self._ref_gap += 1  # the camera moved on: predict the next frame one more frame ahead
            return self._lost(NO_DEPTH, t0)
        if self._last is None:
            return self._accept(self._initial_pose(), INIT, 1.0, 0.0, t0, inp)
        model = inp.at_scale(1 if fine else self.config.model_scale)  # the model stage's resolution
        best, reason, frame_pose = self._register_candidates(inp, model, raycast, self._candidates())
        if best is None and self.consecutive_lost + 1 >= self.config.relocalise_after:
            best, reloc_reason, _ = self._register_candidates(inp, model, raycast, self._keyframe_candidates(),
                                                                  False)
            if best is not None:
                return self._accept(best.T_wc, RELOCALISED, best.fitness, best.rmse, t0, inp)
            reason = reason or reloc_reason
        if best is None:
            reckoned = self._dead_reckon(inp, frame_pose)
            return self._lost(reason or LOW_FITNESS, t0, reckoned=reckoned)
        T_wc = best.T_wc if refine is None else refine(frame, best.T_wc)
        return self._accept(T_wc, RELOCALISED if self.consecutive_lost else TRACKED, best.fitness, best.rmse, t0,
                            inp)

    # ------------------------------------------------------------------------------------------------------------
    def _prepare(self, frame: Frame) -> _Input:
        """The frame at tracking resolution: every scale-th pixel, whose centre u + 0.5 (project convention) is at
        Open3D position (u + 0.5 - 0.5) / scale."""
        s = self.config.scale
        K = np.asarray(frame.K, np.float64).copy()
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        K[:2] /= s
        depth = np.ascontiguousarray(frame.depth[::s, ::s], dtype=np.float32)
        color = np.ascontiguousarray(frame.rgb[::s, ::s], dtype=np.float32) / np.float32(255.0)
        return _Input(depth=depth, color=color, K=K)

    def _initial_pose(self) -> np.ndarray:
        p = self.config.initial_pose
        return np.eye(4) if p is None else np.asarray(p, np.float64).copy()

    def _candidates(self) -> list[np.ndarray]:
        """Predicted poses to register from: constant velocity from the reference frame (the last good one, or
        during a loss the last dead-reckoned one), and after a loss also the last good pose."""
        assert self._last is not None and self._ref is not None
        pred = rigid(self._ref @ np.linalg.matrix_power(self._velocity, self._ref_gap))
        if self.consecutive_lost == 0:
            return [pred]
        return [pred, self._last.copy()]

    def _dead_reckon(self, inp: _Input, frame_pose: np.ndarray | None) -> np.ndarray | None:
        """Carry the motion through a lost frame: when the frame stage registered it to the reference frame with
        at least ``min_fitness`` of its pixels within ``inlier_distance``, that pose becomes the reference (the
        next frame is predicted and registered from it) and is returned; else the reference stays, the prediction
        extrapolates one more frame and None is returned. Nothing is integrated from it: only a pose the model
        checks accept is."""
        c = self.config
        ref, prev = self._ref, self._ref_input
        if frame_pose is not None and ref is not None and prev is not None:
            T = invert_pose(ref) @ frame_pose
            fitness, _, _ = model_fit(inp, T, ModelView(prev.depth, prev.color), c.inlier_distance, c.depth_max)
            if fitness >= c.min_fitness:
                self._velocity = _per_frame(T, self._ref_gap)
                self._ref, self._ref_input, self._ref_gap = rigid(frame_pose), inp, 1
                return self._ref.copy()
        self._ref_gap += 1
        return None

    def _keyframe_candidates(self) -> list[np.ndarray]:
        """Older keyframe poses, most recent first (relocalisation)."""
        n = self.config.relocalise_candidates
        return [T.copy() for T in reversed(self._keyframes[-n:])]

    def _register_candidates(self, inp: _Input, model: _Input, raycast: ModelRaycast,
                             candidates: Sequence[np.ndarray], use_frame: bool = True
                             ) -> tuple[_Registration | None, str | None, np.ndarray | None]:
        """Register from each candidate pose; the best (highest fitness) that passes the checks, or the reason the
        first candidate failed; and the first candidate's pose after the frame stage (None when it had none)."""
        best: _Registration | None = None
        first_reason: str | None = None
        frame_pose: np.ndarray | None = None
        for i, T_pred in enumerate(candidates):
            reg, reason = self._register(inp, model, raycast, T_pred, use_frame)
            if i == 0:
                frame_pose = reg.T_frame
            if reason is not None:
                first_reason = first_reason or reason
                continue
            if best is None or reg.fitness > best.fitness:
                best = reg
        return best, (None if best is not None else first_reason), frame_pose

    def _register(self, inp: _Input, model: _Input, raycast: ModelRaycast, T_pred: np.ndarray,
                  use_frame: bool = True) -> tuple[_Registration, str | None]:
        """Register the frame from ``T_pred`` (``inp`` to the last good frame when ``use_frame``, then ``model``, the
        frame at the model stage's resolution, to the model ray-cast there) and check the result; returns the
        attempt and its failure (or None)."""
        c = self.config
        T_start = self._frame_to_frame(inp, T_pred) if use_frame else T_pred
        T_frame = T_start if T_start is not T_pred else None
        fail = _Registration(T_pred, 0.0, 0.0, 0.0, 0.0, T_frame)
        inp = model
        view = raycast(inp.K_project, T_start, inp.width, inp.height)
        if view.valid_fraction < c.min_model_fraction:
            return fail, EMPTY_MODEL
        warm = use_frame and self._tracked < c.model_warmup and T_start is not T_pred
        T = np.eye(4) if warm else self._model_correction(inp, view, free=use_frame and T_start is not T_pred)
        if T is None:
            return fail, LOW_FITNESS
        T_wc = T_start @ T
        fitness, rmse, ncc = model_fit(inp, T, view, c.inlier_distance, c.depth_max)
        corr = invert_pose(T_pred) @ T_wc
        reg = _Registration(T_wc, fitness, rmse, float(np.linalg.norm(corr[:3, 3])), rotation_deg(corr[:3, :3]),
                            T_frame)
        if not np.all(np.isfinite(reg.T_wc)):
            return fail, LOW_FITNESS
        if reg.correction_m > c.max_correction_m or reg.correction_deg > c.max_correction_deg:
            return reg, MOTION_JUMP
        if fitness < c.min_fitness:
            return reg, LOW_FITNESS
        if rmse > c.max_rmse:
            return reg, LARGE_RESIDUAL
        if ncc < c.min_colour_ncc:
            return reg, COLOUR_MISMATCH
        return reg, None

    def _frame_to_frame(self, inp: _Input, T_pred: np.ndarray) -> np.ndarray:
        """The pose from registering to the last good frame from ``T_pred`` (see ``TrackerConfig.frame_iterations``);
        ``T_pred`` when off, at the start, or when the solve is singular."""
        c = self.config
        prev = self._ref_input
        if not c.frame_iterations or prev is None or self._ref is None:
            return T_pred
        init = invert_pose(self._ref) @ T_pred
        T = rgbd_odometry(inp.depth, inp.color, prev.depth, prev.color, inp.K, init, c, c.frame_method,
                          c.frame_iterations)
        if T is None:
            return T_pred
        if c.frame_refine_iterations and c.constrained_ratio > 0:
            T_hybrid = rgbd_odometry(inp.depth, inp.color, prev.depth, prev.color, inp.K, T, c, "hybrid",
                                     c.frame_refine_iterations)
            if T_hybrid is not None:  # its change, in the directions point-to-plane leaves weak ...
                T_weak = T @ constrained_part(invert_pose(T) @ T_hybrid, prev.information, c.constrained_ratio,
                                              prev.scale_m, weak=True)
                # ... or all of it where it also fits the depth better (point-to-plane stopped short)
                T = T_hybrid if self._depth_cost(inp, prev, T_hybrid) < self._depth_cost(inp, prev, T_weak) else T_weak
        return self._ref @ T

    def _depth_cost(self, inp: _Input, prev: _Input, T: np.ndarray) -> float:
        """Truncated squared depth residual of the frame against ``prev`` under the source-to-target ``T``: the mean
        over the frame's valid pixels of min(d, ``inlier_distance``)^2 (d = depth difference at the projection;
        pixels that miss ``prev`` count as truncated), metres^2: the point-to-plane objective's robust form, by
        which the frame stage's two results are compared."""
        c = self.config
        fitness, rmse, _ = model_fit(inp, T, ModelView(prev.depth, prev.color), c.inlier_distance, c.depth_max)
        return fitness * rmse**2 + (1.0 - fitness) * c.inlier_distance**2

    def _model_correction(self, inp: _Input, view: ModelView, free: bool) -> np.ndarray | None:
        """Register the frame to the model view (source-to-target, float64 [4, 4]; None when singular); with
        ``free`` (the pose came from the frame stages) only the part the model view constrains is kept
        (``constrained_ratio``). During a loss a wider registration comes first (``recover_*``) and the whole
        correction is kept."""
        c = self.config
        if self.consecutive_lost:
            wide = dataclasses.replace(c, depth_outlier_trunc=c.recover_outlier_trunc)
            T0 = rgbd_odometry(inp.depth, inp.color, view.depth, view.color, inp.K, np.eye(4), wide,
                               c.recover_method, c.recover_iterations)
            if T0 is None:
                return None
            T = rgbd_odometry(inp.depth, inp.color, view.depth, view.color, inp.K, T0, c)
            return T0 if T is None else T
        T = rgbd_odometry(inp.depth, inp.color, view.depth, view.color, inp.K, np.eye(4), c)
        if T is None or not free or c.constrained_ratio <= 0:
            return T
        valid = view.depth[view.depth > 0]
        s = float(np.median(valid))
        return constrained_part(T, point_to_plane_information(view.depth, inp.K, s), c.constrained_ratio, s)

    def _accept(self, T_wc: np.ndarray, reason: str, fitness: float, rmse: float, t0: float,
                inp: _Input | None = None) -> TrackResult:
        c = self.config
        T_wc = rigid(T_wc)
        self._tracked += 1
        if self._ref is not None:
            self._velocity = _per_frame(invert_pose(self._ref) @ T_wc, self._ref_gap)
        else:
            self._velocity = np.eye(4)  # at the start (or after a resume) the motion is unknown
        self._last = T_wc.copy()
        self._ref, self._ref_input, self._ref_gap = T_wc.copy(), inp, 1
        self.consecutive_lost = 0
        if not self._keyframes or self._since_keyframe + 1 >= c.keyframe_every:
            self._keyframes.append(T_wc.copy())
            self._keyframes = self._keyframes[-c.max_keyframes:]
            self._since_keyframe = 0
        else:
            self._since_keyframe += 1
        return TrackResult(T_wc.copy(), True, reason, fitness, rmse, 1e3 * (time.perf_counter() - t0))

    def _lost(self, reason: str, t0: float, fitness: float = 0.0, rmse: float = 0.0,
              reckoned: np.ndarray | None = None) -> TrackResult:
        self.consecutive_lost += 1
        self.lost_frames += 1
        self.lost_reasons[reason] = self.lost_reasons.get(reason, 0) + 1
        return TrackResult(self.last_pose, False, reason, fitness, rmse, 1e3 * (time.perf_counter() - t0),
                           reckoned)
