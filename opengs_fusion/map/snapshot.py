"""Read-only snapshots of the hybrid map: what the query engine, exporters and the viewer read.

The :class:`~opengs_fusion.map.hybrid.HybridMap` is the single owner of map state; ``HybridMap.snapshot()`` copies
its arrays under its lock into these frozen dataclasses (numpy, CPU), so readers never touch internals and never
block the mapper for longer than the copy.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class GaussianArrays:
    """Gaussians in activated form (world frame, metres).

    Attributes:
        ids: int64 [N] stable Gaussian ids (never reused within a map).
        means: float32 [N, 3] centres.
        quats: float32 [N, 4] unit rotations, order (w, x, y, z), local-to-world.
        scales: float32 [N, 3] standard deviations along the local axes, metres.
        opacities: float32 [N] in (0, 1).
        colors: float32 [N, 3] RGB in [0, 1].
        voxel_ids: int64 [N] stable id of the voxel each Gaussian is linked to (see ``map.voxels``).
        keyframes: int32 [N] index (into ``MapSnapshot.keyframes``) of the keyframe that created it.
    """

    ids: np.ndarray
    means: np.ndarray
    quats: np.ndarray
    scales: np.ndarray
    opacities: np.ndarray
    colors: np.ndarray
    voxel_ids: np.ndarray
    keyframes: np.ndarray

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def select(self, mask_or_index: np.ndarray) -> GaussianArrays:
        """Subset by boolean mask [N] or integer index array."""
        return GaussianArrays(**{f.name: getattr(self, f.name)[mask_or_index] for f in dataclasses.fields(self)})

    @staticmethod
    def empty() -> GaussianArrays:
        return GaussianArrays(
            ids=np.zeros(0, np.int64),
            means=np.zeros((0, 3), np.float32),
            quats=np.zeros((0, 4), np.float32),
            scales=np.zeros((0, 3), np.float32),
            opacities=np.zeros(0, np.float32),
            colors=np.zeros((0, 3), np.float32),
            voxel_ids=np.zeros(0, np.int64),
            keyframes=np.zeros(0, np.int32),
        )


@dataclasses.dataclass(frozen=True)
class SemanticArrays:
    """Semantic voxels (voxels that received at least one embedding).

    Attributes:
        voxel_ids: int64 [V] stable voxel ids, sorted ascending.
        embeddings: float16 [V, D] fused embeddings (paper eq. 4; not re-normalised).
        confidences: float32 [V] accumulated confidence.
    """

    voxel_ids: np.ndarray
    embeddings: np.ndarray
    confidences: np.ndarray

    def __len__(self) -> int:
        return int(self.voxel_ids.shape[0])


@dataclasses.dataclass(frozen=True)
class KeyframeInfo:
    """One keyframe as stored in the map.

    Attributes:
        frame_index: index of the source frame.
        T_wc: float64 [4, 4] camera-to-world.
        K: float64 [3, 3] intrinsics.
        width, height: image size.
        depth: float32 [H, W] measured depth (metres, 0 invalid) or None.
        region_labels: int32 [H, W] the extractor's region label map (0 = none) or None without semantics.
        region_embeddings: float16 [K, D] the extractor's region embeddings or None.
        region_confidences: float32 [K] or None.
        rgb: uint8 [H, W, 3] colour (the mapper optimises against it) or None.
    """

    frame_index: int
    T_wc: np.ndarray
    K: np.ndarray
    width: int
    height: int
    depth: np.ndarray | None = None
    region_labels: np.ndarray | None = None
    region_embeddings: np.ndarray | None = None
    region_confidences: np.ndarray | None = None
    rgb: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class MapSnapshot:
    """A consistent copy of the hybrid map.

    Attributes:
        version: increases every time the map changes (readers can skip unchanged snapshots).
        voxel_size: TSDF voxel edge, metres.
        gaussians: all Gaussians.
        semantics: all semantic voxels.
        keyframes: keyframes in creation order (``gaussians.keyframes`` indexes this tuple).
        frames_integrated: number of frames fused so far.
    """

    version: int
    voxel_size: float
    gaussians: GaussianArrays
    semantics: SemanticArrays
    keyframes: tuple[KeyframeInfo, ...]
    frames_integrated: int
