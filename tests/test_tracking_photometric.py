"""The tracker's optional photometric refinement against the Gaussians (real mapper, real CPU rasteriser)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource
from opengs_fusion.mapping.mapper import Mapper, MapperConfig
from opengs_fusion.tracking.photometric import PhotometricConfig, refine_pose
from opengs_fusion.tracking.tracker import TrackerConfig


def _errors(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    E = np.linalg.inv(truth) @ T
    angle = np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec())
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(angle))


@pytest.fixture(scope="module")
def mapped() -> tuple[Mapper, SyntheticSource]:
    room = SyntheticSource(SyntheticConfig(num_frames=300, width=320, height=240))
    mapper = Mapper(MapperConfig(keyframe_every=3, iters_new=10, iters_window=5))
    for i in range(12):
        mapper.step(room.frame(i))
    return mapper, room


def test_a_perturbed_pose_is_pulled_back_to_the_truth(mapped) -> None:
    mapper, room = mapped
    f = room.frame(13)
    g = {k: v.detach() for k, v in mapper.map.gaussians.activated().items()}
    D = np.eye(4)
    D[:3, :3] = Rotation.from_rotvec([0.004, -0.006, 0.003]).as_matrix()
    D[:3, 3] = [0.01, -0.008, 0.006]
    start = f.T_wc @ D
    t0, r0 = _errors(start, f.T_wc)
    T, first, last = refine_pose(g, f.rgb, f.depth, f.K, start, PhotometricConfig(iterations=30))
    t1, r1 = _errors(T, f.T_wc)
    assert last < first
    assert t1 < 0.5 * t0 and r1 < r0, (t0, t1, r0, r1)
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5) and np.allclose(T[3], [0, 0, 0, 1])


def test_a_view_the_map_does_not_cover_keeps_the_pose(mapped) -> None:
    mapper, room = mapped
    f = room.frame(13)
    g = {k: v.detach() for k, v in mapper.map.gaussians.activated().items()}
    away = f.T_wc.copy()
    away[:3, :3] = away[:3, :3] @ Rotation.from_euler("y", 180, degrees=True).as_matrix()  # looking backwards
    away[:3, 3] += 20.0  # far outside the room
    T, first, last = refine_pose(g, f.rgb, f.depth, f.K, away, PhotometricConfig(iterations=5))
    assert np.array_equal(T, away) and np.isnan(first) and np.isnan(last)


def test_the_mapper_tracks_with_the_refinement_on(mapped) -> None:
    _, room = mapped
    cfg = MapperConfig(keyframe_every=3, iters_new=3, iters_window=1, poses="track",
                       tracker=dataclasses.replace(TrackerConfig(), photometric=PhotometricConfig(iterations=5)))
    mapper = Mapper(cfg)
    infos = [mapper.step(room.frame(i)) for i in range(8)]
    assert all(not i.lost for i in infos)
    err = [np.linalg.norm(T[:3, 3] - (np.linalg.inv(room.frame(0).T_wc) @ room.frame(i).T_wc)[:3, 3])
           for i, (_, T) in enumerate(mapper.trajectory)]
    assert max(err) < 0.03
