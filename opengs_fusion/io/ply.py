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
from pathlib import Path

import numpy as np

from opengs_fusion.io.atomic import atomic_write_bytes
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
    atomic_write_bytes(path, [splat_header(len(rec)), memoryview(rec.view(np.uint8))])
    return len(rec)


_HEADER_LIMIT = 65536
"""Bytes searched for ``end_header`` (assumption: 64 KiB, far above a 3DGS header of about 1 KiB)."""


def _malformed(path: Path, n: int, parts: list[str], expected: str) -> ValueError:
    """The error for header line ``n`` (its text cut to 80 characters) that is not of the ``expected`` form."""
    return ValueError(f"{path}: malformed PLY header line {n} {' '.join(parts)[:80]!r} (expected {expected!r})")


def _header_line(path: Path, n: int, parts: list[str], count: int, seen_other: bool) -> tuple[int, bool]:
    """Check one ``element`` line (``element <name> <count>``); return the updated (vertex count, seen_other)."""
    if len(parts) != 3 or not parts[2].isdigit() or len(parts[2]) > 19:  # a count fits in 64 bits
        raise _malformed(path, n, parts, "element NAME COUNT")
    if parts[1] != "vertex":
        return count, True
    if seen_other:
        raise ValueError(f"{path}: elements before 'vertex' are not supported")
    if count >= 0:
        raise ValueError(f"{path}: PLY header has two 'vertex' elements")
    return int(parts[2]), seen_other


def _property_line(path: Path, n: int, parts: list[str]) -> tuple[str, str]:
    """Check one vertex ``property`` line (``property <type> <name>``); return (name, numpy dtype str)."""
    if len(parts) >= 2 and parts[1] == "list":
        raise ValueError(f"{path}: list property {parts[-1]!r} in the vertex element is not supported")
    if len(parts) != 3:
        raise _malformed(path, n, parts, "property TYPE NAME")
    if parts[1] not in _PLY_TYPES:
        raise ValueError(f"{path}: unknown PLY property type {parts[1][:40]!r}")
    return parts[2], _PLY_TYPES[parts[1]]


def read_ply_header(path: str | os.PathLike) -> tuple[int, list[tuple[str, str]], int]:
    """Parse a binary little-endian PLY's ``vertex`` element.

    Only the first 64 KiB are read. The vertex count is returned as declared; :func:`read_splats_ply` checks it
    against the file size before reading.

    Returns:
        (vertex count, [(property name, numpy dtype str)] in file order, byte offset of the vertex data).
    Raises:
        ValueError: not a PLY, ASCII/big-endian, a malformed or non-ASCII header line, duplicate vertex properties,
            list properties in the vertex element, or other elements before it (the message names the file).
    """
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(_HEADER_LIMIT)
    end = head.find(b"end_header\n")
    if not head.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file (no 'ply' magic / 'end_header')")
    try:
        lines = head[:end].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: PLY header is not ASCII text") from None
    fmt = next((ln.split() for ln in lines if ln.startswith("format ")), [])
    if fmt[1:2] != ["binary_little_endian"]:
        got = " ".join(fmt[1:2])[:40]
        raise ValueError(f"{path}: PLY format {got!r} not supported (expected binary_little_endian)")
    count, props, current, seen_other = -1, [], None, False
    for n, ln in enumerate(lines, start=1):
        parts = ln.split()
        if not parts:
            continue
        if parts[0] == "element":
            count, seen_other = _header_line(path, n, parts, count, seen_other)
            current = parts[1]
        elif parts[0] == "property" and current == "vertex":
            props.append(_property_line(path, n, parts))
    if count < 0:
        raise ValueError(f"{path}: PLY has no vertex element")
    names = [p for p, _ in props]
    if len(set(names)) != len(names):
        raise ValueError(f"{path}: PLY vertex element has duplicate property names")
    return count, props, end + len(b"end_header\n")


def read_splats_ply(path: str | os.PathLike, voxel_size: float | None = None) -> GaussianArrays:
    """Read a 3DGS PLY into activated Gaussians.

    Args:
        path: the file.
        voxel_size: when given, ``voxel_ids`` are computed from the centres; otherwise they are -1.
    Returns:
        GaussianArrays with ids 0..N-1 (file order), keyframes -1.
    Raises:
        ValueError: the file is not a readable 3DGS PLY: a malformed header (:func:`read_ply_header`), a missing
            property (named), or a vertex count the file is too short for (checked before anything is allocated).
    """
    path = Path(path)
    n, props, off = read_ply_header(path)
    names = [p for p, _ in props]
    missing = [p for p in ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
                           "scale_2", "rot_0", "rot_1", "rot_2", "rot_3") if p not in names]
    if missing:
        raise ValueError(f"{path}: not a 3DGS PLY, missing vertex properties {', '.join(missing)}")
    dt = np.dtype(props)
    need = off + n * dt.itemsize  # Python integers: a forged count cannot overflow; checked before reading
    size = path.stat().st_size
    if size < need:
        raise ValueError(
            f"{path}: PLY is truncated or its vertex count is wrong ({size} bytes, {n} vertices of "
            f"{dt.itemsize} bytes need at least {need})"
        )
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
