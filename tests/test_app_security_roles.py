"""Read-only viewers next to editors (issue 15): a viewer token for watching and querying, an editor token for
edits, deletes, restarts, exports and saves.

The token rules and the gate's role decision are checked directly; then a viewer started with both tokens maps a
small synthetic room, an object is put into its registry, and real headless Chromium pages log in with each token
(the read-only page on ``127.0.0.1``, the editor page on ``localhost``: one browser profile, one cookie per host).
The read-only page shows the map and the query form but no edit, delete, restart, export or save control and no
gizmo; a websocket client holding the viewer token that sends the GUI messages of a delete anyway is refused by the
server, and the object stays in the map, while the same messages from an editor's connection delete it.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

import msgspec
import numpy as np
import pytest
import viser
from browser_utils import chromium_available, fast_mapper_config, node_names, wait_until
from websockets.datastructures import Headers
from websockets.http11 import Request
from websockets.sync.client import ClientConnection, connect

from app.auth import EDITOR_TOKEN_ENV, TOKEN_ENV, AccessConfig, AccessGate, resolve_tokens
from app.mapping_thread import MappingController
from app.roles import ReadOnlyError, Roles
from app.sources import SourceSpec, open_frames, source_factory
from app.viewer import ViewerApp, ViewerConfig
from opengs_fusion.mapping.mapper import Mapper
from opengs_fusion.query.objects import QueryObject, fit_oriented_box
from opengs_fusion.semantics.factory import build_semantics, class_names_of

VIEWER = "viewer-token-for-watching"
EDITOR = "editor-token-for-editing"
VIEWER_READY = "() => !!(window.__viserMutable && window.__viserMutable.nodeRefFromName)"
EDIT_BUTTONS = ("Pause", "Resume", "Step", "Restart", "Apply scale", "Delete object", "Undo", "Redo",
                "Apply instruction")


def _request(path: str = "/", cookie: str | None = None) -> Request:
    headers = Headers({"Host": "127.0.0.1:8080"})
    if cookie is not None:
        headers["Cookie"] = cookie
    return Request(path, headers)


def test_tokens_from_flags_and_environment() -> None:
    assert resolve_tokens("0.0.0.0", None, None, False, env={TOKEN_ENV: VIEWER, EDITOR_TOKEN_ENV: EDITOR}) == (
        VIEWER, EDITOR)
    assert resolve_tokens("0.0.0.0", None, EDITOR, False, env={}) == (None, EDITOR)  # an editor token alone is enough
    assert resolve_tokens("127.0.0.1", None, None, False, env={}) == (None, None)
    with pytest.raises(ValueError, match="must differ"):
        resolve_tokens("0.0.0.0", VIEWER, VIEWER, False, env={})
    with pytest.raises(ValueError, match="contradicts"):
        resolve_tokens("0.0.0.0", None, EDITOR, True, env={})
    with pytest.raises(ValueError, match="editor token must be 8-256"):
        resolve_tokens("127.0.0.1", None, "short", False, env={})
    with pytest.raises(ValueError, match="--editor-token"):
        resolve_tokens("0.0.0.0", None, None, False, env={})


def test_the_serve_flags_give_the_two_tokens(monkeypatch) -> None:
    import argparse

    from app.commands import add_demo_arguments, security_settings

    monkeypatch.delenv(TOKEN_ENV, raising=False)
    monkeypatch.delenv(EDITOR_TOKEN_ENV, raising=False)
    p = argparse.ArgumentParser()
    add_demo_arguments(p)
    access, _ = security_settings(p.parse_args(["--host", "0.0.0.0", "--viewer-token", VIEWER,
                                                "--editor-token", EDITOR]))
    assert (access.token, access.editor_token, access.split_roles) == (VIEWER, EDITOR, True)
    access, _ = security_settings(p.parse_args(["--host", "0.0.0.0", "--token", VIEWER]))  # the old flag
    assert (access.token, access.editor_token, access.split_roles) == (VIEWER, None, False)
    monkeypatch.setenv(EDITOR_TOKEN_ENV, EDITOR)
    access, _ = security_settings(p.parse_args(["--host", "0.0.0.0"]))
    assert (access.token, access.editor_token) == (None, EDITOR)


def test_the_gate_tells_the_roles_apart() -> None:
    split = AccessGate(AccessConfig(token=VIEWER, editor_token=EDITOR), "127.0.0.1")
    assert split.role_of(_request(f"/?token={EDITOR}")) == "editor"
    assert split.role_of(_request(f"/?token={VIEWER}")) == "viewer"
    assert split.role_of(_request(cookie=f"{split.cookie_name}={VIEWER}")) == "viewer"
    assert split.role_of(_request(cookie=f"{split.cookie_name}={EDITOR}")) == "editor"
    assert split.role_of(_request("/?token=wrong-token-1")) is None and split.role_of(_request()) is None
    assert split.check(_request()) is not None  # no token, no page
    one = AccessGate(AccessConfig(token=VIEWER), "127.0.0.1")  # one token: its holders may do everything
    assert one.role_of(_request(f"/?token={VIEWER}")) == "editor" and one.role_of(_request()) is None
    assert AccessGate(AccessConfig(), "127.0.0.1").role_of(_request()) == "editor"


def test_a_guarded_callback_refuses_a_read_only_client() -> None:
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        roles = Roles(server, AccessGate(AccessConfig(token=VIEWER, editor_token=EDITOR), "127.0.0.1"))
        ran: list[object] = []
        cb = roles.guard("delete objects", ran.append)

        class Event:
            client = None

            def __init__(self, client_id: int | None) -> None:
                self.client_id = client_id

        cb(Event(7))  # a client the server never saw as an editor: read-only
        assert ran == [] and roles.refused == 1
        with pytest.raises(ReadOnlyError, match="needs the editor token"):
            roles.require_editor(7, "delete objects")
        roles._roles[8] = "editor"
        cb(Event(8))
        cb(Event(None))  # server code, not a browser
        assert len(ran) == 2
        assert Roles(server, AccessGate(AccessConfig(token=VIEWER), "127.0.0.1")).is_editor(7)  # one role
    finally:
        server.stop()


# ---------------------------------------------------------------------------------------------------------------
# Real browsers


@pytest.fixture(scope="module")
def viewer():
    spec = SourceSpec(synthetic=dict(width=160, height=120, num_frames=12))
    src = open_frames(spec)
    ext = build_semantics("oracle", class_names_of(src))
    cfg = fast_mapper_config()
    ctl = MappingController(source_factory(spec), lambda: Mapper(cfg, ext), first_source=src)
    vcfg = ViewerConfig(port=0, update_hz=2.0, access=AccessConfig(token=VIEWER, editor_token=EDITOR))
    app = ViewerApp(ctl, ext.text_encoder, vcfg).start()
    ctl.wait_for(lambda s: s.state == "done", 300)
    assert app.wait_shown(60), "the viewer never showed the mapped room"  # else its first tick clears the object
    g = ctl.hybrid_map.snapshot(semantics=False, keyframes=False).gaussians
    obj = QueryObject(id=0, query="thing", gaussian_ids=g.ids[:40], voxel_ids=np.unique(g.voxel_ids[:40]),
                      box=fit_oriented_box(g.means[:40]), score=1.0, threshold=0.5, threshold_source="fixed")
    with app.lock:
        (oid,) = app.editor().replace_objects([obj])
        app.objects.sync()
    app.objects.select(oid)
    yield app
    app.stop()


def _open(browser, url: str, token: str):  # type: ignore[no-untyped-def]
    page = browser.new_page()
    page.goto(f"{url}/?token={token}")
    wait_until(lambda: page.evaluate(VIEWER_READY), 60, "the viser client")
    return page


def _buttons(page) -> set[str]:  # type: ignore[no-untyped-def]
    return set(page.evaluate("() => [...document.querySelectorAll('button')].map(b => b.textContent.trim())"))


def _client_by_role(app: ViewerApp, role: str, known: set[int]) -> viser.ClientHandle:
    def find() -> viser.ClientHandle | None:
        for cid, c in app.server.get_clients().items():
            if cid not in known and app.roles.role(cid) == role:
                return c
        return None

    return wait_until(find, 60, f"a new {role} client")  # type: ignore[return-value]


def _button_uuid(client: viser.ClientHandle, label: str) -> str:
    """The uuid of one client's button (its own per-client GUI)."""
    handles = client.gui._gui_input_handle_from_uuid  # viser 1.1.1's table of a GUI's inputs
    return next(uuid for uuid, h in handles.items() if getattr(h, "label", None) == label)


