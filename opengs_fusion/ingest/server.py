"""The ingest endpoint: a WebSocket server (the ``websockets`` library's threaded server) that decodes frames
from other processes into a :class:`~opengs_fusion.ingest.queue.FrameQueue`.

One thread per connection receives: the client's ``hello`` (with the token, compared with ``hmac.compare_digest``)
comes first, then ``frame`` messages, each answered with an ``ack`` or an ``error`` (the frame is dropped, the
connection stays open). Unless ``IngestConfig.decode_threads`` is 0, frames are decoded on a small server-wide
thread pool (Pillow and zlib release the GIL), so the frames a pipelining client has in flight are decoded at once
on several cores; a per-connection reply thread queues them and sends the replies in arrival order, so the queue
sees the camera's order, a client that waits for each ack (window 1) works as before, and a client that does not
read its replies blocks only its own reply thread. Nothing a client sends stops the server: a wrong token, a
corrupt image, a message over the size limit (closed by websockets with code 1009) or a client that vanishes
mid-message is logged (never with the token) and the mapper goes on with what it had. The wire protocol:
:mod:`opengs_fusion.ingest.protocol`, docs/ingest_protocol.md.
"""

from __future__ import annotations

import dataclasses
import hmac
import logging
import os
import secrets
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from queue import SimpleQueue

from websockets.exceptions import ConnectionClosed, ConnectionClosedOK
from websockets.sync.server import Server, ServerConnection, serve

from opengs_fusion.datasets.base import Frame
from opengs_fusion.ingest import protocol as P
from opengs_fusion.ingest.queue import FrameQueue

log = logging.getLogger(__name__)

TOKEN_ENV = "OPENGS_INGEST_TOKEN"
"""Environment variable holding the ingest token (server and client)."""

_WS_LOG = logging.getLogger("opengs_fusion.ingest.websockets")
_WS_LOG.setLevel(logging.WARNING)  # the library logs every connection at INFO; ours are logged by the handler

PATH = "/ingest"
"""The endpoint's WebSocket path (``ws://HOST:PORT/ingest``)."""

DEFAULT_DECODE_THREADS: int = min(4, os.cpu_count() or 1)
"""Decode threads of an endpoint by default (:attr:`IngestConfig.decode_threads`)."""


