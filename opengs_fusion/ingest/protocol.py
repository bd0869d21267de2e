"""The ingest wire protocol, version :data:`PROTOCOL_VERSION` (docs/ingest_protocol.md is the reference).

Every message is one binary WebSocket message holding one msgpack map with a ``"type"`` key:

- client -> server ``hello`` (first): ``version``, ``token``, optional ``client`` (a name for the log);
  server -> client ``welcome`` (``version``, ``max_message_bytes``, ``max_pixels``) or ``error`` and a close.
- client -> server ``frame``: colour (JPEG / PNG bytes), depth (16-bit PNG or raw little-endian uint16 with
  ``width``/``height``) with ``depth_scale`` (raw units per metre), intrinsics ``K`` ([fx, fy, cx, cy] or 9
  row-major numbers, pixels), optional ``T_wc`` (16 row-major numbers, camera-to-world, OpenCV axes, metres),
  ``timestamp`` (seconds), optional ``seq`` (the client's counter, echoed), ``sequence`` (a name) and ``instance`` /
  ``class`` label planes (16-bit PNG, for label-oracle semantics);
  server -> client ``ack`` (``seq``, ``frame``: the server's frame index, ``queued``, ``dropped``) or ``error``
  (``seq``, ``code``, ``message``): the frame is dropped, the connection stays open.

This module turns frames into messages (:func:`encode_frame`, client side) and messages into validated
:class:`~opengs_fusion.datasets.base.Frame` objects (:func:`decode_frame`, server side) and raises
:class:`ProtocolError` with a code and a one-line reason for anything that breaks the protocol.
"""

from __future__ import annotations

import dataclasses
import io
import math
from typing import Any

import msgpack
import numpy as np

from opengs_fusion.datasets.base import (
    MAX_IMAGE_PIXELS,
    DatasetError,
    Frame,
    check_depth_scale,
    check_pose,
    intrinsics_matrix,
    require_depth_scale,
)

PROTOCOL_VERSION: int = 1
"""Version of the wire protocol; a hello with another version is refused (docs/ingest_protocol.md)."""

COLOR_FORMATS = ("png", "jpeg")
DEPTH_FORMATS = ("png", "raw16")
ERROR_CODES = ("bad_message", "version", "auth", "decode", "size", "pixels", "intrinsics", "pose", "depth",
               "closed", "internal")


class ProtocolError(ValueError):
    """A message that breaks the protocol: ``code`` (one of :data:`ERROR_CODES`) and a one-line ``message``."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


@dataclasses.dataclass(frozen=True)
class Limits:
    """What the server accepts.

    Attributes:
        max_message_bytes: largest WebSocket message (assumption: 32 MiB, about ten 1280x720 PNG frames; the
            websockets library closes the connection with code 1009 above it).
        max_pixels: largest colour / depth / label image, width * height (the loaders' pixel limit,
            ``datasets.base.MAX_IMAGE_PIXELS``: 40 MP).
    """

    max_message_bytes: int = 32 * 2**20
    max_pixels: int = MAX_IMAGE_PIXELS


# ----------------------------------------------------------------------------------------------------------------
# Messages


def pack(msg: dict[str, Any]) -> bytes:
    """One message as msgpack bytes (binary-safe: bytes stay bytes)."""
    return msgpack.packb(msg, use_bin_type=True)


def unpack(data: bytes | str, limits: Limits | None = None) -> dict[str, Any]:
    """Parse one message; ProtocolError("bad_message") unless it is a binary msgpack map with a string "type"."""
    if isinstance(data, str):
        raise ProtocolError("bad_message", "expected a binary msgpack message, got a text message")
    lim = limits or Limits()
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True, max_bin_len=lim.max_message_bytes,
                              max_str_len=1 << 20, max_array_len=1 << 16, max_map_len=1 << 10)
    except Exception as e:  # msgpack raises several unrelated types (ExtraData, ValueError, FormatError, ...)
        raise ProtocolError("bad_message", f"not a msgpack message ({type(e).__name__})") from None
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        raise ProtocolError("bad_message", "a message must be a msgpack map with a string 'type'")
    return msg


def hello(token: str, client: str = "opengs-fusion client") -> dict[str, Any]:
    return {"type": "hello", "version": PROTOCOL_VERSION, "token": token, "client": client}


def welcome(limits: Limits) -> dict[str, Any]:
    return {"type": "welcome", "version": PROTOCOL_VERSION, "server": "opengs-fusion",
            "max_message_bytes": limits.max_message_bytes, "max_pixels": limits.max_pixels}


def ack(seq: object, frame: int, queued: int, dropped: int) -> dict[str, Any]:
    return {"type": "ack", "seq": seq, "frame": frame, "queued": queued, "dropped": dropped}


def error(code: str, message: str, seq: object = None) -> dict[str, Any]:
    return {"type": "error", "seq": seq, "code": code, "message": message}


def check_hello(msg: dict[str, Any]) -> str:
    """The hello's token; ProtocolError("bad_message" / "version") for anything but a version-1 hello."""
    if msg.get("type") != "hello":
        raise ProtocolError("bad_message", f"the first message must be a 'hello', got {str(msg['type'])[:40]!r}")
    if msg.get("version") != PROTOCOL_VERSION:
        raise ProtocolError("version", f"protocol version {str(msg.get('version'))[:20]} is not supported; "
                                       f"this server speaks version {PROTOCOL_VERSION}")
    token = msg.get("token")
    if not isinstance(token, str):
        raise ProtocolError("auth", "the hello needs a string 'token'")
    return token


