"""ROS 1 and ROS 2 bags of synthetic-room frames, written by ``rosbags`` itself (its Writers and typestore
serialisation), for tests/test_rosbag.py.

Layout of a written bag: colour ``/camera/color/image_raw`` (``sensor_msgs/Image`` rgb8 or bgr8, or
``/camera/color/image_raw/compressed`` PNG), depth ``/camera/depth/image_raw`` (16UC1 millimetres or 32FC1
metres), ``/camera/color/camera_info``, and optionally ``/tf`` (``map -> base_link`` per frame) with ``/tf_static``
(``base_link -> camera_color_optical_frame``), or a ``/camera/pose`` ``PoseStamped`` topic. Colour stamps lead the
depth stamps by :data:`COLOR_LEAD` seconds, as unsynchronised drivers do.
"""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import numpy as np
from PIL import Image as PILImage

from opengs_fusion.datasets.base import Frame, invert_pose

CAMERA_FRAME = "camera_color_optical_frame"
COLOR_LEAD = 0.004
T0 = 1_700_000_000.0
"""Stamp of the first frame, seconds (a realistic epoch time, so float64 rounding is exercised)."""
T_BASE_CAM = np.array([[0.0, 0.0, 1.0, 0.10], [-1.0, 0.0, 0.0, 0.02], [0.0, -1.0, 0.0, 0.30], [0, 0, 0, 1.0]])
"""base_link (x forward, z up) -> optical frame (z forward, y down), 10 cm ahead and 30 cm above the base."""


@dataclasses.dataclass
class BagSpec:
    """What to write: ``ros2`` (else ROS 1), ``storage`` ("sqlite3" / "mcap", ROS 2 only), ``depth`` ("16UC1" /
    "32FC1"), ``color`` ("rgb8", "bgr8", "png": CompressedImage), ``poses`` ("tf", "pose" topic or None),
    ``info`` (write camera_info), ``fps`` (frame rate of the stamps)."""

    ros2: bool = False
    storage: str = "sqlite3"
    depth: str = "16UC1"
    color: str = "rgb8"
    poses: str | None = "tf"
    info: bool = True
    fps: float = 30.0


def _quat(R: np.ndarray) -> tuple[float, float, float, float]:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return float(x), float(y), float(z), float(w)


