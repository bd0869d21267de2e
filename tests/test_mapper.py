"""The online mapper on a short synthetic sequence."""

from __future__ import annotations

import numpy as np

from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource
from opengs_fusion.eval.metrics import evaluate_views
from opengs_fusion.mapping.mapper import Mapper, MapperConfig


def test_psnr_rises_monotonically_over_keyframes():
    """PSNR on a fixed set of training views rises with every keyframe (coverage grows, optimisation refines)."""
    src = SyntheticSource(SyntheticConfig(num_frames=300, width=128, height=96))
    frames = [src.frame(i) for i in range(30)]
    views = [(f.rgb, f.depth, f.K, f.T_wc) for f in frames[::3]]
    cfg = MapperConfig(keyframe_every=5, keyframe_rotation_deg=360.0, keyframe_translation=100.0,
                       iters_new=6, iters_window=6)  # fmt: skip
    mapper = Mapper(cfg)
    psnr = []
    for f in frames:
        if mapper.step(f).keyframe:
            psnr.append(evaluate_views(mapper.map, views).psnr)
    assert len(psnr) == 6
    assert np.all(np.diff(psnr) > 0), f"PSNR over keyframes: {np.round(psnr, 2)}"
    assert psnr[-1] > psnr[0] + 8
