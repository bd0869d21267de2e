"""Hostile input files are refused with a one-line error naming the file, before anything large is allocated.

Each file is built here in tmp_path: decompression-bomb images (colour and 16-bit depth), NaN/inf timestamps and
escaping paths in TUM lists, zero/negative/NaN depth scales, PLY files with malformed headers or forged vertex
counts, checkpoints whose manifest length or array table is forged, deeply nested JSON. The last part checks that
every output writer is atomic (a failing write leaves the previous file and no temporary file).
"""

from __future__ import annotations

import json
import re
import struct
import tracemalloc
import warnings
import zlib
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from test_io import build_map
from test_loaders import make

from opengs_fusion.cli import main
from opengs_fusion.datasets import base
from opengs_fusion.datasets.base import MAX_IMAGE_PIXELS, DatasetError, read_depth_m, read_image
from opengs_fusion.datasets.registry import open_source
from opengs_fusion.datasets.synthetic import SyntheticDirSource
from opengs_fusion.datasets.synthetic.layout import FORMAT, VERSION, read_gt_ply
from opengs_fusion.datasets.tum import TUMSource
from opengs_fusion.io import checkpoint as ckmod
from opengs_fusion.io.atomic import atomic_path, atomic_write_bytes, atomic_write_json
from opengs_fusion.io.checkpoint import CheckpointError, load_checkpoint, read_manifest, save_checkpoint
from opengs_fusion.io.mesh import export_mesh
from opengs_fusion.io.objects_json import read_objects_json, write_objects_json
from opengs_fusion.io.ply import read_splats_ply, splat_header, write_splats_ply

# ----------------------------------------------------------------------------------------------------------------
# Builders


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def write_png_bomb(path: Path, w: int, h: int, *, depth16: bool = False, rows: bool = True) -> Path:
    """A valid PNG of ``w x h`` zero pixels (RGB8 or gray16): tiny on disk, huge once decoded.

    With ``rows=False`` only the header is real (enough for Pillow's size check at open).
    """
    color_type, bpp = (0, 2) if depth16 else (2, 3)
    ihdr = struct.pack(">IIBBBBB", w, h, 16 if depth16 else 8, color_type, 0, 0, 0)
    comp = zlib.compressobj(9)
    row = b"\0" * (1 + w * bpp)  # filter byte 0 + pixels
    body = b"".join(comp.compress(row) for _ in range(h if rows else 1)) + comp.flush()
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", body) + _chunk(b"IEND", b""))
    return path


def forge_checkpoint(src: Path, dst: Path, edit) -> Path:
    """Copy checkpoint ``src`` to ``dst`` with its manifest changed by ``edit(manifest)`` (crc and length fixed up)."""
    manifest, data_off = read_manifest(src)
    data = src.read_bytes()[data_off:]
    out = edit(manifest)
    manifest = manifest if out is None else out
    mbytes = json.dumps(manifest).encode()
    head = ckmod._HEADER.pack(ckmod.MAGIC, ckmod.FORMAT_VERSION, zlib.crc32(mbytes), len(mbytes)) + mbytes
    head += b"\0" * (ckmod._pad(len(head)) - len(head))
    dst.write_bytes(head + data)
    return dst


def peak_bytes(fn) -> tuple[BaseException | None, int]:
    """Run ``fn``; return (the exception it raised or None, peak Python/numpy heap growth in bytes)."""
    tracemalloc.start()
    err = None
    try:
        fn()
    except Exception as e:  # returned to the caller, which asserts its type
        err = e
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return err, peak


def one_line_cli_error(capsys, argv: list[str], *names: str) -> str:
    """Run the CLI, check it exits 2 with one ``error:`` line (no traceback) naming ``names``; return the line."""
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    for n in names:
        assert n in err, (n, err)
    return err


# ----------------------------------------------------------------------------------------------------------------
# Images over the pixel limit


@pytest.mark.parametrize(
    "w,h,rows,why",
    [
        (7000, 7000, True, "over the limit of"),  # 49 MP: under Pillow's limit, ours refuses before decoding
        (10000, 10000, False, "pixel limit"),  # 100 MP: Pillow only warns here and would go on decoding
        (50000, 50000, False, "pixel limit"),  # 2.5 GP: Pillow's DecompressionBombError (not an OSError)
    ],
)
def test_image_bombs_refused_naming_the_file(tmp_path: Path, w: int, h: int, rows: bool, why: str) -> None:
    assert w * h > MAX_IMAGE_PIXELS
    rgb = write_png_bomb(tmp_path / "bomb.png", w, h, rows=rows)
    depth = write_png_bomb(tmp_path / "bomb_depth.png", w, h, depth16=True, rows=rows)
    assert rgb.stat().st_size < 2_000_000
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no DecompressionBombWarning escapes either
        with pytest.raises(DatasetError, match=f"bomb.png: image .*{why}"):
            read_image(rgb, mode="RGB")
        with pytest.raises(DatasetError, match=f"bomb_depth.png: image .*{why}"):
            read_depth_m(depth, 1000.0)


