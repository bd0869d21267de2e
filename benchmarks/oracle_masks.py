"""The oracle judge's ground-truth mask for bench_objects: the library's (opengs_fusion.eval.protocol) on the
synthetic room."""

from __future__ import annotations

import numpy as np

from opengs_fusion.datasets.synthetic import SyntheticSource
from opengs_fusion.eval.protocol import oracle_mask_fn


def gt_mask_fn(source: SyntheticSource, class_ids: list[int], gt_pts: np.ndarray, gt_inst: np.ndarray,
               gt_cls: np.ndarray):
    """OracleJudge callable (:func:`opengs_fusion.eval.protocol.oracle_mask_fn`) rendering the room's GT instance
    masks."""
    return oracle_mask_fn(lambda K, T, w, h: source.render_view(K, T, w, h).instance, class_ids, gt_pts, gt_inst,
                          gt_cls)
