"""Map checkpoints: the whole hybrid map, objects, edit history, mapper config and state in one file.

File layout (format version 1, all integers little-endian)::

    offset 0   8 bytes   magic b"OGSFCKPT"
    offset 8   uint32    format version
    offset 12  uint32    crc32 of the manifest bytes
    offset 16  uint64    manifest length L
    offset 24  L bytes   manifest (UTF-8 JSON)
    ...        zero padding to a multiple of 64
    data       the raw C-order bytes of every array, each starting at a multiple of 64 from the data start
    end        8 bytes   b"OGSF-END"

The manifest holds ``"arrays"`` (name -> dtype, shape, offset, nbytes, crc32) and the JSON-encoded contents; an
array inside the contents is the reference ``{"__ndarray__": name}``, a dataclass is
``{"__dataclass__": "module.QualName", "fields": {...}}`` (rebuilt on load; only classes under ``opengs_fusion.``
are imported), a tuple is ``{"__tuple__": [...]}``. Data is uncompressed for speed.

Writes are atomic (:func:`opengs_fusion.io.atomic.atomic_write_bytes`): the file is written to a temporary file in
the same folder, fsynced and moved over the target with ``os.replace`` (then the folder is fsynced), so a crash or
a failing save never leaves a half-written file at ``path`` and never destroys the previous checkpoint. A
truncated, corrupted, forged or foreign file raises :class:`CheckpointError` naming the file: the manifest length
is checked against the file size before the manifest is read, and every array's offset, size, dtype and shape
against the data section before any array is read, so a reader never allocates more than the file's size.

Restored arrays are bit-identical to the saved ones: TSDF blocks (keys, tsdf, weight, colour), semantic voxels,
Gaussians (raw parameters, Adam moments and step count, ids, voxel ids, keyframe indices, ``next_id``), keyframes
(poses, intrinsics, rgb, depth, region label maps, embeddings, confidences) and the map version.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import os
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from opengs_fusion.io.atomic import atomic_write_bytes
from opengs_fusion.map.hybrid import HybridMap
from opengs_fusion.map.tsdf import TSDFConfig

MAGIC = b"OGSFCKPT"
END_MAGIC = b"OGSF-END"
FORMAT_VERSION = 1
_HEADER = struct.Struct("<8sIIQ")  # magic, version, manifest crc32, manifest length
_ALIGN = 64


class CheckpointError(ValueError):
    """A checkpoint cannot be read or written (the message names the file)."""


@dataclasses.dataclass
class Checkpoint:
    """What :func:`load_checkpoint` returns.

    Attributes:
        hmap: the restored map.
        mapper_config: the rebuilt config dataclass (e.g. ``MapperConfig``) or None.
        mapper_state: ``Mapper.state()`` as saved (rng state, keyframe bookkeeping) or None.
        objects: the saved objects (as given to :func:`save_checkpoint`: a list of ``QueryObject`` or an
            ``ObjectRegistry``) or None.
        history: the saved edit history (``EditHistory``) or None.
        extra: free-form JSON metadata (e.g. the dataset and encoder used) or None.
        format_version: version of the file format read.
    """

    hmap: HybridMap
    mapper_config: Any = None
    mapper_state: dict | None = None
    objects: Any = None
    history: Any = None
    extra: dict | None = None
    format_version: int = FORMAT_VERSION


# ----------------------------------------------------------------------------------------------------------------
# JSON codec with array references


class _Encoder:
    def __init__(self) -> None:
        self.arrays: dict[str, np.ndarray] = {}

    def array(self, a: np.ndarray, hint: str) -> dict:
        name = f"{len(self.arrays):05d}_{hint}"
        arr = a if a.flags.c_contiguous else np.ascontiguousarray(a)  # (ascontiguousarray turns 0-d into 1-d)
        if arr.dtype.hasobject:
            raise CheckpointError(f"cannot store an object array ({hint})")
        self.arrays[name] = arr
        return {"__ndarray__": name}

    def encode(self, v: Any, hint: str = "v") -> Any:
        if v is None or isinstance(v, (bool, str)):
            return v
        if isinstance(v, (int, np.integer)):
            return int(v)
        if isinstance(v, (float, np.floating)):
            f = float(v)
            return f if np.isfinite(f) else {"__float__": repr(f)}
        if isinstance(v, torch.Tensor):
            return self.array(v.detach().cpu().numpy().copy(), hint)
        if isinstance(v, np.ndarray):
            return self.array(v, hint)
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            cls = type(v)
            fields = {f.name: self.encode(getattr(v, f.name), f"{hint}.{f.name}") for f in dataclasses.fields(v)}
            return {"__dataclass__": f"{cls.__module__}.{cls.__qualname__}", "fields": fields}
        if hasattr(v, "__checkpoint_state__"):
            cls = type(v)
            return {
                "__object__": f"{cls.__module__}.{cls.__qualname__}",
                "state": self.encode(v.__checkpoint_state__(), hint),
            }
        if isinstance(v, tuple):
            return {"__tuple__": [self.encode(x, f"{hint}.{i}") for i, x in enumerate(v)]}
        if isinstance(v, list):
            return [self.encode(x, f"{hint}.{i}") for i, x in enumerate(v)]
        if isinstance(v, dict):
            out = {}
            for k, x in v.items():
                if not isinstance(k, str):
                    raise CheckpointError(f"cannot store a dict with non-string key {k!r} ({hint})")
                if k.startswith("__"):
                    raise CheckpointError(f"cannot store a dict key starting with '__' ({hint}.{k})")
                out[k] = self.encode(x, f"{hint}.{k}")
            return out
        raise CheckpointError(f"cannot store a value of type {type(v).__name__} ({hint})")


def _import_class(qualified: str, path: Path) -> type:
    if not qualified.startswith("opengs_fusion."):
        raise CheckpointError(f"{path}: refusing to rebuild class {qualified!r} from outside opengs_fusion")
    module, _, name = qualified.rpartition(".")
    obj: Any = None
    # nested qualnames (Outer.Inner) are not used; a plain module attribute is expected
    try:
        obj = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as e:
        raise CheckpointError(f"{path}: cannot rebuild {qualified!r} ({type(e).__name__}: {e})") from None
    return obj


def _decode(v: Any, arrays: dict[str, np.ndarray], path: Path) -> Any:
    if isinstance(v, list):
        return [_decode(x, arrays, path) for x in v]
    if not isinstance(v, dict):
        return v
    if "__ndarray__" in v:
        try:
            return arrays[v["__ndarray__"]]
        except KeyError:
            raise CheckpointError(f"{path}: manifest references missing array {v['__ndarray__']!r}") from None
    if "__float__" in v:
        return float(v["__float__"])
    if "__tuple__" in v:
        return tuple(_decode(x, arrays, path) for x in v["__tuple__"])
    if "__dataclass__" in v:
        cls = _import_class(v["__dataclass__"], path)
        if not dataclasses.is_dataclass(cls):
            raise CheckpointError(f"{path}: {v['__dataclass__']!r} is not a dataclass")
        fields = {k: _decode(x, arrays, path) for k, x in v["fields"].items()}
        init = {f.name for f in dataclasses.fields(cls) if f.init}
        try:
            obj = cls(**{k: x for k, x in fields.items() if k in init})
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"{path}: cannot rebuild {v['__dataclass__']!r}: {e}") from None
        for k, x in fields.items():  # non-init fields
            if k not in init:
                object.__setattr__(obj, k, x)
        return obj
    if "__object__" in v:
        cls = _import_class(v["__object__"], path)
        if not hasattr(cls, "__from_checkpoint_state__"):
            raise CheckpointError(f"{path}: {v['__object__']!r} cannot be restored from a checkpoint")
        return cls.__from_checkpoint_state__(_decode(v["state"], arrays, path))
    return {k: _decode(x, arrays, path) for k, x in v.items()}


# ----------------------------------------------------------------------------------------------------------------
# Map state (``HybridMap.export_state`` / ``load_state``)


def _restore_map(state: dict, path: Path, device: str | None) -> HybridMap:
    """Rebuild a map from its saved state on ``device`` (default: the saved one, CPU when CUDA is unavailable)."""
    cfg = state["tsdf_config"]
    if not isinstance(cfg, TSDFConfig):
        raise CheckpointError(f"{path}: tsdf_config is not a TSDFConfig")
    dev = device or state["gaussians"]["device"]
    if dev.startswith("cuda") and not torch.cuda.is_available():
        dev = "cpu"
    hmap = HybridMap(cfg, device=dev)
    try:
        hmap.load_state(state)
    except ValueError as e:
        raise CheckpointError(f"{path}: {e}") from None
    return hmap


# ----------------------------------------------------------------------------------------------------------------
# Save / load


def save_checkpoint(
    path: str | os.PathLike,
    hmap: HybridMap,
    *,
    mapper_config: Any = None,
    mapper_state: dict | None = None,
    objects: Any = None,
    history: Any = None,
    extra: dict | None = None,
) -> int:
    """Write a checkpoint atomically; returns the file size in bytes.

    Args:
        path: target file (conventionally ``*.ogsf``); its folder must exist.
        hmap: the map (its state is copied under its lock; the mapper may keep running afterwards).
        mapper_config: a config dataclass (e.g. ``MapperConfig``), stored field by field and rebuilt on load.
        mapper_state: ``Mapper.state()`` (JSON-compatible values and numpy arrays).
        objects: a list of ``QueryObject`` or an ``ObjectRegistry``.
        history: an ``EditHistory``.
        extra: free-form JSON-compatible metadata.
    Raises:
        CheckpointError: a value cannot be stored, or the write failed (the previous file at ``path`` is intact).
    """
    path = Path(path)
    enc = _Encoder()
    content = {
        "map": enc.encode(hmap.export_state(), "map"),
        "mapper_config": enc.encode(mapper_config, "mapper_config"),
        "mapper_state": enc.encode(mapper_state, "mapper_state"),
        "objects": enc.encode(objects, "objects"),
        "history": enc.encode(history, "history"),
        "extra": enc.encode(extra, "extra"),
    }
    table: dict[str, dict] = {}
    off = 0
    for name, a in enc.arrays.items():
        table[name] = {
            "dtype": a.dtype.str,
            "shape": list(a.shape),
            "offset": off,
            "nbytes": int(a.nbytes),
            "crc32": zlib.crc32(_bytes_of(a)) if a.nbytes else 0,
        }
        off += _pad(int(a.nbytes))
    manifest = {"format": "opengs-fusion-checkpoint", "format_version": FORMAT_VERSION, "arrays": table,
                "content": content}
    try:
        mbytes = json.dumps(manifest, separators=(",", ":"), allow_nan=False).encode("utf-8")
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: cannot encode the manifest ({e})") from None
    head = _HEADER.pack(MAGIC, FORMAT_VERSION, zlib.crc32(mbytes), len(mbytes)) + mbytes
    head += b"\0" * (_pad(len(head)) - len(head))
    return _atomic_write(path, head, enc.arrays, off)


def _bytes_of(a: np.ndarray) -> memoryview:
    """The raw bytes of a C-contiguous array (any ndim, 0-d included)."""
    return memoryview(a.reshape(-1).view(np.uint8))


def _pad(n: int) -> int:
    return (n + _ALIGN - 1) // _ALIGN * _ALIGN


def _file_chunks(head: bytes, arrays: dict[str, np.ndarray]) -> Iterator[bytes | memoryview]:
    """The file's bytes in order: header + manifest + padding, each array padded to 64 bytes, the end marker."""
    yield head
    for a in arrays.values():
        if a.nbytes:
            yield _bytes_of(a)
        pad = _pad(int(a.nbytes)) - int(a.nbytes)
        if pad:
            yield b"\0" * pad
    yield END_MAGIC


