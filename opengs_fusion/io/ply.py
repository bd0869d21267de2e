"""3D Gaussian Splatting PLY files (the layout of the original 3DGS code, read by common splat viewers).

One ``vertex`` element, ``binary_little_endian 1.0``, float32 properties in this exact order::

    x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 opacity scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3

- ``x, y, z``: centre, world frame, metres. ``nx, ny, nz``: zeros (unused by viewers; kept for the layout).
- ``f_dc_*``: degree-0 spherical-harmonic coefficients: ``f_dc = (rgb - 0.5) / C0`` with
  ``C0 = 0.28209479177387814`` (the SH DC basis constant, 1 / (2 sqrt(pi))); a viewer computes
  ``rgb = 0.5 + C0 * f_dc``. Our Gaussians carry plain RGB (no higher-order SH), so no ``f_rest_*`` are written.
- ``opacity``: logit of the opacity (viewers apply a sigmoid).
- ``scale_*``: natural log of the standard deviations in metres (viewers apply exp).
- ``rot_*``: unit quaternion (w, x, y, z), local-to-world.

:func:`read_splats_ply` also reads files from other 3DGS tools (extra properties such as ``f_rest_*`` are
ignored, any scalar property types are accepted), binary little-endian only.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

from opengs_fusion.map.snapshot import GaussianArrays

C0 = 0.28209479177387814
SPLAT_PROPERTIES = (
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
    "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
)  # fmt: skip
SPLAT_DTYPE = np.dtype([(n, "<f4") for n in SPLAT_PROPERTIES])
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2", "int16": "<i2",
    "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
    "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8",
}  # fmt: skip


def splat_header(n: int) -> bytes:
    """The PLY header for ``n`` Gaussians (ASCII, ends with ``end_header\\n``)."""
    lines = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    lines += [f"property float {p}" for p in SPLAT_PROPERTIES]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def splats_to_records(g: GaussianArrays) -> np.ndarray:
    """Gaussians (activated) -> structured array with :data:`SPLAT_DTYPE` [N]."""
    n = len(g)
    rec = np.zeros(n, SPLAT_DTYPE)
    m = np.asarray(g.means, np.float32)
    rec["x"], rec["y"], rec["z"] = m[:, 0], m[:, 1], m[:, 2]
    dc = (np.asarray(g.colors, np.float32) - 0.5) / np.float32(C0)
    rec["f_dc_0"], rec["f_dc_1"], rec["f_dc_2"] = dc[:, 0], dc[:, 1], dc[:, 2]
    o = np.clip(np.asarray(g.opacities, np.float64), 1e-7, 1 - 1e-7)
    rec["opacity"] = np.log(o / (1 - o)).astype(np.float32)
    ls = np.log(np.maximum(np.asarray(g.scales, np.float32), np.float32(1e-12)))
    rec["scale_0"], rec["scale_1"], rec["scale_2"] = ls[:, 0], ls[:, 1], ls[:, 2]
    q = np.asarray(g.quats, np.float32)
    q = q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
    rec["rot_0"], rec["rot_1"], rec["rot_2"], rec["rot_3"] = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return rec


def write_splats_ply(path: str | os.PathLike, g: GaussianArrays) -> int:
    """Write Gaussians as a 3DGS PLY, atomically (temp file + ``os.replace``). Returns the number written."""
    rec = splats_to_records(g)
    _atomic_bytes(Path(path), [splat_header(len(rec)), memoryview(rec.view(np.uint8))])
    return len(rec)


def _atomic_bytes(path: Path, chunks: list) -> None:
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise ValueError(f"{path}: folder {folder} does not exist")
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            for c in chunks:
                f.write(c)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def read_ply_header(path: str | os.PathLike) -> tuple[int, list[tuple[str, str]], int]:
    """Parse a binary little-endian PLY's ``vertex`` element.

    Returns:
        (vertex count, [(property name, numpy dtype str)] in file order, byte offset of the vertex data).
    Raises:
        ValueError: not a PLY, ASCII/big-endian, list properties in the vertex element, or other elements before it.
    """
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(65536)
    end = head.find(b"end_header\n")
    if not head.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file (no 'ply' magic / 'end_header')")
    lines = head[:end].decode("ascii", errors="replace").splitlines()
    fmt = next((ln.split()[1] for ln in lines if ln.startswith("format ")), "")
    if fmt != "binary_little_endian":
        raise ValueError(f"{path}: PLY format {fmt!r} not supported (expected binary_little_endian)")
    count, props, current, seen_other = -1, [], None, False
    for ln in lines:
        parts = ln.split()
        if not parts:
            continue
        if parts[0] == "element":
            current = parts[1]
            if current == "vertex":
                if seen_other:
                    raise ValueError(f"{path}: elements before 'vertex' are not supported")
                count = int(parts[2])
            else:
                seen_other = True
        elif parts[0] == "property" and current == "vertex":
            if parts[1] == "list":
                raise ValueError(f"{path}: list property {parts[-1]!r} in the vertex element is not supported")
            if parts[1] not in _PLY_TYPES:
                raise ValueError(f"{path}: unknown PLY property type {parts[1]!r}")
            props.append((parts[2], _PLY_TYPES[parts[1]]))
    if count < 0:
        raise ValueError(f"{path}: PLY has no vertex element")
    return count, props, end + len(b"end_header\n")


def read_splats_ply(path: str | os.PathLike, voxel_size: float | None = None) -> GaussianArrays:
    """Read a 3DGS PLY into activated Gaussians.

    Args:
        path: the file.
        voxel_size: when given, ``voxel_ids`` are computed from the centres; otherwise they are -1.
    Returns:
        GaussianArrays with ids 0..N-1 (file order), keyframes -1.
    Raises:
        ValueError: the file is not a readable 3DGS PLY (the message names the missing property).
    """
    path = Path(path)
    n, props, off = read_ply_header(path)
    names = [p for p, _ in props]
    missing = [p for p in ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
                           "scale_2", "rot_0", "rot_1", "rot_2", "rot_3") if p not in names]
    if missing:
        raise ValueError(f"{path}: not a 3DGS PLY, missing vertex properties {', '.join(missing)}")
    dt = np.dtype(props)
    need = off + n * dt.itemsize
    size = path.stat().st_size
    if size < need:
        raise ValueError(f"{path}: PLY is truncated ({size} bytes, expected at least {need})")
    rec = np.fromfile(path, dtype=dt, count=n, offset=off)

    def cols(*ks: str) -> np.ndarray:
        return np.stack([rec[k].astype(np.float32) for k in ks], axis=1)

    means = cols("x", "y", "z")
    colors = (0.5 + np.float32(C0) * cols("f_dc_0", "f_dc_1", "f_dc_2")).astype(np.float32)
    opac = (1.0 / (1.0 + np.exp(-rec["opacity"].astype(np.float64)))).astype(np.float32)
    scales = np.exp(cols("scale_0", "scale_1", "scale_2")).astype(np.float32)
    q = cols("rot_0", "rot_1", "rot_2", "rot_3")
    q = (q / np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)).astype(np.float32)
    if voxel_size is not None:
        from opengs_fusion.map.voxels import voxel_ids

        vox = voxel_ids(means, voxel_size)
    else:
        vox = np.full(n, -1, np.int64)
    return GaussianArrays(
        ids=np.arange(n, dtype=np.int64), means=means, quats=q, scales=scales, opacities=opac, colors=colors,
        voxel_ids=vox, keyframes=np.full(n, -1, np.int32),
    )


def select_object(g: GaussianArrays, gaussian_ids: np.ndarray) -> GaussianArrays:
    """The Gaussians whose stable ids are in ``gaussian_ids`` (int64 [n]), in map order."""
    return g.select(np.isin(g.ids, np.asarray(gaussian_ids, np.int64)))


def write_object_ply(path: str | os.PathLike, g: GaussianArrays, gaussian_ids: np.ndarray) -> int:
    """Write one object's Gaussians (e.g. ``QueryObject.gaussian_ids``) as a 3DGS PLY; returns the count.

    Raises:
        ValueError: none of the ids is present in ``g``.
    """
    sub = select_object(g, gaussian_ids)
    if len(sub) == 0:
        raise ValueError(f"{path}: none of the object's {len(np.asarray(gaussian_ids))} Gaussians is in the map")
    return write_splats_ply(path, sub)
