"""Tracking stage: frame-to-model registration on the synthetic room, lost-frame handling, trajectory I/O and
evaluation (real components: the TSDF volume, Open3D's odometry, evo)."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from opengs_fusion.datasets.base import Frame
from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource
from opengs_fusion.map.raycast import ModelView, quiet_open3d, raycast_tsdf
from opengs_fusion.map.tsdf import TSDFConfig, TSDFVolume
from opengs_fusion.tracking.tracker import (
    COLOUR_MISMATCH,
    EMPTY_MODEL,
    LOST_REASONS,
    NO_DEPTH,
    Tracker,
    TrackerConfig,
    TrackResult,
    colour_ncc,
    rotation_deg,
)
from opengs_fusion.tracking.trajectory import Trajectory, TrajectoryError, evaluate, read_tum, write_tum

quiet_open3d()


@pytest.fixture(scope="module")
def room() -> SyntheticSource:
    return SyntheticSource(SyntheticConfig(num_frames=300, width=320, height=240))


def _relative(T0: np.ndarray, T: np.ndarray) -> np.ndarray:
    """T expressed in the frame of T0 (the tracker's world is the first camera)."""
    return np.linalg.inv(T0) @ T


class _Run:
    """Tracker + TSDF driven like the mapper: integrate a frame only when its tracking result is ok."""

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.tsdf = TSDFVolume(TSDFConfig())
        self.tracker = Tracker(config)
        self.raycast = functools.partial(raycast_tsdf, self.tsdf)

    def step(self, frame: Frame) -> TrackResult:
        r = self.tracker.track(frame, self.raycast)
        if r.ok:
            self.tsdf.integrate(frame.depth, frame.K, r.T_wc, frame.rgb)
        return r


def _screw_frames(room: SyntheticSource, n: int, step_m: float = 0.015, step_deg: float = 0.6,
                  start: int = 0) -> list[Frame]:
    """Views of the room along a known rigid motion: frame ``start``'s camera moved by the same screw every frame
    (``step_m`` along its x and z axes, ``step_deg`` about its y axis), rendered without noise."""
    from scipy.spatial.transform import Rotation

    f0 = room.frame(start)
    D = np.eye(4)
    D[:3, :3] = Rotation.from_euler("y", step_deg, degrees=True).as_matrix()
    D[:3, 3] = np.array([1.0, 0.0, 1.0]) * step_m / np.sqrt(2)
    out = []
    T = f0.T_wc.copy()
    for i in range(n):
        r = room.render_view(f0.K, T, f0.width, f0.height)
        out.append(dataclasses.replace(f0, rgb=r.rgb, depth=r.depth, T_wc=T.copy(), index=i, timestamp=i / 30.0,
                                       instance_mask=None, class_mask=None))
        T = T @ D
    return out


GEOMETRY_ONLY = TrackerConfig(frame_refine_iterations=(), constrained_ratio=0.0)


@pytest.mark.parametrize("config", [
    pytest.param(GEOMETRY_ONLY, id="geometry-only"),
    pytest.param(TrackerConfig(), id="default", marks=pytest.mark.xfail(strict=True, reason=(
        "Open3D's hybrid odometry is biased on the synthetic room (0.5-0.7 cm off a noise-free 1.5 cm step from "
        "the true pose, point-to-plane 0.04 cm), and the default tracker takes the weak directions from it"))),
])
@pytest.mark.parametrize("start", [30, 90, 150])
def test_known_rigid_motion_is_recovered(room: SyntheticSource, config: TrackerConfig, start: int) -> None:
    """Ten frames of a known screw from three of the room's views. (Frame 0's view, mostly one wall, constrains the
    motion along it weakly: there the model-based frames slid 1.5-2.8 cm with either ray-cast, docs/decisions.md
    "Tracking"; the views used here see floor, furniture and two walls.)"""
    run = _Run(config)
    frames = _screw_frames(room, 10, start=start)
    results = [run.step(f) for f in frames]
    assert [r.reason for r in results[:2]] == ["init", "tracked"]
    assert all(r.ok for r in results)
    for f, r in zip(frames, results, strict=True):
        gt = _relative(frames[0].T_wc, f.T_wc)
        assert np.linalg.norm(r.T_wc[:3, 3] - gt[:3, 3]) < 0.01  # sub-centimetre
        assert rotation_deg(gt[:3, :3].T @ r.T_wc[:3, :3]) < 1.0  # sub-degree
    # the camera really moved: a tracker that returned the first pose would fail the checks above
    moved = _relative(frames[0].T_wc, frames[-1].T_wc)
    assert np.linalg.norm(moved[:3, 3]) > 0.13 and rotation_deg(moved[:3, :3]) > 5.3


def test_default_trajectory_is_tracked(room: SyntheticSource) -> None:
    """The room's own trajectory moves 6.4 cm and up to 5 degrees per frame (fast); it is still tracked."""
    run = _Run()
    frames = [room.frame(i) for i in range(12)]
    results = [run.step(f) for f in frames]
    assert all(r.ok for r in results)
    err = [np.linalg.norm(r.T_wc[:3, 3] - _relative(frames[0].T_wc, f.T_wc)[:3, 3]) for f, r in zip(frames, results)]
    assert max(err) < 0.03


def _noise_frame(like: Frame, seed: int = 0) -> Frame:
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.5, 4.0, like.depth.shape).astype(np.float32)
    rgb = rng.integers(0, 256, like.rgb.shape, dtype=np.uint8)
    return dataclasses.replace(like, rgb=rgb, depth=depth)


