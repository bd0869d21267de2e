"""Security of the viewer without a browser: real viser servers on port 0, a real WebSocket client, a real loopback
MLLM stand-in.

The judge's endpoint and key variable are fixed at start (no GUI field can change them, a forged judge name is
refused); credentials never show in URLs or errors; user text is escaped before it reaches Markdown; the access
gate refuses other origins, foreign Host names and token-less connections, and the CLI refuses an exposed host
without a token.
"""

from __future__ import annotations

import socket
import urllib.error
import urllib.request

import numpy as np
import pytest
import viser
from mllm_server import MLLMServer, Scripted
from websockets.sync.client import connect

from app.auth import (
    TOKEN_ENV,
    AccessConfig,
    AccessGate,
    exposure_warnings,
    is_loopback,
    resolve_token,
    start_gated_server,
)
from app.markup import escape_code, escape_label, escape_markdown
from app.query_panel import QueryPanel, QueryRequest, make_judge
from opengs_fusion.query import QueryConfig
from opengs_fusion.query.judges.factory import MLLMSettings, judge_choices, redact_text, redact_url
from opengs_fusion.query.judges.openai import OpenAIJudge, build_messages

INJECTION = "zz<img src=x id=pwned onerror=alert(1)>"
TOKEN = "test-token-0123"


# ---------------------------------------------------------------------------------------------------------------
# Escaping and redaction
def test_escape_markdown_leaves_no_markup() -> None:
    out = escape_markdown(INJECTION + "\n# title *bold* [link](http://x) `code` | a |")
    assert "<" not in out and ">" not in out and "\n" not in out
    assert "&lt;img" in out and "\\#" in out and "\\*bold\\*" in out and "\\[link\\]" in out and "\\`" in out
    assert escape_markdown("x" * 50, max_chars=10) == "xxxxxxx\\.\\.\\."
    assert escape_label("a\nb\x00c" + "d" * 200) == ("a b c" + "d" * 200)[:77] + "..."
    assert escape_code("a``b<i>") == "``` a``b<i> ```" and escape_code("x\ny") == "` x y `"


def test_redact_url_strips_credentials_and_secret_parameters() -> None:
    assert redact_url("http://user:pw@h.example:8000/v1?api_key=S3CRET&x=1") == "http://***@h.example:8000/v1?api_key=***&x=1"
    assert redact_url("https://api.openai.com/v1") == "https://api.openai.com/v1"
    msg = redact_text("MLLM endpoint http://a:b@127.0.0.1:9/v1/chat/completions?token=zz refused: HTTP 401")
    assert "a:b" not in msg and "zz" not in msg and "127.0.0.1:9" in msg
    assert MLLMSettings(base_url="http://u:p@host/v1", model="m").describe() == "m at http://***@host/v1"


# ---------------------------------------------------------------------------------------------------------------
# The judge: chosen in the GUI, configured on the command line only
@pytest.fixture()
def panel_server():
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield server
    server.stop()


def _text_inputs(server: viser.ViserServer) -> list:
    # every input handle the GUI holds (viser keeps them in this table; there is no public listing)
    return [h for h in server.gui._gui_input_handle_from_uuid.values() if isinstance(h, viser.GuiTextHandle)]


