"""ROS 1 ``.bag`` files and ROS 2 bags (a folder with ``metadata.yaml`` and sqlite3 ``.db3`` or ``.mcap`` storage,
or one ``.db3`` / ``.mcap`` file), read with the pure-Python ``rosbags`` library: no ROS install.

Topics (each chosen by an argument, else found by message type when unambiguous, see :func:`choose_topics`):

- colour: ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8) or ``sensor_msgs/CompressedImage`` (JPEG/PNG);
- depth: ``sensor_msgs/Image`` 16UC1 / mono16 in millimetres or 32FC1 in metres (REP 118), or a 16-bit
  ``compressedDepth`` ``CompressedImage``; registered to the colour image (same size and camera, e.g. RealSense
  ``aligned_depth_to_color``);
- intrinsics: the first ``sensor_msgs/CameraInfo`` message of the info topic (or ``intrinsics=`` given);
- pose (optional): ``/tf`` + ``/tf_static``, the transform from the fixed frame (default: the root of the tf tree
  holding the image frame, e.g. ``map`` or ``odom``) to the depth messages' ``header.frame_id``, chained through the
  tree and interpolated at the frame's stamp; else a ``geometry_msgs/PoseStamped`` topic, taken as the pose of
  that image frame. The image frame is taken to be an optical frame (REP 103: x right, y down, z forward), as
  ``sensor_msgs/Image`` headers are, so the transform is ``T_wc`` in the project's OpenCV axes as it is.

Each depth message (in bag order, ``Frame.index`` is its position) is paired with the colour message nearest in
``header.stamp`` within ``sync_tolerance`` seconds and posed at its own stamp; a frame with no colour or no pose
there is skipped with a warning (counted in ``skipped``), like a corrupt image in one message. Without any pose
source the frames carry ``T_wc=None`` and the mapper tracks (``has_poses`` False).
"""

from __future__ import annotations

import dataclasses
import logging
import posixpath
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from opengs_fusion.datasets import base
from opengs_fusion.datasets import ros_decode as rd
from opengs_fusion.datasets.base import DatasetError, Frame, SourceOptions
from opengs_fusion.datasets.ros_tf import TransformTrack, TransformTree, transform_matrix
from opengs_fusion.datasets.tum import nearest

log = logging.getLogger(__name__)

SYNC_TOLERANCE: float = 0.02
"""Default max |colour stamp - depth stamp| in seconds for a pair (assumption: 20 ms, under the 33 ms between frames
at 30 Hz, TUM's association limit; aligned RealSense streams share one stamp)."""
POSE_TOLERANCE: float = 0.1
"""Default seconds a pose may be extrapolated from the nearest sample before/after the recorded span (assumption:
100 ms, one sample of a 10 Hz odometry; between samples poses are interpolated as tf2 does)."""

POSE_TYPE = "geometry_msgs/msg/PoseStamped"
TF_TYPE = "tf2_msgs/msg/TFMessage"
_IMAGE_TYPES = (rd.IMAGE_TYPE, rd.COMPRESSED_TYPE)
_NAME = {"color": "colour", "depth": "depth"}


def bag_paths(path: Path) -> list[Path]:
    """The paths ``rosbags.highlevel.AnyReader`` opens for ``path``: a ``.bag`` file, a folder of ``.bag`` files
    (one recording split in parts), a ROS 2 bag folder (``metadata.yaml``) or a single ``.db3`` / ``.mcap`` file."""
    if path.is_file():
        if path.suffix.lower() not in (".bag", ".db3", ".mcap"):
            raise DatasetError(f"{path}: not a ROS bag (expected a .bag, .db3 or .mcap file or a ROS 2 bag folder)")
        return [path]
    if not path.is_dir():
        raise DatasetError(f"{path}: ROS bag not found")
    if (path / "metadata.yaml").is_file():
        return [path]
    parts = sorted(path.glob("*.bag"))
    if parts:
        return parts
    storage = sorted([*path.glob("*.mcap"), *path.glob("*.db3")])
    if len(storage) == 1:
        return storage
    raise DatasetError(f"{path}: folder holds no ROS 2 bag (metadata.yaml) and no .bag file")