def test_pixel_limit_is_explicit_and_adjustable(tmp_path: Path) -> None:
    p = write_png_bomb(tmp_path / "small.png", 64, 48)
    assert read_image(p, mode="RGB").shape == (48, 64, 3)
    with pytest.raises(DatasetError, match=r"small.png: image is 64x48 = 3072 pixels, over the limit of 3000"):
        read_image(p, mode="RGB", max_pixels=3000)


def test_bomb_frame_in_a_dataset_is_a_one_line_cli_error(tmp_path: Path, capsys) -> None:
    root, truth = make("tum", tmp_path)
    write_png_bomb(truth.color_paths[1], 7000, 7000)
    src = TUMSource(root)
    frames = iter(src)
    next(frames)
    with pytest.raises(DatasetError, match=truth.color_paths[1].name):
        next(frames)
    write_png_bomb(truth.color_paths[0], 7000, 7000)  # the first frame: nothing mapped, nothing to save
    one_line_cli_error(capsys, ["map", "--data", str(root), "--format", "tum", "--out", str(tmp_path / "out"),
                                "--no-progress"], truth.color_paths[0].name, "limit")


# ----------------------------------------------------------------------------------------------------------------
# TUM lists: timestamps and paths


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "NaN"])
@pytest.mark.parametrize("name", ["rgb.txt", "depth.txt", "groundtruth.txt"])
def test_tum_non_finite_timestamp_named_with_line(tmp_path: Path, name: str, value: str) -> None:
    root, _ = make("tum", tmp_path)
    lines = (root / name).read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if not ln.startswith("#"))
    lines[k] = " ".join([value, *lines[k].split()[1:]])
    (root / name).write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=rf"{name}:{k + 1}: timestamp '{value}' is not a finite number"):
        TUMSource(root)


@pytest.mark.parametrize("kind", ["absolute", "dotdot", "nested_dotdot", "backslash_dotdot"])
@pytest.mark.parametrize("name", ["rgb.txt", "depth.txt"])
def test_tum_paths_must_stay_inside_the_folder(tmp_path: Path, name: str, kind: str) -> None:
    root, truth = make("tum", tmp_path)
    outside = tmp_path / "outside.png"  # a real image outside the dataset folder: refused, not "not found"
    outside.write_bytes(truth.color_paths[0].read_bytes() if name == "rgb.txt" else truth.depth_paths[0].read_bytes())
    rel = {"absolute": str(outside), "dotdot": "../outside.png", "nested_dotdot": "rgb/../../outside.png",
           "backslash_dotdot": "..\\outside.png"}[kind]
    lines = (root / name).read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if not ln.startswith("#"))
    lines[k] = f"{lines[k].split()[0]} {rel}"
    (root / name).write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=rf"{name}:{k + 1}: path .* must be relative and inside the dataset"):
        TUMSource(root)


def test_relative_paths_inside_the_folder_still_load(tmp_path: Path) -> None:
    root, truth = make("tum", tmp_path)
    text = (root / "rgb.txt").read_text().replace(" rgb/", " ./rgb/")
    (root / "rgb.txt").write_text(text)
    assert base.relative_path_inside("rgb/./a.png", "x").parts == ("rgb", "a.png")
    frames = list(TUMSource(root))
    np.testing.assert_array_equal(frames[0].rgb, truth.rgb[0])


# ----------------------------------------------------------------------------------------------------------------
# Depth scales


@pytest.mark.parametrize("scale", [0.0, -1000.0, float("nan"), float("inf")])
@pytest.mark.parametrize("fmt", ["replica", "scannet", "tum", "7scenes"])
def test_bad_depth_scale_refused_by_every_loader(tmp_path: Path, fmt: str, scale: float) -> None:
    root, truth = make(fmt, tmp_path)
    with pytest.raises(DatasetError, match=rf"{root.name}: depth scale must be a finite number > 0"):
        open_source(root, fmt, depth_scale=scale)
    with pytest.raises(DatasetError, match=rf"{truth.depth_paths[0].name}: depth scale must be a finite number > 0"):
        read_depth_m(truth.depth_paths[0], scale)


