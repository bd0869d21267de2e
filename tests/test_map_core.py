"""The map core: voxel ids, TSDF fusion with the weight cap, semantic fusion (eq. 4), Gaussians, the owner."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from opengs_fusion.map.gaussians import GaussianMap, quat_to_rotmat
from opengs_fusion.map.hybrid import HybridMap
from opengs_fusion.map.semantic_store import SemanticVoxelStore
from opengs_fusion.map.snapshot import KeyframeInfo
from opengs_fusion.map.tsdf import TSDFConfig, TSDFVolume
from opengs_fusion.map.voxels import pack_coords, unpack_ids, voxel_centers, voxel_coords, voxel_ids

K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])


def plane_depth(z: float, h: int = 48, w: int = 64) -> np.ndarray:
    return np.full((h, w), z, np.float32)


# ---------------------------------------------------------------------------------------------------------------
# voxel ids
def test_voxel_ids_round_trip_and_nearest_centre_rule():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-50, 50, (1000, 3))
    ids = voxel_ids(pts, 0.05)
    assert ids.dtype == np.int64
    np.testing.assert_array_equal(unpack_ids(ids), voxel_coords(pts, 0.05))
    # a point lies within half a voxel of its voxel's centre on every axis
    assert np.abs(voxel_centers(ids, 0.05) - pts).max() <= 0.025 + 1e-9
    # negative coordinates pack and unpack
    c = np.array([[-1, -2, -3], [0, 0, 0], [1048575, -1048576, 7]])
    np.testing.assert_array_equal(unpack_ids(pack_coords(c)), c)
    with pytest.raises(ValueError, match="range"):
        pack_coords(np.array([[1 << 21, 0, 0]]))


# ---------------------------------------------------------------------------------------------------------------
# TSDF
def test_tsdf_plane_values_weight_cap_and_lookup_round_trip():
    vol = TSDFVolume(TSDFConfig(w_max=5.0))
    for _ in range(8):
        vol.integrate(plane_depth(2.0), K, np.eye(4))
    # points on the optical axis in front of / on / behind the plane at z = 2.0 (voxel centres at k * 0.05)
    pts = np.array([[0, 0, 1.95], [0, 0, 2.0], [0, 0, 2.05], [0, 0, 1.0], [3, 3, 3]])
    look = vol.lookup(pts)
    np.testing.assert_allclose(look.tsdf[:3], [0.05, 0.0, -0.05], atol=1e-4)
    assert look.observed.tolist() == [True, True, True, False, False]
    np.testing.assert_allclose(look.weight[:3], 5.0)  # capped at w_max after 8 frames
    assert look.tsdf[3] == pytest.approx(vol.config.truncation)  # unobserved: +truncation
    # saturated running mean: with the cap, a new observation weighs 1 / (w_max + 1)
    vol.integrate(plane_depth(2.03), K, np.eye(4))
    z = vol.lookup(np.array([[0, 0, 2.0]])).tsdf[0]
    assert z == pytest.approx((5 * 0.0 + 1 * 0.03) / 6, abs=2e-4)
    # checkpoint-style round trip of the volume
    v2 = TSDFVolume(TSDFConfig(w_max=5.0))
    v2.load_state_arrays(vol.state_arrays())
    l2 = v2.lookup(pts)
    np.testing.assert_array_equal(l2.tsdf, vol.lookup(pts).tsdf)
    np.testing.assert_array_equal(l2.weight, vol.lookup(pts).weight)
    assert len(vol.extract_mesh().triangles) > 0


# ---------------------------------------------------------------------------------------------------------------
# Semantic fusion, eq. (4)
def test_semantic_fusion_matches_hand_computed_example():
    store = SemanticVoxelStore()
    e1 = np.array([1.0, 0.0], np.float32)
    e2 = np.array([0.0, 1.0], np.float32)
    e3 = np.array([0.6, 0.8], np.float32)
    # voxel 7: first c=1 e1; then a batch with c=3 e2 and c=1 e3 (order must not matter); voxel 9: c=0.5 e3
    store.fuse(np.array([7]), e1[None], np.array([1.0]))
    store.fuse(np.array([9, 7, 7]), np.stack([e3, e2, e3]), np.array([0.5, 3.0, 1.0]))
    # by hand: f7 = (1*e1 + 3*e2 + 1*e3) / 5 = (0.32, 0.76), c7 = 5
    found, emb, conf = store.get(np.array([7, 9, 11]))
    assert found.tolist() == [True, True, False]
    np.testing.assert_allclose(emb[0].astype(np.float32), [0.32, 0.76], atol=1e-3)
    np.testing.assert_allclose(emb[1].astype(np.float32), [0.6, 0.8], atol=1e-3)
    np.testing.assert_allclose(conf[:2], [5.0, 0.5])
    assert emb.dtype == np.float16 and conf.dtype == np.float32
    # sequential application equals the batched one
    seq = SemanticVoxelStore()
    for vid, e, c in [(7, e1, 1.0), (7, e2, 3.0), (7, e3, 1.0)]:
        seq.fuse(np.array([vid]), e[None], np.array([c]))
    np.testing.assert_allclose(seq.get(np.array([7]))[1].astype(np.float32), emb[:1].astype(np.float32), atol=1e-3)


@pytest.mark.slow
def test_semantic_store_grows_and_memory_is_proportional():
    rng = np.random.default_rng(1)
    store = SemanticVoxelStore(min_growth=1024)
    D = 512
    for _ in range(5):
        ids = rng.integers(0, 10**9, 20000)
        store.fuse(ids, rng.normal(size=(20000, D)).astype(np.float16), np.ones(20000, np.float32))
    n = len(store)
    assert 99000 < n <= 100000
    per_voxel = store.nbytes / n
    assert per_voxel < 1.2 * 1024  # float16 D=512 + bookkeeping, capacity overshoot < 12.5 %
    arr = store.arrays()
    assert np.all(np.diff(arr.voxel_ids) > 0)
    with pytest.raises(ValueError, match="dimension"):
        store.fuse(np.array([1]), np.zeros((1, 3)), np.ones(1))
    with pytest.raises(ValueError, match="disagree"):
        store.fuse(np.array([1, 2]), np.zeros((1, D)), np.ones(1))


# ---------------------------------------------------------------------------------------------------------------
# Gaussians and the owner
def _add_blob(g: GaussianMap, centre, n, vox, kf=0, rng=None) -> torch.Tensor:
    rng = rng or np.random.default_rng(0)
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return g.add(np.asarray(centre) + rng.normal(scale=0.05, size=(n, 3)), q, rng.uniform(0.01, 0.05, (n, 3)),
                 np.full(n, 0.5), rng.uniform(0, 1, (n, 3)), vox, kf)


def test_gaussian_affine_edit_is_exact_and_ids_are_stable():
    g = GaussianMap()
    ids = _add_blob(g, [0, 0, 0], 6, np.arange(6))
    assert ids.tolist() == list(range(6))
    a = g.to_arrays()
    A = np.array([[0, -1.5, 0], [1.5, 0, 0], [0, 0, 0.5]])  # rotate 90 deg about z and scale anisotropically
    g.transform_rows(torch.arange(6), A, np.array([1.0, 2.0, 3.0]), pivot=np.array([0.1, 0, 0]))
    b = g.to_arrays()
    np.testing.assert_allclose(b.means, (a.means - [0.1, 0, 0]) @ A.T + [0.1, 0, 0] + [1, 2, 3], atol=1e-5)

    def cov(arr):
        R = quat_to_rotmat(torch.from_numpy(arr.quats)).numpy()
        return R @ (arr.scales[:, :, None] ** 2 * np.eye(3)) @ R.transpose(0, 2, 1)

    np.testing.assert_allclose(cov(b), A @ cov(a) @ A.T, atol=1e-6)
    g.keep(np.array([True, False, True, True, False, True]))
    more = _add_blob(g, [1, 1, 1], 2, np.arange(2))
    assert more.tolist() == [6, 7]  # ids never reused
    assert g.rows_of(np.array([5, 1, 7])).tolist() == [3, 5]
    assert len(g.exp_avg["means"]) == len(g) == 6


def test_hybrid_map_edit_keeps_semantics_consistent():
    m = HybridMap()
    with m.mutate():
        obj = _add_blob(m.gaussians, [1.0, 0, 0], 10, m.voxel_ids(np.array([[1.0, 0, 0]] * 10)))
        _add_blob(m.gaussians, [3.0, 0, 0], 10, m.voxel_ids(np.array([[3.0, 0, 0]] * 10)))
    e = np.zeros((2, 4), np.float32)
    e[0, 0] = e[1, 1] = 1
    m.fuse_semantics(m.voxel_ids(np.array([[1.0, 0, 0], [3.0, 0, 0]])), e, np.ones(2))
    v0 = m.version
    m.transform_gaussians(obj.numpy(), np.eye(3), np.array([0, 1.0, 0]))
    assert m.version > v0
    snap = m.snapshot()
    moved_vox = m.voxel_ids(np.array([[1.0, 1.0, 0]]))[0]
    assert moved_vox in snap.semantics.voxel_ids  # the object's embedding moved with it
    assert m.voxel_ids(np.array([[1.0, 0, 0]]))[0] not in snap.semantics.voxel_ids
    removed = m.remove_gaussians(obj.numpy())
    assert len(removed) == 10 and len(m.gaussians) == 10
    assert moved_vox not in m.snapshot().semantics.voxel_ids  # exclusive voxel dropped with the object
    assert len(m.snapshot().semantics) == 1


def test_resident_bytes_count_what_the_map_holds_part_by_part():
    m = HybridMap()
    empty = m.resident_bytes()
    assert empty["tsdf"] == 0 and empty["keyframes"] == 0
    m.integrate(plane_depth(2.0), K, np.eye(4), np.zeros((48, 64, 3), np.uint8))
    blocks = m.tsdf.num_blocks()
    res = m.tsdf_config.block_resolution
    per_block = 12 + res**3 * (4 + 4 + (12 if m.tsdf_config.integrate_color else 0))  # key, tsdf, weight, colour
    with m.mutate():
        _add_blob(m.gaussians, [1.0, 0, 0], 100, m.voxel_ids(np.array([[1.0, 0, 0]] * 100)))
    m.fuse_semantics(m.voxel_ids(np.array([[1.0, 0, 0]])), np.ones((1, 8), np.float32), np.ones(1))
    m.add_keyframe(KeyframeInfo(0, np.eye(4), K, 64, 48, depth=plane_depth(2.0), rgb=np.zeros((48, 64, 3), np.uint8)))
    parts = m.resident_bytes()
    assert blocks > 0 and parts["tsdf"] == blocks * per_block
    p = {k: int(np.prod(v.shape)) * 4 for k, v in m.gaussians.params.items()}
    assert parts["gaussians"] >= 3 * sum(p.values()) + 100 * (8 + 8 + 4)  # params, 2 Adam moments, id links
    assert parts["semantics"] == m.semantics.nbytes >= m.semantics.min_growth * 8 * 2  # spare capacity counted
    assert parts["keyframes"] == 48 * 64 * (4 + 3) + 16 * 8 + 9 * 8
    assert parts["total"] == sum(v for k, v in parts.items() if k != "total")


def test_region_fusion_equals_per_point_fusion():
    rng = np.random.default_rng(3)
    E = rng.normal(size=(5, 16)).astype(np.float32)
    E /= np.linalg.norm(E, axis=1, keepdims=True)
    vox = rng.integers(0, 50, 400)
    reg = rng.integers(0, 5, 400)
    conf = rng.uniform(0.1, 1.0, 400).astype(np.float32)
    a, b = SemanticVoxelStore(), SemanticVoxelStore()
    for half in (slice(0, 200), slice(200, 400)):  # two keyframes
        a.fuse(vox[half], E[reg[half]], conf[half])
        b.fuse_regions(vox[half], reg[half], conf[half], E)
    sa, sb = a.arrays(), b.arrays()
    np.testing.assert_array_equal(sa.voxel_ids, sb.voxel_ids)
    np.testing.assert_allclose(sa.embeddings.astype(np.float32), sb.embeddings.astype(np.float32), atol=2e-3)
    np.testing.assert_allclose(sa.confidences, sb.confidences, rtol=1e-5)
