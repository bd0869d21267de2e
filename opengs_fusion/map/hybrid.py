"""The hybrid map: TSDF voxels + semantic voxels + Gaussians + keyframes, with one owner and one lock.

Every mutation goes through a method of :class:`HybridMap` under its re-entrant lock and bumps ``version``;
readers (query engine, viewer, exporters) call :meth:`HybridMap.snapshot`, which copies what they need under the
lock and returns frozen numpy arrays.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch

from opengs_fusion.map.gaussians import GaussianMap
from opengs_fusion.map.semantic_store import SemanticVoxelStore
from opengs_fusion.map.snapshot import GaussianArrays, KeyframeInfo, MapSnapshot, SemanticArrays
from opengs_fusion.map.tsdf import TSDFConfig, TSDFVolume, VoxelLookup
from opengs_fusion.map.voxels import voxel_centers, voxel_ids


class HybridMap:
    """The single owner of map state.

    Args:
        tsdf: TSDF configuration (voxel size, truncation, w_max, device).
        device: torch device of the Gaussian parameters.
    """

    def __init__(self, tsdf: TSDFConfig | None = None, device: str = "cpu") -> None:
        self.tsdf_config = tsdf or TSDFConfig()
        self.tsdf = TSDFVolume(self.tsdf_config)
        self.semantics = SemanticVoxelStore()
        self.gaussians = GaussianMap(device)
        self.keyframes: list[KeyframeInfo] = []
        self.lock = threading.RLock()
        self.version = 0

    @property
    def voxel_size(self) -> float:
        return self.tsdf_config.voxel_size

    @contextmanager
    def mutate(self) -> Iterator[HybridMap]:
        """Hold the lock for a group of changes; bumps ``version`` once at the end."""
        with self.lock:
            yield self
            self.version += 1

    # ------------------------------------------------------------------------------------------------------------
    # Writes (the mapper and the edit module)
    def integrate(self, depth: np.ndarray, K: np.ndarray, T_wc: np.ndarray, rgb: np.ndarray | None = None) -> None:
        """TSDF-fuse one frame (see :meth:`TSDFVolume.integrate`)."""
        with self.mutate():
            self.tsdf.integrate(depth, K, T_wc, rgb)

    def add_keyframe(self, info: KeyframeInfo) -> int:
        """Store a keyframe; returns its index."""
        with self.mutate():
            self.keyframes.append(info)
            return len(self.keyframes) - 1

    def lookup(self, points: np.ndarray) -> VoxelLookup:
        """TSDF value (metres) and weight at points (world, metres)."""
        with self.lock:
            return self.tsdf.lookup(points)

    def voxel_ids(self, points: np.ndarray) -> np.ndarray:
        """Stable int64 ids of the voxels containing points."""
        return voxel_ids(points, self.voxel_size)

    def fuse_semantics(self, vox: np.ndarray, embeddings: np.ndarray, confidences: np.ndarray) -> int:
        """Eq. (4) for many (voxel, embedding, confidence) triples; returns new semantic voxels."""
        with self.mutate():
            return self.semantics.fuse(vox, embeddings, confidences)

    def fuse_region_semantics(
        self, vox: np.ndarray, regions: np.ndarray, confidences: np.ndarray, region_embeddings: np.ndarray
    ) -> int:
        """Eq. (4) for points labelled with rows of ``region_embeddings`` (see SemanticVoxelStore.fuse_regions)."""
        with self.mutate():
            return self.semantics.fuse_regions(vox, regions, confidences, region_embeddings)

    # ------------------------------------------------------------------------------------------------------------
    # Edits on Gaussians by stable id
    def gaussian_rows(self, ids: np.ndarray) -> torch.Tensor:
        with self.lock:
            return self.gaussians.rows_of(ids)

    def transform_gaussians(
        self, ids: np.ndarray, A: np.ndarray, t: np.ndarray, pivot: np.ndarray | None = None
    ) -> None:
        """Apply x' = A (x - pivot) + pivot + t to the Gaussians with these stable ids and carry their semantics.

        The semantic voxels that only these Gaussians link to move with them (their embeddings are re-keyed to the
        voxels of the moved centres), so a later query finds the object where it now is.
        """
        with self.mutate():
            rows = self.gaussians.rows_of(ids)
            if rows.numel() == 0:
                return
            old_vox = self.gaussians.voxel_ids[rows].cpu().numpy()
            self.gaussians.transform_rows(rows, A, t, pivot)
            # Links follow the transformed voxel centres, so a Gaussian and its embedding stay together.
            src = np.unique(old_vox)
            c = voxel_centers(src, self.voxel_size)
            pv = np.zeros(3) if pivot is None else np.asarray(pivot, np.float64)
            dst = voxel_ids((c - pv) @ np.asarray(A, np.float64).T + pv + np.asarray(t, np.float64), self.voxel_size)
            exclusive = self._exclusive_voxels(rows, src)
            # voxels only this object links to move; voxels shared with other Gaussians are copied
            self.semantics.move(src[exclusive], dst[exclusive])
            found, emb, conf = self.semantics.get(src[~exclusive])
            if found.any():
                self.semantics.fuse(dst[~exclusive][found], emb[found], conf[found])
            new_links = dst[np.searchsorted(src, old_vox)]
            self.gaussians.voxel_ids[rows] = torch.as_tensor(new_links, device=self.gaussians.device)

    def remove_gaussians(self, ids: np.ndarray) -> GaussianArrays:
        """Delete Gaussians by stable id (and the semantic voxels no other Gaussian links to).

        Returns the removed Gaussians (activated), so an undo can re-add them with the same ids.
        """
        with self.mutate():
            rows = self.gaussians.rows_of(ids)
            removed = self.gaussians.to_arrays(rows)
            if rows.numel() == 0:
                return removed
            old_vox = self.gaussians.voxel_ids[rows].cpu().numpy()
            exclusive = self._exclusive_voxels(rows, old_vox)
            mask = torch.ones(len(self.gaussians), dtype=torch.bool, device=self.gaussians.device)
            mask[rows] = False
            self.gaussians.keep(mask)
            self.semantics.remove(np.unique(old_vox[exclusive]))
            return removed

    def _exclusive_voxels(self, rows: torch.Tensor, vox: np.ndarray) -> np.ndarray:
        """bool [len(vox)]: voxel ``vox[i]`` is linked to by no Gaussian outside ``rows``."""
        others = torch.ones(len(self.gaussians), dtype=torch.bool, device=self.gaussians.device)
        others[rows] = False
        other_vox = self.gaussians.voxel_ids[others].cpu().numpy()
        return ~np.isin(vox, other_vox)

    # ------------------------------------------------------------------------------------------------------------
    # Reads
    def snapshot(self, *, semantics: bool = True, keyframes: bool = True) -> MapSnapshot:
        """A consistent copy. ``semantics=False`` / ``keyframes=False`` skip those parts (cheap viewer updates)."""
        with self.lock:
            g = self.gaussians.to_arrays()
            s = (
                self.semantics.arrays()
                if semantics
                else SemanticArrays(np.zeros(0, np.int64), np.zeros((0, 0), np.float16), np.zeros(0, np.float32))
            )
            return MapSnapshot(
                version=self.version,
                voxel_size=self.voxel_size,
                gaussians=g,
                semantics=s,
                keyframes=tuple(self.keyframes) if keyframes else (),
                frames_integrated=self.tsdf.frames_integrated,
            )

    def stats(self) -> dict[str, int]:
        """Counts for progress displays."""
        with self.lock:
            return {
                "frames": self.tsdf.frames_integrated,
                "keyframes": len(self.keyframes),
                "gaussians": len(self.gaussians),
                "semantic_voxels": len(self.semantics),
                "tsdf_blocks": self.tsdf.num_blocks(),
                "version": self.version,
            }

    def extract_mesh(self, weight_threshold: float = 1.0):  # -> open3d.geometry.TriangleMesh
        with self.lock:
            return self.tsdf.extract_mesh(weight_threshold)

