"""The RealSense source is an optional extra: without ``pyrealsense2`` (or without a camera) opening it fails with
one line saying why, from the library and from ``opengs-fusion map``; a live camera has no poses, so ``map``
tracks."""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

import pytest

from opengs_fusion.cli import main
from opengs_fusion.commands.map import resolve_poses
from opengs_fusion.datasets.base import DatasetError
from opengs_fusion.datasets.registry import open_source

HAVE_RS = importlib.util.find_spec("pyrealsense2") is not None


@pytest.mark.skipif(HAVE_RS, reason="pyrealsense2 is installed")
def test_without_the_package_the_message_says_how_to_install_it(tmp_path: Path, capsys) -> None:
    with pytest.raises(DatasetError) as e:
        open_source("any", "realsense")
    assert str(e.value) == ("realsense: the pyrealsense2 package is not installed "
                            "(pip install 'opengs-fusion[realsense]')")
    assert main(["map", "--data", "any", "--format", "realsense", "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err == f"error: {e.value}\n"
    assert not (tmp_path / "o").exists()


@pytest.mark.skipif(not HAVE_RS, reason="pyrealsense2 is not installed")
def test_without_a_camera_the_message_says_so() -> None:
    import pyrealsense2 as rs

    if len(rs.context().query_devices()) > 0:
        pytest.skip("a RealSense camera is connected")
    with pytest.raises(DatasetError, match=r"^realsense: no RealSense camera connected$"):
        open_source("any", "realsense")


def test_a_live_camera_is_tracked() -> None:
    assert resolve_poses(argparse.Namespace(poses=None, data="any", format="realsense")) == "track"
    with pytest.raises(ValueError, match="--poses dataset, but this realsense source has no camera poses"):
        resolve_poses(argparse.Namespace(poses="dataset", data="any", format="realsense"))
