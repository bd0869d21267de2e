"""TSDF mesh of the synthetic room against its ground-truth surface.

Accuracy: distance from each mesh vertex to the nearest dense GT surface sample (mean <= 2 cm).
Completeness: fraction of GT points within 5 cm of a mesh vertex (>= 90 %), over the GT points the trajectory
observed (a GT point is observed when it reprojects onto some frame's depth within 2 cm; surfaces no camera ever sees,
such as most of the ceiling, cannot be reconstructed by any method and are reported separately).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource
from opengs_fusion.map.tsdf import TSDFVolume


def observed_mask(points: np.ndarray, frames, tol: float = 0.02) -> np.ndarray:
    """bool [P]: the point reprojects onto a frame's measured depth within ``tol`` metres."""
    seen = np.zeros(len(points), bool)
    for f in frames:
        T_cw = np.linalg.inv(f.T_wc)
        pc = points @ T_cw[:3, :3].T + T_cw[:3, 3]
        z = pc[:, 2]
        ok = z > 0.05
        u = np.full(len(points), -1)
        v = np.full(len(points), -1)
        u[ok] = np.floor(pc[ok, 0] / z[ok] * f.K[0, 0] + f.K[0, 2]).astype(int)
        v[ok] = np.floor(pc[ok, 1] / z[ok] * f.K[1, 1] + f.K[1, 2]).astype(int)
        ok &= (u >= 0) & (u < f.width) & (v >= 0) & (v < f.height)
        d = np.zeros(len(points))
        d[ok] = f.depth[v[ok], u[ok]]
        seen |= ok & (np.abs(d - z) < tol)
    return seen


@pytest.mark.slow
def test_tsdf_mesh_matches_the_synthetic_room_surface():
    src = SyntheticSource(SyntheticConfig(num_frames=100, width=160, height=120))
    frames = list(src)
    vol = TSDFVolume()
    for f in frames:
        vol.integrate(f.depth, f.K, f.T_wc, f.rgb)
    verts = np.asarray(vol.extract_mesh().vertices)
    assert len(verts) > 10000
    gt = src.gt_points(4000).points.astype(np.float64)
    accuracy = cKDTree(gt).query(verts)[0]
    assert accuracy.mean() <= 0.02, f"mean accuracy {accuracy.mean() * 100:.2f} cm"
    seen = observed_mask(gt, frames[::5])
    assert seen.mean() > 0.3  # the trajectory sees a good part of the room
    completeness = cKDTree(verts).query(gt[seen])[0] < 0.05
    assert completeness.mean() >= 0.90, f"completeness {completeness.mean():.3f}"