def _atomic_write(path: Path, head: bytes, arrays: dict[str, np.ndarray], data_len: int) -> int:
    """Write the file through :func:`atomic_write_bytes`; errors become :class:`CheckpointError`."""
    try:
        atomic_write_bytes(path, _file_chunks(head, arrays))
    except OSError as e:
        raise CheckpointError(f"{path}: write failed ({e}); the previous file is untouched") from None
    except CheckpointError:
        raise
    except ValueError as e:  # the folder does not exist
        raise CheckpointError(str(e)) from None
    return len(head) + data_len + len(END_MAGIC)


def _read_header(path: Path, size: int) -> tuple[int, int, bytes]:
    """(format version, manifest crc32, manifest bytes), the manifest length checked against the file size first.

    The length field is never trusted: a value past the end of the file is refused before anything is read, so a
    forged header cannot make the reader allocate more than the file holds.
    """
    with open(path, "rb") as f:
        raw = f.read(_HEADER.size)
        if len(raw) < 8 or raw[:8] != MAGIC:
            raise CheckpointError(
                f"{path} is not an OpenGS-Fusion checkpoint (bad magic header {raw[:8]!r}, expected {MAGIC!r})"
            )
        if len(raw) < _HEADER.size:
            raise CheckpointError(f"{path}: checkpoint is truncated ({size} bytes, header incomplete)")
        _, version, mcrc, mlen = _HEADER.unpack(raw)
        if version > FORMAT_VERSION:
            raise CheckpointError(
                f"{path}: checkpoint format version {version} is newer than this build supports ({FORMAT_VERSION})"
            )
        if mlen > size - _HEADER.size - len(END_MAGIC):
            raise CheckpointError(
                f"{path}: checkpoint is truncated or its header is corrupted (manifest length {mlen} bytes does not "
                f"fit in the {size}-byte file)"
            )
        mbytes = f.read(mlen)
    if len(mbytes) < mlen:
        raise CheckpointError(f"{path}: checkpoint is truncated ({size} bytes, manifest incomplete)")
    return version, mcrc, mbytes


