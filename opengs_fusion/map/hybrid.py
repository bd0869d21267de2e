"""The hybrid map: TSDF voxels + semantic voxels + Gaussians + keyframes, with one owner and one lock.

Every mutation goes through a method of :class:`HybridMap` under its re-entrant lock and bumps ``version``;
readers (query engine, viewer, exporters) call :meth:`HybridMap.snapshot`, which copies what they need under the
lock and returns frozen numpy arrays. A caller that needs several reads to agree (e.g. Gaussian centres and their
voxel links) groups them in ``with hmap.read():``; a group of writes that must appear as one change goes in
``with hmap.mutate():`` (one ``version`` bump at the end).

Edited Gaussians are frozen (:meth:`HybridMap.freeze_gaussians`): the mapper keeps optimising against the views
it saw before the edit, which would pull a moved object back to where it was and prune a deleted-then-undone one.
So :meth:`adam_step` leaves frozen rows (parameters and Adam moments) exactly as they were, and
:meth:`keep_gaussians` never drops them; the edit history can then undo and redo bit-for-bit at any time, even
after the mapper has pruned and densified around them. (Chosen over pausing the mapper during an edit: a pause
only covers the edit itself, not the many iterations after it.) Freezing is kept in checkpoints.

Lock order (outermost first): the viewer's edit lock (app) -> the :class:`~opengs_fusion.edit.history.Editor`
(which takes no lock of its own, so its callers serialise it) -> the map lock. The map lock is re-entrant and
innermost: code holding it takes no other lock and makes no callbacks (rendering and the loss inside an
optimisation iteration are pure functions of tensors), so it can never wait on a lock taken in the opposite order.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch

from opengs_fusion.map.gaussians import AdamConfig, GaussianMap, GaussianRows
from opengs_fusion.map.raycast import ModelView, raycast_tsdf
from opengs_fusion.map.semantic_store import SemanticPatch, SemanticVoxelStore
from opengs_fusion.map.snapshot import GaussianArrays, KeyframeInfo, MapSnapshot, SemanticArrays
from opengs_fusion.map.tsdf import TSDFConfig, TSDFVolume, VoxelLookup
from opengs_fusion.map.voxels import transformed_voxel_ids, voxel_ids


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
        self._lock = threading.RLock()
        self._mutating = 0  # depth of nested mutate() groups (under the lock)
        self._frozen = np.zeros(0, np.int64)  # sorted stable ids the mapper must not change (edited Gaussians)
        self.version = 0

    @property
    def voxel_size(self) -> float:
        return self.tsdf_config.voxel_size

    @contextmanager
    def read(self) -> Iterator[HybridMap]:
        """Hold the lock for a group of reads that must see one state; yields the map. Changes nothing."""
        with self._lock:
            yield self

    @contextmanager
    def mutate(self) -> Iterator[HybridMap]:
        """Hold the lock for a group of changes; yields the map. ``version`` is bumped once when the outermost
        group ends without an exception (writes nested inside it, e.g. :meth:`remove_gaussians` within an edit,
        add no bumps of their own)."""
        with self._lock:
            self._mutating += 1
            try:
                yield self
            finally:
                self._mutating -= 1
            if self._mutating == 0:
                self.version += 1

    # ------------------------------------------------------------------------------------------------------------
    # Writes (the mapper and the edit module)
    def fusable_pixels(self, depth: np.ndarray) -> int:
        """Pixels of a depth frame (float32 [H, W] metres) the TSDF can fuse (see :meth:`TSDFVolume.fusable_pixels`)."""
        return self.tsdf.fusable_pixels(depth)

    def integrate(self, depth: np.ndarray, K: np.ndarray, T_wc: np.ndarray, rgb: np.ndarray | None = None) -> None:
        """TSDF-fuse one frame (see :meth:`TSDFVolume.integrate`)."""
        with self.mutate():
            self.tsdf.integrate(depth, K, T_wc, rgb)

    def add_keyframe(self, info: KeyframeInfo) -> int:
        """Store a keyframe; returns its index."""
        with self.mutate():
            self.keyframes.append(info)
            return len(self.keyframes) - 1

    def set_keyframe_pose(self, k: int, T_wc: np.ndarray) -> None:
        """Replace keyframe k's camera-to-world pose (float64 [4, 4]; the mapper's keyframe-pose refinement)."""
        with self.mutate():
            self.keyframes[k] = dataclasses.replace(self.keyframes[k], T_wc=np.asarray(T_wc, np.float64).copy())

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

    def add_gaussians(
        self,
        means: np.ndarray,
        quats: np.ndarray,
        scales: np.ndarray,
        opacities: np.ndarray,
        colors: np.ndarray,
        voxel_ids: np.ndarray,
        keyframe: int | np.ndarray,
    ) -> torch.Tensor:
        """Append Gaussians in activated form with fresh ids (see :meth:`GaussianMap.add`); returns int64 [M] ids."""
        with self.mutate():
            return self.gaussians.add(means=means, quats=quats, scales=scales, opacities=opacities, colors=colors,
                                      voxel_ids=voxel_ids, keyframe=keyframe)

    def keep_gaussians(self, keep: np.ndarray | torch.Tensor) -> int:
        """Keep only the rows where ``keep`` (bool [N], current row order) is True; returns the number removed.

        Row order is only stable while the lock is held: compute ``keep`` and call this inside one ``mutate()``.
        """
        with self.mutate():
            if len(self._frozen):
                keep = torch.as_tensor(keep, device=self.gaussians.device).clone()
                keep[self.gaussians.rows_of(self._frozen)] = True
            return self.gaussians.keep(keep)

    def trainable_gaussians(self) -> dict[str, torch.Tensor]:
        """Make the raw parameters autograd leaves and return the differentiable activated ones (see
        :meth:`GaussianMap.activated`). One optimisation iteration runs inside one ``mutate()``: this, the forward
        and backward pass, then :meth:`adam_step`."""
        with self.mutate():
            self.gaussians.leaf_params()
            return self.gaussians.activated()

    def adam_step(self, config: AdamConfig) -> None:
        """One Adam step on the Gaussians' raw parameters from their gradients (clears them)."""
        with self.mutate():
            frozen = self.gaussians.capture_rows(self._frozen) if len(self._frozen) else None
            self.gaussians.adam_step(config)
            if frozen is not None:
                self.gaussians.restore_rows(frozen)

    def freeze_gaussians(self, ids: np.ndarray) -> None:
        """Exclude the Gaussians with these stable ids from optimisation and pruning from now on (see the module
        docstring); ids of absent Gaussians are kept, so a Gaussian re-added by an undo stays frozen."""
        with self.mutate():
            self._frozen = np.union1d(self._frozen, np.asarray(ids, np.int64).reshape(-1))

    @property
    def frozen_ids(self) -> np.ndarray:
        """int64 [F] sorted stable ids of the frozen Gaussians (a copy)."""
        with self._lock:
            return self._frozen.copy()

    # ------------------------------------------------------------------------------------------------------------
    # Edits on Gaussians by stable id
    def rekey_voxels(
        self, vox: np.ndarray, A: np.ndarray, t: np.ndarray, pivot: np.ndarray | None = None
    ) -> np.ndarray:
        """int64 [P]: where :meth:`transform_gaussians` re-keys each voxel (the voxel of its moved centre)."""
        return transformed_voxel_ids(vox, A, t, pivot, self.voxel_size)

    def transform_gaussians(
        self, ids: np.ndarray, A: np.ndarray, t: np.ndarray, pivot: np.ndarray | None = None
    ) -> np.ndarray:
        """Apply x' = A (x - pivot) + pivot + t to the Gaussians with these stable ids and carry their semantics.

        The semantic voxels that only these Gaussians link to move with them (their embeddings are re-keyed to the
        voxels of the moved centres), so a later query finds the object where it now is.

        Returns:
            int64 [n] the new voxel links of the moved Gaussians (those present among ``ids``, in row order).
        """
        with self.mutate():
            rows = self.gaussians.rows_of(ids)
            if rows.numel() == 0:
                return np.zeros(0, np.int64)
            old_vox = self.gaussians.voxel_ids[rows].cpu().numpy()
            self.gaussians.transform_rows(rows, A, t, pivot)
            # Links follow the transformed voxel centres, so a Gaussian and its embedding stay together.
            src = np.unique(old_vox)
            dst = self.rekey_voxels(src, A, t, pivot)
            exclusive = self._exclusive_voxels(rows, src)
            # voxels only this object links to move; voxels shared with other Gaussians are copied
            self.semantics.move(src[exclusive], dst[exclusive])
            found, emb, conf = self.semantics.get(src[~exclusive])
            if found.any():
                self.semantics.fuse(dst[~exclusive][found], emb[found], conf[found])
            new_links = dst[np.searchsorted(src, old_vox)]
            self.gaussians.voxel_ids[rows] = torch.as_tensor(new_links, device=self.gaussians.device)
            return new_links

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
    # Exact capture / restore (undo)
    def capture_rows(self, ids: np.ndarray) -> GaussianRows:
        """Copy the raw rows (parameters, Adam moments, links) of the present Gaussians among stable ``ids``."""
        with self._lock:
            return self.gaussians.capture_rows(ids)

    def capture_semantics(self, vox: np.ndarray) -> SemanticPatch:
        """Copy the state of these semantic voxels (absent ones recorded as absent)."""
        with self._lock:
            return self.semantics.capture(vox)

    def restore(self, rows: GaussianRows, semantics: SemanticPatch) -> None:
        """Write captured Gaussian rows and semantic voxels back bit-for-bit (deleted Gaussians re-added with their
        ids), as one change."""
        with self.mutate():
            self.gaussians.restore_rows(rows)
            self.semantics.restore(semantics)

    # ------------------------------------------------------------------------------------------------------------
    # State export / import (checkpoints)
    def export_state(self) -> dict:
        """A consistent copy of everything needed to rebuild the map: ``version``, ``tsdf_config``, ``tsdf``
        (block arrays), ``semantics``, ``gaussians`` (see :meth:`GaussianMap.export_state`) and ``keyframes``."""
        with self._lock:
            return {
                "version": int(self.version),
                "tsdf_config": self.tsdf_config,
                "tsdf": dict(self.tsdf.state_arrays()),
                "semantics": self.semantics.export_state(),
                "gaussians": self.gaussians.export_state(),
                "keyframes": list(self.keyframes),
                "frozen": self._frozen.copy(),
            }

    def load_state(self, state: dict) -> None:
        """Replace the contents with an :meth:`export_state` dict (``version`` included; ``frozen`` optional: older
        checkpoints have none). The map must have been
        built with ``state["tsdf_config"]``; the Gaussians go to this map's device.

        Raises:
            ValueError: the Gaussian arrays disagree on the number of rows, or a keyframe is not a KeyframeInfo.
        """
        kfs = list(state["keyframes"])
        if not all(isinstance(k, KeyframeInfo) for k in kfs):
            raise ValueError("keyframes are not KeyframeInfo records")
        with self._lock:
            tsdf = {k: (np.asarray(v) if not isinstance(v, np.ndarray) else v) for k, v in state["tsdf"].items()}
            self.tsdf.load_state_arrays(tsdf)
            self.semantics.import_state(state["semantics"])
            self.gaussians.import_state(state["gaussians"])
            self.keyframes = kfs
            self._frozen = np.unique(np.asarray(state.get("frozen", np.zeros(0)), np.int64).reshape(-1))
            self.version = int(state["version"])

    # ------------------------------------------------------------------------------------------------------------
    # Reads
    def lookup(self, points: np.ndarray, interpolate: bool = False) -> VoxelLookup:
        """TSDF value (metres) and weight at points (float [P, 3], world, metres); trilinear when ``interpolate``
        (see :meth:`TSDFVolume.lookup`)."""
        with self._lock:
            return self.tsdf.lookup(points, interpolate=interpolate)

    def voxel_ids(self, points: np.ndarray) -> np.ndarray:
        """Stable int64 ids of the voxels containing points."""
        return voxel_ids(points, self.voxel_size)

    def snapshot(self, *, semantics: bool = True, keyframes: bool = True) -> MapSnapshot:
        """A consistent copy. ``semantics=False`` / ``keyframes=False`` skip those parts (cheap viewer updates)."""
        with self._lock:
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

    def raycast(self, K: np.ndarray, T_wc: np.ndarray, width: int, height: int) -> ModelView:
        """The TSDF surface seen from a camera, read under the lock (:func:`~opengs_fusion.map.raycast.raycast_tsdf`).

        Args:
            K: float64 [3, 3] intrinsics (pixels, ``Frame.K`` convention) for ``width`` x ``height``.
            T_wc: float64 [4, 4] camera-to-world.
        Returns:
            :class:`~opengs_fusion.map.raycast.ModelView` (z-depth metres, colour in [0, 1]); all zero when empty.
        """
        with self.read():
            return raycast_tsdf(self.tsdf, K, T_wc, width, height)

    def stats(self) -> dict[str, int]:
        """Counts for progress displays."""
        with self._lock:
            return {
                "frames": self.tsdf.frames_integrated,
                "keyframes": len(self.keyframes),
                "gaussians": len(self.gaussians),
                "semantic_voxels": len(self.semantics),
                "tsdf_blocks": self.tsdf.num_blocks(),
                "version": self.version,
            }

    def resident_bytes(self) -> dict[str, int]:
        """Bytes the map's state holds in memory, by part: ``tsdf`` (active blocks), ``semantics`` (the store's
        arrays, unused capacity included), ``gaussians`` (parameters, gradients, Adam moments, links),
        ``keyframes`` (images, depth, 2D regions) and ``total``. Unlike the arrays of :meth:`export_state`
        (compact copies), this is what the map costs a running process."""
        with self._lock:
            out = {
                "tsdf": self.tsdf.active_nbytes(),
                "semantics": self.semantics.nbytes,
                "gaussians": self.gaussians.nbytes,
                "keyframes": sum(_keyframe_nbytes(k) for k in self.keyframes),
            }
        out["total"] = sum(out.values())
        return out

    def extract_mesh(self, weight_threshold: float = 1.0):  # -> open3d.geometry.TriangleMesh
        """Marching-cubes mesh of the TSDF (voxels with weight >= ``weight_threshold``)."""
        with self._lock:
            return self.tsdf.extract_mesh(weight_threshold)


def _keyframe_nbytes(k: KeyframeInfo) -> int:
    arrays = (k.T_wc, k.K, k.depth, k.rgb, k.region_labels, k.region_embeddings, k.region_confidences)
    return int(sum(a.nbytes for a in arrays if a is not None))
