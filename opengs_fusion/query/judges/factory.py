"""Build the adaptive query's judge by name: the one place the CLI (``query --judge``) and the viewer's judge
dropdown turn a choice and its endpoint settings into a judge."""

from __future__ import annotations

from opengs_fusion.query.judges.base import Judge
from opengs_fusion.query.judges.offline import OfflineJudge
from opengs_fusion.query.judges.openai import OpenAIJudge, OpenAIJudgeConfig

JUDGES = ("offline", "openai")  # offline: no network; openai: any OpenAI-compatible MLLM endpoint

_DEFAULTS = OpenAIJudgeConfig()


def build_judge(kind: str, *, base_url: str = _DEFAULTS.base_url, model: str = _DEFAULTS.model,
                api_key_env: str = _DEFAULTS.api_key_env, timeout: float = _DEFAULTS.timeout,
                max_retries: int = _DEFAULTS.max_retries) -> Judge:
    """An :class:`OfflineJudge` or an :class:`OpenAIJudge`.

    Args:
        kind: one of ``JUDGES``.
        base_url, model: the OpenAI-compatible endpoint (API root, surrounding blanks and trailing "/" dropped)
            and model name (blanks dropped). api_key_env: NAME of the environment variable holding the key.
        timeout: seconds per HTTP attempt (> 0). max_retries: retries of a failing request (>= 0).
        (Endpoint settings are ignored for "offline".)
    Raises:
        ValueError for an unknown kind or out-of-range timeout / retries.
    """
    if kind == "offline":
        return OfflineJudge()
    if kind != "openai":
        raise ValueError(f"unknown judge {kind!r}; expected one of {', '.join(JUDGES)}")
    if max_retries < 0 or timeout <= 0:
        raise ValueError("--mllm-retries must be >= 0 and --mllm-timeout > 0")
    cfg = OpenAIJudgeConfig(base_url=base_url.strip().rstrip("/"), model=model.strip(),
                            api_key_env=api_key_env.strip(), timeout=float(timeout), max_retries=int(max_retries))
    return OpenAIJudge(cfg)


__all__ = ["JUDGES", "build_judge"]
