"""Decoding ROS image and camera messages (as deserialised by ``rosbags``) into the project's arrays.

- ``sensor_msgs/Image`` colour: ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``, ``mono8`` -> uint8 [H, W, 3] RGB.
- ``sensor_msgs/Image`` depth (REP 118): ``16UC1`` / ``mono16`` in millimetres, ``32FC1`` in metres ->
  float32 [H, W] metres, 0 = invalid (NaN, inf, 0 and negative values).
- ``sensor_msgs/CompressedImage`` colour: JPEG or PNG (``format`` "jpeg", "png", "bgr8; jpeg compressed bgr8")
  -> uint8 [H, W, 3] RGB; ``compressedDepth`` 16UC1 (image_transport's PNG with a 12-byte header) -> metres.
- ``sensor_msgs/CameraInfo`` -> float64 [3, 3] K (pixels) and the image size it was calibrated for.

Every failure raises :class:`~opengs_fusion.datasets.base.DatasetError` with the ``where`` text (topic and message
number) the caller passes.
"""

from __future__ import annotations

import numpy as np

from opengs_fusion.datasets.base import MAX_IMAGE_PIXELS, DatasetError, decode_image_bytes

COLOR_ENCODINGS: tuple[str, ...] = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
"""``sensor_msgs/Image`` encodings read as colour."""
DEPTH_ENCODINGS: tuple[str, ...] = ("16uc1", "mono16", "32fc1")
"""``sensor_msgs/Image`` encodings read as depth (lower-case)."""
MM_PER_M: float = 1000.0
"""Raw units per metre of 16-bit depth (REP 118: ``16UC1`` depth is millimetres)."""

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
INFO_TYPE = "sensor_msgs/msg/CameraInfo"

_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "16uc1": 1, "mono16": 1, "32fc1": 1}
_ITEMSIZE = {"16uc1": 2, "mono16": 2, "32fc1": 4}


def stamp_seconds(msg: object) -> float:
    """``header.stamp`` of a message in seconds (float64)."""
    st = msg.header.stamp  # type: ignore[attr-defined]
    return float(st.sec) + float(st.nanosec) * 1e-9


def image_kind(msgtype: str, msg: object) -> str | None:
    """"color", "depth" or None (an encoding/format this module does not read) for an image message."""
    if msgtype == IMAGE_TYPE:
        enc = str(msg.encoding).lower()  # type: ignore[attr-defined]
        return "color" if enc in COLOR_ENCODINGS else "depth" if enc in DEPTH_ENCODINGS else None
    fmt = str(msg.format).lower()  # type: ignore[attr-defined]
    if "compresseddepth" in fmt:
        return "depth" if fmt.startswith(("16uc1", "mono16")) else None
    return "color" if ("jpeg" in fmt or "jpg" in fmt or "png" in fmt or not fmt) else None


def describe(msgtype: str, msg: object) -> str:
    """The encoding (Image) or format (CompressedImage) of a message, for error messages."""
    return str(msg.encoding if msgtype == IMAGE_TYPE else msg.format)  # type: ignore[attr-defined]


def _raw_pixels(msg: object, where: str) -> tuple[np.ndarray, str]:
    """The pixel rows of a ``sensor_msgs/Image`` as a [H, W, C] array of its element type, and its encoding."""
    enc = str(msg.encoding).lower()  # type: ignore[attr-defined]
    if enc not in _CHANNELS:
        raise DatasetError(f"{where}: unknown image encoding {msg.encoding!r} "  # type: ignore[attr-defined]
                           f"(colour: {', '.join(COLOR_ENCODINGS)}; depth: 16UC1 mm, mono16 mm, 32FC1 m)")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)  # type: ignore[attr-defined]
    if h * w > MAX_IMAGE_PIXELS or h <= 0 or w <= 0:
        raise DatasetError(f"{where}: image size {w}x{h} is empty or over the limit of {MAX_IMAGE_PIXELS} pixels")
    ch, item = _CHANNELS[enc], _ITEMSIZE.get(enc, 1)
    data = _bytes_of(msg.data)  # type: ignore[attr-defined]
    if step < w * ch * item or data.size < h * step:
        raise DatasetError(f"{where}: {msg.encoding} image data is {data.size} bytes, "  # type: ignore[attr-defined]
                           f"too short for {w}x{h} with row step {step} (corrupt or truncated message)")
    rows = data[: h * step].reshape(h, step)[:, : w * ch * item]
    if item == 1:
        return rows.reshape(h, w, ch), enc
    big = bool(msg.is_bigendian)  # type: ignore[attr-defined]
    dtype = np.dtype(("f" if enc == "32fc1" else "u") + str(item)).newbyteorder(">" if big else "<")
    return np.ascontiguousarray(rows).view(dtype).reshape(h, w), enc