@pytest.mark.parametrize("scale", [0, -5, "mm", None])
def test_synthetic_meta_depth_scale_refused(tmp_path: Path, scale: object) -> None:
    root = tmp_path / "seq"
    root.mkdir()
    meta = {"format": FORMAT, "version": VERSION, "class_names": ["a"], "depth_scale": scale, "num_frames": 1}
    (root / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"meta.json: depth scale must be a"):
        SyntheticDirSource(root)


def test_synthetic_meta_nested_too_deep_and_bad_counts(tmp_path: Path) -> None:
    root = tmp_path / "seq"
    root.mkdir()
    (root / "meta.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(DatasetError, match=r"meta.json: unreadable JSON"):
        SyntheticDirSource(root)
    meta = {"format": FORMAT, "version": VERSION, "class_names": ["a"], "depth_scale": 5000, "num_frames": "many"}
    (root / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"meta.json: num_frames must be a positive integer"):
        SyntheticDirSource(root)


# ----------------------------------------------------------------------------------------------------------------
# PLY headers and vertex counts


def _splat_ply(tmp_path: Path) -> Path:
    h, _ = build_map()
    p = tmp_path / "splats.ply"
    write_splats_ply(p, h.snapshot().gaussians)
    return p


@pytest.mark.parametrize(
    "old,new",
    [
        (b"element vertex 120\n", b"element vertex\n"),
        (b"element vertex 120\n", b"element vertex many\n"),
        (b"element vertex 120\n", b"element vertex -5\n"),
        (b"element vertex 120\n", b"element vertex " + b"9" * 5000 + b"\n"),
        (b"element vertex 120\n", b"element\n"),
        (b"property float x\n", b"property float\n"),
        (b"property float x\n", b"property\n"),
        (b"format binary_little_endian 1.0\n", b"format\n"),
        (b"property float x\n", b"property flaot x\n"),
        (b"property float y\n", b"property float x\n"),
        (b"property float x\n", b"property float \xff\xfe\n"),
    ],
)
def test_malformed_ply_header_line_named(tmp_path: Path, old: bytes, new: bytes, capsys) -> None:
    p = _splat_ply(tmp_path)
    raw = p.read_bytes()
    assert old in raw
    bad = tmp_path / "bad.ply"
    bad.write_bytes(raw.replace(old, new, 1))
    with pytest.raises(ValueError, match=r"bad.ply: (malformed PLY header line|PLY format|unknown PLY property type|"
                                         r"PLY header is not ASCII|PLY vertex element has duplicate)") as e:
        read_splats_ply(bad)
    assert "\n" not in str(e.value)


def test_forged_vertex_count_refused_before_reading(tmp_path: Path) -> None:
    p = _splat_ply(tmp_path)
    raw = p.read_bytes()
    forged = tmp_path / "forged.ply"
    forged.write_bytes(raw.replace(b"element vertex 120\n", b"element vertex 9000000000000000000\n", 1))
    err, peak = peak_bytes(lambda: read_splats_ply(forged))
    assert isinstance(err, ValueError) and "forged.ply: PLY is truncated or its vertex count is wrong" in str(err)
    assert peak < 1_000_000  # nothing beyond the header was allocated
    short = tmp_path / "short.ply"
    short.write_bytes(splat_header(1000) + raw[len(splat_header(120)):])
    with pytest.raises(ValueError, match=r"short.ply: PLY is truncated .*1000 vertices of 68 bytes"):
        read_splats_ply(short)


def test_gt_points_ply_malformed_header(tmp_path: Path) -> None:
    p = tmp_path / "gt_points.ply"
    for header in (b"ply\nformat binary_little_endian 1.0\nelement vertex\nend_header\n",
                   b"ply\nformat binary_little_endian 1.0\nelement vertex 1e9\nend_header\n",
                   b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float\nend_header\n"):
        p.write_bytes(header)
        with pytest.raises(DatasetError, match="gt_points.ply: (expected a single 'element vertex COUNT'|malformed)"):
            read_gt_ply(p)


# ----------------------------------------------------------------------------------------------------------------
# Checkpoints: length and count fields


@pytest.fixture(scope="module")
def good_ckpt(tmp_path_factory) -> Path:
    h, objs = build_map()
    p = tmp_path_factory.mktemp("ck") / "map.ogsf"
    save_checkpoint(p, h, objects=objs)
    return p


@pytest.mark.parametrize("mlen", [10**9, 2**63, 2**64 - 1])
def test_manifest_length_beyond_the_file_refused_before_reading(good_ckpt: Path, tmp_path: Path, mlen: int,
                                                               capsys) -> None:
    raw = bytearray(good_ckpt.read_bytes())
    raw[16:24] = struct.pack("<Q", mlen)
    bad = tmp_path / "long.ogsf"
    bad.write_bytes(bytes(raw))
    err, peak = peak_bytes(lambda: load_checkpoint(bad))
    assert isinstance(err, CheckpointError), err
    assert "long.ogsf" in str(err) and f"manifest length {mlen} bytes does not fit" in str(err)
    assert peak < 1_000_000
    one_line_cli_error(capsys, ["export", str(bad), "--what", "splats", "--out", str(tmp_path / "x.ply")],
                       "long.ogsf", "manifest length")


def _first_array(m: dict) -> dict:
    return next(a for a in m["arrays"].values() if a["nbytes"] > 64)


@pytest.mark.parametrize(
    "edit,message",
    [
        (lambda m: _first_array(m).update(nbytes=_first_array(m)["nbytes"] + 8), "is not .* bytes"),
        (lambda m: _first_array(m).update(shape=[10**12], nbytes=8 * 10**12, dtype="<f8"), "truncated or padded"),
        (lambda m: _first_array(m).update(offset=10**15), "lies outside the data section"),
        (lambda m: _first_array(m).update(offset=-64), "must be non-negative integers"),
        (lambda m: _first_array(m).update(shape=[-1]), "must be non-negative integers"),
        (lambda m: _first_array(m).update(nbytes="12"), "must be non-negative integers"),
        (lambda m: _first_array(m).update(dtype="O"), "cannot be read from raw bytes"),
        (lambda m: _first_array(m).update(dtype="not-a-dtype"), "unknown dtype"),
        (lambda m: _first_array(m).update(dtype=[["a", "<f4"]]), "bad table entry"),
        (lambda m: m["arrays"].update(bogus=[1, 2]), "bad table entry"),
        (lambda m: [m], "malformed"),
        (lambda m: m.pop("content") and None, "malformed"),
        (lambda m: m.update(arrays=[]), "malformed"),
    ],
)
def test_forged_array_table_refused(good_ckpt: Path, tmp_path: Path, edit, message: str) -> None:
    bad = forge_checkpoint(good_ckpt, tmp_path / "forged.ogsf", edit)
    err, peak = peak_bytes(lambda: load_checkpoint(bad))
    assert isinstance(err, CheckpointError), repr(err)
    assert "forged.ogsf" in str(err) and "\n" not in str(err)
    assert re.search(message, str(err)), str(err)
    assert peak < 2 * good_ckpt.stat().st_size + 1_000_000  # never more than the file (read once, parsed once)


@pytest.mark.parametrize(
    "content",
    [
        {"map": 5},
        {"map": {"__float__": "not a float"}},
        {"map": {"__dataclass__": "opengs_fusion.map.tsdf.TSDFConfig", "fields": [1, 2]}},
        {"map": {"__tuple__": 7}},
        {"map": {"tsdf_config": {"__dataclass__": "opengs_fusion.map.tsdf.TSDFConfig", "fields": {}},
                 "gaussians": {"device": 3}}},
    ],
)
def test_forged_content_is_a_checkpoint_error(good_ckpt: Path, tmp_path: Path, content: dict) -> None:
    bad = forge_checkpoint(good_ckpt, tmp_path / "content.ogsf", lambda m: m.update(content=content))
    with pytest.raises(CheckpointError, match=r"content.ogsf: checkpoint content is (incomplete|invalid)"):
        load_checkpoint(bad)


def test_deeply_nested_manifest_and_objects_json(good_ckpt: Path, tmp_path: Path) -> None:
    deep = "[" * 100_000 + "]" * 100_000
    bad = forge_checkpoint(good_ckpt, tmp_path / "deep.ogsf", lambda m: None)
    raw = bad.read_bytes()
    mbytes = deep.encode()
    head = ckmod._HEADER.pack(ckmod.MAGIC, 1, zlib.crc32(mbytes), len(mbytes)) + mbytes
    bad.write_bytes(head + raw[ckmod._HEADER.size:])  # the length fits; the JSON nests too deeply
    with pytest.raises(CheckpointError, match=r"deep.ogsf: checkpoint manifest is not valid JSON \(RecursionError"):
        load_checkpoint(bad)
    (tmp_path / "objects.json").write_text(deep)
    with pytest.raises(ValueError, match=r"objects.json: not a JSON file \(nested too deeply\)"):
        read_objects_json(tmp_path / "objects.json")


def test_forged_files_leave_good_checkpoint_loadable(good_ckpt: Path) -> None:
    ck = load_checkpoint(good_ckpt)
    assert len(ck.hmap.gaussians) == 120 and len(ck.objects) == 3


# ----------------------------------------------------------------------------------------------------------------
# Atomic writes


def test_atomic_write_bytes_keeps_previous_file_when_the_writer_fails(tmp_path: Path) -> None:
    p = tmp_path / "out.bin"
    assert atomic_write_bytes(p, [b"abc", memoryview(b"def")]) == 6
    assert p.read_bytes() == b"abcdef"

    def chunks():
        yield b"partial"
        raise RuntimeError("producer died")

    with pytest.raises(RuntimeError, match="producer died"):
        atomic_write_bytes(p, chunks())
    assert p.read_bytes() == b"abcdef" and sorted(x.name for x in tmp_path.iterdir()) == ["out.bin"]
    with pytest.raises(ValueError, match="folder .*missing does not exist"):
        atomic_write_bytes(tmp_path / "missing" / "x.bin", [b"x"])


def test_atomic_write_json_refuses_nan_before_touching_the_file(tmp_path: Path) -> None:
    p = tmp_path / "summary.json"
    atomic_write_json(p, {"frames": 3, "fps": 1.5})
    assert json.loads(p.read_text()) == {"frames": 3, "fps": 1.5} and p.read_text().endswith("\n")
    with pytest.raises(ValueError, match="summary.json: cannot encode as JSON"):
        atomic_write_json(p, {"fps": float("nan")})
    with pytest.raises(ValueError, match="summary.json: cannot encode as JSON"):
        atomic_write_json(p, {"x": {1, 2}})
    assert json.loads(p.read_text()) == {"frames": 3, "fps": 1.5}
    assert sorted(x.name for x in tmp_path.iterdir()) == ["summary.json"]
    atomic_write_json(p, {"out": tmp_path}, default=str)
    assert json.loads(p.read_text()) == {"out": str(tmp_path)}


def test_atomic_path_for_writers_that_open_the_file(tmp_path: Path) -> None:
    p = tmp_path / "mesh.ply"
    with atomic_path(p) as tmp:
        assert tmp.parent == tmp_path and tmp.suffix == ".ply" and tmp != p
        tmp.write_bytes(b"first")
    assert p.read_bytes() == b"first"
    with pytest.raises(OSError, match="disk full"):
        with atomic_path(p) as tmp:
            tmp.write_bytes(b"half")
            raise OSError("disk full")
    with pytest.raises(ValueError, match="mesh.ply: the writer left no file"):
        with atomic_path(p) as tmp:
            tmp.unlink()
    assert p.read_bytes() == b"first" and sorted(x.name for x in tmp_path.iterdir()) == ["mesh.ply"]


def test_mesh_and_objects_writes_are_atomic(tmp_path: Path, monkeypatch) -> None:
    h, objs = build_map()
    mesh_path, obj_path = tmp_path / "mesh.ply", tmp_path / "objects.json"
    export_mesh(mesh_path, h)
    write_objects_json(obj_path, objs)
    good_mesh, good_obj = mesh_path.read_bytes(), obj_path.read_bytes()
    real_write = o3d.io.write_triangle_mesh

    def dies_halfway(name, mesh, **kw):
        real_write(name, mesh, **kw)
        Path(name).write_bytes(Path(name).read_bytes()[:100])
        raise KeyboardInterrupt  # Ctrl-C in the middle of the write

    monkeypatch.setattr(o3d.io, "write_triangle_mesh", dies_halfway)
    with pytest.raises(KeyboardInterrupt):
        export_mesh(mesh_path, h)
    monkeypatch.setattr(o3d.io, "write_triangle_mesh", lambda name, mesh, **kw: False)
    with pytest.raises(ValueError, match="mesh.ply: Open3D could not write the mesh"):
        export_mesh(mesh_path, h)
    monkeypatch.undo()

    def broken_fsync(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("os.fsync", broken_fsync)
    with pytest.raises(OSError, match="No space left"):
        write_objects_json(obj_path, objs[:1])
    monkeypatch.undo()
    assert mesh_path.read_bytes() == good_mesh and obj_path.read_bytes() == good_obj
    assert sorted(x.name for x in tmp_path.iterdir()) == ["mesh.ply", "objects.json"]
