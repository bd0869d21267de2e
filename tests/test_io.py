"""Checkpoints (bit-identical round trip, atomic writes, bad files) and exports (3DGS PLY, mesh, objects JSON)."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import open3d as o3d
import pytest
import torch
from PIL import Image

from opengs_fusion.cli import main
from opengs_fusion.edit import Editor, ObjectRegistry, parse_instruction
from opengs_fusion.io import checkpoint as ckmod
from opengs_fusion.io.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from opengs_fusion.io.mesh import export_mesh
from opengs_fusion.io.objects_json import read_objects_json, write_objects_json
from opengs_fusion.io.ply import C0, SPLAT_PROPERTIES, read_splats_ply, write_object_ply, write_splats_ply
from opengs_fusion.map.gaussians import PARAMS
from opengs_fusion.map.hybrid import HybridMap
from opengs_fusion.map.snapshot import KeyframeInfo
from opengs_fusion.map.tsdf import TSDFConfig
from opengs_fusion.mapping.mapper import Mapper, MapperConfig
from opengs_fusion.query.objects import QueryObject, fit_oriented_box

K = np.array([[80.0, 0, 32], [0, 80.0, 24], [0, 0, 1]])
W, H = 64, 48


def build_map(seed: int = 0) -> tuple[HybridMap, list[QueryObject]]:
    """A wall at z = 2 m seen by two frames, Gaussians of three objects on it, semantic voxels, two keyframes."""
    rng = np.random.default_rng(seed)
    h = HybridMap(TSDFConfig())
    for dx in (0.0, 0.1):
        T = np.eye(4)
        T[0, 3] = dx
        h.integrate(np.full((H, W), 2.0, np.float32), K, T, rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    objs = []
    for i, (name, c) in enumerate((("chair", (-0.5, 0, 2)), ("chair", (0.5, 0, 2)), ("lamp", (0, 0.4, 2)))):
        m = (np.asarray(c) + rng.normal(0, 0.08, (40, 3))).astype(np.float32)
        q = rng.normal(size=(40, 4))
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        vox = h.voxel_ids(m)
        ids = h.gaussians.add(m, q, rng.uniform(0.01, 0.05, (40, 3)), rng.uniform(0.2, 0.9, 40),
                              rng.uniform(0, 1, (40, 3)), vox, i % 2).numpy()
        h.fuse_semantics(vox, rng.normal(size=(40, 16)).astype(np.float32), rng.uniform(0.5, 1, 40))
        objs.append(QueryObject(id=i, query=name, gaussian_ids=ids, voxel_ids=np.unique(vox),
                                box=fit_oriented_box(m), score=0.9, threshold=0.6, threshold_source="fixed"))
    state = h.gaussians.export_state()  # non-trivial optimiser state, set through the map's own state import
    for k in PARAMS:
        state["exp_avg"][k] = torch.randn(state["params"][k].shape).numpy()
        state["exp_avg_sq"][k] = torch.rand(state["params"][k].shape).numpy()
    state["adam_steps"] = 7
    with h.mutate():
        h.gaussians.import_state(state)
    for f in range(2):
        T = np.eye(4)
        T[0, 3] = 0.1 * f
        h.add_keyframe(KeyframeInfo(
            frame_index=f * 10, T_wc=T, K=K.copy(), width=W, height=H,
            depth=np.full((H, W), 2.0, np.float32), region_labels=rng.integers(0, 3, (H, W)).astype(np.int32),
            region_embeddings=rng.normal(size=(3, 16)).astype(np.float16),
            region_confidences=rng.uniform(0, 1, 3).astype(np.float32),
            rgb=rng.integers(0, 255, (H, W, 3), dtype=np.uint8)))
    h.add_keyframe(KeyframeInfo(frame_index=30, T_wc=np.eye(4), K=K.copy(), width=W, height=H))  # no images
    return h, objs


def tsdf_sorted(h: HybridMap) -> dict[str, np.ndarray]:
    s = h.tsdf.state_arrays()
    keys = s["block_keys"]
    o = np.lexsort(keys.T[::-1])
    return {k: (v[o] if k != "frames_integrated" else v) for k, v in s.items()}


def assert_same_map(a: HybridMap, b: HybridMap) -> None:
    ta, tb = tsdf_sorted(a), tsdf_sorted(b)
    assert ta.keys() == tb.keys()
    for k in ta:
        assert ta[k].dtype == tb[k].dtype and np.array_equal(ta[k], tb[k]), k
    sa, sb = a.semantics.arrays(), b.semantics.arrays()
    for f in ("voxel_ids", "embeddings", "confidences"):
        x, y = getattr(sa, f), getattr(sb, f)
        assert x.dtype == y.dtype and np.array_equal(x, y), f
    ga, gb = a.gaussians, b.gaussians
    oa, ob = torch.argsort(ga.ids), torch.argsort(gb.ids)
    for d1, d2 in ((ga.params, gb.params), (ga.exp_avg, gb.exp_avg), (ga.exp_avg_sq, gb.exp_avg_sq)):
        for k in PARAMS:
            assert torch.equal(d1[k].detach()[oa], d2[k].detach()[ob]), k
    for f in ("ids", "voxel_ids", "keyframes"):
        x, y = getattr(ga, f)[oa], getattr(gb, f)[ob]
        assert x.dtype == y.dtype and torch.equal(x, y), f
    assert ga.adam_steps == gb.adam_steps and ga.next_id == gb.next_id
    assert len(a.keyframes) == len(b.keyframes)
    for ka, kb in zip(a.keyframes, b.keyframes):
        for f in dataclasses.fields(KeyframeInfo):
            x, y = getattr(ka, f.name), getattr(kb, f.name)
            if isinstance(x, np.ndarray):
                assert x.dtype == y.dtype and np.array_equal(x, y), f.name
            else:
                assert x == y, f.name


def test_checkpoint_round_trip_is_bit_identical(tmp_path):
    h, objs = build_map()
    cfg = MapperConfig(keyframe_every=7, tsdf=TSDFConfig(voxel_size=0.05, w_max=32.0), seed=3)
    mapper = Mapper(cfg, hybrid_map=h)
    mapper.rng.random(5)
    mapper.frames_seen, mapper._since_kf, mapper._last_kf_pose = 21, 4, np.eye(4) * 1.5
    reg = ObjectRegistry(objs)
    editor = Editor(h, reg)
    editor.apply(parse_instruction("move the lamp 20 cm up"), "move the lamp 20 cm up")
    p = tmp_path / "map.ogsf"
    size = save_checkpoint(p, h, mapper_config=cfg, mapper_state=mapper.state(), objects=reg,
                           history=editor.history, extra={"dataset": "unit"})
    assert size == p.stat().st_size
    ck = load_checkpoint(p)
    assert_same_map(h, ck.hmap)
    assert ck.hmap.version == h.version and ck.format_version == ckmod.FORMAT_VERSION
    assert ck.mapper_config == cfg and isinstance(ck.mapper_config.tsdf, TSDFConfig)
    assert ck.extra == {"dataset": "unit"}
    m2 = Mapper(ck.mapper_config, hybrid_map=ck.hmap)
    m2.load_state(ck.mapper_state)
    assert (m2.frames_seen, m2._since_kf) == (21, 4) and np.array_equal(m2._last_kf_pose, mapper._last_kf_pose)
    assert np.array_equal(m2.rng.random(10), mapper.rng.random(10))  # the RNG continues exactly
    assert isinstance(ck.objects, ObjectRegistry) and len(ck.objects) == 3
    lamp = ck.objects.resolve("the lamp")[0]
    assert np.array_equal(lamp.gaussian_ids, reg.resolve("the lamp")[0].gaussian_ids)
    assert np.allclose(lamp.box.center, reg.resolve("the lamp")[0].box.center)
    # the saved history still undoes on the restored map, to the same state as on the live one
    Editor(ck.hmap, ck.objects, ck.history).undo()
    editor.undo()
    assert_same_map(h, ck.hmap)
    # the TSDF of the restored map keeps integrating like the original
    for m in (h, ck.hmap):
        m.integrate(np.full((H, W), 1.9, np.float32), K, np.eye(4), np.zeros((H, W, 3), np.uint8))
    assert_same_map(h, ck.hmap)


def test_truncated_checkpoint_refused_and_original_survives(tmp_path):
    h, objs = build_map()
    p = tmp_path / "map.ogsf"
    save_checkpoint(p, h, objects=objs)
    data = p.read_bytes()
    for cut in (len(data) // 2, len(data) - 1, 40, 10):
        bad = tmp_path / f"cut{cut}.ogsf"
        bad.write_bytes(data[:cut])
        with pytest.raises(CheckpointError, match=f"cut{cut}.ogsf.*truncated"):
            load_checkpoint(bad)
    manifest, data_off = ckmod.read_manifest(p)
    first = next(a for a in manifest["arrays"].values() if a["nbytes"] > 8)
    flipped = bytearray(data)
    flipped[data_off + first["offset"] + 3] ^= 0xFF
    (tmp_path / "flip.ogsf").write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError, match="corrupted"):
        load_checkpoint(tmp_path / "flip.ogsf")
    assert_same_map(h, load_checkpoint(p).hmap)


def test_foreign_and_missing_files_refused(tmp_path):
    png = tmp_path / "photo.ogsf"
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(png, format="PNG")
    with pytest.raises(CheckpointError, match="photo.ogsf is not an OpenGS-Fusion checkpoint"):
        load_checkpoint(png)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "absent.ogsf")
    assert main(["export", str(png), "--what", "splats", "--out", str(tmp_path / "x.ply")]) == 2


def test_failing_save_leaves_previous_checkpoint_intact(tmp_path, monkeypatch):
    h, objs = build_map()
    p = tmp_path / "map.ogsf"
    save_checkpoint(p, h, objects=objs)
    good = p.read_bytes()
    h.gaussians.add(np.zeros((1, 3)), np.array([[1.0, 0, 0, 0]]), np.full((1, 3), 0.02), np.array([0.5]),
                    np.zeros((1, 3)), h.voxel_ids(np.zeros((1, 3))), 0)
    with pytest.raises(CheckpointError, match="cannot store a value of type set"):
        save_checkpoint(p, h, mapper_state={"bad": {1, 2}})
    assert p.read_bytes() == good

    def broken_fsync(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ckmod.os, "fsync", broken_fsync)
    with pytest.raises(CheckpointError, match="write failed.*previous file is untouched"):
        save_checkpoint(p, h)
    monkeypatch.undo()
    assert p.read_bytes() == good
    assert sorted(os.listdir(tmp_path)) == ["map.ogsf"]  # no temp files left behind
    assert len(load_checkpoint(p).hmap.gaussians) == 120


def test_splat_ply_layout_and_round_trip(tmp_path):
    h, objs = build_map()
    g = h.snapshot().gaussians
    p = tmp_path / "splats.ply"
    assert write_splats_ply(p, g) == len(g)
    raw = p.read_bytes()
    header = raw[: raw.index(b"end_header\n") + len(b"end_header\n")].decode("ascii").splitlines()
    assert header[:3] == ["ply", "format binary_little_endian 1.0", f"element vertex {len(g)}"]
    assert header[3:-1] == [f"property float {n}" for n in SPLAT_PROPERTIES]
    assert SPLAT_PROPERTIES == ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
                                "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")
    assert len(raw) == len(b"\n".join(h_.encode() for h_ in header)) + 1 + len(g) * 17 * 4
    # raw values follow the 3DGS conventions
    rec = np.frombuffer(raw[raw.index(b"end_header\n") + 11 :], dtype="<f4").reshape(len(g), 17)
    assert np.allclose(0.5 + C0 * rec[:, 6:9], g.colors, atol=1e-6)
    assert np.allclose(1 / (1 + np.exp(-rec[:, 9])), g.opacities, atol=1e-6)
    assert np.allclose(np.exp(rec[:, 10:13]), g.scales, rtol=1e-6)
    assert np.allclose(rec[:, 13:17], g.quats, atol=1e-6)
    back = read_splats_ply(p, voxel_size=h.voxel_size)
    for f in ("means", "quats", "scales", "opacities", "colors"):
        assert np.allclose(getattr(back, f), getattr(g, f), atol=1e-6, rtol=1e-5), f
    assert np.array_equal(back.voxel_ids, h.voxel_ids(g.means))
    assert len(o3d.io.read_point_cloud(str(p)).points) == len(g)  # a generic PLY reader agrees
    # per-object PLY: exactly the object's Gaussians
    q = tmp_path / "lamp.ply"
    assert write_object_ply(q, g, objs[2].gaussian_ids) == 40
    lamp = read_splats_ply(q)
    sel = np.isin(g.ids, objs[2].gaussian_ids)
    assert np.allclose(lamp.means, g.means[sel], atol=0)
    with pytest.raises(ValueError, match="none of the object"):
        write_object_ply(q, g, np.array([10_000]))


def test_mesh_and_objects_exports(tmp_path):
    h, objs = build_map()
    nv, nt = export_mesh(tmp_path / "mesh.ply", h)
    mesh = o3d.io.read_triangle_mesh(str(tmp_path / "mesh.ply"))
    assert nt > 0 and len(mesh.triangles) == nt and len(mesh.vertices) == nv
    z = np.asarray(mesh.vertices)[:, 2]
    assert abs(np.median(z) - 2.0) < 0.05  # the wall
    with pytest.raises(ValueError, match="not a 3DGS PLY, missing vertex properties"):
        read_splats_ply(tmp_path / "mesh.ply")
    with pytest.raises(ValueError, match="no TSDF surface"):
        export_mesh(tmp_path / "empty.ply", HybridMap())
    n = write_objects_json(tmp_path / "objects.json", objs, metadata={"scene": "unit"})
    doc = read_objects_json(tmp_path / "objects.json")
    assert n == 3 and doc["metadata"] == {"scene": "unit"} and doc["frame"] == "world"
    assert doc["objects"] == [json.loads(json.dumps(o.to_json())) for o in objs]
    assert len(doc["objects"][0]["center"]) == 3 and len(doc["objects"][0]["rotation_rpy"]) == 3


@pytest.mark.slow
def test_export_command(tmp_path, capsys):
    h, objs = build_map()
    p = tmp_path / "map.ogsf"
    save_checkpoint(p, h, objects=ObjectRegistry(objs))
    assert main(["export", str(p), "--what", "splats", "--out", str(tmp_path / "all.ply")]) == 0
    assert len(read_splats_ply(tmp_path / "all.ply")) == 120
    assert main(["export", str(p), "--what", "splats", "--object", "1", "--out", str(tmp_path / "o1.ply")]) == 0
    assert np.allclose(read_splats_ply(tmp_path / "o1.ply").means,
                       h.snapshot().gaussians.means[np.isin(h.snapshot().gaussians.ids, objs[1].gaussian_ids)])
    assert main(["export", str(p), "--what", "mesh", "--out", str(tmp_path / "new" / "m.ply")]) == 0  # folder made
    assert main(["export", str(p), "--what", "mesh", "--out", str(tmp_path / "m.stl")]) == 0  # normals computed
    assert (tmp_path / "m.stl").stat().st_size > 84  # header + count + triangles
    assert main(["export", str(p), "--what", "objects", "--out", str(tmp_path / "o.json")]) == 0
    assert [o["query"] for o in read_objects_json(tmp_path / "o.json")["objects"]] == ["chair", "chair", "lamp"]
    capsys.readouterr()
    assert main(["export", str(p), "--what", "splats", "--object", "9", "--out", str(tmp_path / "x.ply")]) == 2
    assert "error: no object 9" in capsys.readouterr().err
