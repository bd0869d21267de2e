"""Mapping without ground-truth poses, end to end: the mapper's tracking mode (lost frames change nothing), the
``map --poses track`` CLI on a 7-Scenes folder without pose files and on an unposed RGB-D folder,
``trajectory.txt`` and ``eval-traj``."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from opengs_fusion.cli import main
from opengs_fusion.datasets.base import SourceOptions
from opengs_fusion.datasets.rgbd_folder import RGBDFolderSource
from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource
from opengs_fusion.mapping.mapper import Mapper, MapperConfig
from opengs_fusion.tracking.trajectory import Trajectory, read_tum, write_tum

_REPO = Path(__file__).resolve().parents[1]
# ../shared next to the checkout (a worktree under wt/ finds it one level further up)
SEVEN = next((p / "shared/data/7scenes_redkitchen" for p in (_REPO.parent, _REPO.parent.parent)
              if (p / "shared/data/7scenes_redkitchen").is_dir()), _REPO.parent / "shared/data/7scenes_redkitchen")


def _small_mapper(**kw: object) -> Mapper:
    return Mapper(MapperConfig(iters_new=2, iters_window=2, poses="track", **kw))  # type: ignore[arg-type]


def test_lost_frames_are_not_mapped_and_change_nothing() -> None:
    room = SyntheticSource(SyntheticConfig(num_frames=300, width=160, height=120))
    mapper = _small_mapper(keyframe_every=3)
    frames = [room.frame(i) for i in range(8)]
    for f in frames[:6]:
        info = mapper.step(dataclasses.replace(f, T_wc=None))  # unposed frames are tracked
        assert not info.lost and info.T_wc is not None
    rng = np.random.default_rng(0)
    noise = dataclasses.replace(frames[6], depth=rng.uniform(0.5, 4.0, frames[6].depth.shape).astype(np.float32),
                                rgb=rng.integers(0, 256, frames[6].rgb.shape, dtype=np.uint8))
    empty = dataclasses.replace(frames[6], depth=np.zeros_like(frames[6].depth))
    T_jump = frames[6].T_wc.copy()  # the view from 1 m beside the true camera (towards the room centre)
    T_jump[:3, 3] += np.array([-0.3, -1.0, 0.0]) * (1.0 / np.linalg.norm([-0.3, -1.0, 0.0]))
    view = room.render_view(frames[6].K, T_jump, frames[6].width, frames[6].height)
    jump = dataclasses.replace(frames[6], rgb=view.rgb, depth=view.depth)
    for bad in (noise, empty, jump):
        before = mapper.map.stats()
        n_traj = len(mapper.trajectory)
        info = mapper.step(bad)
        assert info.lost and info.tracking is not None and not info.tracking.ok
        after = mapper.map.stats()
        assert after["gaussians"] == before["gaussians"] and after["tsdf_blocks"] == before["tsdf_blocks"]
        assert after["frames"] == before["frames"] and len(mapper.trajectory) == n_traj
    assert mapper.lost_frames == 3 and sum(mapper.lost_reasons.values()) == 3
    info = mapper.step(frames[6])  # resumes
    assert not info.lost
    gt = np.linalg.inv(frames[0].T_wc) @ frames[6].T_wc
    assert np.linalg.norm(info.T_wc[:3, 3] - gt[:3, 3]) < 0.05
    state = mapper.state()  # the trajectory and the loss counts survive a checkpoint
    other = _small_mapper(keyframe_every=3)
    other.load_state(state)
    assert len(other.trajectory) == 7 and other.lost_frames == 3


def test_dataset_poses_still_mapped_as_given() -> None:
    room = SyntheticSource(SyntheticConfig(num_frames=300, width=96, height=72))
    mapper = Mapper(MapperConfig(iters_new=1, iters_window=0))
    f = room.frame(3)
    info = mapper.step(f)
    assert info.tracking is None and mapper.tracker is None and np.array_equal(info.T_wc, f.T_wc)
    assert mapper.trajectory[0][0] == pytest.approx(f.timestamp)


@pytest.mark.parametrize("poses", ["dataset", "track"])
def test_a_frame_without_depth_to_fuse_is_skipped_and_counted(poses: str) -> None:
    """All-zero depth, or depth all beyond the TSDF's depth_max (wrong units), first or mid-sequence: the frame is
    counted as lost with reason "no depth" and changes nothing; Open3D never sees it (it refuses such a frame)."""
    room = SyntheticSource(SyntheticConfig(num_frames=300, width=96, height=72))
    mapper = Mapper(MapperConfig(iters_new=1, iters_window=0, poses=poses))  # type: ignore[arg-type]
    frames = [room.frame(i) for i in range(4)]
    far = dataclasses.replace(frames[0], depth=frames[0].depth * np.float32(10.0))  # 0.1 mm read as mm
    empty = dataclasses.replace(frames[2], depth=np.zeros_like(frames[2].depth))
    for f in (far, frames[1], empty, frames[3]):
        before = mapper.map.stats()
        info = mapper.step(f)
        after = mapper.map.stats()
        if f is far or f is empty:
            assert info.lost and info.T_wc is None
            assert after["frames"] == before["frames"] and after["tsdf_blocks"] == before["tsdf_blocks"]
        else:
            assert not info.lost
    assert mapper.lost_frames == 2 and mapper.lost_reasons == {"no depth": 2}
    assert len(mapper.trajectory) == 2 and mapper.map.stats()["frames"] == 2


def _seven_without_poses(dst: Path, n: int) -> Path:
    dst.mkdir(parents=True)
    shutil.copy(SEVEN / "camera-intrinsics.txt", dst)
    for i in range(n):
        for suffix in ("color.jpg", "depth.png"):
            shutil.copy(SEVEN / f"frame-{i:06d}.{suffix}", dst)
    return dst


@pytest.mark.skipif(not SEVEN.is_dir(), reason="7-Scenes sample not present")
def test_map_track_on_7scenes_without_pose_files(tmp_path: Path, capsys) -> None:
    data = _seven_without_poses(tmp_path / "seq", 20)
    out = tmp_path / "out"
    code = main(["map", "--data", str(data), "--format", "7scenes", "--poses", "track", "--out", str(out),
                 "--resize", "320x240", "--iters", "2", "--no-progress"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["poses"] == "track" and summary["frames"] == 20
    assert summary["lost_frames"] == 0 and summary["trajectory_frames"] == 20
    est = read_tum(out / "trajectory.txt")
    assert len(est) == 20 and np.allclose(est.timestamps, np.arange(20) / 30.0, atol=1e-6)
    assert np.allclose(est.poses[0], np.eye(4))  # the first frame defines the world frame
    # score against the dataset's poses with eval-traj
    gt = [np.loadtxt(SEVEN / f"frame-{i:06d}.pose.txt") for i in range(20)]
    write_tum(tmp_path / "gt.txt", Trajectory.from_lists(np.arange(20) / 30.0, gt))
    capsys.readouterr()
    assert main(["eval-traj", str(out / "trajectory.txt"), str(tmp_path / "gt.txt"), "--json"]) == 0
    figures = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert figures["matched"] == 20 and figures["ate_rmse_cm"] < 3.0
    # the default pose mode of a folder without pose files is "track", and the run says so
    capsys.readouterr()
    code = main(["map", "--data", str(data), "--format", "7scenes", "--out", str(tmp_path / "o2"), "--max-frames",
                 "3", "--resize", "160x120", "--iters", "1", "--no-progress"])
    assert code == 0 and json.loads((tmp_path / "o2" / "summary.json").read_text())["poses"] == "track"
    assert f"{data}: the source has no camera poses: estimating them online" in capsys.readouterr().err


def _write_folder(root: Path, n: int) -> SyntheticSource:
    room = SyntheticSource(SyntheticConfig(num_frames=300, width=160, height=120))
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    for i in range(n):
        f = room.frame(i)
        Image.fromarray(f.rgb).save(root / "rgb" / f"{i:04d}.png")
        Image.fromarray(np.round(f.depth * 1000).astype(np.uint16)).save(root / "depth" / f"{i:04d}.png")
    K = room.K
    (root / "intrinsics.txt").write_text(f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n")
    return room


def test_unposed_folder_source_and_map(tmp_path: Path) -> None:
    room = _write_folder(tmp_path / "rec", 6)
    src = RGBDFolderSource(tmp_path / "rec", SourceOptions(max_frames=4))
    frames = list(src)
    assert len(frames) == 4 and all(f.T_wc is None for f in frames) and not src.has_poses
    assert np.allclose(frames[0].K, room.K) and frames[2].timestamp == pytest.approx(2 / 30.0)
    assert np.abs(frames[1].depth - room.frame(1).depth).max() < 1e-3
    out = tmp_path / "out"
    assert main(["map", "--data", str(tmp_path / "rec"), "--format", "folder", "--out", str(out), "--iters", "1",
                 "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["poses"] == "track" and summary["trajectory_frames"] + summary["lost_frames"] == 6
    assert len(read_tum(out / "trajectory.txt")) == summary["trajectory_frames"] >= 5


def test_map_refuses_dataset_poses_without_poses_and_says_when_nothing_was_fused(tmp_path: Path, capsys,
                                                                                 caplog) -> None:
    _write_folder(tmp_path / "rec", 3)
    args = ["map", "--data", str(tmp_path / "rec"), "--format", "folder", "--iters", "1", "--no-progress"]
    assert main([*args, "--out", str(tmp_path / "a"), "--poses", "dataset"]) == 2
    assert "--poses dataset, but this folder source has no camera poses" in capsys.readouterr().err
    for i in range(3):  # every depth 12 m: a plausible median, all of it beyond the TSDF's 8 m (wrong units)
        Image.fromarray(np.full((120, 160), 12000, np.uint16)).save(tmp_path / "rec" / "depth" / f"{i:04d}.png")
    assert main([*args, "--out", str(tmp_path / "b")]) == 2
    assert "no frame was fused, all 3 lost (3 no depth)" in capsys.readouterr().err
    assert "median 12 m: check the depth units" in caplog.text


def test_a_bad_first_frame_says_nothing_was_mapped(tmp_path: Path, capsys) -> None:
    _write_folder(tmp_path / "rec", 3)
    (tmp_path / "rec" / "rgb" / "0000.png").write_bytes(b"not a png")
    assert main(["map", "--data", str(tmp_path / "rec"), "--format", "folder", "--out", str(tmp_path / "o"),
                 "--iters", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "0000.png" in err and "at the first frame: nothing was mapped" in err and "--resume" not in err


def test_depth_scale_flag_reads_depth_in_other_units(tmp_path: Path) -> None:
    room = _write_folder(tmp_path / "rec", 3)
    for i in range(3):  # TUM's units: 5000 per metre
        d = np.round(room.frame(i).depth * 5000).astype(np.uint16)
        Image.fromarray(d).save(tmp_path / "rec" / "depth" / f"{i:04d}.png")
    src = RGBDFolderSource(tmp_path / "rec", depth_scale=5000)
    assert np.abs(next(iter(src)).depth - room.frame(0).depth).max() < 1e-3
    out = tmp_path / "out"
    assert main(["map", "--data", str(tmp_path / "rec"), "--format", "folder", "--depth-scale", "5000", "--out",
                 str(out), "--iters", "1", "--no-progress"]) == 0
    assert json.loads((out / "summary.json").read_text())["lost_frames"] == 0
    assert main(["map", "--data", str(tmp_path / "rec"), "--format", "synthetic", "--depth-scale", "5000", "--out",
                 str(out)]) == 2  # not a flag of that format


def test_map_with_dataset_poses_writes_the_trajectory(tmp_path: Path) -> None:
    from opengs_fusion.datasets.synthetic import write_synthetic

    write_synthetic(SyntheticSource(SyntheticConfig(num_frames=6, width=96, height=72)), tmp_path / "room")
    out = tmp_path / "out"
    assert main(["map", "--data", str(tmp_path / "room"), "--format", "synthetic", "--out", str(out), "--iters", "1",
                 "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["poses"] == "dataset" and summary["lost_frames"] == 0
    traj = read_tum(out / "trajectory.txt")
    room = SyntheticSource(SyntheticConfig(num_frames=6, width=96, height=72))
    assert len(traj) == 6 and np.allclose(traj.poses[2], room.frame(2).T_wc, atol=1e-5)


def test_eval_traj_reports_bad_files_in_one_line(tmp_path: Path, capsys) -> None:
    (tmp_path / "a.txt").write_text("0 0 0\n")
    assert main(["eval-traj", str(tmp_path / "a.txt"), str(tmp_path / "a.txt")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "a.txt:1" in err


def test_eval_traj_warns_when_most_poses_do_not_match(tmp_path: Path, capsys) -> None:
    """A folder recording's trajectory starts at 0 s; ground truth written with the dataset's own clock matches only
    where the two time lines overlap: the figures come with a warning naming the counts."""
    room = SyntheticSource(SyntheticConfig(num_frames=300, width=96, height=72))
    poses = [room.frame(i).T_wc for i in range(40)]
    write_tum(tmp_path / "est.txt", Trajectory.from_lists([i / 30 for i in range(40)], poses))
    write_tum(tmp_path / "gt.txt", Trajectory.from_lists([(i + 30) / 30 for i in range(40)], poses))
    assert main(["eval-traj", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt"), "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["matched"] == 10 and json.loads(out)["estimated"] == 40
    assert "only 10 of the 40 estimated poses" in err
    write_tum(tmp_path / "gt.txt", Trajectory.from_lists([i / 30 for i in range(40)], poses))
    assert main(["eval-traj", str(tmp_path / "est.txt"), str(tmp_path / "gt.txt")]) == 0
    out, err = capsys.readouterr()
    assert "(40 poses matched)" in out and err == ""


def test_viewer_controller_reports_tracking_and_lost_frames() -> None:
    from app.mapping_thread import MappingController
    from app.sources import SourceSpec, source_factory
    from app.viewer import tracking_line

    spec = SourceSpec(synthetic=dict(width=96, height=72, num_frames=300), options=SourceOptions(max_frames=5))
    cfg = MapperConfig(keyframe_every=10, iters_new=1, iters_window=0, poses="track")
    ctl = MappingController(source_factory(spec), lambda: Mapper(cfg, None)).start()
    try:
        s = ctl.wait_for(lambda s: s.state == "done", 120)
        assert s.frames_done == 5 and s.tracking == "tracked" and s.lost_frames == 0
        assert len(ctl.trajectory()) == 5 and not ctl.lost_mask().any()
        assert np.allclose(ctl.trajectory()[0], 0.0)  # tracked poses: the first camera is the world origin
        assert "tracking: **tracked** · lost 0" in tracking_line(s)
    finally:
        ctl.stop()
    assert tracking_line(dataclasses.replace(s, tracking="", lost_frames=0)) == ""