def test_gui_cannot_change_the_judge_endpoint_or_key_variable(panel_server, monkeypatch) -> None:
    monkeypatch.setenv("OGSF_SEC_TEST_KEY", "configured-key")
    monkeypatch.setenv("OGSF_SEC_OTHER_SECRET", "must-not-leak")
    with MLLMServer([Scripted(200, "2")]) as srv:
        mllm = MLLMSettings(base_url=srv.base_url, model="test-vlm", api_key_env="OGSF_SEC_TEST_KEY", timeout=5.0,
                            max_retries=0)
        panel = QueryPanel(panel_server, lambda: None, None, QueryConfig(), lambda _r: None, mllm)
        assert tuple(panel.judge.options) == ("offline", "openai")
        # no text field holds (or could change) the endpoint, the model or the key variable
        texts = _text_inputs(panel_server)
        assert [t.label for t in texts] == ["Query"]
        shown = panel.judge_md.content
        assert escape_markdown(srv.base_url) in shown and "OGSF_SEC_TEST_KEY" not in shown
        # drive every input of the form with hostile values: the judge is still the configured one
        for t in texts:
            t.value = "http://evil.example/v1 OGSF_SEC_OTHER_SECRET"
        panel.judge.value = "openai"
        panel.mode.value = "adaptive"
        req = panel.request_from_form()
        assert set(vars(req)) == {"text", "mode", "threshold", "judge"}
        judge = make_judge(req, panel.mllm)
        assert isinstance(judge, OpenAIJudge)
        assert (judge.config.base_url, judge.config.model, judge.config.api_key_env) == (
            srv.base_url, "test-vlm", "OGSF_SEC_TEST_KEY")
        images = [np.full((8, 8, 3), i * 40, np.uint8) for i in range(3)]
        assert judge.complete(build_messages("chair", images)) == "2"
        assert len(srv.requests) == 1
        assert srv.requests[0].headers.get("Authorization") == "Bearer configured-key"
        assert "must-not-leak" not in repr(srv.requests[0].headers)
    # a judge name the server was not started with (a forged client message) is refused, not built
    with pytest.raises(ValueError, match="not configured"):
        make_judge(QueryRequest("chair", judge="http://evil.example"), mllm)


def test_without_a_configured_mllm_the_gui_offers_offline_only(panel_server) -> None:
    panel = QueryPanel(panel_server, lambda: None, None, QueryConfig(), lambda _r: None)
    assert tuple(panel.judge.options) == judge_choices(None) == ("offline",)
    with pytest.raises(ValueError, match="not configured"):
        make_judge(QueryRequest("chair", judge="openai"), None)


def test_query_text_is_escaped_in_the_status_panel(panel_server) -> None:
    panel = QueryPanel(panel_server, lambda: None, None, QueryConfig(), lambda _r: None)
    assert panel.submit(QueryRequest(INJECTION, mode="fixed"))
    assert panel.worker.wait(30)
    assert "<img" not in panel.status_md.content and "&lt;img" in panel.status_md.content


# ---------------------------------------------------------------------------------------------------------------
# Access control
def test_resolve_token_requires_one_off_loopback() -> None:
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("::1")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.5")
    assert resolve_token("127.0.0.1", None, False, env={}) is None and exposure_warnings("127.0.0.1", False) == []
    with pytest.raises(ValueError, match="--token"):
        resolve_token("0.0.0.0", None, False, env={})
    assert resolve_token("0.0.0.0", None, False, env={TOKEN_ENV: TOKEN}) == TOKEN
    assert resolve_token("0.0.0.0", TOKEN, False, env={TOKEN_ENV: "other-token-99"}) == TOKEN  # the flag wins
    assert resolve_token("0.0.0.0", None, True, env={}) is None
    warns = exposure_warnings("0.0.0.0", True)
    assert "exposes" in warns[0] and "--no-auth" in warns[1]
    with pytest.raises(ValueError, match="contradicts"):
        resolve_token("0.0.0.0", TOKEN, True, env={})
    with pytest.raises(ValueError, match="8-256"):
        resolve_token("127.0.0.1", "short", False, env={})


