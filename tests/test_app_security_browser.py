"""Viewer security in a real browser: headless Debian Chromium (software WebGL) driven by playwright-python.

A small synthetic room is mapped by a viewer started with an access token and an MLLM judge configured at start.
A page without the token gets the token form and no scene; the token entered once opens the viewer (a cookie
keeps it); a page from another origin in the same browser cannot open the WebSocket; a query holding HTML/JS is
shown as text and runs nothing (no dialog, no injected element, also after a reload replays the panel); no
editable field holds the judge's endpoint or key variable.
"""

from __future__ import annotations

import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
import viser
from browser_utils import QUERY_INPUT, chromium_available, launch, node_names, wait_until

from app.auth import AccessConfig
from app.mapping_thread import MappingController
from app.markup import escape_code
from app.sources import SourceSpec, build_semantics, class_names_of, open_frames, source_factory
from app.viewer import ViewerApp, ViewerConfig
from opengs_fusion.mapping.mapper import Mapper, MapperConfig
from opengs_fusion.query.judges.factory import MLLMSettings

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.skipif(not chromium_available(), reason="needs /usr/bin/chromium and playwright-python"),
]
TOKEN = "browser-test-token-42"
INJECTION = "zz<img src=x id=pwned onerror=alert(1)>"
MLLM_URL = "http://127.0.0.1:9/v1"  # a closed port: the endpoint is only shown, never called here
KEY_ENV = "OGSF_BROWSER_TEST_KEY"
VIEWER_READY = "() => !!(window.__viserMutable && window.__viserMutable.nodeRefFromName)"
# opens viser's WebSocket from whatever page runs it; resolves to "open" or "refused"
WS_PROBE = """(args) => new Promise((resolve) => {
    const ws = new WebSocket(args.url, ["viser-v" + args.version]);
    ws.onopen = () => { ws.close(); resolve("open"); };
    ws.onerror = () => resolve("refused");
    setTimeout(() => resolve("timeout"), 10000);
})"""


@pytest.fixture(scope="module")
def viewer():
    spec = SourceSpec(synthetic=dict(width=160, height=120, num_frames=16))
    src = open_frames(spec)
    ext = build_semantics("oracle", class_names_of(src))
    cfg = MapperConfig(keyframe_every=4, keyframe_translation=100.0, keyframe_rotation_deg=360.0, iters_new=2,
                       iters_window=1, downsample=4)
    ctl = MappingController(source_factory(spec), lambda: Mapper(cfg, ext), first_source=src)
    vcfg = ViewerConfig(port=0, update_hz=2.0, access=AccessConfig(token=TOKEN),
                        mllm=MLLMSettings(base_url=MLLM_URL, model="test-vlm", api_key_env=KEY_ENV))
    app = ViewerApp(ctl, ext.text_encoder, vcfg).start()
    ctl.wait_for(lambda s: s.state == "done", 300)
    yield app
    app.stop()


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        ctx = launch(p, tmp_path_factory.mktemp("chromium-profile"))
        yield ctx
        ctx.close()


@pytest.fixture(scope="module")
def dialogs() -> list[str]:
    return []


@pytest.fixture(scope="module")
def page(browser, viewer, dialogs):
    """A page that entered the token once (the first test checks how)."""
    pg = browser.new_page()
    pg.on("dialog", lambda d: (dialogs.append(d.message), d.dismiss()))
    return pg


def test_page_without_token_sees_no_scene(viewer: ViewerApp, browser) -> None:
    pg = browser.new_page()
    try:
        rejected = viewer.gate.rejected
        pg.goto(viewer.url)
        assert pg.locator("#token").is_visible()
        time.sleep(3.0)  # what a viser client would need to connect and receive the scene
        assert not pg.evaluate(VIEWER_READY)
        assert pg.locator("canvas").count() == 0 and node_names(pg, "/") == []
        pg.locator("#token").fill("wrong-token-123")
        pg.locator("#submit").click()
        assert "Wrong token" in pg.locator("#message").inner_text()
        assert not pg.evaluate(VIEWER_READY)
        # a script on the token form's page (same origin, no token) is refused too
        port = viewer.port
        assert pg.evaluate(WS_PROBE, {"url": f"ws://127.0.0.1:{port}/", "version": viser.__version__}) == "refused"
        assert viewer.server.get_clients() == {} and viewer.gate.rejected >= rejected + 3
    finally:
        pg.close()