def _is_count(v: Any) -> bool:
    """True for a non-negative JSON integer (not a bool)."""
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _check_array_entry(name: str, a: Any, path: Path) -> int:
    """Check one array-table entry (dtype, shape, offset, nbytes, crc32) is self-consistent; return its nbytes.

    ``nbytes`` must equal ``prod(shape) * itemsize`` (computed in Python integers, so it cannot overflow), so a
    forged shape cannot ask for more bytes than the entry, and the entries together, cover.
    """
    bad = f"{path}: array {name} has a bad table entry"
    if not isinstance(a, dict) or not isinstance(a.get("dtype"), str) or not isinstance(a.get("shape"), list):
        raise CheckpointError(f"{bad} (needs dtype, shape, offset, nbytes, crc32)")
    if not all(_is_count(a.get(k)) for k in ("offset", "nbytes", "crc32")) or not all(map(_is_count, a["shape"])):
        raise CheckpointError(f"{bad} (offset, nbytes, crc32 and shape must be non-negative integers)")
    try:
        dt = np.dtype(a["dtype"])
    except (TypeError, ValueError):
        raise CheckpointError(f"{bad} (unknown dtype {a['dtype'][:40]!r})") from None
    if dt.hasobject or dt.itemsize == 0:
        raise CheckpointError(f"{bad} (dtype {a['dtype'][:40]!r} cannot be read from raw bytes)")
    if math.prod(a["shape"]) * dt.itemsize != a["nbytes"]:
        raise CheckpointError(f"{bad} (shape {a['shape']} of {dt} is not {a['nbytes']} bytes)")
    return a["nbytes"]