def _jump_frame(room: SyntheticSource, like: Frame, metres: float = 1.0) -> Frame:
    """The view from ``metres`` beside the true camera (towards the room centre, at the same height)."""
    centre = np.mean([room.true_pose(i)[:3, 3] for i in range(0, 300, 10)], axis=0)
    T = like.T_wc.copy()
    d = centre - T[:3, 3]
    d[2] = 0.0
    d = d / max(np.linalg.norm(d), 1e-9)
    T[:3, 3] += metres * d
    out = room.render_view(like.K, T, like.width, like.height)
    return dataclasses.replace(like, rgb=out.rgb, depth=out.depth, T_wc=T)


def test_noise_zero_depth_and_jump_are_lost_and_tracking_resumes(room: SyntheticSource) -> None:
    run = _Run()
    good = [room.frame(i) for i in range(20)]
    for f in good[:8]:
        assert run.step(f).ok
    bad = {
        8: _noise_frame(good[8]),
        11: dataclasses.replace(good[11], depth=np.zeros_like(good[11].depth)),
        14: _jump_frame(room, good[14]),
    }
    for i in range(8, 20):
        blocks = run.tsdf.num_blocks()
        integrated = run.tsdf.frames_integrated
        before = run.tracker.last_pose
        r = run.step(bad.get(i, good[i]))
        if i in bad:
            assert not r.ok and r.reason in LOST_REASONS, (i, r)
            assert np.array_equal(r.T_wc, before)  # the last good pose is kept
            assert run.tsdf.num_blocks() == blocks and run.tsdf.frames_integrated == integrated
        else:
            assert r.ok, (i, r)  # resumes on the next good frame
            gt = _relative(good[0].T_wc, good[i].T_wc)
            assert np.linalg.norm(r.T_wc[:3, 3] - gt[:3, 3]) < 0.02
    assert run.tracker.lost_frames == 3
    assert run.tracker.lost_reasons.get(NO_DEPTH) == 1


