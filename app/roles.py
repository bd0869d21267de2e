"""Read-only viewers and editors: which clients see the edit controls, and whose edits the server accepts.

With an editor token set (``AccessConfig.editor_token``, ``--editor-token``) a client that came in with the viewer
token is read-only: it watches the map and runs queries, and it neither sees nor may use the controls that change
the server's state (pause / resume / step / restart, scale / delete / undo / redo / instructions / the gizmo,
exports, Save). viser's shared GUI (``server.gui``) reaches every client, so those controls are built per client
(``client.gui``, nested in the shared folders) for editor clients only, when they connect; and every such callback
checks the sending client's role on the server (:meth:`Roles.guard`), so a read-only client that sends the GUI
messages anyway is refused. With one role (no editor token) the controls are built once on the shared GUI.

A client's role is read from its WebSocket upgrade request (the token its cookie or ``?token=`` carries, through
``app.auth.AccessGate.role_of``), found in viser's table of live connections (private in viser 1.1.1); a client whose
request cannot be found is read-only (fail closed).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import viser

from app.auth import AccessGate, Role

log = logging.getLogger(__name__)

Builder = Callable[[viser.GuiApi, "viser.ClientHandle | None"], None]
"""Builds a set of edit controls on ``gui``: the shared GUI (client None, one role) or one editor client's GUI."""


class ReadOnlyError(PermissionError):
    """An action that changes the server's state, sent by a read-only client."""


class Roles:
    """The role of every connected client, and the edit controls of the editors.

    Args:
        server: the viewer's viser server.
        gate: its access gate (token -> role).
    """

    def __init__(self, server: viser.ViserServer, gate: AccessGate) -> None:
        self.server = server
        self.gate = gate
        self.split = gate.config.split_roles
        self.refused = 0  # actions refused from read-only clients (tests, logs)
        self._lock = threading.Lock()
        self._roles: dict[int, Role] = {}
        self._builders: list[Builder] = []
        self._editor_hooks: list[Callable[[viser.ClientHandle], None]] = []
        if self.split:
            server.on_client_connect(self._on_connect)
            server.on_client_disconnect(self._on_disconnect)

    # ------------------------------------------------------------------------------------------------------------
    def role(self, client_id: int | None) -> Role:
        """The role of a client; "editor" with one role, and for ``client_id`` None (a call from server code, not
        from a browser)."""
        if not self.split or client_id is None:
            return "editor"
        with self._lock:
            return self._roles.get(int(client_id), "viewer")

    def is_editor(self, client_id: int | None) -> bool:
        return self.role(client_id) == "editor"

    def require_editor(self, client_id: int | None, what: str) -> None:
        """Raise :class:`ReadOnlyError` when ``client_id`` may not ``what`` (e.g. "delete objects")."""
        if not self.is_editor(client_id):
            with self._lock:
                self.refused += 1
            raise ReadOnlyError(f"read-only viewer: {what} needs the editor token")

    def guard(self, what: str, fn: Callable[[object], None]) -> Callable[[object], None]:
        """A GUI callback running ``fn(event)`` only for an editor client; a read-only client's event is refused,
        logged and notified to that client."""

        def callback(event: object) -> None:
            client_id = getattr(event, "client_id", None)
            try:
                self.require_editor(client_id, what)
            except ReadOnlyError as e:
                log.warning("refused from client %s: %s", client_id, e)
                self._notify(getattr(event, "client", None), str(e))
                return
            fn(event)

        return callback

    def editor_controls(self, builder: Builder) -> None:
        """Build a set of edit controls: once on the shared GUI with one role; else on the GUI of every editor
        client, now and when one connects."""
        if not self.split:
            builder(self.server.gui, None)
            return
        with self._lock:
            self._builders.append(builder)
            editors = [c for cid, c in self.server.get_clients().items() if self._roles.get(cid) == "editor"]
        for client in editors:
            self._build(builder, client)

    def on_editor_connect(self, hook: Callable[[viser.ClientHandle], None]) -> None:
        """Call ``hook(client)`` for each editor client that connects from now on (split roles only)."""
        with self._lock:
            self._editor_hooks.append(hook)

    def editor_clients(self) -> list[viser.ClientHandle]:
        """The connected editor clients (split roles; empty with one role, where the shared GUI serves all)."""
        if not self.split:
            return []
        with self._lock:
            roles = dict(self._roles)
        return [c for cid, c in self.server.get_clients().items() if roles.get(cid) == "editor"]

    # ------------------------------------------------------------------------------------------------------------
    def _role_from_connection(self, client_id: int) -> Role:
        conns = getattr(getattr(self.server, "_websock_server", None), "_live_connections", None)
        conn = conns.get(client_id) if isinstance(conns, dict) else None
        request = getattr(conn, "request", None)
        role = self.gate.role_of(request) if request is not None else None
        return role or "viewer"

    def _on_connect(self, client: viser.ClientHandle) -> None:
        role = self._role_from_connection(client.client_id)
        with self._lock:
            self._roles[client.client_id] = role
            builders = list(self._builders) if role == "editor" else []
            hooks = list(self._editor_hooks) if role == "editor" else []
        log.info("client %s connected as %s", client.client_id, role)
        for b in builders:
            self._build(b, client)
        for h in hooks:
            try:
                h(client)
            except Exception:  # one client's scene: logged, the others go on
                log.exception("editor connect hook failed for client %s", client.client_id)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            self._roles.pop(client.client_id, None)

    def _build(self, builder: Builder, client: viser.ClientHandle) -> None:
        try:
            builder(client.gui, client)
        except Exception:  # a client that left while its controls were built
            log.warning("edit controls for client %s failed", client.client_id, exc_info=True)

    @staticmethod
    def _notify(client: viser.ClientHandle | None, msg: str) -> None:
        if client is None:
            return
        try:
            client.add_notification("not allowed", msg, auto_close_seconds=6.0, color="yellow")
        except Exception:  # the client left meanwhile
            log.debug("notification failed", exc_info=True)


__all__ = ["Builder", "ReadOnlyError", "Roles"]
