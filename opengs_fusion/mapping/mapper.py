"""The online mapper: ``Mapper.step(frame)`` (paper Sec. III-C; docs/design.md pipeline steps 2-6).

Per frame: TSDF fusion. Per keyframe: 2D regions (when a semantic extractor is set), densification from the
downsampled depth with G-ICP covariances, TSDF gating and overlap rejection, semantic fusion (eq. 4) of every gated
back-projected point into its voxel, optimisation of the Gaussians with the GS-ICP loss on the new keyframe and on
random keyframes of the window, and pruning by voxel TSDF, opacity and size. Poses come from the dataset.

The mapper is synchronous and thread-agnostic: a viewer runs it in a background thread and reads the map through
``HybridMap.snapshot()``; every write happens under the map's lock, one optimisation iteration at a time.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import time
from collections.abc import Callable

import numpy as np
import torch

from opengs_fusion.datasets.base import Frame
from opengs_fusion.map.gaussians import AdamConfig, GaussianMap
from opengs_fusion.map.hybrid import HybridMap
from opengs_fusion.map.snapshot import KeyframeInfo
from opengs_fusion.map.tsdf import TSDFConfig, VoxelLookup
from opengs_fusion.mapping.densify import (
    SampledPoints,
    backproject,
    count_in,
    gicp_covariances,
    overlap_mask,
    per_voxel_cap,
    snap_to_surface,
)
from opengs_fusion.mapping.keyframe_poses import KeyframePoseConfig, KeyframePoses
from opengs_fusion.mapping.losses import mapping_loss
from opengs_fusion.mapping.pose_log import PoseLog
from opengs_fusion.render.api import Camera, RasterSettings
from opengs_fusion.semantics.base import RegionExtractor, RegionSet
from opengs_fusion.tracking.tracker import NO_DEPTH, Tracker, TrackerConfig, TrackResult

log = logging.getLogger(__name__)

NO_DEPTH_WARNINGS: int = 3
"""Frames without depth to fuse that are logged one by one; later ones are only counted (``Mapper.lost_reasons``)."""


@dataclasses.dataclass
class MapperConfig:
    """Mapper settings (the measurements behind the assumed defaults: docs/decisions.md, "Mapping").

    Attributes:
        tsdf: TSDF settings (paper: voxel 0.05 m, truncation 0.07 m).
        keyframe_every: a keyframe every N frames (paper: 10 on Replica-like data, 8 on ScanNet-like data).
        keyframe_translation: also a keyframe when the camera moved this far since the last one (metres;
            assumption: 0.5; 0.3 gave +0.3 dB at 1.6x the cost).
        keyframe_rotation_deg: ... or turned this much (degrees; assumption: 30).
        downsample: densify from every k-th pixel (docs/design.md: 8-10; assumption: 4, which 320x240 input needs
            for detail).
        knn: neighbours for the G-ICP covariance (GS-ICP: 10).
        knn_radius: only neighbours within this many sampling footprints (z x stride / fx) shape a Gaussian, so a
            silhouette Gaussian is not stretched across a depth gap (assumption: 2.5; None = plain kNN as GS-ICP).
        edge_step: sample every ``edge_step``-th pixel within a band around depth discontinuities, so silhouettes
            get smaller Gaussians (assumption: 2; None = off).
        edge_threshold: a jump between neighbouring pixels above this is a depth discontinuity (metres;
            assumption: 0.05 = one voxel).
        edge_band: half-width of that band in pixels (None = downsample // 2 + 1).
        scale_shrink: divide the initial std-devs by max(2 z^1.5, 1) as GS-ICP does (assumption: off; with our
            sparser sampling the shrunk Gaussians leave most pixels uncovered).
        scale_factor: multiplies the initial std-devs after any shrink (assumption: 1.0 = as G-ICP gives them).
        min_scale: smallest initial std-dev, metres (assumption: 1 mm; the surface-normal axis is clamped to it).
        init_opacity: opacity of new Gaussians (paper: 0.5).
        tsdf_gating: gate new Gaussians by the TSDF (paper; ablation switch).
        tsdf_trilinear: read the TSDF for gating and pruning by trilinear interpolation instead of the nearest voxel
            centre (assumption: on; nearest-voxel values reject most points of thin or small objects).
        gamma: gate |phi| <= gamma, metres (assumption: 0.5 x truncation; None = that).
        gate_snap: a candidate that fails the gate but has a TSDF zero crossing within one truncation along its
            camera ray is moved onto it instead of dropped (assumption: on; such points are mostly sensor noise).
        w_min: gate on the voxel's TSDF weight >= w_min (assumption: 1, i.e. observed; the keyframe's own frame is
            fused first).
        overlap_radius: reject a new Gaussian when an existing centre is this close (metres; assumption:
            0.02 = 0.4 voxel; None = voxel / 2).
        max_per_voxel: at most M Gaussians per voxel (assumption: 16).
        prune_theta: prune Gaussians in voxels whose TSDF < theta (assumption: -truncation / 2; None = that).
        prune_min_opacity: prune below this opacity (docs/design.md: 0.005; assumption: 0.1, so that a nearly
            transparent Gaussian does not block densification of the hole it leaves).
        prune_max_scale: prune Gaussians whose largest std-dev exceeds this (metres; assumption: 0.3).
        iters_new: optimisation iterations on the new keyframe (assumption: 10).
        iters_window: further iterations on random keyframes of the window (assumption: 24; 30 gains 0.2 dB for
            16 % more time).
        window_size: the window is the last W keyframes; None = all keyframes so far (assumption: None, random past
            keyframes as MonoGS; a short window lets older views drift).
        window_scale: the window iterations render at 1 / window_scale of the keyframe resolution against
            block-averaged targets (assumption: 1 = full resolution; 2 is 3x cheaper but costs 1.4 dB).
        adam: learning rates (GS-ICP's).
        random_background: render each optimisation iteration over a random background colour (assumption: off;
            it raises opacity but costs PSNR and normalised depth error).
        depth_mode: rendered depth of the depth loss (``RasterSettings.depth_mode``): "center" = camera z of each
            mean (paper eq. 2 as 3DGS-SLAM systems implement it), "planar" = each splat's depth at the pixel
            (assumption: "planar"; lower depth error at the same PSNR).
        loss_l1, loss_ssim, loss_depth, depth_div: the GS-ICP loss 0.8 L1 + 0.2 (1-SSIM) + w L1(depth / 10)
            (paper / GS-ICP: w = 0.1; assumption: w = 5.0, which holds the opacity up so eq. 2 depth is right).
        loss_alpha: weight of an extra opacity term, the mean of (1 - alpha) over pixels with depth (not in the
            paper; assumption: 0 = off).
        render_backend: rasteriser backend ("auto" = gsplat on CUDA, the C++ one on CPU, torch as fallback).
        semantic_downsample: pixel stride of the points whose embeddings are fused (None = ``downsample``).
        refine_iterations: iterations of the optional global refinement over all keyframes after the last frame
            (paper follows MonoGS/GSFusion; assumption: 0 = off).
        poses: "dataset" = use each frame's pose; "track" = estimate every pose with the tracking stage
            (:class:`~opengs_fusion.tracking.tracker.Tracker`, frame-to-model against this map). A frame without a
            pose (``T_wc`` None) is tracked either way. A frame the tracker reports lost is not integrated and adds
            no Gaussians.
        tracker: tracking settings (used when tracking).
        keyframe_poses: refinement of tracked keyframes' poses during the optimisation
            (:class:`~opengs_fusion.mapping.keyframe_poses.KeyframePoseConfig`).
        seed: seed of the keyframe sampling (0; determinism, resumable runs).
        device: torch device for the Gaussians ("cpu"; "cuda" where available).
    """

    tsdf: TSDFConfig = dataclasses.field(default_factory=TSDFConfig)
    keyframe_every: int = 10
    keyframe_translation: float = 0.5
    keyframe_rotation_deg: float = 30.0
    downsample: int = 4
    knn: int = 10
    knn_radius: float | None = 2.5
    edge_step: int | None = 2
    edge_threshold: float = 0.05
    edge_band: int | None = None
    scale_shrink: bool = False
    scale_factor: float = 1.0
    min_scale: float = 1e-3
    init_opacity: float = 0.5
    tsdf_gating: bool = True
    tsdf_trilinear: bool = True
    gamma: float | None = None
    gate_snap: bool = True
    w_min: float = 1.0
    overlap_radius: float | None = 0.02
    max_per_voxel: int = 16
    prune_theta: float | None = None
    prune_min_opacity: float = 0.1
    prune_max_scale: float = 0.3
    iters_new: int = 10
    iters_window: int = 24
    window_size: int | None = None
    window_scale: int = 1
    adam: AdamConfig = dataclasses.field(default_factory=AdamConfig)
    random_background: bool = False
    depth_mode: str = "planar"
    loss_l1: float = 0.8
    loss_ssim: float = 0.2
    loss_depth: float = 5.0
    depth_div: float = 10.0
    loss_alpha: float = 0.0
    render_backend: str = "auto"
    semantic_downsample: int | None = None
    refine_iterations: int = 0
    poses: str = "dataset"
    tracker: TrackerConfig = dataclasses.field(default_factory=TrackerConfig)
    keyframe_poses: KeyframePoseConfig = dataclasses.field(default_factory=KeyframePoseConfig)
    seed: int = 0
    device: str = "cpu"

    @property
    def gamma_m(self) -> float:
        return self.gamma if self.gamma is not None else 0.5 * self.tsdf.truncation

    @property
    def overlap_m(self) -> float:
        return self.overlap_radius if self.overlap_radius is not None else 0.5 * self.tsdf.voxel_size

    @property
    def theta_m(self) -> float:
        return self.prune_theta if self.prune_theta is not None else -0.5 * self.tsdf.truncation

    @staticmethod
    def for_format(fmt: str, **overrides: object) -> MapperConfig:
        """Defaults per dataset family: keyframe every 8 frames on ScanNet-like data, 10 elsewhere (paper).

        7-Scenes: its colour and depth cameras are not registered (no calibration between them is published), so the
        tracker uses geometry only (``TrackerConfig`` with no hybrid refinement and the whole model correction,
        ``constrained_ratio`` 0): with colour the sample's ATE rose from 3.2 to 4.0 cm (docs/decisions.md).
        """
        cfg = MapperConfig(keyframe_every=8 if fmt in ("scannet", "tum", "7scenes") else 10)
        if fmt == "7scenes":
            cfg = dataclasses.replace(cfg, tracker=TrackerConfig(frame_refine_iterations=(), constrained_ratio=0.0))
        return dataclasses.replace(cfg, **overrides)


@dataclasses.dataclass
class StepInfo:
    """What one ``step`` did.

    Attributes:
        frame_index: source index of the frame. keyframe: whether it became a keyframe.
        added: Gaussians added. pruned: Gaussians pruned. rejected_gate / rejected_overlap: candidates rejected.
        snapped: candidates that failed the gate and were moved onto the TSDF surface instead.
        semantic_points: points fused into semantic voxels. loss: last optimisation loss (nan if none).
        seconds: wall time of the step by phase (track, tsdf, semantics, densify, optimise, prune).
        tracking: the tracking result when the pose was estimated (None with dataset poses).
        lost: nothing was integrated or added: the tracker lost the frame (``tracking.reason`` says why), or the
            frame had no valid depth to fuse (counted as "no depth" in ``Mapper.lost_reasons``, with dataset poses too).
        T_wc: the camera-to-world pose the frame was mapped with (None when lost).
        hurried: the step was asked to hurry (a live source behind the camera): a keyframe skipped its window
            iterations.
    """

    frame_index: int
    keyframe: bool
    added: int = 0
    pruned: int = 0
    rejected_gate: int = 0
    rejected_overlap: int = 0
    snapped: int = 0
    semantic_points: int = 0
    loss: float = float("nan")
    seconds: dict[str, float] = dataclasses.field(default_factory=dict)
    tracking: TrackResult | None = None
    lost: bool = False
    T_wc: np.ndarray | None = None
    hurried: bool = False


class Mapper:
    """Builds a :class:`HybridMap` from posed RGB-D frames.

    Args:
        config: mapper settings.
        semantics: a region extractor (oracle, ONNX CLIP+SAM, ...) or None for geometry only.
        hybrid_map: map to extend (e.g. loaded from a checkpoint); a new one otherwise.
    """

    def __init__(
        self,
        config: MapperConfig | None = None,
        semantics: RegionExtractor | None = None,
        hybrid_map: HybridMap | None = None,
    ) -> None:
        self.config = config or MapperConfig()
        self.semantics = semantics
        self.map = hybrid_map or HybridMap(self.config.tsdf, self.config.device)
        self.rng = np.random.default_rng(self.config.seed)
        self.frames_seen = 0
        self._last_kf_pose: np.ndarray | None = None
        self._since_kf = 0
        self._targets: dict[tuple[int, int], tuple[Camera, torch.Tensor | np.ndarray, torch.Tensor]] = {}
        self.skipped_iterations = 0  # optimisation iterations skipped for a non-finite loss
        self.tracker: Tracker | None = None  # created on the first frame that is tracked
        self.keyframe_poses = KeyframePoses(self.config.keyframe_poses)
        self.trajectory = PoseLog()  # (timestamp s, T_wc) of every mapped frame, the pose it was fused with
        self._keyframe_rows: dict[int, int] = {}  # keyframe index -> the trajectory row of its frame
        self.lost_frames = 0
        self.lost_reasons: dict[str, int] = {}
        # called between two optimisation iterations (None = nothing): a live source integrates the frames that
        # arrived meanwhile (``integrate_only``), so a keyframe's optimisation does not hold the TSDF up
        self.interleave: Callable[[], None] | None = None

    # ------------------------------------------------------------------------------------------------------------
    def step(self, frame: Frame, *, hurry: bool = False) -> StepInfo:
        """Process one frame: its pose (the dataset's, or tracked), TSDF fusion; on keyframes densify, fuse
        semantics, optimise, prune. A lost frame returns ``StepInfo.lost`` and changes nothing in the map.

        ``hurry`` (a live source whose backlog grows): a keyframe runs only its ``iters_new`` iterations on itself,
        not the ``iters_window`` iterations on past keyframes, so the mapper catches up with the camera."""
        frame, info = self._pose_and_fuse(frame, hurry)
        if info.lost:
            return info
        info.keyframe = self._is_keyframe(frame)
        if not info.keyframe:
            self._since_kf += 1
            return info
        self._since_kf = 1
        self._last_kf_pose = frame.T_wc.copy()
        self._keyframe(frame, info)
        return info

    def integrate_only(self, frame: Frame) -> StepInfo:
        """A frame that arrived while a keyframe is being optimised (``interleave``, a live source behind the
        camera): its pose and TSDF fusion only, never a keyframe; it counts as a non-keyframe, so the next
        :meth:`step` takes a keyframe when one is due."""
        frame, info = self._pose_and_fuse(frame, True)
        if not info.lost:
            self._since_kf += 1
        return info

    def _pose_and_fuse(self, frame: Frame, hurry: bool) -> tuple[Frame, StepInfo]:
        """Validate, pose (tracked when needed) and TSDF-fuse the frame, record it in the trajectory: (the posed
        frame, its StepInfo with ``keyframe`` False); a lost frame changes nothing (``info.lost``)."""
        frame.validate(f"frame {frame.index}")
        t0 = time.perf_counter()
        tracking = self._track(frame) if self.tracks(frame) else None
        if tracking is not None:
            if not tracking.ok:
                return frame, self._lost(frame, tracking.reason, {"track": tracking.ms / 1e3}, tracking, hurry)
            frame = dataclasses.replace(frame, T_wc=tracking.T_wc)
        if self.map.fusable_pixels(frame.depth) == 0:  # e.g. all-zero depth, or depth in the wrong units
            return frame, self._lost(frame, NO_DEPTH, {"track": time.perf_counter() - t0}, tracking, hurry)
        t1 = time.perf_counter()
        self.map.integrate(frame.depth, frame.K, frame.T_wc, frame.rgb)
        secs = {"track": t1 - t0, "tsdf": time.perf_counter() - t1}
        self.frames_seen += 1
        self.trajectory.append((float(frame.timestamp), frame.T_wc.copy()))
        return frame, StepInfo(frame_index=frame.index, keyframe=False, seconds=secs, tracking=tracking,
                               T_wc=frame.T_wc.copy(), hurried=hurry)

    def _lost(self, frame: Frame, reason: str, seconds: dict[str, float], tracking: TrackResult | None,
              hurry: bool) -> StepInfo:
        """Count a frame that changes nothing in the map (a tracking loss, or no depth to fuse) under ``reason``;
        the first few "no depth" frames are logged with their median depth (wrong units look like this)."""
        self.frames_seen += 1  # seen (a resumed run skips it), not mapped
        self.lost_frames += 1
        self.lost_reasons[reason] = self.lost_reasons.get(reason, 0) + 1
        if reason == NO_DEPTH and self.lost_reasons[reason] <= NO_DEPTH_WARNINGS:
            valid = frame.depth[frame.depth > 0]
            log.warning("frame %d: no depth to fuse (%s; the TSDF fuses depth nearer than %g m): skipped%s",
                        frame.index, f"median {float(np.median(valid)):.3g} m: check the depth units" if valid.size
                        else "all zero", self.map.tsdf.config.depth_max,
                        "; further such frames are counted, not logged" if self.lost_reasons[reason] ==
                        NO_DEPTH_WARNINGS else "")
        return StepInfo(frame_index=frame.index, keyframe=False, seconds=seconds, tracking=tracking, lost=True,
                        hurried=hurry)

    def trajectory_estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """The best pose of every mapped frame: (timestamps float64 [N] s, camera-to-world float64 [N, 4, 4]).

        A keyframe has its refined pose; a frame between two keyframes is moved by their corrections
        (T_refined T_fused^-1, world side) blended by its position between them (rotation slerp, translation
        lerp), so the refinement adds no jumps at keyframes; frames after the last keyframe take its correction.
        With dataset poses this is ``trajectory`` itself."""
        from scipy.spatial.transform import Rotation, Slerp

        ts, poses = self.trajectory.timestamps(), self.trajectory.poses()
        if not any(self.keyframe_poses.refines(k) for k in self._keyframe_rows):
            return ts, poses
        rows, C = self._corrections(poses)
        out = poses.copy()
        for j, r0 in enumerate(rows):
            r1 = rows[j + 1] if j + 1 < len(rows) else len(poses)
            if j + 1 == len(rows) or r1 - r0 <= 1:
                out[r0:r1] = C[j] @ poses[r0:r1]
                continue
            a = (np.arange(r0, r1) - r0) / (r1 - r0)
            R = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([C[j][:3, :3], C[j + 1][:3, :3]])))(a).as_matrix()
            B = np.tile(np.eye(4), (r1 - r0, 1, 1))
            B[:, :3, :3] = R
            B[:, :3, 3] = (1 - a)[:, None] * C[j][:3, 3] + a[:, None] * C[j + 1][:3, 3]
            out[r0:r1] = B @ poses[r0:r1]
        return ts, out

    def _corrections(self, poses: np.ndarray) -> tuple[list[int], list[np.ndarray]]:
        """(trajectory rows of the keyframes, ascending; each one's correction T_keyframe T_fused^-1, float64
        [4, 4], the identity for keyframes that are not refined)."""
        items = sorted((r, k) for k, r in self._keyframe_rows.items() if r < len(poses))
        with self.map.read() as m:
            C = [m.keyframes[k].T_wc @ np.linalg.inv(poses[r]) if self.keyframe_poses.refines(k) else np.eye(4)
                 for r, k in items]
        return [r for r, _ in items], C

    def tracks(self, frame: Frame) -> bool:
        """Whether this frame's pose comes from the tracker (``poses="track"`` or no pose)."""
        return self.config.poses == "track" or frame.T_wc is None

    def _track(self, frame: Frame) -> TrackResult:
        if self.tracker is None:
            self.tracker = Tracker(self.config.tracker)
            if self.trajectory:  # resumed from a checkpoint: go on from the last mapped pose
                self.tracker.resume(self.trajectory[-1][1])
        photo = self.config.tracker.photometric
        refine = self._refine_photometric if photo.iterations > 0 and len(self.map.gaussians) > 0 else None
        # a frame due as a keyframe by count gets the tracker's full-resolution model stage: its pose trains Gaussians
        return self.tracker.track(frame, self.map.raycast, refine, fine=self._keyframe_due())

    def _refine_photometric(self, frame: Frame, T_wc: np.ndarray) -> np.ndarray:
        """The tracker's photometric step: the pose refined against the map's Gaussians (a read snapshot)."""
        from opengs_fusion.tracking.photometric import refine_pose

        with self.map.read() as m:
            g = {k: v.detach() for k, v in m.gaussians.activated().items()}
        T, _, _ = refine_pose(g, frame.rgb, frame.depth, frame.K, T_wc, self.config.tracker.photometric)
        return T

    def _keyframe_due(self) -> bool:
        """The next frame is a keyframe by count (the first one, or ``keyframe_every`` frames since the last)."""
        return self._last_kf_pose is None or self._since_kf >= self.config.keyframe_every

    def _is_keyframe(self, frame: Frame) -> bool:
        c = self.config
        if self._keyframe_due():
            return True
        d = frame.T_wc[:3, 3] - self._last_kf_pose[:3, 3]
        R = self._last_kf_pose[:3, :3].T @ frame.T_wc[:3, :3]
        ang = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))
        return bool(np.linalg.norm(d) > c.keyframe_translation or ang > c.keyframe_rotation_deg)

    def _keyframe(self, frame: Frame, info: StepInfo) -> None:
        """Paper Sec. III-C on a keyframe: densify from its depth, TSDF gate, semantic fusion (eq. 4), add
        Gaussians, optimise on the new keyframe then the window, prune."""
        t = time.perf_counter()
        regions = self.semantics.extract(frame) if self.semantics is not None else None
        info.seconds["semantics"] = time.perf_counter() - t
        if info.tracking is not None and self.keyframe_poses.config.enabled and self._keyframe_rows:
            # start from the last keyframe's correction: the map's frame near here, not the tracker's
            _, C = self._corrections(self.trajectory.poses())
            frame = dataclasses.replace(frame, T_wc=C[-1] @ frame.T_wc)
        kf_index = self.map.add_keyframe(_keyframe_record(frame, regions))
        self._keyframe_rows[kf_index] = len(self.trajectory) - 1
        if info.tracking is not None:
            self.keyframe_poses.add(kf_index)

        t = time.perf_counter()
        pts = self._densify_samples(frame)
        look, gate = self._tsdf_gate(pts.points)
        if regions is not None:
            info.semantic_points = self._fuse_semantics(frame, regions, pts, gate)
        info.snapped = self._snap_to_surface(frame, pts, look, gate)
        info.rejected_gate = int((~gate).sum())
        info.added, info.rejected_overlap = self._add_gaussians(frame, pts, gate, kf_index)
        info.seconds["densify"] = time.perf_counter() - t

        t = time.perf_counter()
        keyframes, scales = self._schedule(kf_index)
        if info.hurried:
            keyframes, scales = keyframes[: self.config.iters_new], scales[: self.config.iters_new]
        info.loss = self.optimise(keyframes, scales)
        info.seconds["optimise"] = time.perf_counter() - t

        t = time.perf_counter()
        info.pruned = self.prune()
        info.seconds["prune"] = time.perf_counter() - t

    def _densify_samples(self, frame: Frame, step: int | None = None) -> SampledPoints:
        """Back-project every ``step``-th pixel of the keyframe's depth (default ``downsample``, plus the finer
        ``edge_step`` samples along depth discontinuities) to world points."""
        c = self.config
        if step is not None:
            return backproject(frame.depth, frame.rgb, frame.K, frame.T_wc, step)
        return backproject(frame.depth, frame.rgb, frame.K, frame.T_wc, c.downsample, edge_step=c.edge_step,
                           edge_threshold=c.edge_threshold, edge_band=c.edge_band)

    def _tsdf_gate(self, points: np.ndarray) -> tuple[VoxelLookup, np.ndarray]:
        """The TSDF gate: (lookup at ``points`` (float [P, 3], world metres), bool [P] |phi| <= gamma and weight >=
        w_min; all True when gating is off)."""
        c = self.config
        look = self.map.lookup(points, interpolate=c.tsdf_trilinear)
        if not c.tsdf_gating:
            return look, np.ones(len(points), bool)
        return look, (np.abs(look.tsdf) <= c.gamma_m) & (look.weight >= c.w_min)

    def _fuse_semantics(self, frame: Frame, regions: RegionSet, pts: SampledPoints, gate: np.ndarray) -> int:
        """Eq. (4): every gated point of the regular grid carries its pixel's region embedding into its voxel (the
        extra edge samples sit on silhouettes, where a region's pixels are the least reliable). Returns the number
        of points fused."""
        c = self.config
        on_grid = _on_grid(pts.v, pts.u, c.downsample)
        sp, sgate = pts.select(on_grid), gate[on_grid]
        if c.semantic_downsample is not None and c.semantic_downsample != c.downsample:
            sp = self._densify_samples(frame, c.semantic_downsample)
            sgate = self._tsdf_gate(sp.points)[1]
        ok, rows = regions.pixel_regions(sp.v[sgate], sp.u[sgate])
        vox = self.map.voxel_ids(sp.points[sgate][ok])
        self.map.fuse_region_semantics(vox, rows, regions.confidences[rows], regions.embeddings)
        return int(ok.sum())

    def _snap_to_surface(self, frame: Frame, pts: SampledPoints, look: VoxelLookup, gate: np.ndarray) -> int:
        """Move observed points that fail the gate onto a TSDF zero crossing within one truncation along their
        camera ray (``gate_snap``; after semantic fusion, which reads the measured points only). Updates ``pts``
        (points, z) and ``gate`` in place; returns the number snapped."""
        c = self.config
        if not (c.tsdf_gating and c.gate_snap):
            return 0
        off = np.flatnonzero(~gate & (look.weight >= c.w_min))
        if not off.size:
            return 0
        snapped, ok = snap_to_surface(functools.partial(self.map.lookup, interpolate=c.tsdf_trilinear),
                                      pts.points[off], frame.T_wc[:3, 3], c.tsdf.truncation, c.tsdf.voxel_size / 5,
                                      c.w_min)
        idx = off[ok]
        pts.points[idx] = snapped[ok]
        pts.z[idx] = ((snapped[ok] - frame.T_wc[:3, 3]) @ frame.T_wc[:3, :3])[:, 2].astype(np.float32)
        gate[idx] = True
        return int(idx.size)

    def _add_gaussians(self, frame: Frame, pts: SampledPoints, gate: np.ndarray, kf_index: int) -> tuple[int, int]:
        """Add a Gaussian for each gated point that no existing centre overlaps and whose voxel is not full, shaped
        by its G-ICP covariance. Returns (added, rejected by overlap or the per-voxel cap)."""
        c = self.config
        cand = pts.select(gate)
        R, s = self._gicp_shapes(frame, pts)
        with self.map.read() as m:
            existing = m.gaussians.means.detach().cpu().numpy().astype(np.float64)
            existing_vox = m.gaussians.voxel_ids.cpu().numpy()
        vox = self.map.voxel_ids(cand.points)
        keep = overlap_mask(cand.points, existing, c.overlap_m)
        keep &= per_voxel_cap(vox, count_in(existing_vox, vox), c.max_per_voxel)
        if keep.any():
            self.map.add_gaussians(
                means=cand.points[keep].astype(np.float32),
                quats=_rotmats_to_quats(R[gate][keep]),
                scales=s[gate][keep],
                opacities=np.full(int(keep.sum()), c.init_opacity, np.float32),
                colors=cand.colors[keep],
                voxel_ids=vox[keep],
                keyframe=kf_index,
            )
        return int(keep.sum()), int((~keep).sum())

    def _gicp_shapes(self, frame: Frame, pts: SampledPoints) -> tuple[np.ndarray, np.ndarray]:
        """G-ICP (rotations [P, 3, 3], std-devs [P, 3] metres) of all sampled points, from their neighbours among
        all of them (denser support than the gate), footprint-limited when ``knn_radius`` is set."""
        c = self.config
        near: dict = {}
        if c.knn_radius is not None:
            near = {"footprint": pts.footprint(frame.K[0, 0]), "radius": c.knn_radius,
                    "camera_center": frame.T_wc[:3, 3]}
        return gicp_covariances(pts.points, pts.z, c.knn, shrink=c.scale_shrink, min_scale=c.min_scale,
                                factor=c.scale_factor, **near)

    def _schedule(self, kf_index: int) -> tuple[list[int], list[int]]:
        """(keyframe, render scale) per iteration: ``iters_new`` on the new keyframe at full resolution, then
        ``iters_window`` on random keyframes of the window at 1 / ``window_scale``."""
        c = self.config
        n = len(self.map.keyframes)
        window = list(range(0 if c.window_size is None else max(0, n - c.window_size), n))
        keyframes = [kf_index] * c.iters_new + [int(self.rng.choice(window)) for _ in range(c.iters_window)]
        return keyframes, [1] * c.iters_new + [c.window_scale] * c.iters_window

    # ------------------------------------------------------------------------------------------------------------
    def optimise(self, keyframe_indices: list[int], scales: list[int] | None = None) -> float:
        """One Adam iteration per listed keyframe (GS-ICP loss); returns the last loss.

        Args:
            keyframe_indices: keyframe of each iteration.
            scales: per iteration, render at 1 / scale of the keyframe resolution (None = all full resolution).
        """
        from opengs_fusion.render.rasterize import render

        c = self.config
        m = self.map
        loss_v = float("nan")
        base_settings = RasterSettings(depth_mode=c.depth_mode)
        for i, k in enumerate(keyframe_indices):
            cam, gt_c, gt_d = self._target(k, 1 if scales is None else int(scales[i]))
            with m.mutate():
                if len(m.gaussians) == 0:
                    return loss_v
                a = m.trainable_gaussians()
                settings = base_settings
                if c.random_background:
                    settings = dataclasses.replace(settings, background=tuple(float(x) for x in self.rng.random(3)))
                refined = self.keyframe_poses.refines(k)
                if refined:
                    a["quats"].retain_grad()  # the pose step reads the loss gradients of means and rotations
                out = render(a["means"], a["quats"], a["scales"], a["opacities"], a["colors"], cam, settings,
                             backend=c.render_backend)
                loss = mapping_loss(out.color, out.depth, gt_c.to(out.color.device), gt_d.to(out.color.device),
                                    c.loss_l1, c.loss_ssim, c.loss_depth, c.depth_div)
                if c.loss_alpha > 0:
                    valid = gt_d.to(out.alpha.device) > 0
                    loss = loss + c.loss_alpha * (1.0 - out.alpha)[valid].mean()
                if not bool(torch.isfinite(loss)):
                    # never let one bad iteration poison the map: skip the update, the next prune drops bad rows
                    self.skipped_iterations += 1
                    log.warning("keyframe %d: non-finite mapping loss, update skipped (%d so far)", k,
                                self.skipped_iterations)
                    continue
                loss.backward()
                if refined:
                    T_wc = self.keyframe_poses.step(k, m.keyframes[k].T_wc, a["means"].detach(), a["quats"].detach(),
                                                    a["means"].grad, a["quats"].grad)
                    m.set_keyframe_pose(k, T_wc)
                m.adam_step(c.adam)
                loss_v = float(loss.detach())
            if self.interleave is not None:
                self.interleave()
        return loss_v

    def _target(self, k: int, scale: int) -> tuple[Camera, torch.Tensor, torch.Tensor]:
        """Camera and float32 targets (rgb [h, w, 3] in [0, 1], depth [h, w] metres) of keyframe k at 1 / scale.

        Cached per (keyframe, scale) (a keyframe's images never change; a refined keyframe's camera is made from
        its current pose on every call). At full resolution the cache holds the
        map's own uint8 colour and float32 depth arrays (no copy) and the colour is made float per call: a float32
        copy of every keyframe's colour grew with the map at four times the size of its images (issue 15's soak)."""
        key = (k, scale)
        hit = self._targets.get(key)
        if hit is None:
            hit = self._targets[key] = self._make_target(k, scale)
        cam, rgb, depth = hit
        if self.keyframe_poses.refines(k):  # its pose moves: the camera is made from the current one
            with self.map.read() as m:
                T_cw = np.linalg.inv(m.keyframes[k].T_wc)
            cam = dataclasses.replace(cam, T_cw=torch.from_numpy(T_cw).float())
        if isinstance(rgb, np.ndarray):  # uint8, the map's own array: the same float32 values as a cached copy
            rgb = torch.from_numpy(rgb.astype(np.float32) / 255.0)
        return cam, rgb, depth

    def _make_target(self, k: int, scale: int) -> tuple[Camera, torch.Tensor | np.ndarray, torch.Tensor]:
        from opengs_fusion.render.rasterize import camera_from

        with self.map.read() as m:
            kf = m.keyframes[k]
        if scale == 1:
            return (camera_from(kf.K, kf.T_wc, kf.width, kf.height), kf.rgb,
                    torch.from_numpy(np.ascontiguousarray(kf.depth, dtype=np.float32)))
        rgb = kf.rgb.astype(np.float32) / 255.0
        K, rgb_s, depth_s = downscale_target(kf.K, rgb, kf.depth, scale)
        return (camera_from(K, kf.T_wc, depth_s.shape[1], depth_s.shape[0]), torch.from_numpy(rgb_s),
                torch.from_numpy(depth_s))

    def prune(self) -> int:
        """Remove Gaussians behind surfaces (voxel TSDF < theta), nearly transparent, oversized or non-finite."""
        c = self.config
        with self.map.mutate() as m:
            if len(m.gaussians) == 0:
                return 0
            means, opacity, max_scale, finite = _prune_inputs(m.gaussians)
            if not finite.all():
                log.warning("pruning %d Gaussians with non-finite parameters", int((~finite).sum()))
                means = np.where(finite[:, None], means, 0.0)
            look = m.lookup(means, interpolate=c.tsdf_trilinear)
            behind = look.observed & (look.tsdf < c.theta_m)
            bad = behind | (opacity < c.prune_min_opacity) | (max_scale > c.prune_max_scale) | ~finite
            return m.keep_gaussians(~bad)

    def refine(self, iterations: int | None = None) -> float:
        """Global refinement over all keyframes after the last frame (random keyframe per iteration)."""
        n = self.config.refine_iterations if iterations is None else iterations
        if n <= 0 or not self.map.keyframes:
            return float("nan")
        sched = [int(self.rng.integers(len(self.map.keyframes))) for _ in range(n)]
        loss = self.optimise(sched)
        self.prune()
        return loss

    # ------------------------------------------------------------------------------------------------------------
    def state(self) -> dict[str, object]:
        """Mapper-private state for checkpoints (rng, keyframe bookkeeping)."""
        return {
            "rng": self.rng.bit_generator.state,
            "frames_seen": self.frames_seen,
            "since_kf": self._since_kf,
            "last_kf_pose": None if self._last_kf_pose is None else self._last_kf_pose.tolist(),
            "trajectory": [[t, T.tolist()] for t, T in self.trajectory],
            "lost_frames": self.lost_frames,
            "lost_reasons": dict(self.lost_reasons),
            "keyframe_rows": [[k, r] for k, r in self._keyframe_rows.items()],
            "refined_keyframes": self.keyframe_poses.refined(),
        }

    def load_state(self, state: dict[str, object]) -> None:
        self.rng.bit_generator.state = state["rng"]  # type: ignore[assignment]
        self.frames_seen = int(state["frames_seen"])  # type: ignore[arg-type]
        self._since_kf = int(state["since_kf"])  # type: ignore[arg-type]
        lp = state.get("last_kf_pose")
        self._last_kf_pose = None if lp is None else np.asarray(lp, np.float64)
        traj = state.get("trajectory", [])
        self.trajectory = PoseLog((float(t), np.asarray(T, np.float64)) for t, T in traj)  # type: ignore[union-attr]
        self.lost_frames = int(state.get("lost_frames", 0))  # type: ignore[arg-type]
        self.lost_reasons = dict(state.get("lost_reasons", {}))  # type: ignore[arg-type]
        self._keyframe_rows = {int(k): int(r) for k, r in state.get("keyframe_rows", [])}  # type: ignore[union-attr]
        for k in state.get("refined_keyframes", []):  # type: ignore[union-attr]
            self.keyframe_poses.add(int(k))  # fresh Adam moments: they are not checkpointed


