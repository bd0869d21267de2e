"""Access control of the viewer: who may load the page and open its WebSocket.

viser 1.x serves its page and its WebSocket on one port through ``websockets.asyncio.server.serve``, passing its
own ``process_request`` hook (static files for plain HTTP, ``None`` for upgrade requests). It has no public hook on
the HTTP request, so :func:`start_gated_server` wraps that one argument while the server starts (a lock-guarded,
start-only substitution of ``serve``; it fails closed when viser stops calling it). Every HTTP request and every
WebSocket upgrade then passes :class:`AccessGate` first:

- **Host**: on a loopback bind only loopback names are accepted (a DNS-rebinding page gets 403).
- **Origin** (browsers always send it on WebSocket upgrades): must be the page's own origin, ``http(s)://<Host>``,
  or one of ``AccessConfig.allowed_origins``; another page open in the same browser cannot drive the server.
  Requests without Origin (non-browser clients) pass this check.
- **Token** (when one is set): the page asks for it once (a small form); a valid ``?token=`` sets an HttpOnly,
  SameSite=Strict cookie and redirects to the bare URL. Upgrades need the cookie (or ``?token=`` on the WebSocket
  URL, for scripts). Without it: 401 for pages, 403 for upgrades, i.e. no scene and no GUI.
- **Role** (:meth:`AccessGate.role_of`): the viewer token (``--viewer-token``) and the editor token
  (``--editor-token``) both open the page; with an editor token set, viewer-token clients are read-only (watch,
  query) and ``app.roles.Roles`` gives the edit controls, and the right to use them, to editor clients only. With
  one token or none every client is an editor (one role, as before roles existed).
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import http
import ipaddress
import os
import re
import threading
import urllib.parse
from collections.abc import Callable, Mapping
from http.cookies import SimpleCookie
from typing import Literal

import viser
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

TOKEN_ENV = "OPENGS_VIEWER_TOKEN"
EDITOR_TOKEN_ENV = "OPENGS_EDITOR_TOKEN"
Role = Literal["viewer", "editor"]
LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
TOKEN_RE = re.compile(r"[A-Za-z0-9._~-]{8,256}")  # URL- and cookie-safe; secrets.token_urlsafe() output fits
_START_LOCK = threading.Lock()

_LOGIN_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>OpenGS-Fusion: access token</title></head>
<body style="font-family: sans-serif; max-width: 28em; margin: 4em auto">
<h1>OpenGS-Fusion viewer</h1>
<p>This server needs an access token (<code>--viewer-token</code> / <code>OPENGS_VIEWER_TOKEN</code> to watch,
<code>--editor-token</code> / <code>OPENGS_EDITOR_TOKEN</code> to edit, where it runs).</p>
<p id="message">{message}</p>
<form method="get" action="/"><input id="token" name="token" type="password" autofocus autocomplete="off">
<button id="submit" type="submit">Open</button></form></body></html>
"""


@dataclasses.dataclass(frozen=True)
class AccessConfig:
    """Who may connect.

    Attributes:
        token: the viewer token, a shared secret a browser must present (None: none needed; assumption: fine on a
            loopback bind, required elsewhere unless ``--no-auth``, see :func:`resolve_tokens`). Its clients are
            editors too while no ``editor_token`` is set (one role).
        allowed_origins: extra WebSocket origins accepted besides the page's own (e.g. "https://lab.example" behind
            a reverse proxy); default none.
        editor_token: the editor token (default None: one role). When set, it is the only way to edit, delete,
            restart, export and save; ``token`` then gives read-only clients (watch, query).
    """

    token: str | None = None
    allowed_origins: tuple[str, ...] = ()
    editor_token: str | None = None

    @property
    def split_roles(self) -> bool:
        """True when read-only viewers and editors are told apart (an editor token is set)."""
        return self.editor_token is not None

    @property
    def needs_token(self) -> bool:
        """True when a page must present a token to get in (either token set)."""
        return self.token is not None or self.editor_token is not None


def is_loopback(host: str) -> bool:
    """True for a bind address or host name that only this machine can reach (127.0.0.0/8, ::1, localhost)."""
    h = host.strip().strip("[]").lower()
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def exposure_warnings(host: str, no_auth: bool) -> list[str]:
    """The warnings to print before serving on ``host`` (none for a loopback bind)."""
    if is_loopback(host):
        return []
    out = [f"warning: --host {host} exposes the viewer (scene, queries, edits, exports) to every machine that can "
           "reach this port; see SECURITY.md"]
    if no_auth:
        out.append("warning: --no-auth: anyone who can reach this port can view and edit the map")
    return out


def resolve_token(host: str, token: str | None, no_auth: bool, env: Mapping[str, str] | None = None) -> str | None:
    """The viewer token the server requires: ``--token``, else the ``OPENGS_VIEWER_TOKEN`` variable, else None
    (:func:`resolve_tokens` without an editor token)."""
    return resolve_tokens(host, token, None, no_auth, env={TOKEN_ENV: "", **(os.environ if env is None else env),
                                                             EDITOR_TOKEN_ENV: ""})[0]


