"""Keyframe poses refined with the Gaussians (real mapper, real CPU rasteriser): the camera-update gradient, a
perturbed keyframe pulled back, and what is never moved."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource
from opengs_fusion.mapping.keyframe_poses import KeyframePoseConfig
from opengs_fusion.mapping.mapper import Mapper, MapperConfig
from opengs_fusion.render.api import Camera, RasterSettings
from opengs_fusion.render.pose_delta import camera_update_grad, to_camera
from opengs_fusion.render.rasterize import camera_from, render


def _errors(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    E = np.linalg.inv(truth) @ T
    angle = np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec())
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(angle))


@pytest.mark.parametrize("backend", ["cpp", "torch"])
def test_the_camera_update_gradient_equals_autograd_through_a_moved_scene(backend: str) -> None:
    torch.manual_seed(0)
    n = 300
    means = (torch.rand(n, 3) * torch.tensor([2.0, 2.0, 1.0]) + torch.tensor([-1.0, -1.0, 2.0])).requires_grad_()
    quats = torch.randn(n, 4).requires_grad_()
    scales, opac, colors = torch.rand(n, 3) * 0.05 + 0.02, torch.rand(n) * 0.8 + 0.1, torch.rand(n, 3)
    T_wc = np.eye(4)
    T_wc[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix()
    T_wc[:3, 3] = [0.1, 0.2, -0.3]
    cam = camera_from(np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]]), T_wc, 80, 60)
    target_c, target_d = torch.rand(60, 80, 3), torch.rand(60, 80) * 2 + 1
    settings = RasterSettings(depth_mode="planar")

    def loss(out) -> torch.Tensor:  # type: ignore[no-untyped-def]
        return (out.color - target_c).abs().mean() + (out.depth - target_d).abs().mean()

    loss(render(means, quats, scales, opac, colors, cam, settings, backend=backend)).backward()
    g_phi, g_rho = camera_update_grad(np.linalg.inv(T_wc), means.detach(), quats.detach(), means.grad, quats.grad)

    phi, rho = torch.zeros(3, requires_grad=True), torch.zeros(3, requires_grad=True)
    m_c, q_c = to_camera(means.detach(), quats.detach(), np.linalg.inv(T_wc), phi, rho)
    out = render(m_c, q_c, scales, opac, colors, Camera(cam.K, torch.eye(4), 80, 60), settings, backend=backend)
    loss(out).backward()
    assert torch.allclose(g_phi, phi.grad, rtol=1e-4, atol=1e-6) and torch.allclose(g_rho, rho.grad, rtol=1e-4,
                                                                                       atol=1e-6)
    assert float(g_phi.abs().max()) > 1e-2  # not a vacuous comparison


@pytest.fixture(scope="module")
def room() -> SyntheticSource:
    return SyntheticSource(SyntheticConfig(num_frames=300, width=320, height=240))


def _mapped(room: SyntheticSource, **kw: object) -> Mapper:
    mapper = Mapper(MapperConfig(keyframe_every=3, iters_new=10, iters_window=5, **kw))  # type: ignore[arg-type]
    for i in range(12):
        mapper.step(room.frame(i))
    return mapper


def test_a_perturbed_keyframe_is_pulled_back_to_the_truth(room: SyntheticSource) -> None:
    # a map of 6 keyframes whose middle one is moved by 1.4 cm / 0.45 degrees; the window iterations (the
    # perturbed keyframe and a random one, as the mapper's window samples them) pull it back
    mapper = Mapper(MapperConfig(keyframe_every=3, iters_new=8, iters_window=4))
    for i in range(18):
        mapper.step(room.frame(i))
    n = len(mapper.map.keyframes)
    k = n // 2
    truth = mapper.map.keyframes[k].T_wc.copy()
    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec([0.004, -0.006, 0.003]).as_matrix()
    D[:3, 3] = [0.01, -0.008, 0.006]
    mapper.map.set_keyframe_pose(k, truth @ D)
    mapper.keyframe_poses.add(k)
    t0, r0 = _errors(mapper.map.keyframes[k].T_wc, truth)
    rng = np.random.default_rng(0)
    for _ in range(30):
        mapper.optimise([k, int(rng.integers(n))])
    T = mapper.map.keyframes[k].T_wc
    t1, r1 = _errors(T, truth)
    assert t1 < 0.6 * t0 and r1 < 0.6 * r0, (t0, t1, r0, r1)
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9) and np.allclose(T[3], [0, 0, 0, 1])


def test_dataset_poses_and_the_first_keyframe_are_never_moved(room: SyntheticSource) -> None:
    mapper = _mapped(room)
    assert [k.T_wc.tobytes() for k in mapper.map.keyframes] == [
        room.frame(k.frame_index).T_wc.tobytes() for k in mapper.map.keyframes]
    tracked = Mapper(MapperConfig(keyframe_every=3, iters_new=5, iters_window=3, poses="track"))
    for i in range(10):
        tracked.step(room.frame(i))
    assert np.array_equal(tracked.map.keyframes[0].T_wc, np.eye(4))
    assert not tracked.keyframe_poses.refines(0) and tracked.keyframe_poses.refines(1)
    off = Mapper(MapperConfig(keyframe_every=3, iters_new=5, iters_window=3, poses="track",
                              keyframe_poses=KeyframePoseConfig(enabled=False)))
    for i in range(10):
        off.step(room.frame(i))
    assert np.array_equal(off.map.keyframes[1].T_wc, off.trajectory[3][1])  # the pose it was tracked at


def test_the_trajectory_carries_the_keyframe_corrections(room: SyntheticSource) -> None:
    from scipy.spatial.transform import Slerp

    mapper = Mapper(MapperConfig(keyframe_every=3, iters_new=5, iters_window=3, poses="track"))
    for i in range(11):
        mapper.step(room.frame(i))
    ts, poses = mapper.trajectory_estimate()
    assert np.array_equal(ts, mapper.trajectory.timestamps())
    raw = mapper.trajectory.poses()
    kfs = mapper.map.keyframes  # keyframe j is frame 3 j (every frame is mapped)
    assert len(kfs) == 4 and not np.allclose(kfs[2].T_wc, raw[6], atol=1e-6)  # the refinement moved it
    for j, kf in enumerate(kfs):
        assert np.allclose(poses[3 * j], kf.T_wc, atol=1e-9)
    C = [kf.T_wc @ np.linalg.inv(raw[3 * j]) for j, kf in enumerate(kfs)]
    # frame 7 lies a third of the way from keyframe 2 to keyframe 3: a third of the way between their corrections
    R = Slerp([0, 1], Rotation.from_matrix([C[2][:3, :3], C[3][:3, :3]]))([1 / 3]).as_matrix()[0]
    B = np.eye(4)
    B[:3, :3], B[:3, 3] = R, (2 * C[2][:3, 3] + C[3][:3, 3]) / 3
    assert np.allclose(poses[7], B @ raw[7], atol=1e-9)
    assert np.allclose(poses[10], C[3] @ raw[10], atol=1e-9)  # after the last keyframe: its correction
    restored = Mapper(dataclasses.replace(mapper.config), hybrid_map=mapper.map)
    restored.load_state(mapper.state())
    assert all(restored.keyframe_poses.refines(j) == mapper.keyframe_poses.refines(j) for j in range(4))
    assert np.allclose(restored.trajectory_estimate()[1], poses)
