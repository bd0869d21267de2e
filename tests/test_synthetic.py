"""The procedural synthetic room: determinism, content, geometry of the renders, GT, disk layout and CLI."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

import numpy as np
import open3d as o3d
import pytest

from opengs_fusion.commands import synth as synth_cmd
from opengs_fusion.datasets.base import DatasetError, SourceOptions
from opengs_fusion.datasets.synthetic import (
    CLASS_NAMES,
    SyntheticConfig,
    SyntheticDirSource,
    SyntheticSource,
    generate_room,
    load_gt,
    write_synthetic,
)
from opengs_fusion.datasets.synthetic.noise import depth_edges as noise_edges

SMALL = SyntheticConfig(seed=0, num_frames=300, width=80, height=60)


@pytest.fixture(scope="module")
def src() -> SyntheticSource:
    return SyntheticSource(SyntheticConfig(seed=0))


def _frames(cfg: SyntheticConfig, options: SourceOptions | None = None) -> list:
    return list(SyntheticSource(cfg, options))


@pytest.mark.slow
def test_same_seed_bit_identical_and_other_seed_differs() -> None:
    opts = SourceOptions(stride=50)
    a, b = _frames(SMALL, opts), _frames(SMALL, opts)
    assert len(a) == len(b) == 6
    for fa, fb in zip(a, b):
        for name in ("rgb", "depth", "instance_mask", "class_mask", "T_wc", "K"):
            np.testing.assert_array_equal(getattr(fa, name), getattr(fb, name))
    # a fresh generation (no memo) gives the same room
    fresh = generate_room(SMALL)
    memo = SyntheticSource(SMALL).room
    assert [b.to_dict() for b in fresh.instances] == [b.to_dict() for b in memo.instances]
    other = SyntheticSource(dataclasses.replace(SMALL, seed=1), opts)
    assert other.room.size != memo.size
    assert not np.array_equal(next(iter(other)).rgb, a[0].rgb)


def test_classes_instances_and_multi_instance(src: SyntheticSource) -> None:
    names = src.class_names
    assert names[0] == "none" and names == list(CLASS_NAMES)
    objs = [b for b in src.instances if b.is_object]
    struct = [b for b in src.instances if not b.is_object]
    assert [b.id for b in src.instances] == list(range(1, len(src.instances) + 1))
    assert {b.class_name for b in struct} == {"wall", "floor", "ceiling"}
    obj_classes = {b.class_name for b in objs}
    assert len(obj_classes) >= 12
    count = {c: sum(b.class_name == c for b in objs) for c in obj_classes}
    assert count["chair"] == 4 and count["bin"] == 2
    assert {"stool", "box", "vase"} <= obj_classes  # distractors of chair, cabinet, bin
    for b in src.instances:
        assert names[b.class_id] == b.class_name
    yaws = {round(float(b.rotation_rpy[2]), 3) for b in objs}
    assert len(yaws) > len(objs) // 2  # yaw varies per instance


def _obb_overlap(a, b, margin: float = 0.0) -> bool:
    za = (a.center[2] - a.size[2] / 2, a.center[2] + a.size[2] / 2)
    zb = (b.center[2] - b.size[2] / 2, b.center[2] + b.size[2] / 2)
    if za[1] <= zb[0] + 1e-6 or zb[1] <= za[0] + 1e-6:
        return False
    axes = []
    for o in (a, b):
        y = o.rotation_rpy[2]
        axes += [np.array([math.cos(y), math.sin(y)]), np.array([-math.sin(y), math.cos(y)])]
    d = b.center[:2] - a.center[:2]
    for ax in axes:
        r = 0.0
        for o, k in ((a, 0), (b, 2)):
            r += (o.size[0] / 2 - margin) * abs(ax @ axes[k]) + (o.size[1] / 2 - margin) * abs(ax @ axes[k + 1])
        if abs(ax @ d) > r:
            return False
    return True


def test_objects_rest_and_do_not_interpenetrate(src: SyntheticSource) -> None:
    objs = [b for b in src.instances if b.is_object]
    lx, ly, _ = src.room.size
    by_class = {c: [b for b in objs if b.class_name == c] for c in {b.class_name for b in objs}}
    for i, a in enumerate(objs):
        for b in objs[i + 1 :]:
            assert not _obb_overlap(a, b, margin=0.002), (a.class_name, b.class_name)
    top = {c: by_class[c][0].center[2] + by_class[c][0].size[2] / 2 for c in ("table", "cabinet")}
    for b in objs:
        bottom = b.center[2] - b.size[2] / 2
        if b.class_name == "monitor":
            assert bottom == pytest.approx(top["table"], abs=1e-6)
        elif b.class_name == "lamp":
            assert bottom == pytest.approx(top["cabinet"], abs=1e-6)
        elif b.class_name == "picture":
            wall_dist = min(lx / 2 - abs(b.center[0]), ly / 2 - abs(b.center[1]))
            assert wall_dist == pytest.approx(b.size[0] / 2, abs=0.005) and bottom > 0.9
        else:
            assert bottom == pytest.approx(0.0, abs=1e-6), b.class_name
        assert abs(b.center[0]) + 0.0 < lx / 2 and abs(b.center[1]) < ly / 2


@pytest.mark.slow
def test_every_object_seen_from_several_viewpoints(src: SyntheticSource) -> None:
    """Default trajectory, 100 of its 300 poses at 320x240: each object >= 100 px in >= 5 % of them."""
    n = len(src.instances) + 1
    hits = np.zeros(n)
    idx = range(0, 300, 3)
    for i in idx:
        lab = src.renderer.render_labels(src.K, src.true_pose(i), 320, 240)
        hits += np.bincount(lab.ravel(), minlength=n) >= 100
    for b in src.instances:
        if b.is_object:
            assert hits[b.id] / len(idx) >= 0.05, (b.class_name, hits[b.id])


def test_trajectory_smooth_and_inside_free_space(src: SyntheticSource) -> None:
    T = np.stack([src.true_pose(i) for i in range(300)])
    step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    dR = np.einsum("nji,njk->nik", T[:-1, :3, :3], T[1:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert step.max() < 0.08 and ang.max() < 6.0
    assert np.all((T[:, 2, 3] > 1.2) & (T[:, 2, 3] < 1.6))
    for R in T[:, :3, :3]:  # proper rotations, OpenCV axes: camera y points down-ish (z up world)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0) and R[2, 1] < 0
    for b in src.instances:  # the camera is never inside (or within 25 cm of) an object box
        if b.is_object:
            q = (T[:, :3, 3] - b.center) @ b.rotation()
            assert np.all(np.any(np.abs(q) > b.size / 2 + 0.25, axis=1)), b.class_name


def test_depth_is_z_depth_on_floor_and_walls(src: SyntheticSource) -> None:
    fr = src.frame(40)
    inst = fr.instance_mask
    h, w = fr.depth.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    d_cam = np.stack([(u - fr.K[0, 2]) / fr.K[0, 0], (v - fr.K[1, 2]) / fr.K[1, 1], np.ones_like(u)], axis=-1)
    d_w = d_cam @ fr.T_wc[:3, :3].T
    o = fr.T_wc[:3, 3]
    lx, ly, _ = src.room.size
    checked = 0
    for b in src.instances:
        if b.class_name not in ("floor", "wall"):
            continue
        m = (inst == b.id) & (fr.depth > 0)
        if b.class_name == "floor":
            t = (0.0 - o[2]) / d_w[..., 2]
        else:
            ax = 0 if abs(b.center[0]) > abs(b.center[1]) else 1
            t = (b.center[ax] - o[ax]) / d_w[..., ax]
        if m.sum():
            np.testing.assert_allclose(fr.depth[m], t[m], atol=2e-4, rtol=1e-5)
            checked += int(m.sum())
    assert checked > 0.3 * h * w
    ray_len = np.linalg.norm(d_w, axis=-1) * fr.depth
    assert np.mean(np.abs(ray_len - fr.depth)[fr.depth > 0]) > 0.01  # ray length differs: this is z-depth


def test_masks_consistent_with_depth() -> None:
    for fr in _frames(SMALL, SourceOptions(stride=37)):
        fr.validate()
        assert fr.instance_mask.dtype == np.int32 and fr.class_mask.dtype == np.int32
        assert np.all(fr.instance_mask[fr.depth > 0] > 0)
        assert np.all(fr.instance_mask > 0)  # closed room: nothing is background
        assert np.all((fr.depth > 0) == (fr.depth <= SMALL.depth_max)) and np.all(fr.depth > 0.05)
        room = SyntheticSource(SMALL).room
        lut = np.array([0] + [b.class_id for b in room.instances])
        np.testing.assert_array_equal(fr.class_mask, lut[fr.instance_mask])
        assert fr.rgb.std() > 10


def test_gt_points_lie_on_rendered_surfaces(src: SyntheticSource) -> None:
    gt = src.gt_points()
    assert 100_000 <= len(gt) <= 300_000
    assert gt.points.dtype == np.float32 and gt.instance_ids.dtype == np.int32 and gt.class_ids.dtype == np.int32
    rng = np.random.default_rng(0)
    sel = rng.choice(len(gt), 20000, replace=False)
    q = o3d.core.Tensor(gt.points[sel])
    dist = src.renderer.scene.compute_distance(q).numpy()
    assert dist.max() < 1e-4
    closest = src.renderer.scene.compute_closest_points(q)["geometry_ids"].numpy().astype(np.int64)
    inst_of = src.renderer._inst_of_geom[closest]
    assert np.mean(inst_of == gt.instance_ids[sel]) > 0.98
    lut = np.array([0] + [b.class_id for b in src.instances])
    np.testing.assert_array_equal(lut[gt.instance_ids], gt.class_ids)
    assert set(np.unique(gt.instance_ids)) == {b.id for b in src.instances}
    # hidden contact faces are not sampled: nothing below the floor's surface layer under the bed
    bed = next(b for b in src.instances if b.class_name == "bed")
    floor_id = next(b.id for b in src.instances if b.class_name == "floor")
    q_local = (gt.points[gt.instance_ids == floor_id] - bed.center) @ bed.rotation()
    assert not np.any(np.all(np.abs(q_local[:, :2]) < bed.size[:2] / 2 - 0.05, axis=1))


def test_noise_options_change_only_what_they_should() -> None:
    opts = SourceOptions(stride=60)
    clean = _frames(SMALL, opts)
    dn = _frames(dataclasses.replace(SMALL, depth_noise=True), opts)
    pn = _frames(dataclasses.replace(SMALL, pose_noise=True), opts)
    dropped = []
    for c, d, p in zip(clean, dn, pn):
        np.testing.assert_array_equal(c.rgb, d.rgb)
        np.testing.assert_array_equal(c.instance_mask, d.instance_mask)
        np.testing.assert_array_equal(c.T_wc, d.T_wc)
        assert not np.array_equal(c.depth, d.depth)
        both = (c.depth > 0) & (d.depth > 0) & ~noise_edges(c.depth, c.instance_mask)  # flying pixels aside
        err = d.depth[both] - c.depth[both]
        assert np.abs(err).max() < 0.2 and 0.0005 < err.std() < 0.05
        np.testing.assert_allclose(d.depth * 1000, np.round(d.depth * 1000), atol=1e-3)  # 1 mm steps
        dropped.append(np.mean((c.depth > 0) & (d.depth == 0)))
        np.testing.assert_array_equal(c.depth, p.depth)
        np.testing.assert_array_equal(c.rgb, p.rgb)
        dt = np.linalg.norm(c.T_wc[:3, 3] - p.T_wc[:3, 3])
        assert 0 < dt < 0.05
        cos = (np.trace(c.T_wc[:3, :3].T @ p.T_wc[:3, :3]) - 1) / 2
        assert np.degrees(np.arccos(np.clip(cos, -1, 1))) < 2.0
    assert 0.005 < np.mean(dropped) < 0.12  # a few % dropped at edges (more at 80x60 than at 320x240)


def test_flying_pixels_float_between_the_surfaces_of_an_edge() -> None:
    """With depth noise, about half of the edge pixels that are not dropped report a depth mixed between the near
    and the far surface around them (within the 3x3 neighbourhood's range); off-edge pixels never do."""
    opts = SourceOptions(stride=60)
    clean = _frames(SMALL, opts)
    noisy = _frames(dataclasses.replace(SMALL, depth_noise=True), opts)
    flying, kept = 0, 0
    for c, d in zip(clean, noisy):
        edge = noise_edges(c.depth, c.instance_mask)
        z = np.where(c.depth > 0, c.depth, np.nan)
        pad = np.pad(z, 1, constant_values=np.nan)
        win = np.stack([pad[i:i + z.shape[0], j:j + z.shape[1]] for i in range(3) for j in range(3)])
        near, far = np.nanmin(win, 0), np.nanmax(win, 0)
        live = edge & (d.depth > 0)
        off = np.abs(d.depth - c.depth) > 0.2
        assert not (off & ~edge & (d.depth > 0)).any()
        f = live & off
        assert np.all(d.depth[f] >= near[f] - 0.01) and np.all(d.depth[f] <= far[f] + 0.01)
        flying += int(f.sum())
        kept += int(live.sum())
    assert flying > 0.1 * kept
    clean_fly = _frames(dataclasses.replace(SMALL, depth_noise=True, flying_pixel_prob=0.0), opts)
    for c, d in zip(clean, clean_fly):
        both = (c.depth > 0) & (d.depth > 0)
        assert np.abs(d.depth[both] - c.depth[both]).max() < 0.2


def test_source_options() -> None:
    s = SyntheticSource(SMALL, SourceOptions(start=10, stride=7, max_frames=4, resize=(40, 30)))
    frames = list(s)
    assert len(s) == 4 and [f.index for f in frames] == [10, 17, 24, 31]
    assert frames[0].rgb.shape == (30, 40, 3) and frames[0].instance_mask.shape == (30, 40)
    assert frames[0].K[0, 0] == pytest.approx(SMALL.intrinsics()[0, 0] / 2)
    assert frames[1].timestamp == pytest.approx(17 / SMALL.fps)


def test_disk_round_trip(tmp_path) -> None:
    cfg = dataclasses.replace(SMALL, depth_noise=True, pose_noise=True)
    mem = SyntheticSource(cfg, SourceOptions(stride=75))
    out = write_synthetic(mem, tmp_path / "seq")
    for name in ("poses.txt", "intrinsics.json", "meta.json", "gt_objects.json", "gt_points.ply", "depth/000003.png"):
        assert (out / name).is_file()
    assert (out / "gt_points.ply").read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    intr = json.loads((out / "intrinsics.json").read_text())
    assert intr["width"] == 80 and intr["height"] == 60
    disk = SyntheticDirSource(out)
    assert len(disk) == len(mem) == 4
    for a, b in zip(mem, disk):
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_array_equal(a.instance_mask, b.instance_mask)
        np.testing.assert_array_equal(a.class_mask, b.class_mask)
        np.testing.assert_array_equal(a.T_wc, b.T_wc)
        np.testing.assert_array_equal(a.K, b.K)
        np.testing.assert_allclose(a.depth, b.depth, atol=0.5 / 5000 + 1e-6)
        assert a.index == b.index and a.timestamp == b.timestamp
    gt = load_gt(out)
    assert gt.class_names == mem.class_names
    assert [i.to_dict() for i in gt.instances] == [i.to_dict() for i in mem.instances]
    ref = mem.gt_points()
    np.testing.assert_array_equal(gt.points.points, ref.points)
    np.testing.assert_array_equal(gt.points.instance_ids, ref.instance_ids)
    assert len(SyntheticDirSource(out, SourceOptions(stride=2))) == 2
    (out / "depth" / "000002.png").unlink()
    with pytest.raises(DatasetError, match="000002.png"):
        SyntheticDirSource(out)
    (out / "rgb" / "000001.png").write_bytes(b"not a png")
    with pytest.raises(DatasetError, match="000001.png"):
        list(SyntheticDirSource(out, SourceOptions(max_frames=2)))
    (out / "meta.json").unlink()
    with pytest.raises(DatasetError, match="meta.json"):
        SyntheticDirSource(out)


def test_a_non_finite_pose_is_named_when_poses_are_read_and_ignored_when_tracking(tmp_path) -> None:
    """A NaN in poses.txt stops the opening with the file and line (not mid-map); opened with its poses ignored
    (``SourceOptions(poses=False)``, what ``--poses track`` does) the frames carry no pose and all of them read."""
    out = write_synthetic(SyntheticSource(SMALL, SourceOptions(stride=75)), tmp_path / "seq")
    lines = (out / "poses.txt").read_text().splitlines()
    row = lines[2].split()
    row[3] = "nan"
    lines[2] = " ".join(row)
    (out / "poses.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"poses.txt:3: the pose of frame 2 is not finite"):
        SyntheticDirSource(out)
    assert len(SyntheticDirSource(out, SourceOptions(max_frames=2))) == 2  # frame 2 not selected: fine
    frames = list(SyntheticDirSource(out, SourceOptions(poses=False)))
    assert len(frames) == 4 and all(f.T_wc is None for f in frames)


def _cli(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    synth_cmd.add_arguments(p)
    return p.parse_args(argv)


def test_cli_writes_layout_and_rejects_bad_arguments(tmp_path, capsys) -> None:
    out = tmp_path / "cli"
    args = _cli(
        ["--seed", "0", "--frames", "3", "--size", "80x60", "--depth-noise", "--out", str(out), "--no-progress"]
    )
    assert synth_cmd.run(args) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["frames"] == 3
    meta = json.loads((out / "meta.json").read_text())
    assert meta["config"]["depth_noise"] is True and meta["num_frames"] == 3
    assert len(list(SyntheticDirSource(out))) == 3
    for bad in ("10", "0x5", "axb", "80x"):
        with pytest.raises(ValueError, match="--size"):
            synth_cmd.run(_cli(["--size", bad, "--out", str(tmp_path / "x")]))
    with pytest.raises(ValueError, match="--frames"):
        synth_cmd.run(_cli(["--frames", "0", "--out", str(tmp_path / "y")]))
    with pytest.raises(ValueError, match="not empty"):
        synth_cmd.run(_cli(["--frames", "2", "--size", "80x60", "--out", str(out)]))