def test_a_fast_turn_is_tracked_where_point_to_plane_stops_short() -> None:
    """The room of seed 7 turns 3-5 degrees a frame from frame 112 on (depth noise). There point-to-plane against
    the last frame stops short of the turn (0.3-0.6 degrees a frame, a worse depth fit than the hybrid solve's); the
    frame stage then takes the whole hybrid result, and the turn is tracked without a lost frame."""
    fast = SyntheticSource(SyntheticConfig(seed=7, num_frames=300, width=320, height=240, depth_noise=True))
    frames = [fast.frame(i) for i in range(112, 130)]
    run = _Run()
    for f in frames:
        r = run.step(f)
        assert r.ok, (f.index, r)
        err = np.linalg.inv(_relative(frames[0].T_wc, f.T_wc)) @ r.T_wc
        assert np.linalg.norm(err[:3, 3]) < 0.025 and rotation_deg(err[:3, :3]) < 0.6, (f.index, err)
    assert rotation_deg(_relative(frames[0].T_wc, frames[-1].T_wc)[:3, :3]) > 45


def test_the_track_comes_back_after_the_camera_moved_far_during_a_loss(room: SyntheticSource) -> None:
    """For 12 frames the model is out of reach (an empty view: every frame lost) while the camera goes on along the
    room's fast trajectory, 78 cm and 22 degrees in all, farther than a registration from the last good pose can
    reach. The lost frames are registered frame to frame (dead reckoning, nothing integrated), so the first frame
    with the model back is found again at its true pose."""
    run = _Run()
    outage = range(8, 20)

    def empty(K: np.ndarray, T_wc: np.ndarray, width: int, height: int) -> ModelView:
        return ModelView(np.zeros((height, width), np.float32), np.zeros((height, width, 3), np.float32))

    frames = [room.frame(i) for i in range(23)]
    for i, f in enumerate(frames):
        integrated = run.tsdf.frames_integrated
        r = run.tracker.track(f, empty if i in outage else run.raycast)
        if r.ok:
            run.tsdf.integrate(f.depth, f.K, r.T_wc, f.rgb)
        if i in outage:
            assert not r.ok and r.reason == EMPTY_MODEL and run.tsdf.frames_integrated == integrated
            # the dead-reckoned pose (what the viewer draws) follows the camera; the result's pose stays behind
            assert r.T_wc_reckoned is not None
            truth = _relative(frames[0].T_wc, f.T_wc)
            assert np.linalg.norm(r.T_wc_reckoned[:3, 3] - truth[:3, 3]) < 0.05, (i, r.T_wc_reckoned)
            if i == outage[-1]:
                assert np.linalg.norm(r.T_wc[:3, 3] - truth[:3, 3]) > 0.5  # the last good pose, frame 7's
        else:
            assert r.ok, (i, r)
            err = np.linalg.inv(_relative(frames[0].T_wc, f.T_wc)) @ r.T_wc
            assert np.linalg.norm(err[:3, 3]) < 0.02 and rotation_deg(err[:3, :3]) < 0.5, (i, err)
    moved = _relative(frames[7].T_wc, frames[20].T_wc)
    assert np.linalg.norm(moved[:3, 3]) > 0.5 and rotation_deg(moved[:3, :3]) > 15  # beyond max_correction_*
    assert run.tracker.lost_frames == 12


@pytest.mark.slow
def test_a_slide_along_a_wall_that_depth_accepts_is_lost_by_colour() -> None:
    """A room seen mostly as a wall, moving 11 cm a frame: point-to-plane slides along the wall and the depth
    checks pass (the pose 33 cm off, fitness 0.7, RMS 0.5 cm); the model's colour there disagrees with the frame,
    so the frame is lost and the map is left as it was."""
    fast = SyntheticSource(SyntheticConfig(seed=7, num_frames=150, width=320, height=240))
    f0, f1 = fast.frame(0), fast.frame(1)
    true_1 = _relative(f0.T_wc, f1.T_wc)
    unchecked = _Run(TrackerConfig(min_colour_ncc=0.0))
    unchecked.step(f0)
    slid = unchecked.step(f1)
    assert slid.ok and np.linalg.norm(slid.T_wc[:3, 3] - true_1[:3, 3]) > 0.15  # what the check is for
    run = _Run()
    run.step(f0)
    blocks = run.tsdf.num_blocks()
    r = run.step(f1)
    assert not r.ok and r.reason == COLOUR_MISMATCH
    assert run.tsdf.num_blocks() == blocks and run.tracker.lost_reasons == {COLOUR_MISMATCH: 1}


