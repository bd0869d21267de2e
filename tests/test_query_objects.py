"""9-DoF oriented boxes recover a rotated box of points; JSON export; rotation conventions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from opengs_fusion.query.objects import fit_oriented_box, rotation_from_rpy, rpy_from_rotation


def _box_points(size: tuple[float, float, float], R: np.ndarray, center: np.ndarray, n: int = 4000) -> np.ndarray:
    rng = np.random.default_rng(1)
    local = rng.uniform(-0.5, 0.5, (n, 3)) * np.asarray(size)
    # make sure the extremes are present (a tight box is then exactly recoverable)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * np.asarray(size) / 2
    return np.concatenate([local, corners]) @ R.T + center


def _yaw_diff(a: float, b: float) -> float:
    d = (a - b) % math.pi
    return min(d, math.pi - d)


@pytest.mark.parametrize("yaw", [0.0, 0.6, -1.2, 1.5])
def test_gravity_box_recovers_center_size_yaw(yaw: float) -> None:
    center = np.array([1.0, -2.0, 0.5])
    pts = _box_points((0.8, 0.4, 0.3), rotation_from_rpy(0, 0, yaw), center)
    box = fit_oriented_box(pts)
    np.testing.assert_allclose(box.center, center, atol=1e-6)
    np.testing.assert_allclose(box.size, [0.8, 0.4, 0.3], atol=1e-6)
    assert _yaw_diff(box.rotation_rpy[2], yaw) < 1e-6
    assert box.rotation_rpy[0] == 0 and box.rotation_rpy[1] == 0
    assert -math.pi / 2 < box.rotation_rpy[2] <= math.pi / 2
    assert box.contains(pts).all()
    np.testing.assert_allclose(box.rotation, rotation_from_rpy(*box.rotation_rpy), atol=1e-12)


def test_gravity_box_square_footprint_is_tight() -> None:
    pts = _box_points((0.3, 0.3, 0.6), rotation_from_rpy(0, 0, 0.3), np.zeros(3))
    box = fit_oriented_box(pts)
    np.testing.assert_allclose(box.size, [0.3, 0.3, 0.6], atol=1e-6)  # horizontal PCA would be ill-defined here


def test_pca_box_recovers_full_rotation() -> None:
    R = rotation_from_rpy(0.3, -0.4, 1.0)
    center = np.array([0.2, 0.1, 1.5])
    pts = _box_points((1.0, 0.5, 0.2), R, center, n=20000)
    box = fit_oriented_box(pts, mode="pca")
    np.testing.assert_allclose(box.center, center, atol=0.02)
    np.testing.assert_allclose(box.size, [1.0, 0.5, 0.2], atol=0.03)
    # same axes up to sign
    np.testing.assert_allclose(np.abs(box.rotation.T @ R), np.eye(3), atol=0.05)
    assert np.isclose(np.linalg.det(box.rotation), 1.0)
    np.testing.assert_allclose(rotation_from_rpy(*box.rotation_rpy), box.rotation, atol=1e-9)


def test_rpy_round_trip_and_errors() -> None:
    for rpy in [(0.1, 0.2, 0.3), (-2.0, 1.2, 3.0), (0.0, -0.5, -1.0)]:
        np.testing.assert_allclose(rpy_from_rotation(rotation_from_rpy(*rpy)), rpy, atol=1e-9)
    with pytest.raises(ValueError, match="zero points"):
        fit_oriented_box(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="mode"):
        fit_oriented_box(np.zeros((3, 3)), mode="obb")
    assert fit_oriented_box(np.array([[1.0, 2.0, 3.0]])).size.tolist() == [0.0, 0.0, 0.0]