def test_token_entered_once_opens_the_viewer(viewer: ViewerApp, page) -> None:
    page.goto(viewer.url)
    page.locator("#token").fill(TOKEN)
    page.locator("#submit").click()
    wait_until(lambda: page.evaluate(VIEWER_READY), 60, "the viser client")
    assert "token=" not in page.url  # the redirect drops it from the address bar
    wait_until(lambda: set(node_names(page, "/map/chunk_")) == set(viewer.streamer.chunk_names()), 60,
               "the map chunks in the page")
    page.reload()  # the cookie keeps the page in: no second prompt
    assert page.locator("#token").count() == 0
    wait_until(lambda: page.evaluate(VIEWER_READY), 60, "the viser client after a reload")


@pytest.fixture()
def other_local_site():
    """A real HTTP server on another loopback port (say, a dev server in another tab): its URL."""

    class Page(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802
            body = b"<html><body>another local page</body></html>"
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, format: str, *args: object) -> None:
            pass

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Page)
    thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()
    httpd.server_close()


def test_page_from_another_origin_cannot_connect(viewer: ViewerApp, browser, page, other_local_site) -> None:
    """Another local page: same site, so the browser sends the token cookie (cookies ignore ports); the server
    must refuse it on its Origin. (A public site is already stopped by Chromium's local-network-access checks
    before the request leaves the browser.)"""
    probe = {"url": f"ws://127.0.0.1:{viewer.port}/", "version": viser.__version__}
    assert page.evaluate(WS_PROBE, probe) == "open"  # the probe works from the viewer's own page
    evil = browser.new_page()
    try:
        evil.goto(f"{other_local_site}/")
        n, rejected = len(viewer.server.get_clients()), viewer.gate.rejected
        assert evil.evaluate(WS_PROBE, probe) == "refused"
        assert len(viewer.server.get_clients()) == n
        assert viewer.gate.rejected == rejected + 1  # refused by the server's gate, not by the browser
    finally:
        evil.close()


def test_query_with_html_is_shown_as_text_and_runs_nothing(viewer: ViewerApp, page, dialogs) -> None:
    done = viewer.query.worker.completed
    viewer.query.mode.value = "fixed"  # the fast mode: this test is about the text, not the search
    box = page.locator(QUERY_INPUT.format(label="Query"))
    box.click()
    box.fill(INJECTION)
    box.press("Enter")
    try:
        wait_until(lambda: viewer.query.worker.completed > done and not viewer.query.worker.busy, 120, "the query")
    except AssertionError as e:
        raise AssertionError(f"{e}; status {viewer.query.status_md.content!r}") from None
    assert viewer.query.worker.completed == done + 1
    wait_until(lambda: page.get_by_text(INJECTION, exact=False).count() > 0, 30, "the query text in the panel")
    time.sleep(1.0)
    assert page.locator("#pwned").count() == 0 and page.locator("img[src='x']").count() == 0
    page.reload()  # the panel's content is replayed to a reconnecting client
    wait_until(lambda: page.evaluate(VIEWER_READY), 60, "the viser client after a reload")
    wait_until(lambda: page.get_by_text(INJECTION, exact=False).count() > 0, 30, "the replayed query text")
    time.sleep(1.0)
    assert page.locator("#pwned").count() == 0 and page.locator("img[src='x']").count() == 0
    # the code-span form (paths in the export panel) renders as the same literal text
    viewer.query.stage_md.content = "path " + escape_code(INJECTION + "`x`")
    wait_until(lambda: page.get_by_text(INJECTION + "`x`", exact=False).count() > 0, 30, "the code span")
    assert page.locator("#pwned").count() == 0
    assert dialogs == []


def test_no_editable_field_for_the_judge_endpoint(viewer: ViewerApp, page) -> None:
    viewer.query.judge.value = "openai"  # what choosing it in the dropdown does
    wait_until(lambda: page.get_by_text("MLLM judge:", exact=False).count() > 0, 30, "the read-only endpoint")
    shown = page.get_by_text("MLLM judge:", exact=False).first.inner_text()
    assert MLLM_URL in shown and KEY_ENV not in shown
    values = page.evaluate("() => [...document.querySelectorAll('input, textarea, [contenteditable=true]')]"
                           ".map(e => (e.value || e.textContent || '') + ' ' + (e.getAttribute('aria-label') || ''))")
    assert values and not any(MLLM_URL in v or KEY_ENV in v or "test-vlm" in v for v in values)
    labels = page.evaluate("() => [...document.querySelectorAll('label')].map(e => e.textContent.trim())")
    assert "Query" in labels and not {"Base URL", "Model", "API key env var"} & set(labels)
    viewer.query.judge.value = "offline"