@contextmanager
def open_bag(path: Path) -> Iterator[Any]:
    """An open ``AnyReader`` on the bag at ``path``; any failure of the bag's parser (truncated or corrupt file,
    unknown storage, bad type definitions), also while reading messages in the ``with`` block, is a
    :class:`DatasetError` naming the bag."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    try:
        reader = AnyReader(bag_paths(path), default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except DatasetError:
        raise
    except Exception as e:  # noqa: BLE001 -- the parser's own errors (struct, sqlite3, yaml, ...) are many
        raise DatasetError(f"{path}: cannot read the bag, truncated or corrupt? ({type(e).__name__}: "
                           f"{base_line(e)})") from None
    try:
        yield reader
    except DatasetError:
        raise
    except Exception as e:  # noqa: BLE001
        raise DatasetError(f"{path}: cannot read the bag, truncated or corrupt? ({type(e).__name__}: "
                           f"{base_line(e)})") from None
    finally:
        try:
            reader.close()
        except Exception:  # noqa: BLE001 -- closing a broken bag may fail again; the first error is the one named
            pass


def base_line(e: BaseException) -> str:
    """The first line of an exception's message, at most 200 characters."""
    text = str(e).strip().splitlines()
    return text[0][:200] if text else ""


@dataclasses.dataclass(frozen=True)
class BagTopics:
    """The topics a :class:`RosbagSource` reads.

    Attributes:
        color, depth: image topics; ``color_type`` / ``depth_type`` their message types.
        info: ``CameraInfo`` topic, or None when intrinsics were given.
        pose: ``PoseStamped`` topic, or None.
        tf: the ``TFMessage`` topics (``/tf``, ``/tf_static``) present in the bag.
    """

    color: str
    color_type: str
    depth: str
    depth_type: str
    info: str | None
    pose: str | None
    tf: tuple[str, ...]


def _by_type(topics: dict[str, Any], types: tuple[str, ...]) -> list[str]:
    return sorted(name for name, info in topics.items() if info.msgtype in types)


def first_messages(reader: Any, names: list[str]) -> dict[str, tuple[str, Any]]:
    """The first message of each topic in ``names``: ``{topic: (msgtype, message)}`` (a topic with no message is
    left out); reading stops once every topic has one."""
    conns = [c for c in reader.connections if c.topic in names]
    out: dict[str, tuple[str, Any]] = {}
    for conn, _, raw in reader.messages(connections=conns):
        if conn.topic not in out:
            out[conn.topic] = (conn.msgtype, reader.deserialize(raw, conn.msgtype))
            if len(out) == len(names):
                break
    return out


def _prefer(cands: list[str], kind: str) -> list[str]:
    """Narrow ambiguous candidates: a raw topic wins over its ``/compressed`` (``/compressedDepth``) twin, and
    among depth topics one named ``aligned``/``registered`` (registered to colour) wins."""
    suffix = ("/compressed", "/compresseddepth")
    narrowed = [c for c in cands if not (c.lower().endswith(suffix) and posixpath.dirname(c) in cands)]
    if kind == "depth" and len(narrowed) > 1:
        reg = [c for c in narrowed if "aligned" in c.lower() or "registered" in c.lower()]
        if len(reg) == 1:
            return reg
    return narrowed


def _pick_image(path: Path, reader: Any, kind: str, given: str | None, flag: str) -> tuple[str, str]:
    """The colour or depth topic and its message type: ``given`` (checked), else the one image topic of that kind."""
    topics = reader.topics
    images = _by_type(topics, _IMAGE_TYPES)
    if given is not None:
        if given not in topics:
            raise DatasetError(f"{path}: {_NAME[kind]} topic {given!r} not in the bag (image topics: "
                               f"{', '.join(images) or 'none'})")
        if topics[given].msgtype not in _IMAGE_TYPES:
            raise DatasetError(f"{path}: {_NAME[kind]} topic {given!r} is {topics[given].msgtype}, not "
                               f"sensor_msgs/Image or sensor_msgs/CompressedImage")
        return given, topics[given].msgtype
    firsts = first_messages(reader, [t for t in images if topics[t].msgcount])  # an empty topic would read it all
    cands = _prefer([t for t in images if t in firsts and rd.image_kind(*firsts[t]) == kind], kind)
    if len(cands) == 1:
        return cands[0], topics[cands[0]].msgtype
    found = ", ".join(f"{t} ({rd.describe(*firsts[t])})" for t in images if t in firsts) or "none"
    name = _NAME[kind]
    what = f"no {name} image topic" if not cands else f"{len(cands)} {name} image topics ({', '.join(cands)})"
    raise DatasetError(f"{path}: {what} found; choose one with {flag} (image topics: {found})")


