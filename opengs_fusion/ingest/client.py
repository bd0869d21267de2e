"""A small synchronous client of the ingest endpoint, for a robot script::

    from opengs_fusion.ingest.client import IngestClient

    with IngestClient("ws://127.0.0.1:8765/ingest", token) as client:
        for rgb, depth_m, K, T_wc, t in my_camera():          # uint8 [H,W,3], float32 [H,W] m, [3,3], [4,4] or None
            client.send_arrays(rgb, depth_m, K, T_wc, t)

``send`` / ``send_arrays`` wait for the server's reply: an :class:`Ack`, or :class:`IngestRejected` when the
server refused that one frame (the connection stays usable). :class:`IngestError` is everything else (no server,
wrong token, connection lost).
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
from websockets.sync.client import ClientConnection, connect

from opengs_fusion.datasets.base import Frame
from opengs_fusion.ingest import protocol as P
from opengs_fusion.ingest.server import TOKEN_ENV


class IngestError(RuntimeError):
    """The connection failed or was refused (one line: why)."""


class IngestRejected(IngestError):
    """The server refused one frame; ``code`` is the protocol's error code. The connection stays open."""

    def __init__(self, code: str, message: str, seq: object = None) -> None:
        super().__init__(f"frame {seq} refused ({code}): {message}")
        self.code = code
        self.seq = seq


@dataclasses.dataclass(frozen=True)
class Ack:
    """The server took the frame: its server-side ``frame`` index, frames ``queued`` there, frames ``dropped`` so
    far by the server's full queue (all clients)."""

    seq: object
    frame: int
    queued: int
    dropped: int


class IngestClient:
    """Connects, says hello with the token and sends frames.

    Args:
        url: the ``ingest: ws://...`` address the server printed.
        token: the server's token (None: ``$OPENGS_INGEST_TOKEN``).
        depth_scale: raw depth units per metre on the wire (1000 = millimetres; use the dataset's own scale, e.g.
            5000 for the synthetic room, to send its depth unchanged).
        color_format: "png" (lossless) or "jpeg" (smaller). depth_format: "png" or "raw16".
        sequence: a name sent with every frame (shown in the server's summary).
        timeout: seconds to wait for the connection and for each reply (assumption: 30 s).
    Raises:
        IngestError: no server at ``url``, handshake failure, or the hello refused (wrong token, version).
    """

    def __init__(self, url: str, token: str | None = None, *, depth_scale: float = 1000.0,
                 color_format: str = "png", depth_format: str = "png", sequence: str | None = None,
                 timeout: float = 30.0, name: str = "opengs-fusion client") -> None:
        token = token if token is not None else os.environ.get(TOKEN_ENV, "")
        if not token:
            raise IngestError(f"no ingest token: pass one or set {TOKEN_ENV}")
        self.url = url
        self.depth_scale = depth_scale
        self.color_format = color_format
        self.depth_format = depth_format
        self.sequence = sequence
        self.timeout = timeout
        self.sent = 0
        self.welcome: dict = {}
        self._seq = 0
        self._conn = self._connect(url, timeout)
        reply = self._request(P.hello(token, name))
        if reply.get("type") != "welcome":
            self.close()
            raise IngestError(f"{url}: the server refused the connection: {reply.get('message', reply.get('type'))}")
        self.welcome = reply

    @staticmethod
    def _connect(url: str, timeout: float) -> ClientConnection:
        try:
            return connect(url, open_timeout=timeout, max_size=2**20, compression=None)
        except (OSError, InvalidHandshake, InvalidURI, TimeoutError) as e:
            raise IngestError(f"{url}: cannot connect to the ingest endpoint ({e})") from None

    def _request(self, msg: dict) -> dict:
        try:
            self._conn.send(P.pack(msg))
            return P.unpack(self._conn.recv(timeout=self.timeout))
        except TimeoutError:
            raise IngestError(f"{self.url}: no reply within {self.timeout:g} s") from None
        except ConnectionClosed as e:
            why = e.rcvd.reason if e.rcvd is not None and e.rcvd.reason else "connection closed"
            raise IngestError(f"{self.url}: the server closed the connection ({why})") from None
        except P.ProtocolError as e:
            raise IngestError(f"{self.url}: unreadable reply ({e})") from None

    def send(self, frame: Frame) -> Ack:
        """Send one frame (its rgb, depth, K, T_wc or None, timestamp; instance / class masks when present) and
        wait for the reply. Raises IngestRejected when the server refused it, IngestError when the link failed."""
        self._seq += 1
        msg = P.encode_frame(frame, depth_scale=self.depth_scale, color_format=self.color_format,
                             depth_format=self.depth_format, sequence=self.sequence, seq=self._seq)
        return self.send_message(msg)

    def send_arrays(self, rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, T_wc: np.ndarray | None,
                    timestamp: float) -> Ack:
        """:meth:`send` from arrays: rgb uint8 [H, W, 3], depth float32 [H, W] metres (0 = invalid), K [3, 3]
        pixels, T_wc [4, 4] camera-to-world (OpenCV axes, metres) or None (the server tracks), timestamp s."""
        return self.send(Frame(rgb=np.asarray(rgb, np.uint8), depth=np.asarray(depth_m, np.float32),
                               K=np.asarray(K, np.float64), T_wc=None if T_wc is None else np.asarray(T_wc, float),
                               timestamp=float(timestamp)))

    def send_message(self, msg: dict) -> Ack:
        """Send an already encoded ``frame`` message (``protocol.encode_frame``) and wait for the reply."""
        reply = self._request(msg)
        if reply.get("type") == "error":
            raise IngestRejected(str(reply.get("code")), str(reply.get("message")), reply.get("seq"))
        if reply.get("type") != "ack":
            raise IngestError(f"{self.url}: unexpected reply {str(reply.get('type'))[:40]!r}")
        self.sent += 1
        return Ack(reply.get("seq"), int(reply.get("frame", -1)), int(reply.get("queued", 0)),
                   int(reply.get("dropped", 0)))

    def close(self) -> None:
        try:
            self._conn.close()
        except Exception:  # noqa: BLE001 -- closing a dead connection: nothing left to do
            pass

    def __enter__(self) -> IngestClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["IngestClient", "IngestError", "IngestRejected", "Ack"]