# ----------------------------------------------------------------------------------------------------------------
# Client side: frame -> message


def encode_color(rgb: np.ndarray, fmt: str = "png", quality: int = 90) -> bytes:
    """uint8 [H, W, 3] RGB -> PNG (fast zlib level 1) or JPEG bytes."""
    from PIL import Image

    if fmt not in COLOR_FORMATS:
        raise ValueError(f"colour format must be one of {COLOR_FORMATS}, got {fmt!r}")
    buf = io.BytesIO()
    im = Image.fromarray(np.ascontiguousarray(rgb, np.uint8), "RGB")
    if fmt == "png":
        im.save(buf, format="PNG", compress_level=1)
    else:
        im.save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def depth_to_raw(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """float32 [H, W] metres (0 = invalid) -> uint16 [H, W] raw units (``depth_scale`` per metre; depths beyond
    65535 / scale, negative or non-finite ones become 0 = invalid)."""
    raw = np.rint(np.asarray(depth_m, np.float64) * depth_scale)
    raw[~np.isfinite(raw) | (raw < 0) | (raw > 65535)] = 0
    return raw.astype(np.uint16)


def encode_plane16(raw: np.ndarray) -> bytes:
    """uint16 [H, W] -> 16-bit greyscale PNG bytes (fast zlib level 1)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(raw, np.uint16)).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def encode_frame(frame: Frame, *, depth_scale: float = 1000.0, color_format: str = "png", depth_format: str = "png",
                 sequence: str | None = None, seq: int | None = None, labels: bool = True) -> dict[str, Any]:
    """A ``frame`` message for ``frame``.

    Args:
        frame: the frame (rgb uint8 [H, W, 3], depth float32 [H, W] metres, K [3, 3] pixels, T_wc [4, 4]
            camera-to-world or None, timestamp seconds).
        depth_scale: raw depth units per metre on the wire (1000 = millimetres, 5000 = the synthetic room's).
        color_format: "png" (lossless) or "jpeg". depth_format: "png" or "raw16".
        sequence: optional sequence name. seq: the client's frame counter (echoed in the reply).
        labels: send the frame's instance / class masks when it has them (label-oracle semantics).
    """
    if depth_format not in DEPTH_FORMATS:
        raise ValueError(f"depth format must be one of {DEPTH_FORMATS}, got {depth_format!r}")
    scale = require_depth_scale(depth_scale, "depth_scale")
    raw = depth_to_raw(frame.depth, scale)
    K = np.asarray(frame.K, np.float64)
    msg: dict[str, Any] = {
        "type": "frame", "seq": seq, "timestamp": float(frame.timestamp),
        "color": encode_color(frame.rgb, color_format), "color_format": color_format,
        "depth": encode_plane16(raw) if depth_format == "png" else raw.astype("<u2").tobytes(),
        "depth_format": depth_format, "depth_scale": scale, "width": frame.width, "height": frame.height,
        "K": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])],
        "T_wc": None if frame.T_wc is None else [float(v) for v in np.asarray(frame.T_wc, np.float64).ravel()],
    }
    if sequence is not None:
        msg["sequence"] = str(sequence)
    if labels and frame.instance_mask is not None and frame.class_mask is not None:
        msg["instance"] = encode_plane16(np.clip(frame.instance_mask, 0, 65535).astype(np.uint16))
        msg["class"] = encode_plane16(np.clip(frame.class_mask, 0, 65535).astype(np.uint16))
    return msg


# ----------------------------------------------------------------------------------------------------------------
# Server side: message -> frame


def _image(data: object, name: str, limits: Limits, mode: str | None = None) -> np.ndarray:
    """Decode PNG / JPEG bytes with Pillow, the header's size checked against the pixel limit before decoding."""
    from PIL import Image, UnidentifiedImageError

    if not isinstance(data, (bytes, bytearray)) or not data:
        raise ProtocolError("bad_message", f"'{name}' must be non-empty binary image bytes")
    try:
        # No warnings filter here: it is process-wide state and the decode pool runs this on several threads. The
        # size check below reads the header only, before any pixel is decoded; Pillow's own bomb error (twice its
        # MAX_IMAGE_PIXELS) is caught below.
        with Image.open(io.BytesIO(data)) as im:
            w, h = im.size
            if w * h > limits.max_pixels:
                raise ProtocolError("pixels", f"'{name}' is {w}x{h} = {w * h} pixels, over the limit of "
                                              f"{limits.max_pixels}")
            if im.format not in ("PNG", "JPEG"):
                raise ProtocolError("decode", f"'{name}' must be PNG or JPEG, got {im.format}")
            if mode is not None and im.mode != mode:
                im = im.convert(mode)
            arr = np.array(im)
    except ProtocolError:
        raise
    except Image.DecompressionBombError:
        raise ProtocolError("pixels", f"'{name}' is over the pixel limit of {limits.max_pixels}") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise ProtocolError("decode", f"'{name}' is not a readable image ({str(e)[:120]})") from None
    if mode is None and arr.dtype == np.int32:
        arr = arr.astype(np.uint16)  # Pillow reads 16-bit PNG as I;16 or I
    return arr


def _plane16(data: object, name: str, limits: Limits) -> np.ndarray:
    arr = _image(data, name, limits)
    if arr.ndim != 2 or arr.dtype != np.uint16:
        raise ProtocolError("decode", f"'{name}' must be a single-channel 16-bit PNG, got {arr.dtype} {arr.shape}")
    return arr


def _raw16(msg: dict[str, Any], limits: Limits) -> np.ndarray:
    w, h = msg.get("width"), msg.get("height")
    if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (w, h)):
        raise ProtocolError("bad_message", "raw16 depth needs positive integer 'width' and 'height'")
    if w * h > limits.max_pixels:  # type: ignore[operator]
        raise ProtocolError("pixels", f"depth is {w}x{h} = {w * h} pixels, over the limit of {limits.max_pixels}")
    data = msg.get("depth")
    if not isinstance(data, (bytes, bytearray)) or len(data) != 2 * w * h:  # type: ignore[operator]
        n = len(data) if isinstance(data, (bytes, bytearray)) else 0
        raise ProtocolError("size", f"raw16 depth must be {2 * w * h} bytes for {w}x{h}, got {n}")  # type: ignore
    return np.frombuffer(bytes(data), dtype="<u2").reshape(h, w).astype(np.uint16)  # type: ignore[arg-type]


def _numbers(value: object, name: str, sizes: tuple[int, ...], code: str) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) not in sizes:
        raise ProtocolError(code, f"'{name}' must be a list of {' or '.join(map(str, sizes))} numbers")
    try:
        arr = np.array([float(v) for v in value], np.float64)
    except (TypeError, ValueError):
        raise ProtocolError(code, f"'{name}' must hold numbers only") from None
    if not np.all(np.isfinite(arr)):
        raise ProtocolError(code, f"'{name}' must hold finite numbers (NaN / inf found)")
    return arr


