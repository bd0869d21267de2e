"""Open-vocabulary 3D object queries with MLLM-assisted adaptive thresholding (paper Sec. III-D)."""

from opengs_fusion.query.adaptive import AdaptiveConfig, QueryCancelled, QueryProgress, run_adaptive
from opengs_fusion.query.engine import QueryConfig, QueryEngine, QueryResult
from opengs_fusion.query.judges import (
    Judge,
    JudgeContext,
    JudgeDecision,
    JudgeError,
    OfflineJudge,
    OfflineJudgeConfig,
    OpenAIJudge,
    OpenAIJudgeConfig,
    OracleJudge,
)
from opengs_fusion.query.objects import OrientedBox, QueryObject, fit_oriented_box

__all__ = [
    "AdaptiveConfig",
    "Judge",
    "JudgeContext",
    "JudgeDecision",
    "JudgeError",
    "OfflineJudge",
    "OfflineJudgeConfig",
    "OpenAIJudge",
    "OpenAIJudgeConfig",
    "OracleJudge",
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
