"""The online mapper on a short synthetic sequence."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource
from opengs_fusion.eval.metrics import ViewMetrics, evaluate_views
from opengs_fusion.mapping.mapper import Mapper, MapperConfig
from opengs_fusion.render.api import RasterSettings


@pytest.mark.slow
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


def test_a_diverged_gaussian_is_pruned_and_mapping_goes_on():
    """NaN parameters (e.g. a diverged update) never crash the next keyframe: the rows are pruned, the rest stays."""
    src = SyntheticSource(SyntheticConfig(num_frames=300, width=64, height=48))
    cfg = MapperConfig(keyframe_every=3, keyframe_rotation_deg=360.0, keyframe_translation=100.0,
                       iters_new=2, iters_window=1)  # fmt: skip
    mapper = Mapper(cfg)
    for i in range(4):
        mapper.step(src.frame(i))
    g = mapper.map.gaussians
    n = len(g)
    bad_id = int(g.ids[0])
    g.params["means"].data[0] = float("nan")
    g.params["opacity_logits"].data[1] = float("inf")
    for i in range(4, 10):
        mapper.step(src.frame(i))
    assert len(g) > n - 2
    assert torch.isfinite(g.params["means"]).all() and torch.isfinite(g.params["opacity_logits"]).all()
    assert bad_id not in set(g.ids.tolist())


def _map_short_run(overrides: dict, settings: RasterSettings | None = None) -> ViewMetrics:
    """Map 20 frames of the 96x72 synthetic room (a keyframe every 4, 8 + 8 iterations) with ``overrides`` on the
    MapperConfig; metrics on every 4th frame, rendered with ``settings``."""
    src = SyntheticSource(SyntheticConfig(num_frames=300, width=96, height=72))
    frames = [src.frame(i) for i in range(20)]
    views = [(f.rgb, f.depth, f.K, f.T_wc) for f in frames[::4]]
    cfg = MapperConfig(keyframe_every=4, keyframe_rotation_deg=360.0, keyframe_translation=100.0,
                       iters_new=8, iters_window=8, **overrides)  # fmt: skip
    mapper = Mapper(cfg)
    for f in frames:
        mapper.step(f)
    return evaluate_views(mapper.map, views, settings=settings)


@pytest.mark.slow
@pytest.mark.parametrize("option", [{"random_background": True}, {"loss_alpha": 0.5}])
def test_opacity_options_make_surfaces_opaque(option: dict) -> None:
    """Training over random backgrounds (no room for half-transparent dark surfaces) or with the (1 - alpha) term
    raises the accumulated alpha on the training views, so eq. (2) depth loses less to missing opacity."""
    paper = {"loss_depth": 0.1}  # at the paper's depth weight, where missing opacity is left unpunished
    alpha = {flag: _map_short_run({**paper, **option} if flag else paper).alpha_mean for flag in (False, True)}
    assert alpha[True] > alpha[False] + 0.002, alpha


@pytest.mark.slow
def test_depth_weight_and_edge_sampling_lower_the_depth_error():
    """The defaults (depth weight 5, finer samples along depth edges, footprint-limited G-ICP neighbours) render a
    depth much closer to the sensor's than the paper's weight with the plain sampling, at no cost in colour."""
    planar = RasterSettings(depth_mode="planar")
    plain = _map_short_run({"loss_depth": 0.1, "edge_step": None, "knn_radius": None}, planar)
    ours = _map_short_run({}, planar)
    assert ours.depth_l1_cm < 0.6 * plain.depth_l1_cm, (ours, plain)
    assert ours.alpha_mean > plain.alpha_mean, (ours, plain)
    assert ours.psnr > plain.psnr - 0.3, (ours, plain)


@pytest.mark.slow
def test_planar_depth_mode_fits_slanted_surfaces_better():
    """Trained and scored with per-pixel (planar) splat depth, the map's depth is closer to the sensor's than with
    the centre depth of each Gaussian, at no cost in colour."""
    m = {mode: _map_short_run({"depth_mode": mode}, RasterSettings(depth_mode=mode)) for mode in ("center", "planar")}
    assert m["planar"].depth_l1_cm_normalized < 0.8 * m["center"].depth_l1_cm_normalized, m
    assert m["planar"].psnr > m["center"].psnr - 0.3, m
