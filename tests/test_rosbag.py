"""ROS 1 and ROS 2 bags written by ``rosbags`` itself (tests/bag_writer.py) from synthetic-room frames: the frames
read back equal the frames written (exact colour, depth within 1 mm, intrinsics from camera_info, poses from /tf
or a pose topic), topic choice and its errors, bad bags, and ``map --format rosbag`` end to end."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from bag_writer import COLOR_LEAD, T0, BagSpec, _messages, _Msgs, write_bag

from opengs_fusion.cli import main
from opengs_fusion.datasets.base import DatasetError, SourceOptions
from opengs_fusion.datasets.registry import open_source
from opengs_fusion.datasets.ros_tf import TransformTree, interpolate
from opengs_fusion.datasets.rosbag import RosbagSource, probe_poses
from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource
from opengs_fusion.datasets.tum import quat_to_pose

ROOM = SyntheticSource(SyntheticConfig(num_frames=300, width=64, height=48))
FRAMES = [ROOM.frame(i) for i in range(4)]


def _bag(tmp_path: Path, spec: BagSpec, name: str = "rec") -> Path:
    return write_bag(tmp_path / (name if spec.ros2 else f"{name}.bag"), FRAMES, spec)


CASES = {
    "ros1-16UC1-tf": BagSpec(),
    "ros1-32FC1-noposes-bgr8": BagSpec(depth="32FC1", poses=None, color="bgr8"),
    "ros2-sqlite-32FC1-tf": BagSpec(ros2=True, depth="32FC1"),
    "ros2-sqlite-16UC1-noposes": BagSpec(ros2=True, poses=None),
    "ros2-mcap-png-posetopic": BagSpec(ros2=True, storage="mcap", color="png", poses="pose"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_frames_equal_the_frames_written(tmp_path: Path, case: str) -> None:
    spec = CASES[case]
    path = _bag(tmp_path, spec)
    src = open_source(path, "rosbag")
    frames = list(src)
    assert len(frames) == len(FRAMES) and src.skipped == 0
    assert src.has_poses == (spec.poses is not None) == probe_poses(path)
    assert src.topics.info == "/camera/color/camera_info"
    for i, (f, gt) in enumerate(zip(frames, FRAMES)):
        assert f.index == i and f.timestamp == pytest.approx(T0 + i / 30.0, abs=1e-6)
        assert np.array_equal(f.rgb, gt.rgb)
        assert np.abs(f.depth - gt.depth).max() <= 0.0005 + 1e-6  # 16UC1: rounded to the millimetre
        assert np.allclose(f.K, gt.K)
        if spec.poses is None:
            assert f.T_wc is None
        else:
            assert np.allclose(f.T_wc, gt.T_wc, atol=1e-6)


def test_options_and_sync_tolerance(tmp_path: Path) -> None:
    path = _bag(tmp_path, BagSpec())
    frames = list(RosbagSource(path, SourceOptions(start=1, stride=2, resize=(32, 24))))
    assert [f.index for f in frames] == [1, 3] and frames[0].rgb.shape == (24, 32, 3)
    assert np.allclose(frames[0].K[0, 0], FRAMES[0].K[0, 0] / 2)
    assert not RosbagSource(path, SourceOptions(poses=False)).has_poses
    # the colour stamps lead the depth stamps by 4 ms: outside a 1 ms tolerance every frame is skipped
    with pytest.warns(UserWarning, match=r"depth message \d: no colour message within 0.001 s"):
        src = RosbagSource(path, sync_tolerance=COLOR_LEAD / 4)
    assert len(src) == 0 and src.skipped == len(FRAMES)


def test_tf_chain_through_a_fixed_frame_below_the_root(tmp_path: Path) -> None:
    # map -> base_link per frame, base_link -> optical static: with --fixed-frame base_link the pose is the static
    src = RosbagSource(_bag(tmp_path, BagSpec()), fixed_frame="base_link")
    from bag_writer import T_BASE_CAM

    assert src.pose_source == "tf base_link -> camera_color_optical_frame"
    assert all(np.allclose(f.T_wc, T_BASE_CAM, atol=1e-9) for f in src)
    with pytest.raises(DatasetError, match=r"rec.bag: no tf transform from the fixed frame 'world' to the image frame "
                                           r"'camera_color_optical_frame' \(tf tree of the image frame: map -> "
                                           r"base_link -> camera_color_optical_frame\)"):
        RosbagSource(tmp_path / "rec.bag", fixed_frame="world")


def test_transform_track_interpolates_between_samples() -> None:
    tree = TransformTree()
    A = quat_to_pose(np.zeros(3), np.array([0, 0, 0, 1.0]))
    B = quat_to_pose(np.array([1.0, 0, 0]), np.array([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)]))  # 90 deg yaw
    tree.add("/map", "cam", 10.0, A, static=False)
    tree.add("map", "cam", 10.2, B, static=False)
    mid = tree.lookup("map", "cam", 10.1, tolerance=0.05)
    assert np.allclose(mid[:3, 3], [0.5, 0, 0]) and np.allclose(mid, interpolate(A, B, 0.5))
    assert np.isclose(np.degrees(np.arctan2(mid[1, 0], mid[0, 0])), 45.0)
    assert tree.lookup("map", "cam", 10.24, tolerance=0.05) is not None  # extrapolated within tolerance
    assert tree.lookup("map", "cam", 10.3, tolerance=0.05) is None
    assert tree.lookup("odom", "cam", 10.1, tolerance=0.05) is None  # another tree


def _write_custom(path: Path, extra: list[tuple[str, float, object]], spec: BagSpec, drop: tuple[str, ...] = (),
                  edit=None) -> Path:  # type: ignore[no-untyped-def]
    """A ROS 1 bag of the spec's messages minus the ``drop`` topics, edited by ``edit(topic, i, msg)``, plus
    ``extra``."""
    from rosbags.rosbag1 import Writer

    m = _Msgs(False)
    msgs = [(t, s, msg) for t, s, msg in _messages(spec, FRAMES, m) if t not in drop] + extra
    counts: dict[str, int] = {}
    with Writer(path) as w:
        conns: dict[str, object] = {}
        for topic, t, msg in sorted(msgs, key=lambda x: x[1]):
            i = counts[topic] = counts.get(topic, -1) + 1
            msg = edit(topic, i, msg) if edit else msg
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msg.__msgtype__, typestore=m.store)
            w.write(conns[topic], int(round(t * 1e9)), m.serialize(msg))  # type: ignore[arg-type]
    return path


def test_topic_choice_by_flag_and_its_errors(tmp_path: Path) -> None:
    m = _Msgs(False)
    second = [("/cam2/image", T0 + i / 30.0, m.image(T0 + i / 30.0, f.rgb, "rgb8")) for i, f in enumerate(FRAMES)]
    path = _write_custom(tmp_path / "two.bag", second, BagSpec())
    with pytest.raises(DatasetError, match=r"two.bag: 2 colour image topics \(/cam2/image, "
                                           r"/camera/color/image_raw\) found; choose one with --color-topic"):
        RosbagSource(path)
    assert RosbagSource(path, color_topic="/cam2/image").topics.color == "/cam2/image"
    with pytest.raises(DatasetError, match=r"colour topic '/nope' not in the bag \(image topics: /cam2/image, "):
        RosbagSource(path, color_topic="/nope")
    with pytest.raises(DatasetError, match=r"depth topic '/tf' is tf2_msgs/msg/TFMessage, not sensor_msgs/Image"):
        RosbagSource(path, color_topic="/cam2/image", depth_topic="/tf")
    with pytest.raises(DatasetError, match=r"pose topic '/odom' is not a geometry_msgs/PoseStamped topic"):
        RosbagSource(path, color_topic="/cam2/image", pose_topic="/odom")


def test_unknown_encoding_is_named(tmp_path: Path) -> None:
    def yuv(topic: str, i: int, msg):  # type: ignore[no-untyped-def]
        return dataclasses.replace(msg, encoding="yuv422") if topic == "/camera/depth/image_raw" else msg

    path = _write_custom(tmp_path / "yuv.bag", [], BagSpec(), edit=yuv)
    with pytest.raises(DatasetError, match=r"yuv.bag: no depth image topic found; choose one with --depth-topic "
                                           r"\(image topics: /camera/color/image_raw \(rgb8\), "
                                           r"/camera/depth/image_raw \(yuv422\)\)"):
        RosbagSource(path)
    with pytest.raises(DatasetError, match=r"/camera/depth/image_raw message 0: unknown image encoding 'yuv422'"):
        RosbagSource(path, depth_topic="/camera/depth/image_raw")


def test_colour_depth_size_mismatch_is_named(tmp_path: Path) -> None:
    m = _Msgs(False)

    def small(topic: str, i: int, msg):  # type: ignore[no-untyped-def]
        if topic != "/camera/depth/image_raw":
            return msg
        return m.image(T0 + i / 30.0, np.round(FRAMES[i].depth[::2, ::2] * 1000).astype(np.uint16), "16UC1")

    with pytest.raises(DatasetError, match=r"colour topic /camera/color/image_raw is 64x48 but depth topic "
                                           r"/camera/depth/image_raw is 32x24"):
        RosbagSource(_write_custom(tmp_path / "s.bag", [], BagSpec(), edit=small))


def test_a_corrupt_depth_message_is_a_counted_skip(tmp_path: Path) -> None:
    def cut(topic: str, i: int, msg):  # type: ignore[no-untyped-def]
        if topic == "/camera/depth/image_raw" and i == 2:
            return dataclasses.replace(msg, data=msg.data[:100])
        return msg

    src = RosbagSource(_write_custom(tmp_path / "c.bag", [], BagSpec(), edit=cut))
    with pytest.warns(UserWarning, match=r"skipping depth message 2: .*message 2: 16UC1 image data is 100 bytes, "
                                         r"too short for 64x48"):
        frames = list(src)
    assert [f.index for f in frames] == [0, 1, 3] and src.skipped == 1


def test_missing_camera_info_asks_for_intrinsics(tmp_path: Path) -> None:
    path = _write_custom(tmp_path / "noinfo.bag", [], BagSpec(), drop=("/camera/color/camera_info",))
    with pytest.raises(DatasetError, match=r"noinfo.bag: no sensor_msgs/CameraInfo topic in the bag; pass the "
                                           r"intrinsics \(--intrinsics FX,FY,CX,CY\)"):
        RosbagSource(path)
    K = FRAMES[0].K
    f = next(iter(RosbagSource(path, intrinsics=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]))))
    assert np.allclose(f.K, K)


@pytest.mark.parametrize("storage", ["ros1", "mcap", "sqlite3"])
def test_truncated_bag_is_a_one_line_error(tmp_path: Path, storage: str) -> None:
    ros2 = storage != "ros1"
    path = _bag(tmp_path, BagSpec(ros2=ros2, storage=storage))
    file = next(p for p in path.glob("*") if p.suffix in (".mcap", ".db3")) if ros2 else path
    data = file.read_bytes()
    file.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match=r"cannot read the bag, truncated or corrupt\?") as e:
        RosbagSource(path)
    assert "\n" not in str(e.value)


def test_map_a_ros_bag_end_to_end(tmp_path: Path, capsys) -> None:
    posed = _bag(tmp_path, BagSpec(), "posed")
    out = tmp_path / "out"
    assert main(["map", "--data", str(posed), "--format", "rosbag", "--out", str(out), "--iters", "1",
                 "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["poses"] == "dataset" and summary["frames"] == len(FRAMES) and summary["tsdf_blocks"] > 0
    # without /tf the mapper tracks
    bare = _bag(tmp_path, BagSpec(ros2=True, poses=None), "bare")
    assert main(["map", "--data", str(bare), "--format", "rosbag", "--out", str(tmp_path / "o2"), "--iters", "1",
                 "--no-progress"]) == 0
    summary = json.loads((tmp_path / "o2" / "summary.json").read_text())
    assert summary["poses"] == "track" and summary["trajectory_frames"] + summary["lost_frames"] == len(FRAMES)
    capsys.readouterr()
    assert main(["map", "--data", str(posed), "--format", "rosbag", "--out", str(out), "--depth-topic", "/x"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "depth topic '/x' not in the bag" in err and "\n" not in err


def test_serve_takes_the_recording_flags(tmp_path: Path, capsys) -> None:
    """``serve`` opens a bag with the same topic flags as ``map``: without --color-topic a two-camera bag is a
    one-line error naming the flag, with it the viewer maps the chosen camera's frames; a flag of another format is
    refused by name."""
    m = _Msgs(False)
    second = [("/cam2/image", T0 + i / 30.0, m.image(T0 + i / 30.0, f.rgb, "rgb8")) for i, f in enumerate(FRAMES)]
    path = _write_custom(tmp_path / "two.bag", second, BagSpec())
    base = ["serve", "--data", str(path), "--format", "rosbag", "--port", "0", "--host", "127.0.0.1",
            "--semantics", "none", "--exit-after-mapping", "--export-dir", str(tmp_path / "exp")]
    assert main(base) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "choose one with --color-topic" in err
    assert main([*base, "--min-confidence", "1"]) == 2
    assert "--min-confidence is not used by --format rosbag" in capsys.readouterr().err
    assert main([*base, "--color-topic", "/cam2/image"]) == 0
    ck = tmp_path / "exp" / "map.ckpt"
    assert ck.is_file()
    from opengs_fusion.commands.common import load_map

    _, loaded = load_map(ck)
    assert loaded.hmap.stats()["frames"] == len(FRAMES)


def test_every_supported_encoding_decodes() -> None:
    import io

    from PIL import Image

    from opengs_fusion.datasets import ros_decode as rd

    m = _Msgs(True)
    rgb = FRAMES[0].rgb
    alpha = np.full(rgb.shape[:2] + (1,), 255, np.uint8)
    cases = {"rgba8": np.concatenate([rgb, alpha], 2), "bgra8": np.concatenate([rgb[:, :, ::-1], alpha], 2),
             "bgr8": rgb[:, :, ::-1], "rgb8": rgb}
    for enc, arr in cases.items():
        assert np.array_equal(rd.decode_color(rd.IMAGE_TYPE, m.image(0.0, arr, enc), enc), rgb), enc
    mono = rd.decode_color(rd.IMAGE_TYPE, m.image(0.0, rgb[:, :, 1], "mono8"), "mono8")
    assert mono.shape == rgb.shape and np.array_equal(mono[:, :, 2], rgb[:, :, 1])
    mm = np.round(FRAMES[0].depth * 1000).astype(np.uint16)
    big = dataclasses.replace(m.image(0.0, mm.astype(">u2"), "16UC1"), is_bigendian=1)
    assert np.allclose(rd.decode_depth(rd.IMAGE_TYPE, big, "be"), mm / 1000.0)
    metres = FRAMES[0].depth.copy()
    metres[0, :3] = [np.nan, np.inf, -1.0]
    d = rd.decode_depth(rd.IMAGE_TYPE, m.image(0.0, metres, "32FC1"), "f")
    assert np.all(d[0, :3] == 0) and np.array_equal(d[1:], FRAMES[0].depth[1:])
    png = io.BytesIO()
    Image.fromarray(mm).save(png, format="PNG")
    cd = m.T["sensor_msgs/msg/CompressedImage"](header=m.header(0.0, "c"), format="16UC1; compressedDepth png",
                                                data=np.frombuffer(b"\0" * 12 + png.getvalue(), np.uint8))
    assert rd.image_kind(rd.COMPRESSED_TYPE, cd) == "depth"
    assert np.allclose(rd.decode_depth(rd.COMPRESSED_TYPE, cd, "cd"), mm / 1000.0)
    jpg = io.BytesIO()
    Image.fromarray(rgb).save(jpg, format="JPEG", quality=98)
    cj = m.T["sensor_msgs/msg/CompressedImage"](header=m.header(0.0, "c"), format="bgr8; jpeg compressed bgr8",
                                                data=np.frombuffer(jpg.getvalue(), np.uint8))
    assert rd.image_kind(rd.COMPRESSED_TYPE, cj) == "color"
    assert np.abs(rd.decode_color(rd.COMPRESSED_TYPE, cj, "j").astype(float) - rgb).mean() < 3.0
    with pytest.raises(DatasetError, match=r"^where: unreadable image"):
        rd.decode_color(rd.COMPRESSED_TYPE, dataclasses.replace(cj, data=np.zeros(50, np.uint8)), "where")
