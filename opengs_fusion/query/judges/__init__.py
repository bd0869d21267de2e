"""Judges that pick one candidate render per view (paper Sec. III-D, Stage 4)."""

from opengs_fusion.query.judges.base import Judge, JudgeContext, JudgeDecision, JudgeError
from opengs_fusion.query.judges.offline import OfflineJudge, OfflineJudgeConfig
from opengs_fusion.query.judges.openai import OpenAIJudge, OpenAIJudgeConfig
from opengs_fusion.query.judges.oracle import OracleJudge

__all__ = [
    "Judge",
    "JudgeContext",
    "JudgeDecision",
    "JudgeError",
    "OfflineJudge",
    "OfflineJudgeConfig",
    "OpenAIJudge",
    "OpenAIJudgeConfig",
    "OracleJudge",
]
