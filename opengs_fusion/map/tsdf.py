"""TSDF fusion on Open3D's sparse ``VoxelBlockGrid`` (paper Sec. III-C.1, eq. 3).

Open3D's integration keeps a running mean with an unbounded weight; we cap the weight at ``w_max`` after every
integration on exactly the blocks the frame touched, which makes each new observation count ``1 / (w_max + 1)``
once a voxel is saturated -- the VDBFusion behaviour the paper adopts (eq. 3). TSDF values are stored by Open3D
normalised by the truncation distance; :meth:`TSDFVolume.lookup` returns metres.

Voxel centres lie at integer multiples of ``voxel_size`` (Open3D's convention), so the voxel of a point ``p`` is
``floor(p / voxel_size + 0.5)`` -- the same rule as :mod:`opengs_fusion.map.voxels`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import open3d as o3d
import open3d.core as o3c

from opengs_fusion.map.voxels import pack_coords, unpack_ids, voxel_coords


@dataclasses.dataclass
class TSDFConfig:
    """TSDF parameters.

    Attributes:
        voxel_size: voxel edge in metres (paper: 0.05).
        truncation: truncation distance in metres (paper: 0.07).
        w_max: weight cap of eq. (3) (assumption: 64; the paper names w_max without a value).
        depth_max: ignore depth beyond this (metres; assumption: 8.0).
        block_resolution: voxels per block edge (Open3D; 8).
        initial_blocks: hash-map capacity to start with; Open3D grows it on demand (assumption: 20000).
        device: Open3D device string, "CPU:0" or "CUDA:0".
        integrate_color: also fuse RGB per voxel (needed for coloured meshes; small cost).
    """

    voxel_size: float = 0.05
    truncation: float = 0.07
    w_max: float = 64.0
    depth_max: float = 8.0
    block_resolution: int = 8
    initial_blocks: int = 20000
    device: str = "CPU:0"
    integrate_color: bool = True

    def __post_init__(self) -> None:
        if self.voxel_size <= 0 or self.truncation <= 0:
            raise ValueError("voxel_size and truncation must be positive")
        if self.w_max < 1:
            raise ValueError("w_max must be >= 1")


@dataclasses.dataclass
class VoxelLookup:
    """Result of :meth:`TSDFVolume.lookup` for P query points.

    Attributes:
        tsdf: float32 [P] signed distance in metres (positive in front of the surface), ``truncation`` where unknown.
        weight: float32 [P] integration weight, 0 where the voxel was never observed.
        observed: bool [P] the voxel exists and has weight > 0.
    """

    tsdf: np.ndarray
    weight: np.ndarray
    observed: np.ndarray


class TSDFVolume:
    """A sparse TSDF volume with a weight cap.

    Not thread-safe by itself: :class:`~opengs_fusion.map.hybrid.HybridMap` serialises access.
    """

    def __init__(self, config: TSDFConfig | None = None) -> None:
        self.config = config or TSDFConfig()
        c = self.config
        self.device = o3c.Device(c.device)
        names: tuple[str, ...] = ("tsdf", "weight")
        dtypes: tuple = (o3c.float32, o3c.float32)
        channels: tuple = (1, 1)
        if c.integrate_color:
            names += ("color",)
            dtypes += (o3c.float32,)
            channels += (3,)
        self.grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=names,
            attr_dtypes=dtypes,
            attr_channels=channels,
            voxel_size=c.voxel_size,
            block_resolution=c.block_resolution,
            block_count=c.initial_blocks,
            device=self.device,
        )
        self.frames_integrated = 0
        self._trunc_mult = c.truncation / c.voxel_size

    # ------------------------------------------------------------------------------------------------------------
    def fusable_pixels(self, depth: np.ndarray) -> int:
        """Pixels of ``depth`` (float32 [H, W] metres, 0 = invalid) that :meth:`integrate` can use: valid and
        nearer than ``depth_max``. A frame with none touches no block (Open3D refuses it)."""
        d = np.asarray(depth)
        return int(np.count_nonzero((d > 0) & (d < self.config.depth_max)))

    def integrate(self, depth: np.ndarray, K: np.ndarray, T_wc: np.ndarray, rgb: np.ndarray | None = None) -> None:
        """Fuse one frame.

        Args:
            depth: float32 [H, W] metres, 0 = invalid.
            K: [3, 3] intrinsics.
            T_wc: [4, 4] camera-to-world.
            rgb: optional uint8 [H, W, 3] (used when ``integrate_color``).
        Raises:
            ValueError: no pixel has valid depth nearer than ``depth_max`` (:meth:`fusable_pixels` is 0); the
                mapper skips such frames before they get here.
        """
        c = self.config
        if self.fusable_pixels(depth) == 0:
            raise ValueError(f"no valid depth nearer than depth_max {c.depth_max:g} m: nothing to fuse")
        depth_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth, dtype=np.float32))).to(self.device)
        intr = o3c.Tensor(np.asarray(K, dtype=np.float64))
        extr = o3c.Tensor(np.linalg.inv(np.asarray(T_wc, dtype=np.float64)))  # Open3D wants world-to-camera
        blocks = self.grid.compute_unique_block_coordinates(
            depth_img, intr, extr, depth_scale=1.0, depth_max=c.depth_max, trunc_voxel_multiplier=self._trunc_mult
        )
        if c.integrate_color:
            if rgb is None:
                rgb = np.zeros((*depth.shape, 3), np.uint8)
            col = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb, dtype=np.float32) / 255.0)).to(self.device)
            self.grid.integrate(blocks, depth_img, col, intr, intr, extr, 1.0, c.depth_max, self._trunc_mult)
        else:
            self.grid.integrate(blocks, depth_img, intr, extr, 1.0, c.depth_max, self._trunc_mult)
        if self.frames_integrated + 1 > c.w_max:  # before that, no voxel can have exceeded w_max (exact)
            self._cap_weights(blocks)
        self.frames_integrated += 1

    def _cap_weights(self, blocks: o3c.Tensor) -> None:
        """Clamp the weight of the touched blocks to w_max (eq. 3)."""
        if blocks.shape[0] == 0:
            return
        buf, _ = self.grid.hashmap().find(blocks)
        w = self.grid.attribute("weight")
        if self.device.get_type() == o3c.Device.DeviceType.CPU:
            # on CPU the attribute tensor shares memory with numpy: clamp the touched blocks in place
            wn = w.numpy().reshape(w.shape[0], -1)
            b = buf.numpy().astype(np.int64)
            wn[b] = np.minimum(wn[b], self.config.w_max)
        else:
            b = buf.to(o3c.int64)
            w2 = w.reshape((w.shape[0], -1))  # a view: [block_count, res^3]
            w2[b] = w2[b].clip(0.0, self.config.w_max)

    # ------------------------------------------------------------------------------------------------------------
    def _voxel_values(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw values of integer voxels.

        Args:
            v: int64 [M, 3] voxel coordinates.
        Returns:
            (tsdf float32 [M] in metres, weight float32 [M]); weight 0 (and tsdf = truncation) where the voxel's
            block is not allocated or the voxel was never observed.
        """
        M = v.shape[0]
        tsdf = np.full(M, self.config.truncation, np.float32)
        weight = np.zeros(M, np.float32)
        if M == 0:
            return tsdf, weight
        res = self.config.block_resolution
        blk = np.floor_divide(v, res)
        loc = v - blk * res
        # one hash-map query per distinct block (neighbouring points share blocks)
        uid, inv = np.unique(pack_coords(blk), return_inverse=True)
        keys = o3c.Tensor(unpack_ids(uid).astype(np.int32)).to(self.device)
        buf, found = self.grid.hashmap().find(keys)
        buf_np = buf.cpu().numpy().astype(np.int64)[inv.reshape(-1)]
        found_np = found.cpu().numpy().astype(bool)[inv.reshape(-1)]
        lin = buf_np * res**3 + loc[:, 0] + res * loc[:, 1] + res * res * loc[:, 2]
        lin_f = lin[found_np]
        if lin_f.size:
            if self.device.get_type() == o3c.Device.DeviceType.CPU:
                t_all = self.grid.attribute("tsdf").numpy().reshape(-1)  # shared memory, no copy
                w_all = self.grid.attribute("weight").numpy().reshape(-1)
                tsdf[found_np] = t_all[lin_f] * self.config.truncation
                weight[found_np] = w_all[lin_f]
            else:
                idx = o3c.Tensor(lin_f).to(self.device)
                tsdf[found_np] = self.grid.attribute("tsdf").reshape((-1,))[idx].cpu().numpy() * self.config.truncation
                weight[found_np] = self.grid.attribute("weight").reshape((-1,))[idx].cpu().numpy()
        tsdf[weight <= 0] = self.config.truncation
        return tsdf, weight

    def lookup(self, points: np.ndarray, interpolate: bool = False) -> VoxelLookup:
        """TSDF value and weight at ``points``.

        Args:
            points: float [P, 3] world coordinates, metres.
            interpolate: False: the value of the voxel containing each point (nearest voxel centre). True:
                trilinear interpolation over the 8 surrounding voxel centres, renormalised over the observed ones
                (exact for a planar surface, where the nearest-voxel value is off by up to half a voxel diagonal,
                about 4 cm at 5 cm voxels); the weight is interpolated the same way.
        Returns:
            :class:`VoxelLookup` (unobserved: tsdf = +truncation, weight 0).
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        P = p.shape[0]
        if P == 0:
            return VoxelLookup(np.zeros(0, np.float32), np.zeros(0, np.float32), np.zeros(0, bool))
        if not interpolate:
            tsdf, weight = self._voxel_values(voxel_coords(p, self.config.voxel_size))
            return VoxelLookup(tsdf=tsdf, weight=weight, observed=weight > 0)
        return self._trilinear(p)

    def _trilinear(self, p: np.ndarray) -> VoxelLookup:
        """Trilinear lookup (see :meth:`lookup`): one hash-map query for the blocks around the distinct base
        blocks, then 8 gathers of [P] values (the 8 corners of a point lie in its base block or the next one
        along each axis)."""
        c = self.config
        res = c.block_resolution
        P = p.shape[0]
        u = p / c.voxel_size
        v0 = np.floor(u).astype(np.int64)
        fr = (u - v0).astype(np.float32)  # [P, 3] in [0, 1)
        blk0 = np.floor_divide(v0, res)
        loc0 = v0 - blk0 * res
        ub, inv = np.unique(pack_coords(blk0), return_inverse=True)
        inv = inv.reshape(-1)
        offs = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.int64)  # code = 4i + 2j + k
        cand = (unpack_ids(ub)[:, None, :] + offs[None]).reshape(-1, 3)
        buf, found = self.grid.hashmap().find(o3c.Tensor(cand.astype(np.int32)).to(self.device))
        buf_np = buf.cpu().numpy().astype(np.int64).reshape(-1, 8)
        found_np = found.cpu().numpy().astype(bool).reshape(-1, 8)
        on_cpu = self.device.get_type() == o3c.Device.DeviceType.CPU
        t_all = self.grid.attribute("tsdf").reshape((-1,))
        w_all = self.grid.attribute("weight").reshape((-1,))
        if on_cpu:
            t_all, w_all = t_all.numpy(), w_all.numpy()  # shared memory, no copy
        acc_t = np.zeros(P, np.float32)
        acc_w = np.zeros(P, np.float32)
        acc_f = np.zeros(P, np.float32)
        for i, j, k in offs:
            loc = loc0 + (i, j, k)
            carry = loc // res
            loc -= carry * res
            cc = carry[:, 0] * 4 + carry[:, 1] * 2 + carry[:, 2]
            ok = found_np[inv, cc]
            lin = buf_np[inv, cc] * res**3 + loc[:, 0] + res * loc[:, 1] + res * res * loc[:, 2]
            tv = np.zeros(P, np.float32)
            wv = np.zeros(P, np.float32)
            if ok.any():
                li = lin[ok]
                if on_cpu:
                    tv[ok] = t_all[li]
                    wv[ok] = w_all[li]
                else:
                    idx = o3c.Tensor(li).to(self.device)
                    tv[ok] = t_all[idx].cpu().numpy().reshape(-1)
                    wv[ok] = w_all[idx].cpu().numpy().reshape(-1)
            f = np.ones(P, np.float32)
            for axis, bit in enumerate((i, j, k)):
                f *= fr[:, axis] if bit else 1 - fr[:, axis]
            f = np.where(wv > 0, f, np.float32(0))
            acc_t += f * tv
            acc_w += f * wv
            acc_f += f
        observed = acc_f > 1e-6
        den = np.where(observed, acc_f, np.float32(1))
        tsdf = np.where(observed, acc_t / den * c.truncation, c.truncation).astype(np.float32)
        weight = np.where(observed, acc_w / den, 0.0).astype(np.float32)
        return VoxelLookup(tsdf=tsdf, weight=weight, observed=observed)

    def num_blocks(self) -> int:
        """Number of allocated voxel blocks."""
        return int(self.grid.hashmap().size())

    def active_nbytes(self) -> int:
        """Bytes of the active blocks: key (int32 [3]) and voxel attributes per block, times the block count.

        The hash map's preallocated capacity (``initial_blocks``) is not counted: a block's pages are first written
        when Open3D activates it, so it is the active blocks that grow resident memory."""
        per_block = 3 * 4
        for name in ("tsdf", "weight", "color"):
            try:
                a = self.grid.attribute(name)
            except RuntimeError:
                continue
            per_block += int(np.prod(a.shape[1:])) * a.dtype.byte_size()
        return per_block * self.num_blocks()

    def extract_mesh(self, weight_threshold: float = 1.0) -> o3d.geometry.TriangleMesh:
        """Marching-cubes mesh (legacy Open3D TriangleMesh, world frame, metres; vertex colours when fused)."""
        if self.num_blocks() == 0:
            return o3d.geometry.TriangleMesh()
        mesh = self.grid.extract_triangle_mesh(weight_threshold=weight_threshold).to_legacy()
        if mesh.has_vertex_colors():  # interpolation leaves a few just outside [0, 1]; Open3D's PLY writer warns
            mesh.vertex_colors = o3d.utility.Vector3dVector(np.clip(np.asarray(mesh.vertex_colors), 0.0, 1.0))
        return mesh

    def extract_points(self, weight_threshold: float = 1.0) -> np.ndarray:
        """Zero-crossing surface points float32 [P, 3]."""
        if self.num_blocks() == 0:
            return np.zeros((0, 3), np.float32)
        pcd = self.grid.extract_point_cloud(weight_threshold=weight_threshold)
        return pcd.point.positions.cpu().numpy().astype(np.float32)

    # ------------------------------------------------------------------------------------------------------------
    def state_arrays(self) -> dict[str, np.ndarray]:
        """Active blocks and their voxel data, for checkpoints: keys int32 [B, 3] and per-attribute arrays."""
        hm = self.grid.hashmap()
        active = hm.active_buf_indices().to(o3c.int64)
        keys = hm.key_tensor()[active].cpu().numpy().astype(np.int32)
        out = {"block_keys": keys, "frames_integrated": np.array(self.frames_integrated, np.int64)}
        for name in ("tsdf", "weight", "color"):
            try:
                out[name] = self.grid.attribute(name)[active].cpu().numpy()
            except RuntimeError:
                continue
        return out

    def load_state_arrays(self, state: dict[str, np.ndarray]) -> None:
        """Restore from :meth:`state_arrays` (the volume must have been built with the same config)."""
        keys = o3c.Tensor(np.ascontiguousarray(state["block_keys"], dtype=np.int32)).to(self.device)
        if keys.shape[0]:
            hm = self.grid.hashmap()
            hm.reserve(max(int(keys.shape[0]) * 2, self.config.initial_blocks))
            buf, _ = hm.activate(keys)
            buf = buf.to(o3c.int64)
            for name in ("tsdf", "weight", "color"):
                if name in state:
                    attr = self.grid.attribute(name)
                    attr[buf] = o3c.Tensor(np.ascontiguousarray(state[name])).to(self.device)
        self.frames_integrated = int(state.get("frames_integrated", 0))
