"""The ingest endpoint: a WebSocket server (the ``websockets`` library's threaded server) that decodes frames
from other processes into a :class:`~opengs_fusion.ingest.queue.FrameQueue`.

One thread per connection: the client's ``hello`` (with the token, compared with ``hmac.compare_digest``) comes
first, then ``frame`` messages, each answered with an ``ack`` or an ``error`` (the frame is dropped, the connection
stays open). Nothing a client sends stops the server: a wrong token, a corrupt image, a message over the size limit
(closed by websockets with code 1009) or a client that vanishes mid-message is logged (never with the token) and
the mapper goes on with what it had. The wire protocol: :mod:`opengs_fusion.ingest.protocol`,
docs/ingest_protocol.md.
"""

from __future__ import annotations

import dataclasses
import hmac
import logging
import os
import secrets
import threading
import time

from websockets.exceptions import ConnectionClosed, ConnectionClosedOK
from websockets.sync.server import Server, ServerConnection, serve

from opengs_fusion.ingest import protocol as P
from opengs_fusion.ingest.queue import FrameQueue

log = logging.getLogger(__name__)

TOKEN_ENV = "OPENGS_INGEST_TOKEN"
"""Environment variable holding the ingest token (server and client)."""

_WS_LOG = logging.getLogger("opengs_fusion.ingest.websockets")
_WS_LOG.setLevel(logging.WARNING)  # the library logs every connection at INFO; ours are logged by the handler

PATH = "/ingest"
"""The endpoint's WebSocket path (``ws://HOST:PORT/ingest``)."""


@dataclasses.dataclass(frozen=True)
class IngestConfig:
    """Endpoint settings.

    Attributes:
        host: bind address (default 127.0.0.1: local processes only; the token guards every client anyway).
        port: TCP port (assumption: 8765; 0 = any free port, see :attr:`IngestServer.port`).
        token: the secret every client's hello must carry (see :func:`resolve_ingest_token`).
        limits: message size and pixel limits (``protocol.Limits``).
        hello_timeout_s: a connection that sends no hello within this is closed (assumption: 10 s).
    """

    host: str = "127.0.0.1"
    port: int = 8765
    token: str = ""
    limits: P.Limits = dataclasses.field(default_factory=P.Limits)
    hello_timeout_s: float = 10.0


def resolve_ingest_token(explicit: str | None = None) -> tuple[str, bool]:
    """(token, generated): ``explicit``, else ``$OPENGS_INGEST_TOKEN``, else a new ``secrets.token_urlsafe(24)``
    (generated True: the caller prints it once so a client can be given it)."""
    for value in (explicit, os.environ.get(TOKEN_ENV)):
        if value is not None and value.strip():
            return value.strip(), False
    return secrets.token_urlsafe(24), True