CAMERA = {"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.0, -3.0, 2.0), "fov": 1.0,
          "near": 0.01, "far": 100.0, "image_height": 600, "image_width": 800, "look_at": (0.0, 0.0, 0.0),
          "up_direction": (0.0, 0.0, 1.0)}


@contextlib.contextmanager
def _ws_client(port: int, token: str) -> Iterator[ClientConnection]:
    """A non-browser client with ``token`` that says where its camera is (viser then counts it as connected)."""
    with connect(f"ws://127.0.0.1:{port}/?token={token}", subprotocols=["viser-v" + viser.__version__],
                 max_size=None, open_timeout=10) as ws:  # type: ignore[list-item]
        ws.send(msgspec.msgpack.encode(CAMERA))
        yield ws


def _click(ws: ClientConnection, uuid: str) -> None:
    """The GUI message of a button click for ``uuid``, as a modified page could send it."""
    ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": True}}))


def _send_gui_click(port: int, token: str, uuid: str) -> None:
    """Connect with ``token`` and send a button click for ``uuid``."""
    with _ws_client(port, token) as ws:
        time.sleep(1.0)
        _click(ws, uuid)
        time.sleep(2.0)


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.skipif(not chromium_available(), reason="needs /usr/bin/chromium and playwright-python")
def test_a_read_only_client_sees_no_edit_controls_and_cannot_delete(viewer: ViewerApp, browser) -> None:
    oid = viewer.objects.selected
    ids = viewer.objects.objects[oid].ids
    n_before = len(viewer.current_map().capture_rows(ids).ids)
    known = set(viewer.server.get_clients())
    ro = _open(browser, f"http://127.0.0.1:{viewer.port}", VIEWER)
    ro_client = _client_by_role(viewer, "viewer", known)
    ed = _open(browser, f"http://localhost:{viewer.port}", EDITOR)
    ed_client = _client_by_role(viewer, "editor", known | {ro_client.client_id})
    try:
        # the editor page has the controls and the gizmo (the check below is not vacuous) ...
        wait_until(lambda: set(EDIT_BUTTONS) <= _buttons(ed), 60, "the editor's controls")
        wait_until(lambda: node_names(ed, "/gizmo"), 60, "the editor's gizmo")
        assert ed.get_by_text("Export", exact=True).count() == 1
        # ... the read-only page shows the map, the objects and the query form, and none of them
        wait_until(lambda: node_names(ro, f"/objects/{oid}"), 60, "the object in the read-only page")
        assert node_names(ro, "/map/chunk_") and "Run query" in _buttons(ro)
        assert not set(EDIT_BUTTONS) & _buttons(ro) and "Save map now" not in _buttons(ro)
        assert ro.get_by_text("Export", exact=True).count() == 0 and node_names(ro, "/gizmo") == []
        # the GUI messages of a delete from a viewer-token connection: refused, the object stays in the map
        _send_gui_click(viewer.port, VIEWER, _button_uuid(ed_client, "Delete object"))
        assert viewer.objects.commits == 0 and oid in viewer.objects.objects
        assert len(viewer.current_map().capture_rows(ids).ids) == n_before == len(ids)
        assert set(node_names(ro, f"/objects/{oid}"))
        # the same messages from an editor-token connection (its own Delete button) delete it
        known = set(viewer.server.get_clients())
        with_editor = _send_gui_click_as_editor(viewer, known)
        assert with_editor and viewer.objects.commits == 1
        assert len(viewer.current_map().capture_rows(ids).ids) == 0
    finally:
        ro.close()
        ed.close()


def _send_gui_click_as_editor(app: ViewerApp, known: set[int]) -> bool:
    """Connect with the editor token, find this connection's own Delete button and click it by message; True once
    the delete was committed."""
    with _ws_client(app.port, EDITOR) as ws:
        client = _client_by_role(app, "editor", known)
        uuid = wait_until(lambda: _maybe_uuid(client, "Delete object"), 30, "the new editor's Delete button")
        _click(ws, uuid)
        wait_until(lambda: app.objects.commits >= 1, 30, "the editor's delete")
    return True


def _maybe_uuid(client: viser.ClientHandle, label: str) -> str | None:
    try:
        return _button_uuid(client, label)
    except StopIteration:
        return None