def _pick_info(path: Path, reader: Any, given: str | None, depth: str, color: str) -> str | None:
    """The CameraInfo topic: ``given``, else the only one, else the one next to the depth (or colour) topic."""
    topics = reader.topics
    infos = _by_type(topics, (rd.INFO_TYPE,))
    if given is not None:
        if given not in topics or topics[given].msgtype != rd.INFO_TYPE:
            raise DatasetError(f"{path}: camera_info topic {given!r} is not a sensor_msgs/CameraInfo topic of the bag "
                               f"(CameraInfo topics: {', '.join(infos) or 'none'})")
        return given
    if len(infos) <= 1:
        return infos[0] if infos else None
    for image in (depth, color):
        near = [t for t in infos if posixpath.dirname(t) == posixpath.dirname(image)]
        if len(near) == 1:
            return near[0]
    raise DatasetError(f"{path}: {len(infos)} CameraInfo topics ({', '.join(infos)}); choose one with --info-topic")


def choose_topics(path: Path, reader: Any, *, color: str | None = None, depth: str | None = None,
                  info: str | None = None, pose: str | None = None, need_info: bool = True) -> BagTopics:
    """Pick the topics to read (arguments win; else by message type when unambiguous).

    Raises:
        DatasetError naming the bag and the topic: a given topic missing or of the wrong type, no or several
        candidates (the message lists them and the flag that chooses), no CameraInfo when ``need_info``.
    """
    c_topic, c_type = _pick_image(path, reader, "color", color, "--color-topic")
    d_topic, d_type = _pick_image(path, reader, "depth", depth, "--depth-topic")
    if c_topic == d_topic:
        raise DatasetError(f"{path}: the colour and depth topic are the same ({c_topic})")
    info_topic = _pick_info(path, reader, info, d_topic, c_topic)
    if info_topic is None and need_info:
        raise DatasetError(f"{path}: no sensor_msgs/CameraInfo topic in the bag; pass the intrinsics "
                           f"(--intrinsics FX,FY,CX,CY)")
    topics = reader.topics
    poses = _by_type(topics, (POSE_TYPE,))
    if pose is not None and pose not in poses:
        raise DatasetError(f"{path}: pose topic {pose!r} is not a geometry_msgs/PoseStamped topic of the bag "
                           f"(PoseStamped topics: {', '.join(poses) or 'none'})")
    tf = tuple(t for t in _by_type(topics, (TF_TYPE,)) if t.lstrip("/") in ("tf", "tf_static"))
    return BagTopics(c_topic, c_type, d_topic, d_type, info_topic, pose, tf)


@dataclasses.dataclass
class PoseSource:
    """Where the frames' poses come from: the tf tree (``fixed`` -> image frame) or one pose topic's samples."""

    tree: TransformTree | None = None
    fixed: str | None = None
    track: TransformTrack | None = None
    what: str = ""

    def at(self, frame_id: str, t: float, tolerance: float) -> np.ndarray | None:
        if self.track is not None:
            return self.track.at(t, tolerance)
        assert self.tree is not None and self.fixed is not None
        return self.tree.lookup(self.fixed, frame_id, t, tolerance)


def read_transforms(reader: Any, topics: BagTopics) -> tuple[TransformTree, TransformTrack | None]:
    """The tf tree of ``/tf`` + ``/tf_static`` and the samples of the pose topic (None without one)."""
    tree = TransformTree()
    track = TransformTrack() if topics.pose else None
    names = [*topics.tf, *([topics.pose] if topics.pose else [])]
    conns = [c for c in reader.connections if c.topic in names]
    for conn, _, raw in reader.messages(connections=conns) if conns else ():
        msg = reader.deserialize(raw, conn.msgtype)
        if conn.topic == topics.pose:
            T = transform_matrix(msg.pose.position, msg.pose.orientation)
            if track is not None and np.all(np.isfinite(T)):
                track.add(rd.stamp_seconds(msg), T)
            continue
        static = conn.topic.lstrip("/") == "tf_static"
        for ts in msg.transforms:
            T = transform_matrix(ts.transform.translation, ts.transform.rotation)
            tree.add(ts.header.frame_id, ts.child_frame_id, rd.stamp_seconds(ts), T, static=static)
    return tree, track