def _check_token(tok: str, flag: str) -> None:
    if not TOKEN_RE.fullmatch(tok):
        raise ValueError(f"the {flag} must be 8-256 characters of A-Z a-z 0-9 . _ ~ - "
                         "(e.g. python -c 'import secrets; print(secrets.token_urlsafe(24))')")


def resolve_tokens(
    host: str, token: str | None, editor_token: str | None, no_auth: bool, env: Mapping[str, str] | None = None
) -> tuple[str | None, str | None]:
    """(viewer token, editor token): ``--viewer-token`` else ``OPENGS_VIEWER_TOKEN``, ``--editor-token`` else
    ``OPENGS_EDITOR_TOKEN``; None where neither is given.

    Raises:
        ValueError: a non-loopback ``host`` without any token and without ``no_auth``, ``no_auth`` with a token, a
            token outside ``TOKEN_RE``, or the same value for both tokens (the roles would be one).
    """
    env = os.environ if env is None else env
    tok = (token or env.get(TOKEN_ENV, "") or "").strip() or None
    etok = (editor_token or env.get(EDITOR_TOKEN_ENV, "") or "").strip() or None
    if no_auth and (tok is not None or etok is not None):
        raise ValueError(f"--no-auth contradicts --viewer-token / {TOKEN_ENV} and --editor-token / "
                         f"{EDITOR_TOKEN_ENV}: choose one")
    if tok is not None:
        _check_token(tok, "viewer token")
    if etok is not None:
        _check_token(etok, "editor token")
        if tok is not None and hmac.compare_digest(tok.encode(), etok.encode()):
            raise ValueError("the viewer token and the editor token must differ")
    if tok is None and etok is None and not no_auth and not is_loopback(host):
        raise ValueError(f"--host {host} is reachable from other machines: set --viewer-token (alias --token, or "
                         f"{TOKEN_ENV}) and/or --editor-token (or {EDITOR_TOKEN_ENV}), or pass --no-auth to serve "
                         "without one")
    return tok, etok


def _header(request: Request, name: str) -> str | None:
    """The one value of header ``name``; None when absent; "" (never valid) when it is repeated."""
    values = request.headers.get_all(name)
    if not values:
        return None
    return values[0] if len(values) == 1 else ""


def _hostname(host_header: str) -> str:
    try:
        return (urllib.parse.urlsplit("//" + host_header).hostname or "").lower()
    except ValueError:
        return ""


