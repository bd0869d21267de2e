"""Disk layout of a synthetic sequence (see docs/synthetic_layout.md): writer, reader and GT loader.

::

    out_dir/
      rgb/%06d.png        uint8 RGB
      depth/%06d.png      uint16, metres * DEPTH_SCALE (5000 per metre), 0 = invalid
      instance/%06d.png   uint16 instance ids (0 = none)
      class/%06d.png      uint16 class ids (0 = none)
      poses.txt           one 4x4 T_wc (camera-to-world, OpenCV axes) per line, 16 numbers row-major
      intrinsics.json     {"fx", "fy", "cx", "cy", "width", "height"}
      meta.json           {"format", "version", "config", "class_names", "depth_scale", "num_frames",
                           "frame_indices", "timestamps", "room_size", "gt_points_density"}
      gt_objects.json     [{"id", "class", "class_id", "center", "size", "rotation_rpy", "is_object"}, ...]
      gt_points.ply       binary little-endian PLY: float x, y, z; int instance, class
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from opengs_fusion.io.atomic import atomic_write_bytes

from ..base import (
    DatasetError,
    Frame,
    SourceOptions,
    read_image,
    require_depth_scale,
    resize_frame,
    select_indices,
)
from .scene import GTPoints, InstanceBox
from .source import SyntheticGT, SyntheticSource

FORMAT = "opengs-fusion-synthetic"
VERSION = 1
DEPTH_SCALE = 5000.0  # raw units per metre in depth/*.png (TUM convention; 0.2 mm steps, max 13.1 m)
GT_DENSITY = 1000.0  # GT points per m^2 written to gt_points.ply
_PLY_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("instance", "<i4"), ("class", "<i4")])
_PLY_PROPS = [("float", "x"), ("float", "y"), ("float", "z"), ("int", "instance"), ("int", "class")]


# ----------------------------------------------------------------------------------------------------------------
# PLY


def write_gt_ply(path: Path, pts: GTPoints) -> None:
    """Write labelled points as a binary little-endian PLY (float x, y, z; int instance, class), atomically."""
    arr = np.empty(len(pts), dtype=_PLY_DTYPE)
    arr["x"], arr["y"], arr["z"] = pts.points[:, 0], pts.points[:, 1], pts.points[:, 2]
    arr["instance"], arr["class"] = pts.instance_ids, pts.class_ids
    header = "ply\nformat binary_little_endian 1.0\ncomment opengs-fusion synthetic GT points (world metres)\n"
    header += f"element vertex {len(pts)}\n"
    header += "".join(f"property {t} {n}\n" for t, n in _PLY_PROPS) + "end_header\n"
    atomic_write_bytes(path, [header.encode("ascii"), memoryview(arr.view(np.uint8))])


def read_gt_ply(path: Path) -> GTPoints:
    """Read a PLY written by :func:`write_gt_ply`; :class:`DatasetError` naming the file on any mismatch."""
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise DatasetError(f"{path}: not a PLY file (missing 'ply' magic or 'end_header')")
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    n = None
    props = []
    for ln in lines[1:]:
        parts = ln.split()
        if not parts or parts[0] == "comment":
            continue
        if parts[0] == "format" and parts[1:2] != ["binary_little_endian"]:
            raise DatasetError(f"{path}: expected format binary_little_endian, got {' '.join(parts[1:])[:80]!r}")
        if parts[0] == "element":
            count_ok = len(parts) == 3 and parts[2].isdigit() and len(parts[2]) <= 19  # a count fits in 64 bits
            if parts[1:2] != ["vertex"] or n is not None or not count_ok:
                raise DatasetError(f"{path}: expected a single 'element vertex COUNT', got {ln[:80]!r}")
            n = int(parts[2])  # checked against the body length below, before anything is read into arrays
        if parts[0] == "property":
            if len(parts) != 3:
                raise DatasetError(f"{path}: malformed PLY header line {ln[:80]!r} (expected 'property TYPE NAME')")
            props.append((parts[1], parts[2]))
    if n is None or props != _PLY_PROPS:
        raise DatasetError(f"{path}: expected vertex properties {_PLY_PROPS}, got {props}")
    body = data[end + len(b"end_header\n") :]
    if len(body) != n * _PLY_DTYPE.itemsize:
        raise DatasetError(f"{path}: expected {n} vertices ({n * _PLY_DTYPE.itemsize} bytes), got {len(body)} bytes")
    arr = np.frombuffer(body, dtype=_PLY_DTYPE)
    pts = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float32)
    return GTPoints(pts, arr["instance"].astype(np.int32), arr["class"].astype(np.int32))


# ----------------------------------------------------------------------------------------------------------------
# writer


def _png(path: Path, arr: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(arr).save(path, compress_level=1)


def write_synthetic(source: SyntheticSource, out_dir: str | Path, progress: bool = False) -> Path:
    """Render every frame of ``source`` (honouring its options) and write the layout into ``out_dir``.

    Files are numbered 0..n-1 in the order written; meta.json keeps each frame's trajectory index and timestamp.

    Args:
        source: the in-memory source.
        out_dir: target directory (created; existing files of the layout are overwritten).
        progress: show a tqdm progress bar.
    Returns:
        the output directory.
    """
    from tqdm import tqdm

    out = Path(out_dir)
    if source.config.depth_max > 65535 / DEPTH_SCALE:
        raise ValueError(f"depth_max {source.config.depth_max} m does not fit uint16 depth at {DEPTH_SCALE:g} per m")
    for sub in ("rgb", "depth", "instance", "class"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    poses, indices, stamps = [], [], []
    K = None
    size = None
    for k, fr in enumerate(tqdm(source, total=len(source), desc="synth", unit="frame", disable=not progress)):
        name = f"{k:06d}.png"
        _png(out / "rgb" / name, fr.rgb)
        _png(out / "depth" / name, np.round(fr.depth.astype(np.float64) * DEPTH_SCALE).astype(np.uint16))
        _png(out / "instance" / name, fr.instance_mask.astype(np.uint16))
        _png(out / "class" / name, fr.class_mask.astype(np.uint16))
        poses.append(" ".join(f"{v:.17g}" for v in fr.T_wc.ravel()))
        indices.append(fr.index)
        stamps.append(fr.timestamp)
        K, size = fr.K, (fr.width, fr.height)
    if K is None or size is None:
        raise ValueError("source has no frames to write")
    atomic_write_bytes(out / "poses.txt", ["\n".join(poses).encode() + b"\n"])
    intr = {
        "fx": float(K[0, 0]),
        "fy": float(K[1, 1]),
        "cx": float(K[0, 2]),
        "cy": float(K[1, 2]),
        "width": int(size[0]),
        "height": int(size[1]),
    }
    atomic_write_bytes(out / "intrinsics.json", [json.dumps(intr, indent=2).encode()])
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "config": dataclasses.asdict(source.config),
        "class_names": source.class_names,
        "depth_scale": DEPTH_SCALE,
        "num_frames": len(indices),
        "frame_indices": indices,
        "timestamps": stamps,
        "room_size": list(source.room.size),
        "gt_points_density": GT_DENSITY,
    }
    atomic_write_bytes(out / "meta.json", [json.dumps(meta, indent=2).encode()])
    gt_objects = json.dumps([b.to_dict() for b in source.instances], indent=2)
    atomic_write_bytes(out / "gt_objects.json", [gt_objects.encode()])
    write_gt_ply(out / "gt_points.ply", source.gt_points(GT_DENSITY))
    return out


# ----------------------------------------------------------------------------------------------------------------
# reader


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise DatasetError(f"{path}: unreadable JSON ({type(e).__name__}: {str(e)[:200]})") from None


def _read_meta(root: Path) -> dict[str, Any]:
    if not root.is_dir():
        raise DatasetError(f"{root}: not a directory")
    meta = _read_json(root / "meta.json")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DatasetError(f"{root / 'meta.json'}: not a synthetic sequence (format must be {FORMAT!r})")
    if meta.get("version") != VERSION:
        raise DatasetError(f"{root / 'meta.json'}: unsupported version {meta.get('version')!r} (expected {VERSION})")
    for key in ("class_names", "depth_scale", "num_frames"):
        if key not in meta:
            raise DatasetError(f"{root / 'meta.json'}: missing field {key!r}")
    return meta


class SyntheticDirSource:
    """Reads the layout written by :func:`write_synthetic` (a :class:`~opengs_fusion.datasets.base.FrameSource`).

    All files of the selected frames are checked to exist up front, and their poses to be finite when they are
    read; a missing or unreadable file or a non-finite pose raises :class:`DatasetError` naming it. With
    ``SourceOptions.poses`` False the poses are not used (frames carry ``T_wc`` None; the mapper tracks).
    """

    def __init__(self, root: str | Path, options: SourceOptions | None = None) -> None:
        self.root = Path(root)
        self.options = options if options is not None else SourceOptions()
        self.name = f"synthetic-dir:{self.root.name}"
        self.skipped = 0
        meta = _read_meta(self.root)
        self.meta = meta
        self.class_names: list[str] = [str(c) for c in meta["class_names"]]
        mpath = self.root / "meta.json"
        self.depth_scale = require_depth_scale(meta["depth_scale"], str(mpath))
        n = meta["num_frames"]
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise DatasetError(f"{mpath}: num_frames must be a positive integer, got {str(n)[:40]!r}")
        ipath = self.root / "intrinsics.json"
        intr = _read_json(ipath)
        try:
            self.width, self.height = int(intr["width"]), int(intr["height"])
            fx, fy, cx, cy = (float(intr[k]) for k in ("fx", "fy", "cx", "cy"))
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetError(f"{ipath}: needs numeric fx, fy, cx, cy, width, height ({e})") from e
        self.K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        ppath = self.root / "poses.txt"
        if not ppath.is_file():
            raise DatasetError(f"{ppath}: file not found")
        try:
            rows = [ln.split() for ln in ppath.read_text().splitlines() if ln.strip()]
            poses = np.array(rows, dtype=np.float64)
        except ValueError as e:
            raise DatasetError(f"{ppath}: expected one line of 16 numbers per frame ({e})") from e
        if poses.ndim != 2 or poses.shape != (n, 16):
            raise DatasetError(f"{ppath}: expected {n} lines of 16 numbers (meta.json num_frames), got {poses.shape}")
        self._poses = poses.reshape(n, 4, 4)
        try:
            self._frame_indices = [int(i) for i in meta.get("frame_indices", range(n))]
            self._stamps = [float(t) for t in meta.get("timestamps", [i / 30.0 for i in range(n)])]
        except (TypeError, ValueError, OverflowError) as e:
            raise DatasetError(f"{mpath}: frame_indices/timestamps must be lists of numbers ({e})") from None
        if len(self._frame_indices) != n or len(self._stamps) != n:
            raise DatasetError(f"{mpath}: frame_indices/timestamps must have num_frames={n} entries")
        if not all(np.isfinite(self._stamps)):
            raise DatasetError(f"{mpath}: timestamps must be finite numbers (NaN/inf found)")
        self._indices = select_indices(n, self.options)
        self.has_poses = self.options.poses
        if self.has_poses:
            bad = [k for k in self._indices if not np.all(np.isfinite(self._poses[k]))]
            if bad:
                raise DatasetError(f"{ppath}:{bad[0] + 1}: the pose of frame {bad[0]} is not finite (NaN/inf; "
                                   f"{len(bad)} such frames); --poses track maps without the poses")
        for k in self._indices:
            for sub in ("rgb", "depth", "instance", "class"):
                p = self._path(sub, k)
                if not p.is_file():
                    raise DatasetError(f"{p}: file not found")

    def _path(self, sub: str, k: int) -> Path:
        return self.root / sub / f"{k:06d}.png"

    def _read_plane(self, sub: str, k: int) -> np.ndarray:
        p = self._path(sub, k)
        arr = read_image(p)
        if arr.ndim != 2 or arr.shape != (self.height, self.width):
            raise DatasetError(f"{p}: expected a {self.width}x{self.height} single-channel image, got {arr.shape}")
        return arr

    def frame(self, k: int) -> Frame:
        """Read written frame number ``k`` (0-based file number), resized per options."""
        rgb_path = self._path("rgb", k)
        rgb = read_image(rgb_path, mode="RGB")
        if rgb.shape[:2] != (self.height, self.width):
            raise DatasetError(f"{rgb_path}: expected {self.width}x{self.height}, got {rgb.shape[1]}x{rgb.shape[0]}")
        depth = (self._read_plane("depth", k).astype(np.float64) / self.depth_scale).astype(np.float32)
        frame = Frame(
            rgb=rgb,
            depth=depth,
            K=self.K.copy(),
            T_wc=self._poses[k].copy() if self.has_poses else None,
            index=self._frame_indices[k],
            timestamp=self._stamps[k],
            instance_mask=self._read_plane("instance", k).astype(np.int32),
            class_mask=self._read_plane("class", k).astype(np.int32),
        )
        frame.validate(str(rgb_path))
        return resize_frame(frame, self.options.resize)

    def __len__(self) -> int:
        return len(self._indices)

    def __iter__(self) -> Iterator[Frame]:
        for k in self._indices:
            yield self.frame(k)


def load_gt(root: str | Path) -> SyntheticGT:
    """Class names, instance table and GT points of a written sequence (DatasetError naming a bad file)."""
    root = Path(root)
    meta = _read_meta(root)
    opath = root / "gt_objects.json"
    objs = _read_json(opath)
    if not isinstance(objs, list):
        raise DatasetError(f"{opath}: expected a JSON list of instances")
    instances = []
    for k, d in enumerate(objs):
        try:
            instances.append(InstanceBox.from_dict(d))
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetError(f"{opath}: instance #{k} is malformed ({e})") from e
    return SyntheticGT([str(c) for c in meta["class_names"]], instances, read_gt_ply(root / "gt_points.ply"))
