"""The Gaussians' Adam step (GS-ICP learning rates, eps 1e-15) against a float64 hand-written Adam."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from opengs_fusion.map.gaussians import PARAMS, AdamConfig, GaussianMap


def _reference_adam(p, grads, lr, b1=0.9, b2=0.999, eps=1e-15):
    m = np.zeros_like(p)
    v = np.zeros_like(p)
    for t, g in enumerate(grads, start=1):
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        p = p - lr * (m / (1 - b1**t)) / (np.sqrt(v / (1 - b2**t)) + eps)
    return p


@pytest.mark.parametrize("fused", [True, False])
def test_adam_steps_match_the_textbook_update_for_every_parameter(fused: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    if not fused:
        monkeypatch.delattr(torch, "_fused_adam_", raising=False)  # the plain torch path
    rng = np.random.default_rng(0)
    g = GaussianMap()
    n = 7
    g.add(
        means=rng.normal(size=(n, 3)).astype(np.float32),
        quats=np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
        scales=np.full((n, 3), 0.02, np.float32),
        opacities=np.full(n, 0.5, np.float32),
        colors=np.full((n, 3), 0.5, np.float32),
        voxel_ids=np.arange(n, dtype=np.int64),
        keyframe=0,
    )
    cfg = AdamConfig()
    start = {k: g.params[k].detach().double().numpy().copy() for k in PARAMS}
    grads = {k: [rng.normal(size=start[k].shape) * 10.0 ** rng.integers(-4, 1) for _ in range(4)] for k in PARAMS}
    for i in range(4):
        g.leaf_params()
        for k in PARAMS:
            g.params[k].grad = torch.from_numpy(grads[k][i]).float()
        g.adam_step(cfg)
        assert all(g.params[k].grad is None for k in PARAMS)
    for k in PARAMS:
        ref = _reference_adam(start[k], grads[k], cfg.lr(k))
        if k == "colors":
            ref = np.clip(ref, 0.0, 1.0)  # only the final clamp matters here: the steps keep colours inside [0, 1]
        np.testing.assert_allclose(g.params[k].detach().double().numpy(), ref, rtol=1e-5, atol=1e-6, err_msg=k)
    assert g.adam_steps == 4
