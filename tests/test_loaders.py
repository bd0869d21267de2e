"""Real-dataset loaders (Replica, ScanNet, TUM RGB-D, 7-Scenes) and the format registry.

Fixture folders are written into tmp_path in each dataset's own on-disk format (16-bit PNG depth in that dataset's
units, its pose text format, JPEG/PNG colour), then read back through the loaders and compared with the values
that were written. The real 7-Scenes sample in <repo>/../shared/data is read in place when present.
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from opengs_fusion.datasets.base import DatasetError, Frame, SourceOptions
from opengs_fusion.datasets.registry import FORMATS, open_source
from opengs_fusion.datasets.replica import ReplicaSource
from opengs_fusion.datasets.scannet import ScanNetSource
from opengs_fusion.datasets.sevenscenes import ColorRegistration, SevenScenesSource, register_color
from opengs_fusion.datasets.tum import ROS_DEFAULT_INTRINSICS, TUMSource, quat_to_pose

W, H = 32, 24
SCALES = {"replica": 6553.5, "scannet": 1000.0, "tum": 5000.0, "7scenes": 1000.0}
REAL_7SCENES = Path(__file__).resolve().parents[2] / "shared/data/7scenes_redkitchen"


# ----------------------------------------------------------------------------------------------------------------
# Fixture writers


@dataclasses.dataclass
class Truth:
    """What a fixture folder holds: per frame depth (m, after quantisation), colour, pose; the intrinsics."""

    depth: list[np.ndarray]
    rgb: list[np.ndarray]
    T_wc: list[np.ndarray]
    K: np.ndarray
    instance: list[np.ndarray] | None = None
    cls: list[np.ndarray] | None = None
    color_paths: list[Path] = dataclasses.field(default_factory=list)
    depth_paths: list[Path] = dataclasses.field(default_factory=list)


def _pose(i: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [0.02 * i, 0.05 * i, -0.01 * i]).as_matrix()
    T[:3, 3] = [0.1 * i, -0.05 * i, 0.02 * i]
    return T


def _rgb(i: int, w: int = W, h: int = H) -> np.ndarray:
    """A smooth colour gradient (JPEG reproduces it within a few levels)."""
    u, v = np.meshgrid(np.linspace(0, 1, w), np.linspace(0, 1, h))
    return (np.stack([u, v, 0.5 * np.ones_like(u) * (1 + i % 2) / 2], -1) * 200 + 20).astype(np.uint8)


def _depth_m(i: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    return (1.0 + 0.05 * u + 0.03 * v + 0.1 * i).astype(np.float64)


def _save_depth(path: Path, depth_m: np.ndarray, units_per_m: float) -> np.ndarray:
    raw = np.round(depth_m * units_per_m).astype(np.uint16)
    Image.fromarray(raw).save(path)
    return raw


def _save_mask(path: Path, ids: np.ndarray) -> None:
    Image.fromarray(ids.astype(np.uint16)).save(path)


def _masks(i: int, w: int = W, h: int = H) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    inst = (u * 4 // w) + 4 * (v * 3 // h) + 1 + i  # 12 blocks of ids
    cls = np.where(u < w // 2, 3, 7)
    return inst.astype(np.int32), cls.astype(np.int32)


def write_7scenes(root: Path, n: int = 4, *, units: float = 1000.0, intrinsics_file: bool = True, ext: str = "png"):
    root.mkdir(parents=True, exist_ok=True)
    K = np.array([[30.0, 0, 16.0], [0, 31.0, 12.0], [0, 0, 1]])
    if intrinsics_file:
        np.savetxt(root / "camera-intrinsics.txt", K)
    t = Truth([], [], [], K if intrinsics_file else np.array([[585.0, 0, 320], [0, 585, 240], [0, 0, 1]]))
    for i in range(n):
        stem = root / f"frame-{i:06d}"
        rgb = _rgb(i)
        Image.fromarray(rgb).save(f"{stem}.color.{ext}")
        raw = _save_depth(Path(f"{stem}.depth.png"), _depth_m(i), units)
        if i == 0:  # invalid markers
            raw[0, 0], raw[0, 1] = 65535, 0
            Image.fromarray(raw).save(f"{stem}.depth.png")
        d = raw.astype(np.float32) / np.float32(units)
        d[(raw == 0) | (raw == 65535)] = 0
        np.savetxt(f"{stem}.pose.txt", _pose(i))
        t.depth.append(d)
        t.rgb.append(rgb)
        t.T_wc.append(_pose(i))
        t.color_paths.append(Path(f"{stem}.color.{ext}"))
        t.depth_paths.append(Path(f"{stem}.depth.png"))
    return t


def write_replica(root: Path, n: int = 4, *, units: float = 6553.5, masks: bool = True) -> Truth:
    res = root / "results"
    res.mkdir(parents=True, exist_ok=True)
    t = Truth([], [], [], np.array([[20.0, 0, 15.5], [0, 20.0, 11.5], [0, 0, 1]]), [], [])
    lines = []
    for i in range(n):
        rgb = _rgb(i)
        Image.fromarray(rgb).save(res / f"frame{i:06d}.jpg", quality=95)
        raw = _save_depth(res / f"depth{i:06d}.png", _depth_m(i), units)
        if masks:
            inst, cls = _masks(i)
            _save_mask(res / f"instance{i:06d}.png", inst)
            _save_mask(res / f"class{i:06d}.png", cls)
            t.instance.append(inst)
            t.cls.append(cls)
        lines.append(" ".join(f"{v:.17g}" for v in _pose(i).ravel()))
        t.depth.append(raw.astype(np.float32) / np.float32(units))
        t.rgb.append(rgb)
        t.T_wc.append(_pose(i))
        t.color_paths.append(res / f"frame{i:06d}.jpg")
        t.depth_paths.append(res / f"depth{i:06d}.png")
    (root / "traj.txt").write_text("\n".join(lines) + "\n")
    return t


REPLICA_KW = {"intrinsics": (20.0, 20.0, 15.5, 11.5), "image_size": (W, H)}


def write_scannet(root: Path, n: int = 4, *, units: float = 1000.0, masks: bool = True) -> Truth:
    for d in ("color", "depth", "pose", "intrinsic"):
        (root / d).mkdir(parents=True, exist_ok=True)
    K4 = np.eye(4)
    K4[:3, :3] = [[28.0, 0, 16.2], [0, 29.0, 11.8], [0, 0, 1]]
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", K4)
    t = Truth([], [], [], K4[:3, :3].copy(), [], [])
    if masks:
        (root / "instance-filt").mkdir()
        (root / "label-filt").mkdir()
    for i in range(n):
        big = _rgb(i, 2 * W, 2 * H)  # colour at twice the depth size, as ScanNet's 1296x968 vs 640x480
        Image.fromarray(big).save(root / "color" / f"{i}.jpg", quality=95)
        raw = _save_depth(root / "depth" / f"{i}.png", _depth_m(i), units)
        np.savetxt(root / "pose" / f"{i}.txt", _pose(i))
        if masks:
            inst, cls = _masks(i, 2 * W, 2 * H)
            Image.fromarray(inst.astype(np.uint8)).save(root / "instance-filt" / f"{i}.png")
            _save_mask(root / "label-filt" / f"{i}.png", cls)
            t.instance.append(_masks(i)[0])
            t.cls.append(_masks(i)[1])
        t.depth.append(raw.astype(np.float32) / np.float32(units))
        t.rgb.append(_rgb(i))
        t.T_wc.append(_pose(i))
        t.color_paths.append(root / "color" / f"{i}.jpg")
        t.depth_paths.append(root / "depth" / f"{i}.png")
    return t


TUM_T0 = 1305031102.0


def write_tum(root: Path, n: int = 4, *, units: float = 5000.0) -> Truth:
    """Depth at 30 Hz; colour 5 ms later; ground truth at 100 Hz (poses at depth time + 3 ms)."""
    (root / "rgb").mkdir(parents=True, exist_ok=True)
    (root / "depth").mkdir(exist_ok=True)
    t = Truth([], [], [], np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]]))
    rgb_lines, depth_lines, gt_lines = ["# colour images", "# timestamp filename"], ["# depth maps"], ["# gt"]
    for i in range(n):
        td = TUM_T0 + i / 30.0
        tr = td + 0.005
        Image.fromarray(_rgb(i)).save(root / "rgb" / f"{tr:.6f}.png")
        raw = _save_depth(root / "depth" / f"{td:.6f}.png", _depth_m(i), units)
        rgb_lines.append(f"{tr:.6f} rgb/{tr:.6f}.png")
        depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
        T = _pose(i)
        q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x y z w
        gt_lines.append(f"{td + 0.003:.6f} " + " ".join(f"{v:.9f}" for v in (*T[:3, 3], *q)))
        gt_lines.append(f"{td + 0.05:.6f} 9 9 9 0 0 0 1")  # a decoy pose further away
        t.depth.append(raw.astype(np.float32) / np.float32(units))
        t.rgb.append(_rgb(i))
        t.T_wc.append(T)
        t.color_paths.append(root / "rgb" / f"{tr:.6f}.png")
        t.depth_paths.append(root / "depth" / f"{td:.6f}.png")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (root / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    return t


def make(fmt: str, tmp_path: Path, **kw) -> tuple[Path, Truth]:
    """Write a 4-frame fixture of ``fmt`` under tmp_path; returns (root, truth)."""
    if fmt == "replica":
        root = tmp_path / "room0"
        return root, write_replica(root, **kw)
    if fmt == "scannet":
        root = tmp_path / "scene0000_00"
        return root, write_scannet(root, **kw)
    if fmt == "tum":
        root = tmp_path / "rgbd_dataset_freiburg1_xyz"
        return root, write_tum(root, **kw)
    root = tmp_path / "seq-01"
    return root, write_7scenes(root, **kw)


def open_fmt(fmt: str, root: Path, options: SourceOptions | None = None):
    return open_source(root, fmt, options, **(REPLICA_KW if fmt == "replica" else {}))


REAL_FORMATS = ("replica", "scannet", "tum", "7scenes")
LOSSY = {"replica", "scannet"}  # JPEG colour


def _check_frames(frames: list[Frame], truth: Truth, fmt: str, indices: list[int]) -> None:
    assert [f.index for f in frames] == indices
    for f, i in zip(frames, indices):
        assert f.depth.dtype == np.float32 and f.depth.shape == (H, W)
        np.testing.assert_allclose(f.depth, truth.depth[i], rtol=0, atol=1e-6)
        np.testing.assert_allclose(f.K, truth.K, atol=1e-9)
        np.testing.assert_allclose(f.T_wc, truth.T_wc[i], atol=1e-6)
        assert f.rgb.dtype == np.uint8 and f.rgb.shape == (H, W, 3)
        want = truth.rgb[i]
        if fmt == "7scenes":  # the loader registers the (unregistered Kinect) colour to the depth pixels
            want = register_color(truth.rgb[i], truth.depth[i], truth.K, ColorRegistration())
        err = np.abs(f.rgb.astype(int) - want.astype(int))
        assert err.mean() < (4.0 if fmt in LOSSY else 1e-9), err.mean()


# ----------------------------------------------------------------------------------------------------------------
# Decoding


@pytest.mark.parametrize("fmt", REAL_FORMATS)
def test_decodes_depth_pose_intrinsics_colour(fmt: str, tmp_path: Path) -> None:
    root, truth = make(fmt, tmp_path)
    src = open_fmt(fmt, root)
    assert len(src) == 4 and src.skipped == 0 and src.name.startswith(fmt)
    frames = list(src)
    _check_frames(frames, truth, fmt, [0, 1, 2, 3])
    assert list(src)[2].index == 2  # iterable more than once
    if fmt == "tum":
        np.testing.assert_allclose([f.timestamp for f in frames], [TUM_T0 + i / 30.0 for i in range(4)], atol=1e-6)
    else:
        np.testing.assert_allclose([f.timestamp for f in frames], [i / 30.0 for i in range(4)])


def test_7scenes_invalid_depth_default_intrinsics_and_jpg(tmp_path: Path) -> None:
    truth = write_7scenes(tmp_path / "seq", n=3, intrinsics_file=False, ext="jpg")
    with pytest.warns(UserWarning, match="no camera-intrinsics.txt: using the 7-Scenes Kinect's fx=fy=585"):
        src = SevenScenesSource(tmp_path / "seq")
    np.testing.assert_allclose(src.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    f0 = next(iter(src))
    assert f0.depth[0, 0] == 0.0 and f0.depth[0, 1] == 0.0  # 65535 and 0 both mean invalid
    np.testing.assert_allclose(f0.depth, truth.depth[0], atol=1e-6)
    src2 = SevenScenesSource(tmp_path / "seq", intrinsics=(10.0, 11.0, 5.0, 6.0))
    np.testing.assert_allclose(src2.K, [[10, 0, 5], [0, 11, 6], [0, 0, 1]])


def test_replica_masks_and_intrinsics_size_guard(tmp_path: Path) -> None:
    root, truth = make("replica", tmp_path)
    frames = list(ReplicaSource(root, **REPLICA_KW))
    for f, inst, cls in zip(frames, truth.instance, truth.cls):
        assert f.instance_mask is not None and f.instance_mask.dtype == np.int32
        np.testing.assert_array_equal(f.instance_mask, inst)
        np.testing.assert_array_equal(f.class_mask, cls)
    # The defaults are NICE-SLAM's 1200x680 intrinsics: a 32x24 frame must not silently get them.
    src = ReplicaSource(root)
    np.testing.assert_allclose(src.K, [[600, 0, 599.5], [0, 600, 339.5], [0, 0, 1]])
    with pytest.raises(DatasetError, match=r"frame000000\.jpg: image is 32x24 but the intrinsics are for 1200x680"):
        next(iter(src))
    # No label images: masks are None.
    root2 = tmp_path / "office0"
    write_replica(root2, n=2, masks=False)
    f = next(iter(ReplicaSource(root2, **REPLICA_KW)))
    assert f.instance_mask is None and f.class_mask is None
    # Labels present for frame 0 but missing for frame 1: an error naming the file, not silently no mask.
    (root / "results" / "class000001.png").unlink()
    with pytest.raises(DatasetError, match=r"class000001\.png: class label file not found"):
        list(ReplicaSource(root, **REPLICA_KW))


def test_scannet_resizes_colour_and_masks_to_depth(tmp_path: Path) -> None:
    root, truth = make("scannet", tmp_path)
    frames = list(ScanNetSource(root))
    for f, inst, cls in zip(frames, truth.instance, truth.cls):
        assert f.rgb.shape == (H, W, 3)
        np.testing.assert_array_equal(f.instance_mask, inst)  # block labels survive a 2x nearest downsample
        np.testing.assert_array_equal(f.class_mask, cls)
    np.testing.assert_allclose(frames[0].K, truth.K)


def test_tum_association_intrinsics_and_quaternions(tmp_path: Path) -> None:
    root, truth = make("tum", tmp_path)
    # Add a depth frame whose nearest colour frame is 40 ms away: skipped with a warning under the 0.02 s default,
    # kept with a looser limit.
    td = TUM_T0 + 4 / 30.0
    Image.fromarray(np.round(_depth_m(4) * 5000).astype(np.uint16)).save(root / "depth" / "late.png")
    with (root / "depth.txt").open("a") as fh:
        fh.write(f"{td:.6f} depth/late.png\n")
    tr = td + 0.04
    Image.fromarray(_rgb(4)).save(root / "rgb" / "late.png")
    with (root / "rgb.txt").open("a") as fh:
        fh.write(f"{tr:.6f} rgb/late.png\n")
    with (root / "groundtruth.txt").open("a") as fh:
        q = Rotation.from_matrix(_pose(4)[:3, :3]).as_quat()
        fh.write(f"{td + 0.003:.6f} " + " ".join(f"{v:.9f}" for v in (*_pose(4)[:3, 3], *q)) + "\n")
    with pytest.warns(UserWarning, match=r"depth frame 4: no colour frame within 0.02 s"):
        src = TUMSource(root)
    assert len(src) == 4 and src.skipped == 1
    _check_frames(list(src), truth, "tum", [0, 1, 2, 3])  # nearest pose picked over the 50 ms decoy
    loose = TUMSource(root, max_dt_rgb=0.05)
    assert len(loose) == 5 and loose.skipped == 0
    # Pose limit: a 0.001 s pose limit drops every frame (poses are 3 ms from the depth times).
    with pytest.warns(UserWarning, match="no ground-truth pose within 0.001 s"):
        strict = TUMSource(root, max_dt_pose=0.001, max_dt_rgb=0.05)
    assert len(strict) == 0 and strict.skipped == 5
    # Intrinsics: freiburg1 from the folder name; ROS default for an unknown camera; explicit override.
    np.testing.assert_allclose(src.K, truth.K)
    other = tmp_path / "my_kinect_seq"
    root.rename(other)
    ros = TUMSource(other, max_dt_rgb=0.05)
    np.testing.assert_allclose(ros.K, [[525, 0, 319.5], [0, 525, 239.5], [0, 0, 1]])
    assert ROS_DEFAULT_INTRINSICS == (525.0, 525.0, 319.5, 239.5)
    given = TUMSource(other, intrinsics=(1.0, 2.0, 3.0, 4.0), max_dt_rgb=0.05)
    np.testing.assert_allclose(given.K, [[1, 0, 3], [0, 2, 4], [0, 0, 1]])


def test_quat_to_pose_matches_scipy() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4) * 3  # not unit: must be normalised
        t = rng.normal(size=3)
        T = quat_to_pose(t, q)
        np.testing.assert_allclose(T[:3, :3], Rotation.from_quat(q).as_matrix(), atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], t)
    assert not np.all(np.isfinite(quat_to_pose(np.zeros(3), np.zeros(4))))


# ----------------------------------------------------------------------------------------------------------------
# Source options


@pytest.mark.parametrize("fmt", REAL_FORMATS)
def test_start_stride_max_frames_resize(fmt: str, tmp_path: Path) -> None:
    root, truth = make(fmt, tmp_path, n=5)
    src = open_fmt(fmt, root, SourceOptions(start=1, stride=2))
    _check_frames(list(src), truth, fmt, [1, 3])
    assert len(open_fmt(fmt, root, SourceOptions(stride=2, max_frames=2))) == 2
    frames = list(open_fmt(fmt, root, SourceOptions(resize=(16, 12), max_frames=2)))
    assert len(frames) == 2
    for f, i in zip(frames, (0, 1)):
        assert f.rgb.shape == (12, 16, 3) and f.depth.shape == (12, 16)
        np.testing.assert_allclose(f.K[:2], truth.K[:2] * 0.5)
        np.testing.assert_allclose(f.depth, truth.depth[i][1::2, 1::2], atol=1e-6)  # nearest: centre samples
        if f.instance_mask is not None:
            assert f.instance_mask.shape == (12, 16)
            assert set(np.unique(f.instance_mask)) <= set(np.unique(truth.instance[i]))


# ----------------------------------------------------------------------------------------------------------------
# Bad input


@pytest.mark.parametrize("fmt", REAL_FORMATS)
def test_missing_depth_file_named(fmt: str, tmp_path: Path) -> None:
    root, truth = make(fmt, tmp_path)
    truth.depth_paths[2].unlink()
    with pytest.raises(DatasetError, match=rf"{truth.depth_paths[2].name}: depth file not found"):
        open_fmt(fmt, root)


@pytest.mark.parametrize("fmt", REAL_FORMATS)
def test_corrupt_colour_named(fmt: str, tmp_path: Path) -> None:
    root, truth = make(fmt, tmp_path)
    truth.color_paths[1].write_bytes(b"\x89PNG this is not an image")
    src = open_fmt(fmt, root)
    it = iter(src)
    next(it)  # frame 0 is fine
    with pytest.raises(DatasetError, match=rf"{truth.color_paths[1].name}: unreadable image"):
        next(it)


@pytest.mark.parametrize("fmt", REAL_FORMATS)
def test_corrupt_depth_named(fmt: str, tmp_path: Path) -> None:
    root, truth = make(fmt, tmp_path)
    truth.depth_paths[0].write_bytes(b"garbage")
    with pytest.raises(DatasetError, match=rf"{truth.depth_paths[0].name}: unreadable image"):
        list(open_fmt(fmt, root))


@pytest.mark.parametrize("fmt", ["replica", "tum", "7scenes"])
def test_colour_depth_size_mismatch_names_both(fmt: str, tmp_path: Path) -> None:
    root, truth = make(fmt, tmp_path)
    cp = truth.color_paths[1]
    Image.fromarray(_rgb(1, 40, 30)).save(cp, format="JPEG" if cp.suffix == ".jpg" else "PNG")
    with pytest.raises(DatasetError) as e:
        list(open_fmt(fmt, root))
    msg = str(e.value)
    assert str(cp) in msg and str(truth.depth_paths[1]) in msg and "40x30" in msg and f"{W}x{H}" in msg


def _nan_pose(fmt: str, root: Path, i: int) -> None:
    if fmt == "replica":
        lines = (root / "traj.txt").read_text().splitlines()
        lines[i] = " ".join(["nan"] * 16)
        (root / "traj.txt").write_text("\n".join(lines) + "\n")
    elif fmt == "scannet":
        (root / "pose" / f"{i}.txt").write_text("\n".join(["-inf -inf -inf -inf"] * 4) + "\n")  # as ScanNet writes
    elif fmt == "7scenes":
        (root / f"frame-{i:06d}.pose.txt").write_text("\n".join(["nan nan nan nan"] * 4) + "\n")
    else:
        lines = (root / "groundtruth.txt").read_text().splitlines()
        j = 1 + 2 * i  # comment line, then (pose, decoy) per frame
        ts = lines[j].split()[0]
        lines[j] = f"{ts} nan nan nan 0 0 0 1"
        (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("fmt", REAL_FORMATS)
def test_nan_pose_skipped_counted_and_warned(fmt: str, tmp_path: Path) -> None:
    root, truth = make(fmt, tmp_path)
    _nan_pose(fmt, root, 2)
    with pytest.warns(UserWarning, match=r"skipping .*(frame 2|depth frame 2): non-finite pose"):
        src = open_fmt(fmt, root)
    assert src.skipped == 1 and len(src) == 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # iterating does not warn again
        frames = list(src)
    _check_frames(frames, truth, fmt, [0, 1, 3])


@pytest.mark.parametrize("fmt", REAL_FORMATS)
def test_wrong_depth_scale_names_file_and_scale(fmt: str, tmp_path: Path) -> None:
    root, truth = make(fmt, tmp_path, units=1.0)  # depth written in metres: raw values 1..4
    with pytest.raises(DatasetError) as e:
        list(open_fmt(fmt, root))
    msg = str(e.value)
    assert str(truth.depth_paths[0]) in msg and f"depth scale {SCALES[fmt]:g}" in msg and "median depth" in msg


def test_non_rigid_pose_rejected(tmp_path: Path) -> None:
    root, _ = make("7scenes", tmp_path)
    T = _pose(1)
    T[:3, :3] *= 2.0
    np.savetxt(root / "frame-000001.pose.txt", T)
    with pytest.raises(DatasetError, match=r"frame-000001\.pose\.txt: pose is not a rigid"):
        SevenScenesSource(root)


@pytest.mark.parametrize(
    ("fmt", "remove", "message"),
    [
        ("replica", "traj.txt", r"traj\.txt: trajectory file not found"),
        ("replica", "results", r"results: Replica results .* folder not found"),
        ("scannet", "pose", r"pose: ScanNet pose folder not found"),
        ("scannet", "intrinsic/intrinsic_depth.txt", r"intrinsic_depth\.txt: ScanNet depth intrinsics file not found"),
        ("tum", "groundtruth.txt", r"groundtruth\.txt: TUM list file not found"),
        ("7scenes", "frame-000003.pose.txt",
         r"frame-000003\.pose\.txt: pose file not found \(1 of the 4 frames have none\): map with --poses track"),
    ],
)
def test_missing_layout_fails_fast(fmt: str, remove: str, message: str, tmp_path: Path) -> None:
    import shutil

    root, _ = make(fmt, tmp_path)
    p = root / remove
    shutil.rmtree(p) if p.is_dir() else p.unlink()
    with pytest.raises(DatasetError, match=message):
        open_fmt(fmt, root)


def test_malformed_text_named(tmp_path: Path) -> None:
    root, _ = make("replica", tmp_path)
    with (root / "traj.txt").open("a") as fh:
        fh.write("1 2 3\n")
    with pytest.raises(DatasetError, match=r"traj\.txt:5: expected 16 numbers"):
        ReplicaSource(root, **REPLICA_KW)
    root, _ = make("tum", tmp_path)
    (root / "depth.txt").write_text("# nothing\nabc depth/x.png\n")
    with pytest.raises(DatasetError, match=r"depth\.txt:2: timestamp 'abc' is not a number"):
        TUMSource(root)


def test_empty_folder_is_not_a_dataset(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no frame-%06d.color.png|jpg files found"):
        SevenScenesSource(tmp_path / "empty")


# ----------------------------------------------------------------------------------------------------------------
# Registry


def test_registry_formats_and_errors(tmp_path: Path) -> None:
    assert FORMATS == ("synthetic", "replica", "scannet", "tum", "7scenes", "folder", "rosbag", "r3d", "realsense")
    with pytest.raises(DatasetError, match="unknown dataset format 'kitti'.*synthetic, replica, scannet, tum, 7scenes, "
                                           "folder, rosbag, r3d, realsense"):
        open_source(tmp_path, "kitti")
    missing = tmp_path / "nope"
    with pytest.raises(DatasetError, match=rf"{missing}: dataset root folder not found"):
        open_source(missing, "replica")
    root, _ = make("7scenes", tmp_path)
    assert isinstance(open_source(root, "7Scenes"), SevenScenesSource)


def test_registry_synthetic_branch(tmp_path: Path) -> None:
    synthetic = pytest.importorskip("opengs_fusion.datasets.synthetic", reason="synthetic module not present yet")
    cls = getattr(synthetic, "SyntheticDirSource", None)
    if cls is None:
        pytest.skip("opengs_fusion.datasets.synthetic has no SyntheticDirSource yet")
    with pytest.raises(DatasetError, match="dataset root folder not found"):
        open_source(tmp_path / "missing", "synthetic")
    (tmp_path / "empty").mkdir()
    try:  # an empty folder: the synthetic loader either rejects it or yields nothing, but it is the one called
        src = open_source(tmp_path / "empty", "synthetic")
    except DatasetError:
        return
    assert isinstance(src, cls)


# ----------------------------------------------------------------------------------------------------------------
# The real 7-Scenes sample (read in place from <repo>/../shared/data)


@pytest.fixture(scope="module")
def redkitchen() -> SevenScenesSource:
    if not (REAL_7SCENES / "frame-000000.depth.png").is_file():
        pytest.skip(f"7-Scenes sample {REAL_7SCENES} not present")
    return SevenScenesSource(REAL_7SCENES)


def test_real_7scenes_sample(redkitchen: SevenScenesSource) -> None:
    src = redkitchen
    assert len(src) == 300 and src.skipped == 0
    np.testing.assert_allclose(src.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    frames = list(open_source(REAL_7SCENES, "7scenes", SourceOptions(stride=30)))
    assert [f.index for f in frames] == list(range(0, 300, 30))
    for f in frames:
        assert f.rgb.shape == (480, 640, 3) and f.depth.shape == (480, 640)
        valid = f.depth[f.depth > 0]
        assert valid.size > 0.5 * f.depth.size
        assert 0.3 < float(np.median(valid)) < 5.0
        assert valid.max() < 10.0  # 65535 markers were zeroed
        assert np.all(np.isfinite(f.T_wc))
        R = f.T_wc[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-3)


def _reproject_depth_error(a: Frame, b: Frame) -> np.ndarray:
    """|z predicted from frame a's depth in frame b - frame b's measured depth| (m), at pixels valid in both."""
    v, u = np.nonzero(a.depth > 0)
    z = a.depth[v, u].astype(np.float64)
    pix = np.stack([u + 0.5, v + 0.5, np.ones_like(z)])  # pixel centres (integer + 0.5)
    pts_a = np.linalg.inv(a.K) @ pix * z
    T_ba = b.T_cw @ a.T_wc
    pts_b = T_ba[:3, :3] @ pts_a + T_ba[:3, 3:4]
    proj = b.K @ pts_b
    ub = np.floor(proj[0] / proj[2]).astype(int)
    vb = np.floor(proj[1] / proj[2]).astype(int)
    ok = (pts_b[2] > 0) & (ub >= 0) & (ub < b.width) & (vb >= 0) & (vb < b.height)
    zb = b.depth[vb[ok], ub[ok]]
    m = zb > 0
    return np.abs(pts_b[2][ok][m] - zb[m])


def test_real_7scenes_reprojection(redkitchen: SevenScenesSource) -> None:
    frames = {f.index: f for f in open_source(REAL_7SCENES, "7scenes", SourceOptions(stride=10, max_frames=2))}
    err = _reproject_depth_error(frames[0], frames[10])
    assert err.size > 100_000
    assert float(np.median(err)) < 0.02, float(np.median(err))
    # The pose convention matters: reading the files as world-to-camera instead gives a far larger error.
    a, b = (dataclasses.replace(f, T_wc=f.T_cw) for f in (frames[0], frames[10]))
    assert float(np.median(_reproject_depth_error(a, b))) > 2 * float(np.median(err))


def test_7scenes_colour_registration_maps_the_colour_camera_onto_the_depth_pixels() -> None:
    """A textured plane seen by a colour camera with its own focal length and baseline, resampled onto the depth
    camera's pixels, equals what the depth camera's pixels see (up to bilinear interpolation)."""
    Hn, Wn = 120, 160
    K = np.array([[146.25, 0, 80.0], [0, 146.25, 60.0], [0, 0, 1]])  # 585 px at 640 wide, scaled to 160
    reg = ColorRegistration()
    Z = 1.5

    def texture(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        return (127.5 + 100 * np.sin(9 * X) * np.cos(7 * Y)).astype(np.float64)

    v, u = np.mgrid[0:Hn, 0:Wn].astype(np.float64)
    fc = reg.focal_ratio * K[0, 0]
    Xc = (u - K[0, 2]) * Z / fc - reg.baseline_x  # point seen by colour pixel (u, v), depth-camera frame
    Yc = (v - K[1, 2] - reg.dy * K[1, 1]) * Z / (reg.focal_ratio * K[1, 1])
    colour_cam = np.repeat(np.clip(texture(Xc, Yc), 0, 255).round().astype(np.uint8)[..., None], 3, 2)
    depth = np.full((Hn, Wn), Z, np.float32)
    got = register_color(colour_cam, depth, K, reg)
    Xd, Yd = (u - K[0, 2]) * Z / K[0, 0], (v - K[1, 2]) * Z / K[1, 1]
    want = texture(Xd, Yd)
    inner = (slice(10, -10), slice(10, -10))
    assert np.abs(got[..., 0].astype(float) - want)[inner].mean() < 3.0
    assert np.abs(colour_cam[..., 0].astype(float) - want)[inner].mean() > 15.0  # unregistered: clearly off