def _intrinsics(value: object) -> np.ndarray:
    k = _numbers(value, "K", (4, 9), "intrinsics")
    fx, fy, cx, cy = (k[0], k[1], k[2], k[3]) if k.size == 4 else (k[0], k[4], k[2], k[5])
    try:
        return intrinsics_matrix(fx, fy, cx, cy)
    except DatasetError as e:
        raise ProtocolError("intrinsics", str(e)) from None


def _pose(value: object) -> np.ndarray | None:
    if value is None:
        return None
    T = _numbers(value, "T_wc", (16,), "pose").reshape(4, 4)
    try:
        return check_pose(T, "T_wc")
    except DatasetError as e:
        raise ProtocolError("pose", str(e)) from None


def _depth_m(msg: dict[str, Any], limits: Limits) -> np.ndarray:
    fmt = msg.get("depth_format", "png")
    if fmt not in DEPTH_FORMATS:
        raise ProtocolError("bad_message", f"'depth_format' must be one of {DEPTH_FORMATS}, got {str(fmt)[:20]!r}")
    try:
        scale = require_depth_scale(msg.get("depth_scale"), "depth_scale")
    except DatasetError as e:
        raise ProtocolError("depth", str(e)) from None
    raw = _plane16(msg.get("depth"), "depth", limits) if fmt == "png" else _raw16(msg, limits)
    depth = (raw.astype(np.float64) / scale).astype(np.float32)  # as the synthetic reader converts
    try:
        check_depth_scale(depth[::4, ::4], "depth", scale)  # the loaders' median test, on every 16th pixel
    except DatasetError as e:
        raise ProtocolError("depth", str(e)) from None
    return depth


