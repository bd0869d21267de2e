"""A real loopback HTTP server standing in for an OpenAI-compatible MLLM endpoint (tests only).

It binds 127.0.0.1 on port 0 in a background thread, answers ``POST .../chat/completions`` from a script of
responses (status, answer text or raw body, delay), records every request (path, headers, JSON body), and stops
itself on context exit. A hanging handler (delay) is released at shutdown.
"""

from __future__ import annotations

import dataclasses
import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


@dataclasses.dataclass
class Scripted:
    """One scripted response.

    Attributes:
        status: HTTP status.
        answer: assistant message content (wrapped into a chat-completion body) or None.
        body: raw body instead of a chat completion (bytes), or None.
        delay: seconds to wait before answering (a hanging handler when large).
    """

    status: int = 200
    answer: str | None = None
    body: bytes | None = None
    delay: float = 0.0


@dataclasses.dataclass
class Recorded:
    path: str
    headers: dict[str, str]
    json: object


class MLLMServer:
    """Scripted chat-completions server; the last scripted response repeats when the script runs out."""

    def __init__(self, script: list[Scripted]) -> None:
        if not script:
            raise ValueError("script must contain at least one response")
        self.script = list(script)
        self.requests: list[Recorded] = []
        self._lock = threading.Lock()
        self._release = threading.Event()
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, format: str, *args: object) -> None:  # keep test output quiet
                pass

            def do_POST(self) -> None:  # noqa: N802
                n = int(self.headers.get("Content-Length", "0"))
                raw = self.rfile.read(n)
                try:
                    payload = json.loads(raw)
                except ValueError:
                    payload = None
                with server._lock:
                    server.requests.append(Recorded(self.path, {k: v for k, v in self.headers.items()}, payload))
                    i = len(server.requests) - 1
                    step = server.script[min(i, len(server.script) - 1)]
                if step.delay > 0:
                    server._release.wait(step.delay)
                if step.body is not None:
                    body = step.body
                else:
                    body = json.dumps(
                        {
                            "id": f"chatcmpl-{i}",
                            "object": "chat.completion",
                            "choices": [{"index": 0, "message": {"role": "assistant", "content": step.answer or ""}}],
                        }
                    ).encode()
                try:
                    self.send_response(step.status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)
                except (BrokenPipeError, ConnectionResetError):  # the client timed out and left
                    pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self._thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def __enter__(self) -> MLLMServer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._release.set()
        self.httpd.shutdown()
        self.httpd.server_close()
        self._thread.join(timeout=5)
