"""``SyntheticSource``: the procedural room as an in-memory :class:`~opengs_fusion.datasets.base.FrameSource`."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import numpy as np

from ..base import Frame, SourceOptions, resize_frame, select_indices
from .config import SyntheticConfig
from .noise import apply_depth_noise, perturb_pose
from .render import RenderResult, RoomRenderer
from .scene import GTPoints, InstanceBox, Room, generate_room
from .trajectory import make_trajectory


@dataclasses.dataclass
class SyntheticGT:
    """Ground truth of a synthetic room.

    Attributes:
        class_names: index = class id (0 = "none").
        instances: instance table (structure and objects), ordered by id.
        points: labelled surface samples (world metres).
    """

    class_names: list[str]
    instances: list[InstanceBox]
    points: GTPoints


_ROOMS: dict[tuple, Room] = {}


def _room_for(config: SyntheticConfig) -> Room:
    """generate_room(config), memoised on the fields the room depends on (rooms are immutable after creation)."""
    key = (
        config.seed, config.room_x_range, config.room_y_range, config.room_height_range, config.camera_height,
        config.hfov_deg, config.width / config.height,
    )  # fmt: skip
    if key not in _ROOMS:
        if len(_ROOMS) >= 8:
            _ROOMS.pop(next(iter(_ROOMS)))
        _ROOMS[key] = generate_room(config)
    return _ROOMS[key]


class SyntheticSource:
    """Frames of the synthetic room, rendered lazily while iterating (deterministic per config).

    Frames carry ``instance_mask`` and ``class_mask`` (int32, 0 = none). ``T_wc`` is the true pose unless
    ``config.pose_noise`` (then a perturbed copy; rendering always uses the true pose, see :meth:`true_pose`).

    Args:
        config: scene/trajectory/noise configuration (default :class:`SyntheticConfig`).
        options: stride / max_frames / resize / start, as for every loader.
    Attributes:
        room: the generated :class:`~.scene.Room` (GT geometry, instances, class names).
        name: "synthetic-seed<seed>".
        skipped: always 0.
    """

    def __init__(self, config: SyntheticConfig | None = None, options: SourceOptions | None = None) -> None:
        self.config = config if config is not None else SyntheticConfig()
        self.options = options if options is not None else SourceOptions()
        self.name = f"synthetic-seed{self.config.seed}"
        self.skipped = 0
        self.room: Room = _room_for(self.config)
        self.renderer = RoomRenderer(self.room)
        self._poses = make_trajectory(
            self.config.num_frames, self.room.size, self.config.camera_height, self.config.seed
        )
        self._indices = select_indices(self.config.num_frames, self.options)

    # -- ground truth ------------------------------------------------------------------------------------------
    @property
    def class_names(self) -> list[str]:
        """Class names, index = class id (0 = "none")."""
        return list(self.room.class_names)

    @property
    def instances(self) -> list[InstanceBox]:
        """Instance table with 9-DoF boxes (world frame)."""
        return self.room.instances

    def gt_points(self, density: float = 1000.0) -> GTPoints:
        """Labelled surface points, ``density`` samples per m^2 (see :meth:`Room.gt_points`)."""
        return self.room.gt_points(density, seed=self.config.seed)

    def gt(self, density: float = 1000.0) -> SyntheticGT:
        """Class names, instances and GT points together."""
        return SyntheticGT(self.class_names, self.instances, self.gt_points(density))

    # -- cameras -----------------------------------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """float64 [3, 3] intrinsics at the native (config) size."""
        return self.config.intrinsics()

    @property
    def indices(self) -> list[int]:
        """Trajectory indices this source yields (after start/stride/max_frames)."""
        return list(self._indices)

    def true_pose(self, index: int) -> np.ndarray:
        """float64 [4, 4] noise-free T_wc of trajectory frame ``index``."""
        return self._poses[index].copy()

    def render_view(self, K: np.ndarray, T_wc: np.ndarray, width: int, height: int) -> RenderResult:
        """Noise-free render from any camera (e.g. novel views for evaluation)."""
        return self.renderer.render(K, T_wc, width, height, self.config.depth_max)

    # -- frames ------------------------------------------------------------------------------------------------
    def frame(self, index: int) -> Frame:
        """Render trajectory frame ``index`` (0 <= index < num_frames), with noise and resize applied."""
        cfg = self.config
        if not (0 <= index < cfg.num_frames):
            raise IndexError(f"frame index {index} outside 0..{cfg.num_frames - 1}")
        T_true = self._poses[index]
        out = self.renderer.render(self.K, T_true, cfg.width, cfg.height, cfg.depth_max)
        depth = out.depth
        if cfg.depth_noise:
            depth = apply_depth_noise(depth, np.random.default_rng([cfg.seed, index, 1]), cfg, out.instance)
        T_wc = perturb_pose(T_true, np.random.default_rng([cfg.seed, index, 2]), cfg) if cfg.pose_noise else T_true
        frame = Frame(
            rgb=out.rgb,
            depth=depth,
            K=self.K,
            T_wc=T_wc.copy(),
            index=index,
            timestamp=index / cfg.fps,
            instance_mask=out.instance,
            class_mask=out.class_,
        )
        return resize_frame(frame, self.options.resize)

    def __len__(self) -> int:
        return len(self._indices)

    def __iter__(self) -> Iterator[Frame]:
        for i in self._indices:
            yield self.frame(i)
