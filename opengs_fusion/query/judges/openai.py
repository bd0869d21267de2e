"""An MLLM judge over any OpenAI-compatible chat-completions endpoint (hosted, vLLM, llama.cpp, Ollama).

The API key is read from the environment variable *named* in the config at call time; it is never stored on the
object, never logged and never placed in exception messages (errors from httpx are reduced to their class name
and status code, and are raised ``from None`` so no request object with headers travels with the exception).
Without a key no Authorization header is sent (fine for local servers).
"""

from __future__ import annotations

import base64
import dataclasses
import io
import logging
import os
import re
import time

import httpx
import numpy as np
from PIL import Image

from opengs_fusion.query.judges.base import JudgeContext, JudgeDecision, JudgeError, middle_index

log = logging.getLogger(__name__)

#: The authors' prompt (published on their project page), with the images numbered 1..n in the text.
PROMPT_TEMPLATE = (
    "You are a visual retrieval expert. Given a series of images for the object query '{query}', identify the "
    "image in which the queried object is most clearly presented with minimal background and irrelevant "
    "elements, showing only the object with a clear, unobstructed view. The images are numbered {numbers} in "
    "the order given. Return only the index (an integer from 1 to {n}) of that image."
)


@dataclasses.dataclass(frozen=True)
class OpenAIJudgeConfig:
    """Endpoint settings.

    Attributes:
        base_url: API root; requests go to ``{base_url}/chat/completions`` (e.g. "https://api.openai.com/v1",
            "http://127.0.0.1:8000/v1" for vLLM, "http://127.0.0.1:11434/v1" for Ollama).
        model: model name; paper: "gpt-4o-mini".
        api_key_env: NAME of the environment variable holding the key (read at each call; unset or empty -> no
            Authorization header).
        timeout: seconds per HTTP attempt (assumption: 60).
        max_retries: extra attempts after the first on 429, 5xx, connect errors and timeouts (assumption: 3).
        backoff: first retry delay in seconds, doubled each retry (assumption: 1.0).
        max_backoff: cap of one delay, seconds (assumption: 30).
        temperature: sampling temperature (assumption: 0, deterministic answers).
        max_tokens: answer budget (assumption: 16; the answer is one integer).
    """

    base_url: str = "https://api.openai.com/v1"
    model: str = "gpt-4o-mini"
    api_key_env: str = "OPENAI_API_KEY"
    timeout: float = 60.0
    max_retries: int = 3
    backoff: float = 1.0
    max_backoff: float = 30.0
    temperature: float = 0.0
    max_tokens: int = 16


def png_data_url(image: np.ndarray) -> str:
    """uint8 [H, W, 3] RGB -> "data:image/png;base64,..."."""
    arr = np.asarray(image)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"judge images must be uint8 [H,W,3], got {arr.dtype} {arr.shape}")
    buf = io.BytesIO()
    Image.fromarray(arr, mode="RGB").save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def build_messages(query: str, images: list[np.ndarray]) -> list[dict]:
    """The chat messages: one user message with the prompt text followed by the images as PNG data URLs."""
    n = len(images)
    text = PROMPT_TEMPLATE.format(query=query, n=n, numbers=", ".join(str(i) for i in range(1, n + 1)))
    content: list[dict] = [{"type": "text", "text": text}]
    content += [{"type": "image_url", "image_url": {"url": png_data_url(im)}} for im in images]
    return [{"role": "user", "content": content}]


def parse_index(answer: str | None, n: int) -> tuple[int, bool]:
    """First integer in 1..n in the answer -> (0-based index, False); else (middle candidate, True)."""
    if answer:
        for m in re.finditer(r"\d+", answer):
            k = int(m.group())
            if 1 <= k <= n:
                return k - 1, False
    return middle_index(n), True


def _answer_text(payload: object) -> str | None:
    try:
        content = payload["choices"][0]["message"]["content"]  # type: ignore[index]
    except (KeyError, IndexError, TypeError):
        return None
    if isinstance(content, str):
        return content
    if isinstance(content, list):  # some servers return content parts
        return " ".join(str(p.get("text", "")) for p in content if isinstance(p, dict))
    return None


class OpenAIJudge:
    """Judge backed by an OpenAI-compatible vision chat model."""

    def __init__(self, config: OpenAIJudgeConfig | None = None, transport: httpx.BaseTransport | None = None) -> None:
        self.config = config or OpenAIJudgeConfig()
        self._transport = transport

    def __repr__(self) -> str:
        c = self.config
        return f"OpenAIJudge(base_url={c.base_url!r}, model={c.model!r}, api_key_env={c.api_key_env!r})"

    def _headers(self) -> dict[str, str]:
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(self.config.api_key_env, "") if self.config.api_key_env else ""
        if key:
            headers["Authorization"] = f"Bearer {key}"
        return headers

    def complete(self, messages: list[dict]) -> str | None:
        """POST the messages; return the answer text (None if the body is not a chat completion).

        Raises:
            JudgeError: non-retryable HTTP error, or still failing after ``max_retries`` retries.
        """
        c = self.config
        url = c.base_url.rstrip("/") + "/chat/completions"
        body = {"model": c.model, "messages": messages, "temperature": c.temperature, "max_tokens": c.max_tokens}
        last = "no attempt"
        with httpx.Client(timeout=c.timeout, transport=self._transport) as client:
            for attempt in range(c.max_retries + 1):
                if attempt:
                    time.sleep(min(c.max_backoff, c.backoff * 2 ** (attempt - 1)))
                try:
                    resp = client.post(url, json=body, headers=self._headers())
                except httpx.TimeoutException as e:
                    last = f"timeout after {c.timeout:g} s ({type(e).__name__})"
                    log.debug("judge attempt %d: %s", attempt + 1, last)
                    continue
                except httpx.TransportError as e:
                    last = f"cannot connect ({type(e).__name__})"
                    log.debug("judge attempt %d: %s", attempt + 1, last)
                    continue
                if resp.status_code == 429 or resp.status_code >= 500:
                    last = f"HTTP {resp.status_code}"
                    log.debug("judge attempt %d: %s, retrying", attempt + 1, last)
                    continue
                if resp.status_code >= 400:
                    raise JudgeError(f"MLLM endpoint {url} refused the request: HTTP {resp.status_code}") from None
                try:
                    return _answer_text(resp.json())
                except ValueError:
                    return resp.text or None
        raise JudgeError(f"MLLM endpoint {url} unavailable after {c.max_retries + 1} attempts: {last}") from None

    def pick(self, query: str, images: list[np.ndarray], context: JudgeContext) -> JudgeDecision:
        """Ask the MLLM for the index; unparseable answers fall back to the middle candidate (fallback=True)."""
        if not images:
            raise ValueError("OpenAIJudge.pick needs at least one image")
        answer = self.complete(build_messages(query, images))
        index, fallback = parse_index(answer, len(images))
        if fallback:
            log.info("judge answer not parseable as an index in 1..%d; using the middle candidate", len(images))
        return JudgeDecision(index=index, fallback=fallback, raw=answer)