def _bytes_of(data: object) -> np.ndarray:
    """uint8 [N] view of a message's ``data`` field (``rosbags`` gives a numpy array; bytes are accepted too)."""
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).view(np.uint8).ravel()
    return np.frombuffer(bytes(data), dtype=np.uint8)  # type: ignore[arg-type]


def decode_color(msgtype: str, msg: object, where: str) -> np.ndarray:
    """uint8 [H, W, 3] RGB of a colour ``Image`` or ``CompressedImage``."""
    if msgtype == COMPRESSED_TYPE:
        return decode_compressed(_bytes_of(msg.data).tobytes(), where, mode="RGB")  # type: ignore[attr-defined]
    px, enc = _raw_pixels(msg, where)
    if enc not in COLOR_ENCODINGS:
        raise DatasetError(f"{where}: encoding {msg.encoding!r} is not a colour encoding "  # type: ignore[attr-defined]
                           f"({', '.join(COLOR_ENCODINGS)})")
    if enc == "mono8":
        return np.repeat(px, 3, axis=2)
    rgb = px[:, :, :3]
    if enc.startswith("bgr"):
        rgb = rgb[:, :, ::-1]
    return np.ascontiguousarray(rgb)


def decode_depth(msgtype: str, msg: object, where: str) -> np.ndarray:
    """float32 [H, W] metres (0 = invalid) of a depth ``Image`` (16UC1/mono16 mm, 32FC1 m) or a 16-bit
    ``compressedDepth`` ``CompressedImage``."""
    if msgtype == COMPRESSED_TYPE:
        fmt = str(msg.format).lower()  # type: ignore[attr-defined]
        if "compresseddepth" not in fmt or not fmt.startswith(("16uc1", "mono16")):
            raise DatasetError(f"{where}: compressed format {msg.format!r} is not 16-bit compressedDepth")  # type: ignore[attr-defined]
        raw = decode_compressed(_bytes_of(msg.data)[12:].tobytes(), where, mode=None)  # type: ignore[attr-defined]
        if raw.ndim != 2:
            raise DatasetError(f"{where}: compressedDepth image is not single-channel")
        return _mm_to_m(raw.astype(np.uint16))
    px, enc = _raw_pixels(msg, where)
    if enc not in DEPTH_ENCODINGS:
        raise DatasetError(f"{where}: encoding {msg.encoding!r} is not a depth encoding "  # type: ignore[attr-defined]
                           f"(16UC1 mm, mono16 mm, 32FC1 m)")
    if enc == "32fc1":
        d = px.astype(np.float32)
        d[~np.isfinite(d) | (d < 0)] = 0.0
        return d
    return _mm_to_m(px)


def _mm_to_m(raw: np.ndarray) -> np.ndarray:
    return (raw.astype(np.float32) / np.float32(MM_PER_M)).astype(np.float32)


def decode_compressed(data: bytes, where: str, mode: str | None) -> np.ndarray:
    """Decode JPEG/PNG bytes (:func:`opengs_fusion.datasets.base.decode_image_bytes`)."""
    return decode_image_bytes(data, where, mode=mode)


def camera_info_K(msg: object, where: str) -> tuple[np.ndarray, tuple[int, int]]:
    """float64 [3, 3] K (pixels) and the ``(width, height)`` of a ``sensor_msgs/CameraInfo``.

    ROS 2 names the matrix ``k``, ROS 1 ``K`` (row-major 9 numbers); both are read.
    Raises:
        DatasetError: K not finite with positive focal lengths (an uncalibrated camera publishes zeros).
    """
    k = getattr(msg, "k", None)
    if k is None:
        k = msg.K  # type: ignore[attr-defined]
    K = np.asarray(k, dtype=np.float64).reshape(3, 3)
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DatasetError(f"{where}: camera_info K must be finite with positive focal lengths (uncalibrated?), "
                           f"got {K.ravel().tolist()}")
    return K, (int(msg.width), int(msg.height))  # type: ignore[attr-defined]


__all__ = ["COLOR_ENCODINGS", "DEPTH_ENCODINGS", "MM_PER_M", "IMAGE_TYPE", "COMPRESSED_TYPE", "INFO_TYPE",
           "stamp_seconds", "image_kind", "describe", "decode_color", "decode_depth", "decode_compressed",
           "camera_info_K"]
