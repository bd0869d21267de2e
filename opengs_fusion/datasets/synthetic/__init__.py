"""The procedural synthetic room with ground truth: the project's embedded default scene.

Public API::

    SyntheticConfig(seed=0, num_frames=300, width=320, height=240, hfov_deg=65, depth_noise=False, ...)
    SyntheticSource(config=None, options=None)      # in-memory FrameSource; .room, .class_names, .instances,
                                                    # .gt_points(density), .gt(), .render_view(K, T_wc, w, h)
    write_synthetic(source, out_dir, progress=False) -> Path     # docs/synthetic_layout.md
    SyntheticDirSource(root, options=None)          # reads that layout back
    load_gt(root) -> SyntheticGT                    # class names, instances, GT points
    generate_room(config) -> Room; CLASS_NAMES; InstanceBox; GTPoints
"""

from .config import SyntheticConfig
from .layout import DEPTH_SCALE, SyntheticDirSource, load_gt, read_gt_ply, write_gt_ply, write_synthetic
from .render import RenderResult, RoomRenderer
from .scene import CLASS_NAMES, OBJECT_CLASSES, STRUCTURE_CLASSES, GTPoints, InstanceBox, Room, generate_room
from .source import SyntheticGT, SyntheticSource
from .trajectory import make_trajectory

__all__ = [
    "CLASS_NAMES",
    "DEPTH_SCALE",
    "GTPoints",
    "InstanceBox",
    "OBJECT_CLASSES",
    "RenderResult",
    "Room",
    "RoomRenderer",
    "STRUCTURE_CLASSES",
    "SyntheticConfig",
    "SyntheticDirSource",
    "SyntheticGT",
    "SyntheticSource",
    "generate_room",
    "load_gt",
    "make_trajectory",
    "read_gt_ply",
    "write_gt_ply",
    "write_synthetic",
]