class AccessGate:
    """The checks run on each HTTP request and WebSocket upgrade (see the module docstring).

    Args:
        config: token and extra origins.
        bind_host: the address the server binds (a loopback bind accepts only loopback Host names).
    """

    def __init__(self, config: AccessConfig, bind_host: str) -> None:
        self.config = config
        self.loopback_only = is_loopback(bind_host)
        self.rejected = 0  # requests refused (tests and logs)
        tok = f"{config.token or ''}\n{config.editor_token or ''}"
        # one cookie name per token pair: servers on other ports of the same host keep their own cookies apart
        self.cookie_name = "opengs_token_" + hashlib.sha256(tok.encode()).hexdigest()[:10]

    # ------------------------------------------------------------------------------------------------------------
    def _presented(self, request: Request) -> list[str]:
        """The tokens a request carries: its ``?token=`` and its cookie (either may be absent)."""
        out = [urllib.parse.parse_qs(urllib.parse.urlsplit(request.path).query).get("token", [""])[0]]
        cookie = SimpleCookie()
        try:
            cookie.load("; ".join(request.headers.get_all("Cookie")))
        except Exception:  # a malformed Cookie header is no token
            return out
        morsel = cookie.get(self.cookie_name)
        return out + ([morsel.value] if morsel is not None else [])

    def role_of(self, request: Request) -> Role | None:
        """The role a request's token grants: "editor" (the editor token, or any valid token while roles are not
        split), "viewer" (the viewer token while an editor token is set), None (no valid token: refused)."""
        if not self.config.needs_token:
            return "editor"
        got = [t.encode() for t in self._presented(request) if t]
        etok, vtok = self.config.editor_token, self.config.token
        if etok is not None and any(hmac.compare_digest(g, etok.encode()) for g in got):
            return "editor"
        if vtok is not None and any(hmac.compare_digest(g, vtok.encode()) for g in got):
            return "viewer" if self.config.split_roles else "editor"
        return None

    def _token_ok(self, request: Request) -> bool:
        return self.role_of(request) is not None

    def _host_ok(self, request: Request) -> bool:
        name = _hostname(_header(request, "Host") or "")
        return bool(name) and (not self.loopback_only or name in LOOPBACK_NAMES or is_loopback(name))

    def _origin_ok(self, request: Request) -> bool:
        origin = _header(request, "Origin")
        if origin is None:
            return True  # not a browser page: nothing to forge
        host = _header(request, "Host") or ""
        allowed = {f"http://{host}", f"https://{host}", *self.config.allowed_origins}
        return origin.rstrip("/").lower() in {a.rstrip("/").lower() for a in allowed}

    def check(self, request: Request) -> Response | None:
        """None to let the request through, else the response that refuses it."""
        upgrade = any(v.lower() == "websocket" for v in request.headers.get_all("Upgrade"))
        if not self._host_ok(request):
            return self._refuse(http.HTTPStatus.FORBIDDEN, "host not allowed")
        if upgrade:
            if not self._origin_ok(request):
                return self._refuse(http.HTTPStatus.FORBIDDEN, "origin not allowed")
            if not self._token_ok(request):
                return self._refuse(http.HTTPStatus.FORBIDDEN, "token required")
            return None
        if not self.config.needs_token:
            return None
        query = urllib.parse.parse_qs(urllib.parse.urlsplit(request.path).query)
        if "token" in query:
            if not self._token_ok(request):
                return self._login(http.HTTPStatus.UNAUTHORIZED, "Wrong token.")
            return self._redirect_with_cookie(request)
        if not self._token_ok(request):
            return self._login(http.HTTPStatus.UNAUTHORIZED, "")
        return None

    def wrap(self, inner: Callable[..., Response | None] | None) -> Callable[..., Response | None]:
        """viser's ``process_request`` hook behind this gate (frame-busting headers added to pages it serves)."""

        def process_request(connection: object, request: Request) -> Response | None:
            refused = self.check(request)
            if refused is not None:
                return refused
            resp = inner(connection, request) if inner is not None else None
            if resp is not None:
                resp.headers["X-Frame-Options"] = "DENY"
                resp.headers["Content-Security-Policy"] = "frame-ancestors 'none'"
                resp.headers["Cache-Control"] = "no-store"
            return resp

        return process_request

    # ------------------------------------------------------------------------------------------------------------
    def _refuse(self, status: http.HTTPStatus, why: str) -> Response:
        self.rejected += 1
        body = f"{status.value} {status.phrase}: {why}\n".encode()
        return Response(status.value, status.phrase, Headers({"Content-Type": "text/plain; charset=utf-8",
                                                              "Content-Length": str(len(body))}), body)

    def _login(self, status: http.HTTPStatus, message: str) -> Response:
        self.rejected += 1
        body = _LOGIN_PAGE.replace("{message}", message).encode()
        return Response(status.value, status.phrase, Headers({
            "Content-Type": "text/html; charset=utf-8", "Content-Length": str(len(body)), "Cache-Control": "no-store",
            "X-Frame-Options": "DENY", "Content-Security-Policy": "frame-ancestors 'none'",
        }), body)

    def _redirect_with_cookie(self, request: Request) -> Response:
        path = urllib.parse.urlsplit(request.path).path or "/"
        token = self._presented(request)[0]  # the ?token= just checked (either role's)
        cookie = f"{self.cookie_name}={token}; Path=/; HttpOnly; SameSite=Strict"
        return Response(http.HTTPStatus.SEE_OTHER.value, "See Other", Headers({
            "Location": path if path.startswith("/") and not path.startswith("//") else "/",
            "Set-Cookie": cookie, "Content-Length": "0", "Cache-Control": "no-store",
        }), b"")


def start_gated_server(gate: AccessGate, **kwargs: object) -> viser.ViserServer:
    """``viser.ViserServer(**kwargs)`` with ``gate`` in front of every request it serves.

    Raises:
        RuntimeError: viser did not start its server through ``websockets.asyncio.server.serve`` (an incompatible
            viser: refuse to serve ungated).
    """
    import websockets.asyncio.server as ws_server

    original = ws_server.serve
    calls: list[int] = []

    def gated_serve(*args: object, **kw: object) -> object:
        kw["process_request"] = gate.wrap(kw.get("process_request"))  # type: ignore[arg-type]
        calls.append(1)
        return original(*args, **kw)  # type: ignore[arg-type]

    with _START_LOCK:
        ws_server.serve = gated_serve  # type: ignore[assignment,misc]
        try:
            server = viser.ViserServer(**kwargs)  # type: ignore[arg-type]
        finally:
            ws_server.serve = original  # type: ignore[misc]
    if not calls:
        server.stop()
        raise RuntimeError("this viser version starts its server differently: the access gate could not be installed")
    return server


__all__ = ["EDITOR_TOKEN_ENV", "AccessConfig", "AccessGate", "LOOPBACK_NAMES", "Role", "TOKEN_ENV", "TOKEN_RE",
           "exposure_warnings", "is_loopback", "resolve_token", "resolve_tokens", "start_gated_server"]