def test_colour_ncc_says_nothing_without_evidence() -> None:
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, (500, 3))
    assert colour_ncc(a, a) == pytest.approx(1.0)
    assert colour_ncc(a, 1.0 - a) == pytest.approx(-1.0)
    assert colour_ncc(a, 0.5 * a + 0.2) == pytest.approx(1.0)  # gain and offset (exposure) do not matter
    assert colour_ncc(a, np.zeros_like(a)) == 1.0  # a model without colour: no evidence
    assert colour_ncc(a[:50], 1.0 - a[:50]) == 1.0  # too few pixels: no evidence


def test_first_frame_without_depth_does_not_initialise(room: SyntheticSource) -> None:
    run = _Run()
    f0 = room.frame(0)
    r = run.step(dataclasses.replace(f0, depth=np.zeros_like(f0.depth)))
    assert not r.ok and r.reason == NO_DEPTH and not run.tracker.initialised
    r = run.step(f0)
    assert r.ok and r.reason == "init" and np.array_equal(r.T_wc, np.eye(4))


def test_initial_pose_defines_the_world_frame(room: SyntheticSource) -> None:
    T0 = room.frame(0).T_wc
    run = _Run(TrackerConfig(initial_pose=T0))
    for i in range(4):
        r = run.step(room.frame(i))
    assert r.ok and np.linalg.norm(r.T_wc[:3, 3] - room.frame(3).T_wc[:3, 3]) < 0.01


def test_raycast_depth_matches_the_surface(room: SyntheticSource) -> None:
    tsdf = TSDFVolume(TSDFConfig())
    frames = [room.frame(i) for i in range(6)]
    for f in frames[:5]:
        tsdf.integrate(f.depth, f.K, f.T_wc, f.rgb)
    f = frames[5]
    view = raycast_tsdf(tsdf, f.K, f.T_wc, f.width, f.height, normals=True)
    ok = (view.depth > 0) & (f.depth > 0)
    assert ok.mean() > 0.5
    err = np.abs(view.depth[ok] - f.depth[ok])
    assert np.median(err) < 0.01  # Open3D's own ray-cast is off by about a voxel (5 cm) here
    assert np.all(view.color[view.depth == 0] == 0) and view.color.max() <= 1.0
    # the model's colour is the frames' colour (Open3D fuses it on a 0-255 scale; the view was all 1.0 once)
    seen = f.rgb[ok].astype(np.float64) / 255.0
    assert np.abs(view.color[ok] - seen).mean() < 0.06
    assert np.corrcoef(view.color[ok].mean(1), seen.mean(1))[0, 1] > 0.8
    n = np.linalg.norm(view.normal[ok], axis=1)
    assert np.all(np.isfinite(n)) and (n > 0.5).mean() > 0.95 and np.allclose(n[n > 0.5], 1.0, atol=1e-3)
    empty = raycast_tsdf(TSDFVolume(TSDFConfig()), f.K, f.T_wc, f.width, f.height)
    assert empty.valid_fraction == 0.0


def test_raycast_returns_the_whole_view(room: SyntheticSource) -> None:
    """Every part of the image that sees a fused surface gets a depth (Open3D's ray-cast left block-shaped parts of
    the view empty whenever its range-map buffer grew, 71 % of the pixels here), and the depth agrees with a
    rendering of the room at that pose; a thin surface is not stepped over."""
    frames = _screw_frames(room, 6)
    tsdf = TSDFVolume(TSDFConfig())
    for f in frames[:5]:
        tsdf.integrate(f.depth, f.K, _relative(frames[0].T_wc, f.T_wc), f.rgb)
    f = frames[5]
    K = f.K.copy()
    K[:2] /= 2
    view = raycast_tsdf(tsdf, K, _relative(frames[0].T_wc, f.T_wc), 160, 120)
    truth = room.render_view(K, f.T_wc, 160, 120).depth
    assert view.valid_fraction > 0.8
    ok = (view.depth > 0) & (truth > 0)
    err = np.abs(view.depth[ok] - truth[ok])
    assert np.median(err) < 0.002 and (err < 0.01).mean() > 0.95 and (err > 0.03).mean() < 0.01