def find_pose_source(path: Path, reader: Any, topics: BagTopics, frame_id: str,
                     fixed_frame: str | None) -> PoseSource | None:
    """The pose source of the frames (a pose topic when given, else tf when it links the fixed frame to
    ``frame_id``, else a single PoseStamped topic of the bag), or None.

    Raises:
        DatasetError naming the bag: ``fixed_frame`` given but not linked to ``frame_id`` by the tf tree.
    """
    tree, track = read_transforms(reader, topics)
    if topics.pose is not None and track is not None:
        return PoseSource(track=track, what=f"pose topic {topics.pose}")
    frame = TransformTree.frame_name(frame_id)
    if frame in tree.parent:
        fixed = TransformTree.frame_name(fixed_frame) if fixed_frame else tree.root_of(frame)
        if tree.connected(fixed, frame):
            return PoseSource(tree=tree, fixed=fixed, what=f"tf {fixed} -> {frame}")
    if fixed_frame:
        chain = " -> ".join(reversed(tree.ancestors(frame)))
        raise DatasetError(f"{path}: no tf transform from the fixed frame {fixed_frame!r} to the image frame {frame!r} "
                           f"(tf tree of the image frame: {chain})")
    if topics.tf:
        log.info("the tf tree has no transform to the image frame %r", frame)
    poses = _by_type(reader.topics, (POSE_TYPE,))
    if len(poses) == 1:
        auto = dataclasses.replace(topics, pose=poses[0])
        _, track = read_transforms(reader, dataclasses.replace(auto, tf=()))
        return PoseSource(track=track, what=f"pose topic {poses[0]}")
    return None


@dataclasses.dataclass(frozen=True)
class _Stamped:
    """One image message of the index: its position on its topic, ``header.stamp`` (s) and ``frame_id``."""

    ordinal: int
    stamp: float
    frame_id: str


def index_images(reader: Any, topics: BagTopics) -> tuple[list[_Stamped], list[_Stamped], dict[str, Any]]:
    """Stamps of every colour and depth message, and the first message of colour, depth and info topics
    (``{"color": msg, "depth": msg, "info": msg}``). A zero header stamp falls back to the bag's record time."""
    names = [topics.color, topics.depth, *([topics.info] if topics.info else [])]
    conns = [c for c in reader.connections if c.topic in names]
    lists: dict[str, list[_Stamped]] = {topics.color: [], topics.depth: []}
    firsts: dict[str, Any] = {}
    role = {topics.color: "color", topics.depth: "depth", topics.info: "info"}
    for conn, t_ns, raw in reader.messages(connections=conns):
        msg = reader.deserialize(raw, conn.msgtype)
        firsts.setdefault(role[conn.topic], msg)
        if conn.topic == topics.info:
            continue
        stamp = rd.stamp_seconds(msg) or t_ns * 1e-9
        seq = lists[conn.topic]
        seq.append(_Stamped(len(seq), stamp, str(msg.header.frame_id)))
    return lists[topics.color], lists[topics.depth], firsts


@dataclasses.dataclass(frozen=True)
class _Pair:
    index: int
    timestamp: float
    color: int
    depth: int
    T_wc: np.ndarray | None


