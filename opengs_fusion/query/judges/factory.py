"""Build the adaptive query's judge by name: the one place the CLI (``query --judge``) and the viewer's judge
dropdown turn a choice and its endpoint settings into a judge.

The viewer's browser may only *choose* among the judges the server was started with (:class:`MLLMSettings`, fixed
at start from the command line): endpoint, model and key variable never come from a client, and
:func:`redact_url` / :func:`redact_text` strip credentials from any URL that is shown or logged.
"""

from __future__ import annotations

import dataclasses
import re
import urllib.parse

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


@dataclasses.dataclass(frozen=True)
class MLLMSettings:
    """The MLLM judge a server offers, fixed when it starts (``serve --mllm --base-url ... --model ...``).

    Attributes:
        base_url: OpenAI-compatible API root (default: OpenAIJudgeConfig's, the hosted OpenAI API).
        model: model name (default: OpenAIJudgeConfig's, the paper's "gpt-4o-mini").
        api_key_env: NAME of the environment variable holding the key (default "OPENAI_API_KEY").
        timeout: seconds per HTTP attempt (default: OpenAIJudgeConfig's 60 s).
        max_retries: retries of a failing request (default: OpenAIJudgeConfig's 3).
    """

    base_url: str = _DEFAULTS.base_url
    model: str = _DEFAULTS.model
    api_key_env: str = _DEFAULTS.api_key_env
    timeout: float = _DEFAULTS.timeout
    max_retries: int = _DEFAULTS.max_retries

    def describe(self) -> str:
        """What a client may be shown: "model at URL" with credentials stripped from the URL."""
        return f"{self.model.strip()} at {redact_url(self.base_url.strip())}"


def judge_choices(mllm: MLLMSettings | None) -> tuple[str, ...]:
    """The judge names a server offers: always "offline"; "openai" only when an MLLM was configured at start."""
    return JUDGES if mllm is not None else ("offline",)


def build_configured_judge(kind: str, mllm: MLLMSettings | None) -> Judge:
    """The judge named ``kind`` among those configured at start (a client's choice; never its settings).

    Raises:
        ValueError: ``kind`` is not one of :func:`judge_choices` (e.g. "openai" on a server started without one).
    """
    if kind not in judge_choices(mllm):
        raise ValueError(f"judge {str(kind)[:40]!r} is not configured on this server; available: "
                         f"{', '.join(judge_choices(mllm))}")
    if kind == "offline" or mllm is None:
        return OfflineJudge()
    return build_judge("openai", **dataclasses.asdict(mllm))


_SECRET_KEYS = re.compile(r"(key|token|secret|passw|pwd|auth|sig|credential|session)", re.IGNORECASE)
_URL_RE = re.compile(r"[A-Za-z][A-Za-z0-9+.-]*://[^\s'\"<>]+")


def redact_url(url: str) -> str:
    """``url`` without credentials: "user:pass@" becomes "***@" and the values of query parameters whose names
    look secret (key, token, secret, password, auth, sig, ...) become "***". A string that does not parse as a
    URL is returned as "<unparseable URL>"."""
    try:
        parts = urllib.parse.urlsplit(url)
        host = parts.hostname or ""
        port = parts.port
    except ValueError:
        return "<unparseable URL>"
    netloc = parts.netloc
    if "@" in netloc:
        host_part = f"[{host}]" if ":" in host else host
        netloc = "***@" + host_part + (f":{port}" if port is not None else "")
    query = parts.query
    if query:
        pairs = urllib.parse.parse_qsl(query, keep_blank_values=True)
        query = "&".join(f"{urllib.parse.quote(k)}=" + ("***" if _SECRET_KEYS.search(k) else urllib.parse.quote(v))
                         for k, v in pairs)
    return urllib.parse.urlunsplit((parts.scheme, netloc, parts.path, query, "***" if parts.fragment else ""))


def redact_text(text: str) -> str:
    """``text`` (an error message, a log line) with every URL in it passed through :func:`redact_url`."""
    return _URL_RE.sub(lambda m: redact_url(m.group(0)), str(text))


__all__ = ["JUDGES", "MLLMSettings", "build_configured_judge", "build_judge", "judge_choices", "redact_text",
           "redact_url"]
