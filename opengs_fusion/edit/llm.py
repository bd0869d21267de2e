"""LLM front end: an OpenAI-compatible chat-completions model writes the edit operations as JSON.

The answer must be a JSON object ``{"operations": [...]}`` (a fenced ```json block is accepted); each operation is
validated by :func:`validate_operations` against :data:`OPERATION_SCHEMA` (hand-written validator, no dependency).
Non-JSON answers and schema violations raise :class:`EditError` and change nothing.

The API key is read from the environment variable *named* by ``api_key_env`` at call time; it is never stored,
logged or put into an exception message (httpx errors are reduced to their class name / status code and raised
``from None``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import re

import httpx

from opengs_fusion.edit.operations import KINDS, EditError, EditOp

log = logging.getLogger(__name__)

#: The schema the model is asked to follow (also shown to it in the prompt).
OPERATION_SCHEMA: dict = {
    "type": "object",
    "required": ["operations"],
    "properties": {
        "operations": {
            "type": "array",
            "minItems": 1,
            "items": {
                "type": "object",
                "required": ["op", "target"],
                "properties": {
                    "op": {"enum": list(KINDS)},
                    "target": {"type": "string", "description": "object name as in the list, e.g. 'the chair', "
                               "'all chairs', 'object 3'"},
                    "vector": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3,
                               "description": "translate: metres along (right, forward, up)"},
                    "angle_deg": {"type": "number", "description": "rotate: degrees, counterclockwise seen from "
                                  "above is positive"},
                    "axis": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3,
                             "description": "rotate: axis along (right, forward, up); default [0, 0, 1]"},
                    "factors": {"type": "array", "items": {"type": "number", "exclusiveMinimum": 0}, "minItems": 3,
                                "maxItems": 3, "description": "scale: factors along the object's (length, width, "
                                "height)"},
                },
                "additionalProperties": False,
            },
        }
    },
    "additionalProperties": False,
}
_REQUIRED = {"translate": ("vector",), "rotate": ("angle_deg",), "scale": ("factors",), "delete": ()}
_ALLOWED = {"op", "target", "vector", "angle_deg", "axis", "factors"}


@dataclasses.dataclass(frozen=True)
class LLMEditConfig:
    """Endpoint settings.

    Attributes:
        base_url: API root; requests go to ``{base_url}/chat/completions``.
        model: model name (assumption: "gpt-4o-mini", the paper's MLLM).
        api_key_env: NAME of the environment variable holding the key (unset/empty -> no Authorization header).
        timeout: seconds per request (assumption: 60).
        temperature: 0 (deterministic).
        max_tokens: answer budget (assumption: 512).
    """

    base_url: str = "https://api.openai.com/v1"
    model: str = "gpt-4o-mini"
    api_key_env: str = "OPENAI_API_KEY"
    timeout: float = 60.0
    temperature: float = 0.0
    max_tokens: int = 512


SYSTEM_PROMPT = (
    "You turn 3D scene editing instructions into JSON edit operations. Reply with ONLY a JSON object "
    '{{"operations": [...]}} following this JSON schema: {schema}. Directions are in the {frame} frame: '
    "right, forward and up are the components of 'vector' and 'axis' (left = negative right, back = negative "
    "forward, down = negative up); distances in metres; rotations in degrees, counterclockwise seen from above is "
    "positive; scale factors multiply the object's length, width and height (20% bigger = 1.2). Use a plural "
    "target ('all chairs') only when the instruction means every such object. Objects already in the scene's "
    "list: {objects}. Any other object may be named too, by what it is ('the bins', 'the sofa'): it is found by an "
    "open-vocabulary search of the map."
)


def build_messages(instruction: str, object_names: list[str], frame: str = "world") -> list[dict]:
    """System prompt (schema, conventions, the registry's object names) and the user's instruction. Names not in
    the list are allowed: ``opengs-fusion edit`` finds them by a query (``edit.registry.ground_targets``)."""
    frame_txt = "world (x right, y forward, z up)" if frame == "world" else "viewer camera (horizontal)"
    system = SYSTEM_PROMPT.format(
        schema=json.dumps(OPERATION_SCHEMA, separators=(",", ":")),
        frame=frame_txt,
        objects=", ".join(object_names) if object_names else "(none yet)",
    )
    return [{"role": "system", "content": system}, {"role": "user", "content": instruction}]


def _number(v: object, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise EditError(f"LLM answer: {where} must be a finite number, got {v!r}")
    return float(v)


def _triple(v: object, where: str) -> tuple[float, float, float]:
    if not isinstance(v, list) or len(v) != 3:
        raise EditError(f"LLM answer: {where} must be a list of 3 numbers, got {v!r}")
    a, b, c = (_number(x, f"{where}[{i}]") for i, x in enumerate(v))
    return (a, b, c)


def validate_operations(payload: object, frame: str = "world") -> list[EditOp]:
    """Check an answer against :data:`OPERATION_SCHEMA` and build the ops.

    Raises:
        EditError: naming the first violation (path and reason).
    """
    if not isinstance(payload, dict):
        raise EditError(f"LLM answer: expected a JSON object with 'operations', got {type(payload).__name__}")
    extra = set(payload) - {"operations"}
    if extra:
        raise EditError(f"LLM answer: unexpected keys {sorted(extra)}")
    ops_in = payload.get("operations")
    if not isinstance(ops_in, list) or not ops_in:
        raise EditError("LLM answer: 'operations' must be a non-empty list")
    out: list[EditOp] = []
    for i, o in enumerate(ops_in):
        where = f"operations[{i}]"
        if not isinstance(o, dict):
            raise EditError(f"LLM answer: {where} must be an object")
        bad = set(o) - _ALLOWED
        if bad:
            raise EditError(f"LLM answer: {where} has unexpected keys {sorted(bad)}")
        kind = o.get("op")
        if kind not in KINDS:
            raise EditError(f"LLM answer: {where}.op must be one of {list(KINDS)}, got {kind!r}")
        target = o.get("target")
        if not isinstance(target, str) or not target.strip():
            raise EditError(f"LLM answer: {where}.target must be a non-empty string")
        for k in _REQUIRED[kind]:
            if k not in o:
                raise EditError(f"LLM answer: {where} ({kind}) needs {k!r}")
        kw: dict = {}
        if "vector" in o:
            kw["vector"] = _triple(o["vector"], f"{where}.vector")
        if "angle_deg" in o:
            kw["angle_deg"] = _number(o["angle_deg"], f"{where}.angle_deg")
        if "axis" in o:
            kw["axis"] = _triple(o["axis"], f"{where}.axis")
            if max(abs(x) for x in kw["axis"]) == 0:
                raise EditError(f"LLM answer: {where}.axis must be non-zero")
        if "factors" in o:
            kw["factors"] = _triple(o["factors"], f"{where}.factors")
            if min(kw["factors"]) <= 0:
                raise EditError(f"LLM answer: {where}.factors must be > 0")
        out.append(EditOp(kind, target.strip(), frame=frame, **kw))
    return out


def parse_answer(text: str | None, frame: str = "world") -> list[EditOp]:
    """Answer text -> ops (JSON, optionally inside a ``` fence). Raises EditError if not JSON or invalid."""
    if not text or not text.strip():
        raise EditError("LLM answer is empty")
    t = text.strip()
    fence = re.search(r"```(?:json)?\s*(.*?)```", t, re.S)
    if fence:
        t = fence.group(1).strip()
    try:
        payload = json.loads(t)
    except json.JSONDecodeError as e:
        raise EditError(f"LLM answer is not JSON ({e.msg} at position {e.pos})") from None
    return validate_operations(payload, frame)


class LLMEditor:
    """Asks an OpenAI-compatible chat model for edit operations."""

    def __init__(self, config: LLMEditConfig | None = None, transport: httpx.BaseTransport | None = None) -> None:
        self.config = config or LLMEditConfig()
        self._transport = transport

    def __repr__(self) -> str:
        c = self.config
        return f"LLMEditor(base_url={c.base_url!r}, model={c.model!r}, api_key_env={c.api_key_env!r})"

    def _headers(self) -> dict[str, str]:
        h = {"Content-Type": "application/json"}
        key = os.environ.get(self.config.api_key_env, "") if self.config.api_key_env else ""
        if key:
            h["Authorization"] = f"Bearer {key}"
        return h

    def complete(self, messages: list[dict]) -> str:
        """POST the messages; return the answer text. Raises EditError on HTTP/transport failure."""
        c = self.config
        url = c.base_url.rstrip("/") + "/chat/completions"
        body = {"model": c.model, "messages": messages, "temperature": c.temperature, "max_tokens": c.max_tokens,
                "response_format": {"type": "json_object"}}
        try:
            with httpx.Client(timeout=c.timeout, transport=self._transport) as client:
                resp = client.post(url, json=body, headers=self._headers())
        except httpx.TimeoutException as e:
            raise EditError(f"LLM endpoint {url} timed out ({type(e).__name__})") from None
        except httpx.HTTPError as e:
            raise EditError(f"LLM endpoint {url} unreachable ({type(e).__name__})") from None
        if resp.status_code >= 400:
            raise EditError(f"LLM endpoint {url} answered HTTP {resp.status_code}") from None
        try:
            content = resp.json()["choices"][0]["message"]["content"]
        except (ValueError, KeyError, IndexError, TypeError):
            raise EditError(f"LLM endpoint {url} did not return a chat completion") from None
        if isinstance(content, list):
            content = " ".join(str(p.get("text", "")) for p in content if isinstance(p, dict))
        log.debug("LLM answered %d characters", len(content or ""))
        return str(content or "")

    def parse(self, instruction: str, object_names: list[str], frame: str = "world") -> list[EditOp]:
        """Instruction -> validated ops. Raises EditError (unreachable endpoint, non-JSON or invalid answer)."""
        return parse_answer(self.complete(build_messages(instruction, object_names, frame)), frame)