class RosbagSource:
    """Frames of a ROS 1 or ROS 2 bag (see the module docstring).

    Args:
        path: ``.bag`` file, folder of ``.bag`` parts, ROS 2 bag folder, or ``.db3`` / ``.mcap`` file.
        options: shared loader options (start/stride/max_frames count depth messages); ``None`` = defaults.
        color_topic, depth_topic, info_topic, pose_topic: topic names (None: found by message type).
        fixed_frame: tf frame the poses are given in (None: the root of the tf tree holding the image frame).
        sync_tolerance: max |colour - depth| stamp difference in seconds (default :data:`SYNC_TOLERANCE`).
        pose_tolerance: see :data:`POSE_TOLERANCE`.
        intrinsics: ``(fx, fy, cx, cy)`` pixels, used instead of the CameraInfo topic.
    Attributes:
        name: ``"rosbag:<bag name>"``.
        topics: the :class:`BagTopics` read.
        K: float64 [3, 3] intrinsics of the native image size.
        size: native ``(width, height)``.
        has_poses: whether the frames carry poses (``options.poses`` and a pose source found).
        pose_source: text naming the pose source ("tf map -> camera_color_optical_frame"), or "none".
        skipped: frames dropped with a warning (no colour or pose within tolerance, undecodable message).
    """

    def __init__(
        self,
        path: Path | str,
        options: SourceOptions | None = None,
        *,
        color_topic: str | None = None,
        depth_topic: str | None = None,
        info_topic: str | None = None,
        pose_topic: str | None = None,
        fixed_frame: str | None = None,
        sync_tolerance: float = SYNC_TOLERANCE,
        pose_tolerance: float = POSE_TOLERANCE,
        intrinsics: tuple[float, float, float, float] | None = None,
    ) -> None:
        self.path = Path(path)
        self.options = options or SourceOptions()
        self.name = f"rosbag:{self.path.name}"
        self.skipped = 0
        self.sync_tolerance, self.pose_tolerance = float(sync_tolerance), float(pose_tolerance)
        with open_bag(self.path) as reader:
            self.topics = choose_topics(self.path, reader, color=color_topic, depth=depth_topic, info=info_topic,
                                        pose=pose_topic, need_info=intrinsics is None)
            colors, depths, firsts = index_images(reader, self.topics)
            self._check_first(firsts, intrinsics)
            poses = None
            if self.options.poses:
                poses = find_pose_source(self.path, reader, self.topics, depths[0].frame_id, fixed_frame)
        self.has_poses = poses is not None
        self.pose_source = poses.what if poses is not None else "none"
        self._pairs = self._associate(colors, depths, poses)

    def _check_first(self, firsts: dict[str, Any], intrinsics: tuple[float, float, float, float] | None) -> None:
        """Decode the first colour and depth messages: encodings known, sizes equal, CameraInfo for that size."""
        t = self.topics
        for role, topic in (("color", t.color), ("depth", t.depth)):
            if role not in firsts:
                raise DatasetError(f"{self.path}: {_NAME[role]} topic {topic} has no messages")
        where = f"{self.path} {t.color} message 0"
        rgb = rd.decode_color(t.color_type, firsts["color"], where)
        depth = rd.decode_depth(t.depth_type, firsts["depth"], f"{self.path} {t.depth} message 0")
        if rgb.shape[:2] != depth.shape:
            raise DatasetError(f"{self.path}: colour topic {t.color} is {rgb.shape[1]}x{rgb.shape[0]} but depth "
                               f"topic {t.depth} is {depth.shape[1]}x{depth.shape[0]}; the depth must be registered "
                               f"to the colour image (e.g. RealSense aligned_depth_to_color)")
        self.size = (depth.shape[1], depth.shape[0])
        if intrinsics is not None:
            self.K = base.intrinsics_matrix(*intrinsics)
            return
        if "info" not in firsts:
            raise DatasetError(f"{self.path}: camera_info topic {t.info} has no messages")
        self.K, info_size = rd.camera_info_K(firsts["info"], f"{self.path} {t.info}")
        if info_size != self.size and info_size != (0, 0):
            raise DatasetError(f"{self.path}: camera_info topic {t.info} is for {info_size[0]}x{info_size[1]} "
                               f"images but the images are {self.size[0]}x{self.size[1]}")

    def _associate(self, colors: list[_Stamped], depths: list[_Stamped], poses: PoseSource | None) -> list[_Pair]:
        """Pair each selected depth message with the nearest colour message and its pose (or skip it)."""
        pairs: list[_Pair] = []
        color_t = np.array([c.stamp for c in colors], dtype=np.float64)
        order = np.argsort(color_t, kind="stable")
        for i in base.select_indices(len(depths), self.options):
            d = depths[i]
            j, dt = nearest(color_t[order], d.stamp)
            if dt > self.sync_tolerance:
                self._skip(f"depth message {i}: no colour message within {self.sync_tolerance:g} s of its stamp "
                           f"{d.stamp:.6f} (nearest {dt:.3f} s)")
                continue
            T = None
            if poses is not None:
                T = poses.at(d.frame_id, d.stamp, self.pose_tolerance)
                if T is None:
                    self._skip(f"depth message {i}: no pose from {poses.what} at its stamp {d.stamp:.6f}")
                    continue
                T = base.check_pose(T, f"{self.path}: pose from {poses.what} at {d.stamp:.6f}")
            pairs.append(_Pair(i, d.stamp, colors[int(order[j])].ordinal, d.ordinal, T))
        return pairs

    def _skip(self, what: str) -> None:
        self.skipped += 1
        base.warn_skip(self.name, what, stacklevel=4)

    def __len__(self) -> int:
        return len(self._pairs)

    def __iter__(self) -> Iterator[Frame]:
        for pair, color_msg, depth_msg in self._paired_messages():
            frame = self._decode(pair, color_msg, depth_msg)
            if frame is not None:
                yield base.finish_frame(frame, self.options, f"{self.path} {self.topics.depth} message {pair.depth}")

    def _decode(self, pair: _Pair, color_msg: Any, depth_msg: Any) -> Frame | None:
        """The frame of a pair, or None (a counted, warned skip) when one of its messages cannot be decoded."""
        t = self.topics
        try:
            rgb = rd.decode_color(t.color_type, color_msg, f"{self.path} {t.color} message {pair.color}")
            depth = rd.decode_depth(t.depth_type, depth_msg, f"{self.path} {t.depth} message {pair.depth}")
        except DatasetError as e:
            self._skip(f"depth message {pair.index}: {e}")
            return None
        if rgb.shape[:2] != depth.shape or (depth.shape[1], depth.shape[0]) != self.size:
            raise DatasetError(f"{self.path}: {t.color} message {pair.color} is {rgb.shape[1]}x{rgb.shape[0]} and "
                               f"{t.depth} message {pair.depth} is {depth.shape[1]}x{depth.shape[0]}, not the "
                               f"{self.size[0]}x{self.size[1]} of the first frame")
        T = None if pair.T_wc is None else pair.T_wc.copy()
        return Frame(rgb=rgb, depth=depth, K=self.K.copy(), T_wc=T, index=pair.index, timestamp=pair.timestamp)

    def _paired_messages(self) -> Iterator[tuple[_Pair, Any, Any]]:
        """The pairs in order with their deserialised colour and depth messages, read in one pass over the bag;
        a message is kept only until the last pair that uses it is yielded."""
        t = self.topics
        need_color = {p.color for p in self._pairs}
        need_depth = {p.depth for p in self._pairs}
        last_use = {p.color: k for k, p in enumerate(self._pairs)}
        held: dict[tuple[str, int], Any] = {}
        count = {t.color: 0, t.depth: 0}
        k = 0
        with open_bag(self.path) as reader:
            conns = [c for c in reader.connections if c.topic in (t.color, t.depth)]
            for conn, _, raw in reader.messages(connections=conns):
                n = count[conn.topic]
                count[conn.topic] += 1
                if n in (need_color if conn.topic == t.color else need_depth):
                    held[(conn.topic, n)] = reader.deserialize(raw, conn.msgtype)
                while k < len(self._pairs) and (t.color, self._pairs[k].color) in held \
                        and (t.depth, self._pairs[k].depth) in held:
                    p = self._pairs[k]
                    yield p, held[(t.color, p.color)], held.pop((t.depth, p.depth))
                    if last_use[p.color] == k:
                        del held[(t.color, p.color)]
                    k += 1


def probe_poses(path: Path | str, *, color_topic: str | None = None, depth_topic: str | None = None,
                info_topic: str | None = None, pose_topic: str | None = None, fixed_frame: str | None = None,
                **_: object) -> bool:
    """Whether the bag's frames would carry poses (tf linking the fixed frame to the depth frame, or a pose
    topic), reading only the first image messages and the tf / pose topics. ``map`` uses it to default to
    ``--poses track`` for a bag without poses."""
    p = Path(path)
    with open_bag(p) as reader:
        topics = choose_topics(p, reader, color=color_topic, depth=depth_topic, info=info_topic, pose=pose_topic,
                               need_info=False)
        first = first_messages(reader, [topics.depth])
        if topics.depth not in first:
            return False
        frame_id = str(first[topics.depth][1].header.frame_id)
        return find_pose_source(p, reader, topics, frame_id, fixed_frame) is not None


__all__ = ["RosbagSource", "BagTopics", "choose_topics", "probe_poses", "bag_paths", "open_bag", "SYNC_TOLERANCE",
           "POSE_TOLERANCE"]