def _check_array_table(manifest: Any, path: Path) -> int:
    """Validate the manifest's structure and array table; return the data section's length in bytes.

    Every array must lie inside the data section, whose length is the sum of the padded array sizes (the writer's
    layout), so the caller can compare it with the file size before reading any data.
    """
    if not isinstance(manifest, dict) or not isinstance(manifest.get("arrays"), dict):
        raise CheckpointError(f"{path}: checkpoint manifest is malformed (no array table)")
    if not isinstance(manifest.get("content"), dict):
        raise CheckpointError(f"{path}: checkpoint manifest is malformed (no content)")
    sizes = {name: _check_array_entry(name, a, path) for name, a in manifest["arrays"].items()}
    data_len = sum(_pad(n) for n in sizes.values())
    for name, n in sizes.items():
        if manifest["arrays"][name]["offset"] + n > data_len:
            raise CheckpointError(f"{path}: array {name} lies outside the data section (bad offset)")
    return data_len


def read_manifest(path: str | os.PathLike) -> tuple[dict, int]:
    """Validate the header and return (manifest, data offset) without reading the arrays.

    Every length and count read from the file (manifest length, array offsets, sizes and shapes) is checked
    against the file size before it is used.

    Raises:
        CheckpointError: missing, foreign, truncated or corrupted file, or a newer format version.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    size = path.stat().st_size
    _, mcrc, mbytes = _read_header(path, size)
    if zlib.crc32(mbytes) != mcrc:
        raise CheckpointError(f"{path}: checkpoint manifest is corrupted (crc mismatch)")
    try:
        manifest = json.loads(mbytes.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:
        raise CheckpointError(f"{path}: checkpoint manifest is not valid JSON ({type(e).__name__})") from None
    data_off = _pad(_HEADER.size + len(mbytes))
    expected = data_off + _check_array_table(manifest, path) + len(END_MAGIC)
    if size != expected:
        raise CheckpointError(f"{path}: checkpoint is truncated or padded ({size} bytes, expected {expected})")
    return manifest, data_off


def load_checkpoint(path: str | os.PathLike, *, device: str | None = None, verify: bool = True) -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: the file.
        device: torch device for the Gaussians (default: the saved one, CPU when CUDA is unavailable).
        verify: check every array's crc32 (cheap: about 1 GB/s).
    Raises:
        CheckpointError: missing, foreign, truncated or corrupted file (the message names it).
    """
    path = Path(path)
    manifest, data_off = read_manifest(path)
    size = path.stat().st_size
    buf = bytearray(size - data_off)
    with open(path, "rb") as f:
        f.seek(data_off)
        n = f.readinto(buf)
    if n != len(buf) or bytes(buf[-len(END_MAGIC):]) != END_MAGIC:
        raise CheckpointError(f"{path}: checkpoint is truncated (end marker missing)")
    mv = memoryview(buf)
    arrays: dict[str, np.ndarray] = {}
    for name, a in manifest["arrays"].items():
        off, nbytes = int(a["offset"]), int(a["nbytes"])
        chunk = mv[off : off + nbytes]
        if verify and nbytes and zlib.crc32(chunk) != int(a["crc32"]):
            raise CheckpointError(f"{path}: array {name} is corrupted (crc mismatch)")
        try:
            arrays[name] = np.frombuffer(chunk, dtype=np.dtype(a["dtype"])).reshape(a["shape"])
        except (TypeError, ValueError) as e:
            raise CheckpointError(f"{path}: array {name} has a bad layout ({e})") from None
    content = manifest["content"]
    try:
        state = _decode(content["map"], arrays, path)
        hmap = _restore_map(state, path, device)
        return Checkpoint(
            hmap=hmap,
            mapper_config=_decode(content.get("mapper_config"), arrays, path),
            mapper_state=_decode(content.get("mapper_state"), arrays, path),
            objects=_decode(content.get("objects"), arrays, path),
            history=_decode(content.get("history"), arrays, path),
            extra=_decode(content.get("extra"), arrays, path),
            format_version=int(manifest["format_version"]),
        )
    except CheckpointError:
        raise
    except (KeyError, TypeError, AttributeError, IndexError) as e:
        raise CheckpointError(f"{path}: checkpoint content is incomplete ({type(e).__name__}: {e})") from None
    except (ValueError, RuntimeError, RecursionError) as e:  # a forged value the map or a class refuses
        msg = str(e).strip().splitlines()[0][:200] if str(e).strip() else ""
        raise CheckpointError(f"{path}: checkpoint content is invalid ({type(e).__name__}: {msg})") from None