@pytest.mark.parametrize("cmd", ["demo", "serve"])
def test_cli_refuses_an_exposed_host_without_a_token(cmd: str, capsys, monkeypatch) -> None:
    from opengs_fusion.cli import main

    monkeypatch.delenv(TOKEN_ENV, raising=False)
    extra = ["--data", ".", "--format", "synthetic"] if cmd == "serve" else []
    assert main([cmd, *extra, "--host", "0.0.0.0", "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "warning: --host 0.0.0.0 exposes" in err and "error:" in err and "--token" in err
    assert "Traceback" not in err


@pytest.fixture()
def gated():
    gate = AccessGate(AccessConfig(token=TOKEN), "127.0.0.1")
    server = start_gated_server(gate, host="127.0.0.1", port=0, verbose=False)
    server.scene.add_box("/secret_box", (1.0, 1.0, 1.0))
    yield gate, server
    server.stop()


def _ws(port: int, headers: dict[str, str], path: str = "") -> str:
    """Open a viser WebSocket with these headers: "open" (and one message received) or the refusal."""
    try:
        with connect(f"ws://127.0.0.1:{port}/{path}", additional_headers=headers, open_timeout=10,
                     subprotocols=["viser-v" + viser.__version__]) as c:  # type: ignore[list-item]
            c.recv(timeout=10)
            return "open"
    except Exception as e:  # InvalidStatus carries the HTTP status of the refusal
        return str(e)


def _raw_upgrade(port: int, headers: dict[str, str]) -> str:
    """Send a WebSocket upgrade request with exactly these headers (Host included); the response's status line."""
    lines = ["GET / HTTP/1.1", "Upgrade: websocket", "Connection: Upgrade", "Sec-WebSocket-Version: 13",
             "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==", f"Sec-WebSocket-Protocol: viser-v{viser.__version__}",
             *(f"{k}: {v}" for k, v in headers.items())]
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        return sock.recv(4096).split(b"\r\n", 1)[0].decode()


def _get(port: int, path: str, headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
    class NoRedirect(urllib.request.HTTPRedirectHandler):
        def redirect_request(self, *a, **k):  # type: ignore[no-untyped-def]
            return None

    req = urllib.request.Request(f"http://127.0.0.1:{port}{path}", headers=headers or {})
    try:
        with urllib.request.build_opener(NoRedirect).open(req, timeout=10) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def test_gate_refuses_other_origins_and_tokenless_connections(gated) -> None:
    gate, server = gated
    port = server.get_port()
    own = {"Origin": f"http://127.0.0.1:{port}"}
    cookie = {"Cookie": f"{gate.cookie_name}={TOKEN}"}
    assert "403" in _ws(port, own)  # no token
    assert "403" in _ws(port, {"Origin": "http://evil.example", **cookie})  # another page in the same browser
    # a DNS-rebinding page (its own origin, a foreign Host name on a loopback bind)
    rebind = f"evil.example:{port}"
    assert "403" in _raw_upgrade(port, {"Host": rebind, "Origin": f"http://{rebind}", **cookie})
    assert "101" in _raw_upgrade(port, {"Host": f"127.0.0.1:{port}", "Origin": f"http://127.0.0.1:{port}", **cookie})
    assert "403" in _raw_upgrade(port, {"Host": f"127.0.0.1:{port}", "Origin": "http://evil.example",
                                        "Cookie": "broken=\"x; " + cookie["Cookie"]})
    assert "403" in _ws(port, own, "?token=wrong-token-000")
    assert server.get_clients() == {}  # refused connections never became clients: no scene, no GUI
    assert _ws(port, {**own, **cookie}) == "open"
    assert _ws(port, {}, f"?token={TOKEN}") == "open"  # a script (no Origin) with the token


def test_page_asks_for_the_token_once_then_sets_a_cookie(gated) -> None:
    gate, server = gated
    port = server.get_port()
    status, _, body = _get(port, "/")
    assert status == 401 and b'id="token"' in body and b"viser" not in body.lower()
    status, _, body = _get(port, "/?token=wrong-token-000")
    assert status == 401 and b"Wrong token" in body
    status, headers, _ = _get(port, f"/?token={TOKEN}")
    assert status == 303 and headers["Location"] == "/"
    cookie = headers["Set-Cookie"]
    assert cookie.startswith(f"{gate.cookie_name}={TOKEN};") and "HttpOnly" in cookie and "SameSite=Strict" in cookie
    status, headers, body = _get(port, "/", {"Cookie": f"{gate.cookie_name}={TOKEN}"})
    assert status == 200 and len(body) > 10_000 and headers["X-Frame-Options"] == "DENY"
    assert _get(port, "/", {"Host": f"evil.example:{port}", "Cookie": f"{gate.cookie_name}={TOKEN}"})[0] == 403


def test_gate_without_token_still_checks_the_origin() -> None:
    gate = AccessGate(AccessConfig(), "127.0.0.1")
    server = start_gated_server(gate, host="127.0.0.1", port=0, verbose=False)
    try:
        port = server.get_port()
        assert _get(port, "/")[0] == 200
        assert "101" in _raw_upgrade(port, {"Host": f"localhost:{port}", "Origin": f"http://localhost:{port}"})
        assert _ws(port, {"Origin": f"http://127.0.0.1:{port}"}) == "open"
        assert "403" in _ws(port, {"Origin": "http://evil.example"})
        assert "403" in _ws(port, {"Origin": "null"})  # sandboxed iframes and file:// pages
    finally:
        server.stop()
