"""Open-vocabulary 3D object queries with MLLM-assisted adaptive thresholding (paper Sec. III-D).

Usage (the judges are exported by their own package, ``opengs_fusion.query.judges``)::

    from opengs_fusion.query import QueryEngine
    from opengs_fusion.query.judges import OpenAIJudge, OpenAIJudgeConfig

    engine = QueryEngine(text_encoder, judge=OpenAIJudge(OpenAIJudgeConfig(base_url=..., model=...)))
    result = engine.query(hybrid_map.snapshot(), "trash bin", mode="adaptive", on_progress=print)
    for obj in result.objects:
        print(obj.to_json())   # id, query, center, size, rotation_rpy, num_gaussians, threshold, score

Modules: ``similarity`` (cosine + min-max, Gaussian-through-voxel lookup), ``clustering`` (DBSCAN),
``views`` (keyframe scoring), ``rendering`` (the one place that calls the rasteriser), ``judges`` (OpenAI-compatible
MLLM, offline, oracle), ``adaptive`` (the four stages), ``objects`` (9-DoF boxes), ``engine`` (QueryEngine).
"""

from opengs_fusion.query.adaptive import AdaptiveConfig, QueryCancelled, QueryProgress, run_adaptive
from opengs_fusion.query.engine import QueryConfig, QueryEngine, QueryResult
from opengs_fusion.query.objects import OrientedBox, QueryObject, fit_oriented_box

__all__ = [
    "AdaptiveConfig",
    "OrientedBox",
    "QueryCancelled",
    "QueryConfig",
    "QueryEngine",
    "QueryObject",
    "QueryProgress",
    "QueryResult",
    "fit_oriented_box",
    "run_adaptive",
]