def downscale_target(K: np.ndarray, rgb: np.ndarray, depth: np.ndarray, scale: int,
                     max_depth_range: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Block-average a training view by an integer factor.

    Args:
        K: [3, 3] intrinsics (px). rgb: float32 [H, W, 3] in [0, 1]. depth: float32 [H, W] metres, 0 = invalid.
        scale: block size s >= 1 (the last H % s rows / W % s columns are dropped).
        max_depth_range: a block whose valid depths span more than this (metres) is marked invalid (a depth edge).
    Returns:
        (K' [3, 3] for the s x s-block pixel grid with pixel centres at +0.5, rgb float32 [H/s, W/s, 3] block means,
        depth float32 [H/s, W/s] block means, 0 where any pixel of the block is invalid or the block spans an edge).
    """
    s = int(scale)
    if s < 1:
        raise ValueError(f"scale must be >= 1, got {scale}")
    H, W = depth.shape
    h, w = H // s, W // s
    c = rgb[: h * s, : w * s].reshape(h, s, w, s, 3).mean(axis=(1, 3)).astype(np.float32)
    d = depth[: h * s, : w * s].reshape(h, s, w, s)
    ok = (d > 0).all(axis=(1, 3)) & ((d.max(axis=(1, 3)) - d.min(axis=(1, 3))) <= max_depth_range)
    dm = np.where(ok, d.mean(axis=(1, 3)), 0.0).astype(np.float32)
    K2 = np.asarray(K, dtype=np.float64).copy()
    K2[0, 0] /= s
    K2[1, 1] /= s
    K2[0, 2] = (K2[0, 2] + 0.5) / s - 0.5
    K2[1, 2] = (K2[1, 2] + 0.5) / s - 0.5
    return K2, np.ascontiguousarray(c), np.ascontiguousarray(dm)


def _keyframe_record(frame: Frame, regions: RegionSet | None) -> KeyframeInfo:
    """The stored keyframe: copies of the frame's pose (camera-to-world), intrinsics, rgb and depth, and its
    2D regions (label map, embeddings, confidences) when a semantic extractor gave them."""
    return KeyframeInfo(
        frame_index=frame.index,
        T_wc=frame.T_wc.copy(),
        K=frame.K.copy(),
        width=frame.width,
        height=frame.height,
        depth=frame.depth.copy(),
        region_labels=None if regions is None else regions.label_map,
        region_embeddings=None if regions is None else regions.embeddings,
        region_confidences=None if regions is None else regions.confidences,
        rgb=frame.rgb.copy(),
    )


def _prune_inputs(g: GaussianMap) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per Gaussian (call under the map lock): centres float32 [N, 3] (world metres), opacities float32 [N],
    largest std-dev float32 [N] (metres), and bool [N] whether every raw parameter is finite."""
    with torch.no_grad():
        a = g.activated()
        means = a["means"].detach().cpu().numpy()
        opacity = a["opacities"].cpu().numpy()
        max_scale = a["scales"].max(-1).values.cpu().numpy()
        finite = np.ones(len(g), bool)
        for v in g.params.values():
            finite &= torch.isfinite(v.detach().reshape(len(g), -1)).all(1).cpu().numpy()
    return means, opacity, max_scale, finite


def _on_grid(v: np.ndarray, u: np.ndarray, step: int) -> np.ndarray:
    """bool [P]: the pixels (rows v, columns u) of the regular sampling grid of ``backproject`` (offset step // 2)."""
    off = step // 2
    return ((v - off) % step == 0) & ((u - off) % step == 0)


def _rotmats_to_quats(R: np.ndarray) -> np.ndarray:
    from opengs_fusion.map.gaussians import rotmat_to_quat

    return rotmat_to_quat(torch.from_numpy(np.ascontiguousarray(R, dtype=np.float32))).numpy()