class _Msgs:
    """Message constructors for one typestore (ROS 1 headers have ``seq``, ROS 2 camera_info lower-case K)."""

    def __init__(self, ros2: bool) -> None:
        from rosbags.typesys import Stores, get_typestore

        self.ros2 = ros2
        self.store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
        if "tf2_msgs/msg/TFMessage" not in self.store.types:  # the noetic store lacks tf2_msgs: its definition
            from rosbags.typesys import get_types_from_msg

            self.store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms",
                                                   "tf2_msgs/msg/TFMessage"))
        self.T = self.store.types

    def header(self, t: float, frame_id: str) -> object:
        sec = int(np.floor(t))
        stamp = self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=int(round((t - sec) * 1e9)))
        if self.ros2:
            return self.T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)
        return self.T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame_id)

    def image(self, t: float, arr: np.ndarray, encoding: str) -> object:
        h, w = arr.shape[:2]
        data = np.ascontiguousarray(arr).view(np.uint8).reshape(-1)
        return self.T["sensor_msgs/msg/Image"](header=self.header(t, CAMERA_FRAME), height=h, width=w,
                                               encoding=encoding, is_bigendian=0, step=data.size // h, data=data)

    def compressed(self, t: float, rgb: np.ndarray) -> object:
        buf = io.BytesIO()
        PILImage.fromarray(rgb).save(buf, format="PNG")
        return self.T["sensor_msgs/msg/CompressedImage"](header=self.header(t, CAMERA_FRAME), format="png",
                                                         data=np.frombuffer(buf.getvalue(), dtype=np.uint8))

    def camera_info(self, t: float, K: np.ndarray, w: int, h: int) -> object:
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        P = np.zeros(12)
        P[[0, 1, 2, 4, 5, 6, 8, 9, 10]] = K.ravel()
        mats = {"d": np.zeros(5), "k": K.ravel().astype(np.float64), "r": np.eye(3).ravel(), "p": P}
        if not self.ros2:
            mats = {k.upper(): v for k, v in mats.items()}
        return self.T["sensor_msgs/msg/CameraInfo"](header=self.header(t, CAMERA_FRAME), height=h, width=w,
                                                    distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi,
                                                    **mats)

    def _transform(self, T: np.ndarray) -> object:
        tr = self.T["geometry_msgs/msg/Vector3"](x=T[0, 3], y=T[1, 3], z=T[2, 3])
        q = self.T["geometry_msgs/msg/Quaternion"](*_quat(T[:3, :3]))
        return self.T["geometry_msgs/msg/Transform"](translation=tr, rotation=q)

    def tf(self, t: float, parent: str, child: str, T: np.ndarray) -> object:
        ts = self.T["geometry_msgs/msg/TransformStamped"](header=self.header(t, parent), child_frame_id=child,
                                                          transform=self._transform(T))
        return self.T["tf2_msgs/msg/TFMessage"](transforms=[ts])

    def pose(self, t: float, T: np.ndarray) -> object:
        p = self.T["geometry_msgs/msg/Point"](x=T[0, 3], y=T[1, 3], z=T[2, 3])
        q = self.T["geometry_msgs/msg/Quaternion"](*_quat(T[:3, :3]))
        return self.T["geometry_msgs/msg/PoseStamped"](header=self.header(t, "map"),
                                                       pose=self.T["geometry_msgs/msg/Pose"](position=p, orientation=q))

    def serialize(self, msg: object) -> bytes:
        typ = msg.__msgtype__  # type: ignore[attr-defined]
        return self.store.serialize_cdr(msg, typ) if self.ros2 else self.store.serialize_ros1(msg, typ)


def _messages(spec: BagSpec, frames: list[Frame], m: _Msgs) -> list[tuple[str, float, object]]:
    """(topic, stamp seconds, message) in time order."""
    out: list[tuple[str, float, object]] = []
    if spec.poses == "tf":
        out.append(("/tf_static", T0 - 0.5, m.tf(T0 - 0.5, "base_link", CAMERA_FRAME, T_BASE_CAM)))
    for i, f in enumerate(frames):
        t = T0 + i / spec.fps
        color_topic = "/camera/color/image_raw" + ("/compressed" if spec.color == "png" else "")
        rgb = f.rgb[:, :, ::-1] if spec.color == "bgr8" else f.rgb
        color = m.compressed(t - COLOR_LEAD, f.rgb) if spec.color == "png" else m.image(t - COLOR_LEAD, rgb,
                                                                                           spec.color)
        out.append((color_topic, t - COLOR_LEAD, color))
        if spec.info:
            out.append(("/camera/color/camera_info", t - COLOR_LEAD, m.camera_info(t, f.K, f.width, f.height)))
        if spec.depth == "16UC1":
            depth = m.image(t, np.round(f.depth * 1000.0).astype(np.uint16), "16UC1")
        else:
            depth = m.image(t, f.depth.astype(np.float32), "32FC1")
        out.append(("/camera/depth/image_raw", t, depth))
        if spec.poses == "tf":
            out.append(("/tf", t, m.tf(t, "map", "base_link", f.T_wc @ invert_pose(T_BASE_CAM))))
        elif spec.poses == "pose":
            out.append(("/camera/pose", t, m.pose(t, f.T_wc)))
    return sorted(out, key=lambda x: x[1])


def write_bag(path: Path, frames: list[Frame], spec: BagSpec) -> Path:
    """Write ``frames`` as a bag at ``path`` (a ``.bag`` file for ROS 1, a folder for ROS 2); returns ``path``."""
    m = _Msgs(spec.ros2)
    msgs = _messages(spec, frames, m)
    if spec.ros2:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if spec.storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
    else:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    with writer:
        conns: dict[str, object] = {}
        for topic, t, msg in msgs:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=m.store)  # type: ignore
            writer.write(conns[topic], int(round(t * 1e9)), m.serialize(msg))  # type: ignore[arg-type]
    return path