@dataclasses.dataclass(frozen=True)
class IngestConfig:
    """Endpoint settings.

    Attributes:
        host: bind address (default 127.0.0.1: local processes only; the token guards every client anyway).
        port: TCP port (assumption: 8765; 0 = any free port, see :attr:`IngestServer.port`).
        token: the secret every client's hello must carry (see :func:`resolve_ingest_token`).
        limits: message size and pixel limits (``protocol.Limits``).
        hello_timeout_s: a connection that sends no hello within this is closed (assumption: 10 s).
        decode_threads: threads decoding frames, shared by all connections, so a pipelining client's frames are
            decoded at once (``serve --ingest-decode-threads``; assumption: the CPU count, at most 4: decoding is
            the endpoint's cost, and on 2 free cores two threads accept 1.6-1.9 times the frames of one, see
            docs/decisions.md). 0: each connection decodes its frames in its own thread, one at a time.
        decode_window: with a pool, frames of one connection received and not yet answered, at most (assumption:
            twice the decode threads, at least 2; beyond it the server stops reading that connection, so its memory
            is bounded and TCP slows the client down).
    """

    host: str = "127.0.0.1"
    port: int = 8765
    token: str = ""
    limits: P.Limits = dataclasses.field(default_factory=P.Limits)
    hello_timeout_s: float = 10.0
    decode_threads: int = DEFAULT_DECODE_THREADS
    decode_window: int | None = None

    def __post_init__(self) -> None:
        if self.decode_threads < 0:
            raise ValueError(f"decode_threads must be >= 0, got {self.decode_threads}")
        if self.decode_window is not None and self.decode_window < 1:
            raise ValueError(f"decode_window must be >= 1 or None, got {self.decode_window}")

    @property
    def window(self) -> int:
        """Frames of one connection in flight on the server (see ``decode_window``)."""
        if self.decode_window is not None:
            return self.decode_window
        return max(2, 2 * self.decode_threads)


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
        self._pool: ThreadPoolExecutor | None = None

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
        if self.config.decode_threads > 0:
            self._pool = ThreadPoolExecutor(self.config.decode_threads, thread_name_prefix="ingest-decode")
        self._server = serve(self._handle, self.config.host, self.config.port,
                             max_size=self.config.limits.max_message_bytes, compression=None,
                             logger=_WS_LOG)
        self._port = int(self._server.socket.getsockname()[1])
        self._thread = threading.Thread(target=self._server.serve_forever, name="ingest", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop accepting, finish the frames being decoded, then close the queue (the mapper maps what is queued;
        a frame that comes later is answered with a ``closed`` error)."""
        if self._server is not None:
            self._server.shutdown()
        if self._thread is not None:
            self._thread.join(10.0)
        if self._pool is not None:
            self._pool.shutdown(wait=True)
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
        """Receive frames until the client leaves. With a decode pool, the frames received go to the pool in
        arrival order and a reply thread queues and answers them in that order; at most ``config.window`` are
        unanswered (the next message is not read before a slot frees)."""
        if self._pool is None:
            while True:
                data = self._recv(conn, peer)
                if data is None:
                    return
                arrival = time.monotonic()
                if not _send(conn, self._finish(self._start(data, peer), arrival, peer)):
                    return
        pending: SimpleQueue[tuple[Future[_Decoded], float] | None] = SimpleQueue()
        slots = threading.Semaphore(self.config.window)
        replier = threading.Thread(target=self._reply_loop, args=(conn, peer, pending, slots),
                                   name=f"ingest-reply {peer}", daemon=True)
        replier.start()
        try:
            while True:
                slots.acquire()
                data = self._recv(conn, peer)
                if data is None:
                    slots.release()
                    return
                arrival = time.monotonic()
                pending.put((self._submit(data, peer), arrival))
        finally:
            pending.put(None)  # the reply thread answers (queues) what was received, then ends
            replier.join()

    def _recv(self, conn: ServerConnection, peer: str) -> bytes | str | None:
        """The next message, or None when the client left (logged)."""
        try:
            return conn.recv()
        except ConnectionClosedOK:
            log.info("ingest: client %s closed the connection", peer)
        except ConnectionClosed as e:
            log.warning("ingest: client %s disconnected (%s); what it sent before is kept", peer, _close_reason(e))
        return None

    def _submit(self, data: bytes | str, peer: str) -> Future[_Decoded]:
        """Parse the message and reserve its frame index here (arrival order); decode it on the pool."""
        started = self._start(data, peer)
        if started.reply is not None:
            return _done(started)
        assert self._pool is not None  # only the pool path submits
        try:
            return self._pool.submit(self._decode, started, peer)
        except RuntimeError:  # the pool is shut down: the server is stopping
            return _done(_Decoded(started.seq, reply=P.error("closed", "the server is stopping", started.seq)))

    def _reply_loop(self, conn: ServerConnection, peer: str,
                    pending: SimpleQueue[tuple[Future[_Decoded], float] | None],
                    slots: threading.Semaphore) -> None:
        """Queue and answer the received frames in arrival order until the end marker; after a failed send the
        rest is still queued (the client left; what it sent is kept), not answered."""
        alive = True
        while True:
            item = pending.get()
            if item is None:
                return
            future, arrival = item
            try:
                reply = self._finish(future.result(), arrival, peer)
                alive = alive and _send(conn, reply)
            finally:
                slots.release()

    def _start(self, data: bytes | str, peer: str) -> _Decoded:
        """Unpack one message and reserve its frame index (in the receiving thread: the index follows arrival
        order); an error reply for a message that is not a msgpack map."""
        try:
            msg = P.unpack(data, self.config.limits)
        except P.ProtocolError as e:
            return _Decoded(None, reply=self._refused(None, e, peer))
        seq = msg.get("seq") if isinstance(msg.get("seq"), (int, str)) else None
        return _Decoded(seq, msg=msg, index=self.queue.next_index())

    def _decode(self, started: _Decoded, peer: str) -> _Decoded:
        """Decode and validate one unpacked message (any thread); the frame, or the error reply."""
        seq = started.seq
        try:
            assert started.msg is not None
            frame = P.decode_frame(started.msg, started.index, self.config.limits)
            if self.queue.class_names and (frame.instance_mask is None or frame.class_mask is None):
                raise P.ProtocolError("bad_message", "this server maps with label-oracle semantics: every frame "
                                                     "needs its 'instance' and 'class' planes")
            seqname = started.msg.get("sequence") if isinstance(started.msg.get("sequence"), str) else None
            return _Decoded(seq, frame=frame, sequence=seqname)
        except P.ProtocolError as e:
            return _Decoded(seq, reply=self._refused(seq, e, peer))
        except Exception as e:  # a bug must not end the connection silently: reply and log the traceback
            return _Decoded(seq, reply=self._internal(seq, e, peer, "failed"))

    def _internal(self, seq: object, e: Exception, peer: str, what: str) -> dict:
        """The reply to a frame a bug stopped (counted as rejected; the traceback logged)."""
        self.queue.reject()
        log.exception("ingest: frame %s from %s %s", seq, peer, what)
        return P.error("internal", f"the server could not process the frame ({type(e).__name__})", seq)

    def _refused(self, seq: object, e: P.ProtocolError, peer: str) -> dict:
        self.queue.reject()
        log.warning("ingest: frame %s from %s refused (%s): %s", seq, peer, e.code, e.message)
        return P.error(e.code, e.message, seq)

    def _finish(self, d: _Decoded, arrival: float, peer: str) -> dict:
        """Queue a decoded frame (decoding it first when it was not: the inline path); its ack, or the error."""
        if d.reply is None and d.frame is None:
            d = self._decode(d, peer)
        if d.reply is not None:
            return d.reply
        assert d.frame is not None
        try:
            queued, dropped = self.queue.put(d.frame, arrival, d.sequence)
        except RuntimeError as e:  # the queue closed: the server is stopping
            return P.error("closed", str(e), d.seq)
        except Exception as e:  # a bug must not end the connection (or its reply thread) silently
            return self._internal(d.seq, e, peer, "could not be queued")
        return P.ack(d.seq, d.frame.index, queued, dropped)


@dataclasses.dataclass
class _Decoded:
    """One frame message on its way: unpacked (``msg``, ``index``), then decoded (``frame``, ``sequence``) or
    refused (``reply``: the error to send)."""

    seq: object
    msg: dict | None = None
    index: int = -1
    frame: Frame | None = None
    sequence: str | None = None
    reply: dict | None = None


def _done(d: _Decoded) -> Future[_Decoded]:
    f: Future[_Decoded] = Future()
    f.set_result(d)
    return f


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


__all__ = ["TOKEN_ENV", "PATH", "DEFAULT_DECODE_THREADS", "IngestConfig", "IngestServer", "resolve_ingest_token"]
