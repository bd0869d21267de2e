"""An MLLM judge over any OpenAI-compatible chat-completions endpoint (hosted, vLLM, llama.cpp, Ollama).

The API key is read from the environment variable *named* in the config at call time; it is never stored on the
object, never logged and never placed in exception messages (errors from httpx are reduced to their class name
and status code, and are raised ``from None`` so no request object with headers travels with the exception).
Without a key no Authorization header is sent (fine for local servers).

Bounded work: one judge object serves one query, and all its requests (retries and slow bodies included) share the
``deadline_s`` budget from its first request; a body is read in chunks and refused beyond ``max_response_bytes``
or past the deadline (so a server trickling bytes cannot hold a query), and the ``cancel`` flag is checked before
every attempt and during the backoff. The answer parser falls back (the middle candidate), never raises, on any
text: huge digit runs, deeply nested or malformed JSON.
"""

from __future__ import annotations

import base64
import dataclasses
import io
import json
import logging
import os
import re
import threading
import time
from collections.abc import Callable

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
        deadline_s: wall-clock budget of all requests of one judge object (= one query), retries, backoff and
            body reads included, from its first request (assumption: 180 s, three slow attempts).
        max_response_bytes: larger bodies are refused (assumption: 1 MiB; a chat completion of 16 tokens is under
            4 KiB).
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
    deadline_s: float = 180.0
    max_response_bytes: int = 1 << 20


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


_INDEX = re.compile(r"(?<!\d)\d{1,9}(?!\d)")  # digit runs of 10+ (no index) are skipped, never int()-ed


def parse_index(answer: str | None, n: int) -> tuple[int, bool]:
    """First integer in 1..n in the answer -> (0-based index, False); else (middle candidate, True). Never raises:
    digit runs longer than 9 are no index (``int()`` of a 5000-digit run raises in Python >= 3.11)."""
    if isinstance(answer, str) and answer:
        for m in _INDEX.finditer(answer[:100_000]):
            k = int(m.group())
            if 1 <= k <= n:
                return k - 1, False
    return middle_index(n), True


def _parse_body(raw: bytes) -> str | None:
    """The answer text of a response body: the chat completion's content, or the body itself when it is not JSON
    (or nested too deeply for the JSON parser); None for an empty body."""
    text = raw.decode("utf-8", errors="replace")
    try:
        return _answer_text(json.loads(text))
    except (ValueError, RecursionError):
        return text or None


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

    def __init__(self, config: OpenAIJudgeConfig | None = None, transport: httpx.BaseTransport | None = None,
                 cancel: threading.Event | Callable[[], bool] | None = None) -> None:
        self.config = config or OpenAIJudgeConfig()
        self._transport = transport
        self.cancel = cancel  # checked before every attempt and during backoff (raises QueryCancelled)
        self._deadline: float | None = None  # monotonic end of this judge's budget, set by the first request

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
        """POST the messages; return the answer text (None if the body is empty).

        Raises:
            JudgeError: non-retryable HTTP error, still failing after ``max_retries`` retries, the deadline passed
                or the body over ``max_response_bytes``.
            QueryCancelled: the cancel flag was set.
        """
        c = self.config
        url = c.base_url.rstrip("/") + "/chat/completions"
        body = {"model": c.model, "messages": messages, "temperature": c.temperature, "max_tokens": c.max_tokens}
        if self._deadline is None:
            self._deadline = time.monotonic() + c.deadline_s
        last = "no attempt"
        with httpx.Client(transport=self._transport) as client:
            for attempt in range(c.max_retries + 1):
                if attempt:
                    self._sleep(min(c.max_backoff, c.backoff * 2 ** (attempt - 1)))
                self._check_cancel()
                status, raw, last = self._attempt(client, url, body)
                if raw is None:
                    log.debug("judge attempt %d: %s", attempt + 1, last)
                    continue
                if status >= 400:
                    raise JudgeError(f"MLLM endpoint {url} refused the request: HTTP {status}") from None
                return _parse_body(raw)
        raise JudgeError(f"MLLM endpoint {url} unavailable after {c.max_retries + 1} attempts: {last}") from None

    def _remaining(self) -> float:
        left = (self._deadline or time.monotonic()) - time.monotonic()
        if left <= 0:
            raise JudgeError(f"MLLM judge deadline of {self.config.deadline_s:g} s passed") from None
        return left

    def _check_cancel(self) -> None:
        from opengs_fusion.query.adaptive import QueryCancelled, is_cancelled

        if is_cancelled(self.cancel):
            raise QueryCancelled("query cancelled")

    def _sleep(self, seconds: float) -> None:
        """Backoff in short steps (cancel and deadline checked in between)."""
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            self._check_cancel()
            time.sleep(min(0.1, left, self._remaining()))

    def _attempt(self, client: httpx.Client, url: str, body: dict) -> tuple[int, bytes | None, str]:
        """One request: (status, body bytes, "") or (status, None, reason to retry). Non-retryable outcomes are
        raised as JudgeError."""
        c = self.config
        timeout = min(c.timeout, self._remaining())
        try:
            with client.stream("POST", url, json=body, headers=self._headers(), timeout=timeout) as resp:
                if resp.status_code == 429 or resp.status_code >= 500:
                    return resp.status_code, None, f"HTTP {resp.status_code}"
                if resp.status_code >= 400:
                    return resp.status_code, b"", ""
                return resp.status_code, self._read_body(resp, url), ""
        except httpx.TimeoutException as e:
            return 0, None, f"timeout after {timeout:g} s ({type(e).__name__})"
        except httpx.TransportError as e:
            return 0, None, f"cannot connect ({type(e).__name__})"

    def _read_body(self, resp: httpx.Response, url: str) -> bytes:
        """The body in chunks, within ``max_response_bytes`` and the deadline."""
        c = self.config
        declared = resp.headers.get("content-length", "")
        if declared.isdigit() and int(declared) > c.max_response_bytes:
            raise JudgeError(f"MLLM endpoint {url} answered {declared} bytes (at most {c.max_response_bytes})")
        buf = bytearray()
        for chunk in resp.iter_bytes():
            buf += chunk
            if len(buf) > c.max_response_bytes:
                raise JudgeError(f"MLLM endpoint {url} answered over {c.max_response_bytes} bytes") from None
            self._remaining()
            self._check_cancel()
        return bytes(buf)

    def pick(self, query: str, images: list[np.ndarray], context: JudgeContext) -> JudgeDecision:
        """Ask the MLLM for the index; unparseable answers fall back to the middle candidate (fallback=True)."""
        if not images:
            raise ValueError("OpenAIJudge.pick needs at least one image")
        answer = self.complete(build_messages(query, images))
        index, fallback = parse_index(answer, len(images))
        if fallback:
            log.info("judge answer not parseable as an index in 1..%d; using the middle candidate", len(images))
        return JudgeDecision(index=index, fallback=fallback, raw=answer)