# ----------------------------------------------------------------------------------------------------------------
def _poses(n: int, rng: np.random.Generator) -> list[np.ndarray]:
    from scipy.spatial.transform import Rotation

    out = []
    for i in range(n):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
        T[:3, 3] = [0.1 * i, np.sin(i / 5.0), 0.05 * i * i / n]
        out.append(T)
    return out


def test_tum_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(1)
    traj = Trajectory.from_lists(np.arange(20) / 30.0, _poses(20, rng))
    back = read_tum(write_tum(tmp_path / "t.txt", traj))
    assert np.allclose(back.timestamps, traj.timestamps, atol=1e-6)
    assert np.allclose(back.poses, traj.poses, atol=1e-6)
    (tmp_path / "bad.txt").write_text("0 1 2 3\n")
    with pytest.raises(TrajectoryError, match="bad.txt:1"):
        read_tum(tmp_path / "bad.txt")


def test_evaluate_is_alignment_invariant_and_measures_error() -> None:
    rng = np.random.default_rng(2)
    gt = Trajectory.from_lists(np.arange(30) / 30.0, _poses(30, rng))
    # the same trajectory in another world frame: zero error after Umeyama alignment
    G = np.eye(4)
    G[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    G[:3, 3] = [5.0, -2.0, 1.0]
    moved = Trajectory(gt.timestamps.copy(), np.einsum("ij,njk->nik", G, gt.poses))
    e = evaluate(moved, gt)
    assert e.matched == 30 and e.ate_rmse_m < 1e-6 and e.rpe_trans_m < 1e-6
    # a 1 cm offset on every other pose: ATE about 0.5 cm (the alignment splits it), RPE about 1 cm
    noisy = moved.poses.copy()
    noisy[::2, 0, 3] += 0.01
    e = evaluate(Trajectory(gt.timestamps.copy(), noisy), gt)
    assert 0.003 < e.ate_rmse_m < 0.007 and 0.008 < e.rpe_trans_m < 0.012
    with pytest.raises(TrajectoryError):
        evaluate(Trajectory(gt.timestamps[:2] + 100.0, gt.poses[:2]), gt)


def test_model_stage_runs_at_a_quarter_of_the_pixels_unless_asked_for_the_full_view(room: SyntheticSource) -> None:
    """``TrackerConfig.model_scale`` 2: the model view is ray-cast at half the tracking resolution (80x60 for
    320x240 input at ``scale`` 2); ``track(..., fine=True)`` (the mapper's frames due as keyframes) ray-casts it at
    the tracking resolution. Both track the known motion."""
    run = _Run(dataclasses.replace(GEOMETRY_ONLY, model_scale=2))
    sizes: list[tuple[int, int]] = []

    def recording(K: np.ndarray, T: np.ndarray, w: int, h: int):
        sizes.append((w, h))
        return run.raycast(K, T, w, h)

    frames = _screw_frames(room, 8, start=90)
    for i, f in enumerate(frames):
        sizes.clear()
        r = run.tracker.track(f, recording, fine=(i % 4 == 3))
        assert r.ok, r.reason
        run.tsdf.integrate(f.depth, f.K, r.T_wc, f.rgb)
        if i > 0:
            assert sizes == ([(160, 120)] if i % 4 == 3 else [(80, 60)])
        gt = _relative(frames[0].T_wc, f.T_wc)
        assert np.linalg.norm(r.T_wc[:3, 3] - gt[:3, 3]) < 0.01
