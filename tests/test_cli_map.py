"""`opengs-fusion map` end to end: outputs, bad input, and resume == uninterrupted run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from opengs_fusion.cli import main
from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource, write_synthetic
from opengs_fusion.io.checkpoint import load_checkpoint


@pytest.fixture(scope="module")
def room_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("room") / "room"
    write_synthetic(SyntheticSource(SyntheticConfig(num_frames=30, width=96, height=72)), out)
    return out


def _map(room: Path, out: Path, *extra: str) -> int:
    return main(["map", "--data", str(room), "--format", "synthetic", "--out", str(out), "--no-progress",
                 "--iters", "4", "--keyframe-every", "5", *extra])  # fmt: skip


@pytest.mark.slow
def test_map_writes_mesh_checkpoint_and_summary(room_dir: Path, tmp_path: Path) -> None:
    assert _map(room_dir, tmp_path / "run", "--semantics", "oracle") == 0
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["frames"] == 30 and summary["keyframes"] >= 6
    assert summary["gaussians"] > 100 and summary["semantic_voxels"] > 100 and summary["mesh_triangles"] > 1000
    assert (tmp_path / "run" / "mesh.ply").stat().st_size > 10000
    ck = load_checkpoint(tmp_path / "run" / "map.ckpt")
    assert len(ck.hmap.gaussians) == summary["gaussians"]
    assert ck.extra["semantics"]["kind"] == "oracle" and ck.extra["semantics"]["dim"] == 384


@pytest.mark.slow
def test_resume_gives_the_same_map_as_an_uninterrupted_run(room_dir: Path, tmp_path: Path) -> None:
    assert _map(room_dir, tmp_path / "full") == 0
    assert _map(room_dir, tmp_path / "half", "--max-frames", "17") == 0
    assert _map(room_dir, tmp_path / "resumed", "--resume", str(tmp_path / "half" / "map.ckpt")) == 0
    a = load_checkpoint(tmp_path / "full" / "map.ckpt").hmap
    b = load_checkpoint(tmp_path / "resumed" / "map.ckpt").hmap
    assert a.tsdf.frames_integrated == b.tsdf.frames_integrated == 30
    assert len(a.keyframes) == len(b.keyframes)
    ga, gb = a.gaussians.to_arrays(), b.gaussians.to_arrays()
    np.testing.assert_array_equal(ga.ids, gb.ids)
    for name in ("means", "quats", "scales", "opacities", "colors"):
        np.testing.assert_allclose(getattr(ga, name), getattr(gb, name), atol=1e-5, err_msg=name)
    sa, sb = a.tsdf.state_arrays(), b.tsdf.state_arrays()
    order_a = np.lexsort(sa["block_keys"].T)
    order_b = np.lexsort(sb["block_keys"].T)
    np.testing.assert_array_equal(sa["block_keys"][order_a], sb["block_keys"][order_b])
    np.testing.assert_allclose(sa["tsdf"][order_a], sb["tsdf"][order_b], atol=1e-6)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--data", "/nonexistent/room", "--format", "synthetic"], "/nonexistent/room"),
        (["--data", "{room}", "--format", "replica"], "results"),
        (["--data", "{room}", "--format", "synthetic", "--resize", "12"], "320x240"),
        (["--data", "{room}", "--format", "synthetic", "--resume", "{room}/meta.json"], "meta.json"),
    ],
)
def test_bad_input_exits_2_with_one_line_reason(room_dir: Path, tmp_path: Path, capsys, argv, message) -> None:
    argv = [a.format(room=room_dir) for a in argv]
    code = main(["map", *argv, "--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err[-1].startswith("error: ") and message in err[-1]
    assert "Traceback" not in "\n".join(err)


@pytest.mark.slow
def test_an_unreadable_frame_mid_sequence_keeps_the_frames_before_it(room_dir: Path, tmp_path: Path, capsys) -> None:
    """A corrupt colour image at frame 20 stops the run with the file named, but the 20 frames before it are saved
    (checkpoint, mesh, summary) and the run can be resumed once the file is fixed."""
    import shutil

    room = tmp_path / "room"
    shutil.copytree(room_dir, room)
    good = (room / "rgb" / "000020.png").read_bytes()
    (room / "rgb" / "000020.png").write_bytes(b"not a png")
    assert _map(room, tmp_path / "run") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and "000020.png: unreadable image" in err[-1] and "--resume" in err[-1]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["frames"] == 20 and "000020.png" in summary["stopped_early"]
    ck = load_checkpoint(tmp_path / "run" / "map.ckpt")
    assert ck.hmap.tsdf.frames_integrated == 20 and len(ck.hmap.gaussians) > 0
    (room / "rgb" / "000020.png").write_bytes(good)
    assert _map(room, tmp_path / "resumed", "--resume", str(tmp_path / "run" / "map.ckpt")) == 0
    assert load_checkpoint(tmp_path / "resumed" / "map.ckpt").hmap.tsdf.frames_integrated == 30


def test_a_run_in_which_every_frame_is_skipped_fails_saying_so(tmp_path: Path, capsys) -> None:
    """A 7-Scenes folder whose every pose is non-finite: each frame is a counted skip with a warning, and the run
    exits 2 naming the folder instead of reporting success with an empty map."""
    from PIL import Image

    room = tmp_path / "seq"
    room.mkdir()
    for i in range(2):
        Image.fromarray(np.full((480, 640, 3), 128, np.uint8)).save(room / f"frame-{i:06d}.color.png")
        Image.fromarray(np.full((480, 640), 1500, np.uint16)).save(room / f"frame-{i:06d}.depth.png")
        (room / f"frame-{i:06d}.pose.txt").write_text("\n".join(["nan nan nan nan"] * 4) + "\n")
    code = main(["map", "--data", str(room), "--format", "7scenes", "--out", str(tmp_path / "run"), "--no-progress",
                 "--poses", "dataset"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and str(room) in err[-1] and "no frame could be mapped" in err[-1]
    # as a command, each skip is said once (the log line), not again as a Python warning
    run = subprocess.run([sys.executable, "-m", "opengs_fusion.cli", "map", "--data", str(room), "--format",
                          "7scenes", "--out", str(tmp_path / "run2"), "--no-progress", "--poses", "dataset"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 2
    for i in range(2):
        assert run.stderr.count(f"skipping frame {i}:") == 1, run.stderr


def test_a_map_with_no_surface_saves_everything_but_the_mesh(tmp_path: Path, caplog, capsys) -> None:
    """Every frame lost (all-zero depth, tracked poses): Open3D writes no file for an empty mesh, so ``mesh.ply`` is
    left out with a warning naming it, and the checkpoint, trajectory and summary (with the lost frames) are saved;
    the command then fails saying that no frame was fused."""
    from PIL import Image

    room = tmp_path / "seq"
    room.mkdir()
    for i in range(3):
        Image.fromarray(np.full((120, 160, 3), 128, np.uint8)).save(room / f"frame-{i:06d}.color.png")
        Image.fromarray(np.zeros((120, 160), np.uint16)).save(room / f"frame-{i:06d}.depth.png")
    out = tmp_path / "run"
    assert main(["map", "--data", str(room), "--format", "7scenes", "--out", str(out), "--no-progress",
                 "--poses", "track"]) == 2
    assert "no frame was fused, all 3 lost (3 no depth)" in capsys.readouterr().err
    assert f"{out / 'mesh.ply'}: not written: the map has no TSDF surface" in caplog.text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["lost_frames"] == 3 and summary["mesh_triangles"] == 0 and summary["lost_reasons"] == {"no depth": 3}
    assert not (out / "mesh.ply").exists() and (out / "map.ckpt").is_file()
    lines = (out / "trajectory.txt").read_text().splitlines()
    assert lines and all(line.startswith("#") for line in lines)  # the header only: lost frames are left out
