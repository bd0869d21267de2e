"""Record3D ``.r3d`` files built by the test (a zip of JSON metadata, LZFSE float32 depth, JPEG colour, ARKit
poses) from synthetic-room frames: the frames read back match what was written, the ARKit -> OpenCV pose
convention, the confidence mask, bad archives, and ``map --format r3d`` end to end."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import lzfse
import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from opengs_fusion.cli import main
from opengs_fusion.datasets.base import DatasetError, SourceOptions, invert_pose
from opengs_fusion.datasets.r3d import ARKIT_TO_OPENCV, Y_UP_TO_Z_UP, R3DSource, arkit_to_opencv_pose
from opengs_fusion.datasets.registry import open_source
from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource

N = 4
LO = SyntheticSource(SyntheticConfig(num_frames=300, width=64, height=48))  # the depth camera's size
HI = SyntheticSource(SyntheticConfig(num_frames=300, width=128, height=96))  # the colour camera's size, same poses


def _arkit_pose(T_wc: np.ndarray) -> list[float]:
    """[qx, qy, qz, qw, px, py, pz] of the ARKit camera-to-world that the loader turns into ``T_wc``."""
    T = invert_pose(Y_UP_TO_Z_UP) @ T_wc @ ARKIT_TO_OPENCV  # ARKIT_TO_OPENCV is its own inverse
    return [*Rotation.from_matrix(T[:3, :3]).as_quat().tolist(), *T[:3, 3].tolist()]


def write_r3d(path: Path, n: int = N, *, conf: dict[int, np.ndarray] | None = None, meta_edit: dict | None = None,
              corrupt_depth: int | None = None, with_metadata: bool = True) -> Path:
    """An ``.r3d`` of synthetic frames 0..n-1: 128x96 JPEG colour, 64x48 LZFSE depth, poses, timestamps."""
    K = HI.K
    meta = {"w": 128, "h": 96, "dw": 64, "dh": 48, "fps": 30, "cameraType": 1,
            "K": K.T.ravel().tolist(),  # column-major, as Record3D writes it
            "poses": [_arkit_pose(LO.frame(i).T_wc) for i in range(n)],
            "initPose": [0, 0, 0, 1, 0, 0, 0], "frameTimestamps": [10.0 + i / 30.0 for i in range(n)]}
    meta.update(meta_edit or {})
    with zipfile.ZipFile(path, "w") as zf:
        if with_metadata:
            zf.writestr("metadata", json.dumps(meta))
        for i in range(n):
            buf = io.BytesIO()
            Image.fromarray(HI.frame(i).rgb).save(buf, format="JPEG", quality=95)
            zf.writestr(f"rgbd/{i}.jpg", buf.getvalue())
            depth = lzfse.compress(LO.frame(i).depth.astype("<f4").tobytes())
            zf.writestr(f"rgbd/{i}.depth", b"not lzfse" if i == corrupt_depth else depth)
            if conf is not None and i in conf:
                zf.writestr(f"rgbd/{i}.conf", lzfse.compress(conf[i].astype(np.uint8).tobytes()))
    return path


def test_frames_match_what_was_recorded_at_the_depth_size(tmp_path: Path) -> None:
    src = open_source(write_r3d(tmp_path / "room.r3d"), "r3d")
    frames = list(src)
    assert len(frames) == N and src.has_poses and src.skipped == 0 and src.size == (64, 48)
    for i, f in enumerate(frames):
        gt = LO.frame(i)
        assert f.index == i and f.timestamp == pytest.approx(10.0 + i / 30.0)
        assert np.allclose(f.K, LO.K)  # the colour K scaled to the depth size
        assert np.array_equal(f.depth, gt.depth)
        assert np.allclose(f.T_wc, gt.T_wc, atol=1e-9)
        # colour: the 128x96 JPEG resized to 64x48 against the room rendered at 64x48
        assert np.abs(f.rgb.astype(float) - gt.rgb).mean() < 12.0


def test_color_size_keeps_the_colour_and_resizes_depth(tmp_path: Path) -> None:
    src = R3DSource(write_r3d(tmp_path / "room.r3d", 2), SourceOptions(), match="color")
    f = next(iter(src))
    assert f.rgb.shape == (96, 128, 3) and np.allclose(f.K, HI.K)
    assert np.abs(f.rgb.astype(float) - HI.frame(0).rgb).mean() < 3.0  # JPEG only
    assert np.array_equal(f.depth[::2, ::2], LO.frame(0).depth)  # nearest upsampling


def test_arkit_camera_axes_become_opencv_axes_in_a_z_up_world() -> None:
    # ARKit identity: the camera looks along world -z (horizontal), its y axis is world up (+y)
    T = arkit_to_opencv_pose(np.array([0.0, 0.0, 0.0, 1.0]), np.array([1.0, 2.0, 3.0]))
    assert np.allclose(T[:3, 2], [0, 1, 0])  # OpenCV forward (+z) -> horizontal
    assert np.allclose(T[:3, 1], [0, 0, -1])  # OpenCV down (+y) -> world down (z-up world)
    assert np.allclose(T[:3, 0], [1, 0, 0])
    assert np.allclose(T[:3, 3], [1.0, -3.0, 2.0])  # ARKit (x, y up, z) -> (x, -z, y)


def test_low_confidence_depth_is_cleared(tmp_path: Path) -> None:
    conf = np.full((48, 64), 2, np.uint8)
    conf[:, :10] = 0
    path = write_r3d(tmp_path / "c.r3d", 1, conf={0: conf})
    d = next(iter(R3DSource(path))).depth
    assert np.all(d[:, :10] == 0) and np.array_equal(d[:, 10:], LO.frame(0).depth[:, 10:])
    assert np.array_equal(next(iter(R3DSource(path, min_confidence=0))).depth, LO.frame(0).depth)


def test_old_export_without_depth_size_and_without_poses(tmp_path: Path) -> None:
    path = write_r3d(tmp_path / "old.r3d", 2, meta_edit={"poses": []})
    meta_less = tmp_path / "old2.r3d"
    with zipfile.ZipFile(path) as zin, zipfile.ZipFile(meta_less, "w") as zout:
        for item in zin.namelist():
            data = zin.read(item)
            if item == "metadata":
                meta = json.loads(data)
                del meta["dw"], meta["dh"]
                data = json.dumps(meta).encode()
            zout.writestr(item, data)
    src = R3DSource(meta_less)
    frames = list(src)
    assert not src.has_poses and all(f.T_wc is None for f in frames)
    assert src.size == (64, 48) and np.array_equal(frames[1].depth, LO.frame(1).depth)


def test_bad_archives_are_one_line_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"no 'metadata' entry"):
        R3DSource(write_r3d(tmp_path / "m.r3d", 1, with_metadata=False))
    (tmp_path / "z.r3d").write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(DatasetError, match=r"z.r3d: not a Record3D .r3d file"):
        R3DSource(tmp_path / "z.r3d")
    with pytest.raises(DatasetError, match=r"metadata 'poses' must be lists of 7 numbers"):
        R3DSource(write_r3d(tmp_path / "p.r3d", 1, meta_edit={"poses": [[1, 2, 3]]}))
    with pytest.raises(DatasetError, match=r"different aspect ratios"):
        list(R3DSource(write_r3d(tmp_path / "a.r3d", 1, meta_edit={"w": 128, "h": 96, "dw": 48, "dh": 64})))
    with pytest.raises(DatasetError, match=r"nope.r3d: Record3D .r3d file not found"):
        R3DSource(tmp_path / "nope.r3d")


def test_a_corrupt_depth_blob_skips_that_frame_with_a_warning(tmp_path: Path) -> None:
    src = R3DSource(write_r3d(tmp_path / "c.r3d", 3, corrupt_depth=1))
    with pytest.warns(UserWarning, match=r"skipping frame 1: .*rgbd/1.depth is not a valid LZFSE blob"):
        frames = list(src)
    assert [f.index for f in frames] == [0, 2] and src.skipped == 1


def test_map_an_r3d_file_end_to_end(tmp_path: Path, capsys) -> None:
    path = write_r3d(tmp_path / "room.r3d", 3)
    out = tmp_path / "out"
    assert main(["map", "--data", str(path), "--format", "r3d", "--out", str(out), "--iters", "1",
                 "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["poses"] == "dataset" and summary["frames"] == 3 and summary["tsdf_blocks"] > 0
    capsys.readouterr()
    assert main(["map", "--data", str(path), "--format", "r3d", "--out", str(out), "--color-topic", "/x"]) == 2
    assert capsys.readouterr().err.strip() == "error: --color-topic is not used by --format r3d (only rosbag)"
