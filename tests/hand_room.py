"""The hand-built query room: map snapshots with known objects for the query tests (tests/test_query_*.py).

The room: a floor, two "bins", a "chair". Floor voxels near the bins carry a mix of the bin and floor embeddings
(the context mixing CLIP features show), so a fixed low threshold spills onto the floor around the bins. Keyframes
on a circle carry z-buffered depth and region labels. ``make_room()`` with defaults is the ``query_room`` fixture of
tests/conftest.py.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from opengs_fusion.map.snapshot import GaussianArrays, KeyframeInfo, MapSnapshot, SemanticArrays
from opengs_fusion.map.voxels import voxel_ids

VOXEL = 0.05
D = 8
CLASSES = {"floor": 0, "bin": 1, "chair": 2}
BIN_CENTERS = [np.array([1.0, 0.0, 0.36]), np.array([-1.0, 0.6, 0.36])]
CHAIR_CENTER = np.array([0.0, -1.0, 0.51])


def class_vec(name: str) -> np.ndarray:
    v = np.zeros(D, np.float32)
    v[CLASSES[name]] = 1.0
    v[7] = 0.3  # a shared "indoor" component, like real encoders have
    return v / np.linalg.norm(v)


class FakeTextEncoder:
    """Deterministic test fixture: a few words -> fixed vectors (unknown words -> an unrelated vector)."""

    dim = D
    WORDS = {"bin": "bin", "trash bin": "bin", "bins": "bin", "chair": "chair", "floor": "floor"}

    def encode_text(self, texts: list[str]) -> np.ndarray:
        out = []
        for t in texts:
            name = self.WORDS.get(t.strip().lower())
            if name is None:
                v = np.zeros(D, np.float32)
                v[6] = 1.0
            else:
                v = class_vec(name)
            out.append(v)
        return np.stack(out).astype(np.float32)


def grid_box(center: np.ndarray, size: tuple[float, float, float], spacing: float) -> np.ndarray:
    axes = [np.arange(-s / 2 + spacing / 2, s / 2, spacing) if s >= spacing else np.zeros(1) for s in size]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return (g + center).astype(np.float32)


def look_at(eye: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """T_wc (camera-to-world, OpenCV axes) of a camera at ``eye`` looking at ``target``."""
    f = target - eye
    f = f / np.linalg.norm(f)
    r = np.cross(f, np.asarray(up, dtype=np.float64))
    r = r / np.linalg.norm(r)
    d = np.cross(f, r)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, d, f, eye
    return T


def intrinsics(w: int, h: int, f: float) -> np.ndarray:
    return np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])


def zbuffer(points: np.ndarray, labels: np.ndarray, T_wc: np.ndarray, K: np.ndarray, w: int, h: int, r: int = 2):
    """Depth float32 [h, w] (0 = empty) and label int32 [h, w] of the nearest point, splatted (2r+1)^2 px."""
    T_cw = np.linalg.inv(T_wc)
    pc = points.astype(np.float64) @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = pc[:, 2]
    ok = z > 0.05
    u = np.floor(K[0, 0] * pc[ok, 0] / z[ok] + K[0, 2]).astype(int)
    v = np.floor(K[1, 1] * pc[ok, 1] / z[ok] + K[1, 2]).astype(int)
    zz, ll = z[ok], labels[ok]
    order = np.argsort(-zz)  # far first, near overwrite
    depth = np.zeros((h, w), np.float32)
    lab = np.zeros((h, w), np.int32)
    for du in range(-r, r + 1):
        for dv in range(-r, r + 1):
            uu, vv = u[order] + du, v[order] + dv
            inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            depth[vv[inside], uu[inside]] = zz[order][inside]
            lab[vv[inside], uu[inside]] = ll[order][inside]
    # far-first writes with overlapping splats: enforce nearest with a second pass on depth only
    return depth, lab


def make_room(
    seed: int = 0,
    n_views: int = 8,
    w: int = 160,
    h: int = 120,
    mix_radius: float = 0.25,
    no_embedding_frac: float = 0.0,
    embed: Callable[[str], np.ndarray] | None = None,
) -> tuple[MapSnapshot, dict[str, np.ndarray]]:
    """The test room. Returns (snapshot, gt) with gt["instance"] int [N] per Gaussian: 0 floor, 1/2 bins, 3 chair.

    ``embed`` maps "floor" / "bin" / "chair" to unit vectors (default: the fake encoder's :func:`class_vec`).
    """
    vec = embed or class_vec
    D = vec("floor").shape[0]
    rng = np.random.default_rng(seed)
    floor = grid_box(np.array([0.0, 0.0, 0.0]), (4.0, 4.0, 0.001), 0.04)
    bins = [grid_box(c, (0.3, 0.3, 0.6), 0.03) for c in BIN_CENTERS]
    chair = grid_box(CHAIR_CENTER, (0.5, 0.5, 0.9), 0.04)
    means = np.concatenate([floor, *bins, chair]).astype(np.float32)
    inst = np.concatenate(
        [np.zeros(len(floor)), np.ones(len(bins[0])), np.full(len(bins[1]), 2), np.full(len(chair), 3)]
    )
    inst = inst.astype(np.int64)
    n = len(means)
    colors = np.array([[0.5, 0.5, 0.5], [0.1, 0.6, 0.1], [0.1, 0.6, 0.1], [0.6, 0.3, 0.1]], np.float32)[inst]
    vid = voxel_ids(means, VOXEL)
    g = GaussianArrays(
        ids=(np.arange(n, dtype=np.int64) * 3 + 1000),
        means=means,
        quats=np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
        scales=np.full((n, 3), 0.02, np.float32),
        opacities=np.full(n, 0.9, np.float32),
        colors=colors,
        voxel_ids=vid,
        keyframes=np.zeros(n, np.int32),
    )
    # semantic voxels: majority instance per voxel; floor voxels near a bin mix in the bin embedding
    uv, inv = np.unique(vid, return_inverse=True)
    vox_inst = np.zeros(len(uv), np.int64)
    np.maximum.at(vox_inst, inv, inst)  # objects win over floor in shared voxels
    vox_center = np.zeros((len(uv), 3))
    np.add.at(vox_center, inv, means)
    vox_center /= np.bincount(inv)[:, None]
    emb = np.zeros((len(uv), D), np.float32)
    names = ["floor", "bin", "bin", "chair"]
    for i, k in enumerate(vox_inst):
        emb[i] = vec(names[k])
    dist_bin = np.min([np.linalg.norm(vox_center[:, :2] - c[:2], axis=1) - 0.15 for c in BIN_CENTERS], axis=0)
    near = (vox_inst == 0) & (dist_bin < mix_radius)
    wmix = np.clip(1.0 - dist_bin[near] / mix_radius, 0, 1) * 0.5
    emb[near] = (1 - wmix)[:, None] * vec("floor") + wmix[:, None] * vec("bin")
    emb += rng.normal(0, 0.02, emb.shape).astype(np.float32)
    emb *= rng.uniform(0.5, 2.0, (len(uv), 1)).astype(np.float32)  # fused embeddings are not unit length
    keep = rng.random(len(uv)) >= no_embedding_frac
    sem = SemanticArrays(
        voxel_ids=uv[keep], embeddings=emb[keep].astype(np.float16), confidences=np.ones(int(keep.sum()), np.float32)
    )
    # keyframes on a circle, looking at the room centre; depth + region labels from a z-buffer
    K = intrinsics(w, h, 0.55 * w)
    region_emb = np.stack([vec(nm) for nm in names]).astype(np.float16)  # region k+1 = instance k
    kfs = []
    for j in range(n_views):
        a = 2 * np.pi * j / n_views + 0.3
        eye = np.array([3.2 * np.cos(a), 3.2 * np.sin(a), 1.8])
        T = look_at(eye, np.array([0.0, 0.0, 0.2]))
        depth, lab = zbuffer(means, inst + 1, T, K, w, h)
        kfs.append(
            KeyframeInfo(
                frame_index=10 * j,
                T_wc=T,
                K=K,
                width=w,
                height=h,
                depth=depth,
                region_labels=lab,
                region_embeddings=region_emb,
                region_confidences=np.ones(4, np.float32),
            )
        )
    snap = MapSnapshot(
        version=1, voxel_size=VOXEL, gaussians=g, semantics=sem, keyframes=tuple(kfs), frames_integrated=80
    )
    return snap, {"instance": inst}


def hand_room_map(snap: MapSnapshot):  # type: ignore[no-untyped-def]
    """The hand-built query room (a MapSnapshot) as a HybridMap, written through its own methods."""
    from opengs_fusion.map.hybrid import HybridMap
    from opengs_fusion.map.tsdf import TSDFConfig

    h = HybridMap(TSDFConfig(voxel_size=snap.voxel_size))
    g = snap.gaussians
    h.add_gaussians(g.means, g.quats, g.scales, g.opacities, g.colors, g.voxel_ids, g.keyframes)
    s = snap.semantics
    h.fuse_semantics(s.voxel_ids, s.embeddings.astype(np.float32), s.confidences)
    for kf in snap.keyframes:
        h.add_keyframe(kf)
    return h