def _labels(msg: dict[str, Any], shape: tuple[int, int], limits: Limits) -> tuple[np.ndarray | None, ...]:
    out: list[np.ndarray | None] = []
    for name in ("instance", "class"):
        if msg.get(name) is None:
            out.append(None)
            continue
        m = _plane16(msg[name], name, limits)
        if m.shape != shape:
            raise ProtocolError("size", f"'{name}' is {m.shape[1]}x{m.shape[0]} but depth is {shape[1]}x{shape[0]}")
        out.append(m.astype(np.int32))
    return tuple(out)


def decode_frame(msg: dict[str, Any], index: int, limits: Limits | None = None) -> Frame:
    """A validated :class:`Frame` from a ``frame`` message (the server's ``index``); ProtocolError otherwise.

    Depth is converted to float32 metres (raw / ``depth_scale``, raw 0 = invalid) and checked with the loaders'
    median-depth test, so a wrong scale is refused with its reason.
    """
    lim = limits or Limits()
    if msg.get("type") != "frame":
        raise ProtocolError("bad_message", f"expected a 'frame' message, got {str(msg.get('type'))[:40]!r}")
    ts = msg.get("timestamp")
    if isinstance(ts, bool) or not isinstance(ts, (int, float)) or not math.isfinite(ts):
        raise ProtocolError("bad_message", "'timestamp' must be a finite number of seconds")
    K = _intrinsics(msg.get("K"))
    T_wc = _pose(msg.get("T_wc"))
    rgb = _image(msg.get("color"), "color", lim, mode="RGB")
    depth = _depth_m(msg, lim)
    if rgb.shape[:2] != depth.shape:
        raise ProtocolError("size", f"colour is {rgb.shape[1]}x{rgb.shape[0]} but depth is "
                                    f"{depth.shape[1]}x{depth.shape[0]}: they must be registered, same size")
    inst, cls = _labels(msg, depth.shape, lim)
    frame = Frame(rgb=rgb, depth=depth, K=K, T_wc=T_wc, index=int(index), timestamp=float(ts),
                  instance_mask=inst, class_mask=cls)
    try:
        frame.validate(f"frame {index}")
    except DatasetError as e:
        raise ProtocolError("bad_message", str(e)) from None
    return frame


__all__ = ["PROTOCOL_VERSION", "COLOR_FORMATS", "DEPTH_FORMATS", "ERROR_CODES", "ProtocolError", "Limits", "pack",
           "unpack", "hello", "welcome", "ack", "error", "check_hello", "encode_color", "depth_to_raw",
           "encode_plane16", "encode_frame", "decode_frame"]