class IngestServer:
    """The endpoint; frames go into ``queue``.

    Args:
        queue: where decoded frames go (its counters count received / rejected frames and clients).
        config: bind address, token, limits. An empty token is refused (a server must not take frames from anyone).
    """

    def __init__(self, queue: FrameQueue, config: IngestConfig) -> None:
        if not config.token:
            raise ValueError("the ingest endpoint needs a token (resolve_ingest_token)")
        self.queue = queue
        self.config = config
        self._server: Server | None = None
        self._thread: threading.Thread | None = None
        self._port: int | None = None

    @property
    def port(self) -> int:
        if self._port is None:
            raise RuntimeError("the ingest server is not started")
        return self._port

    @property
    def url(self) -> str:
        """The address a client passes to ``--to`` (``ws://HOST:PORT/ingest``)."""
        host = self.config.host if self.config.host not in ("0.0.0.0", "::", "") else "127.0.0.1"
        host = f"[{host}]" if ":" in host else host
        return f"ws://{host}:{self.port}{PATH}"

    def start(self) -> IngestServer:
        self._server = serve(self._handle, self.config.host, self.config.port,
                             max_size=self.config.limits.max_message_bytes, compression=None,
                             logger=_WS_LOG)
        self._port = int(self._server.socket.getsockname()[1])
        self._thread = threading.Thread(target=self._server.serve_forever, name="ingest", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop accepting, close every connection, then close the queue (the mapper maps what is queued)."""
        if self._server is not None:
            self._server.shutdown()
        if self._thread is not None:
            self._thread.join(10.0)
        self.queue.close()

    # ------------------------------------------------------------------------------------------------------------
    def _handle(self, conn: ServerConnection) -> None:
        peer = _peer(conn)
        path = conn.request.path if conn.request is not None else ""
        if path.split("?")[0] != PATH:
            _send(conn, P.error("bad_message", f"unknown path {path[:60]!r}; the ingest endpoint is {PATH}"))
            conn.close(1008, "unknown path")
            return
        client = self._authenticate(conn, peer)
        if client is None:
            return
        log.info("ingest: client %s (%s) connected", peer, client)
        self.queue.client_joined(+1)
        try:
            self._serve_frames(conn, peer)
        finally:
            self.queue.client_joined(-1)

    def _authenticate(self, conn: ServerConnection, peer: str) -> str | None:
        """Read and check the hello; the client's name, or None after an error reply and a close."""
        try:
            msg = P.unpack(conn.recv(timeout=self.config.hello_timeout_s), self.config.limits)
            token = P.check_hello(msg)
        except TimeoutError:
            log.warning("ingest: client %s sent no hello within %g s: closed", peer, self.config.hello_timeout_s)
            conn.close(1008, "no hello")
            return None
        except ConnectionClosed:
            log.info("ingest: client %s left before its hello", peer)
            return None
        except P.ProtocolError as e:
            log.warning("ingest: refused client %s: %s", peer, e.message)
            _send(conn, P.error(e.code, e.message))
            conn.close(1008, e.code)
            return None
        if not hmac.compare_digest(token.encode("utf-8"), self.config.token.encode("utf-8")):
            log.warning("ingest: refused client %s: wrong token", peer)  # never the token itself
            _send(conn, P.error("auth", "wrong token"))
            conn.close(1008, "wrong token")
            return None
        _send(conn, P.welcome(self.config.limits))
        return str(msg.get("client", "client"))[:80]

    def _serve_frames(self, conn: ServerConnection, peer: str) -> None:
        while True:
            try:
                data = conn.recv()
            except ConnectionClosedOK:
                log.info("ingest: client %s closed the connection", peer)
                return
            except ConnectionClosed as e:
                log.warning("ingest: client %s disconnected (%s); what it sent before is kept", peer,
                            _close_reason(e))
                return
            arrival = time.monotonic()
            reply = self._frame_reply(data, arrival, peer)
            if not _send(conn, reply):
                return

    def _frame_reply(self, data: bytes | str, arrival: float, peer: str) -> dict:
        """Decode, queue and acknowledge one message; an error reply (and a log line) for anything wrong."""
        seq = None
        try:
            msg = P.unpack(data, self.config.limits)
            seq = msg.get("seq") if isinstance(msg.get("seq"), (int, str)) else None
            index = self.queue.next_index()
            frame = P.decode_frame(msg, index, self.config.limits)
            if self.queue.class_names and (frame.instance_mask is None or frame.class_mask is None):
                raise P.ProtocolError("bad_message", "this server maps with label-oracle semantics: every frame "
                                                     "needs its 'instance' and 'class' planes")
            seqname = msg.get("sequence") if isinstance(msg.get("sequence"), str) else None
            queued, dropped = self.queue.put(frame, arrival, seqname)
            return P.ack(seq, index, queued, dropped)
        except P.ProtocolError as e:
            self.queue.reject()
            log.warning("ingest: frame %s from %s refused (%s): %s", seq, peer, e.code, e.message)
            return P.error(e.code, e.message, seq)
        except RuntimeError as e:  # the queue closed: the server is stopping
            return P.error("closed", str(e), seq)
        except Exception as e:  # a bug must not end the connection thread silently: reply and log the traceback
            self.queue.reject()
            log.exception("ingest: frame %s from %s failed", seq, peer)
            return P.error("internal", f"the server could not process the frame ({type(e).__name__})", seq)


def _send(conn: ServerConnection, msg: dict) -> bool:
    try:
        conn.send(P.pack(msg))
        return True
    except ConnectionClosed:
        return False


def _peer(conn: ServerConnection) -> str:
    try:
        host, port = conn.remote_address[:2]
        return f"{host}:{port}"
    except (TypeError, ValueError, OSError):
        return "?"


def _close_reason(e: ConnectionClosed) -> str:
    if e.sent is not None and e.sent.code == 1009:
        return "a message over the size limit: closed with code 1009"
    if e.rcvd is None:
        return "no close frame: the connection dropped, a message in flight is lost"
    return f"code {e.rcvd.code}{' ' + e.rcvd.reason if e.rcvd.reason else ''}"


__all__ = ["TOKEN_ENV", "PATH", "IngestConfig", "IngestServer", "resolve_ingest_token"]
