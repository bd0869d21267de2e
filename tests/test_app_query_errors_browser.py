"""A query that fails, typed into the query panel of real headless Chromium (issue 15, item 6): the page shows the
error, gives the form back, and the next query runs.

Two failures: a live viewer whose map has no semantics (``serve --semantics none``: the panel says so before anyone
types, and every query ends with "queries are unavailable"), and the hand-built room queried through an MLLM judge
whose endpoint (the loopback stand-in of tests/mllm_server.py) answers HTTP 401; there the next query, with a fixed
threshold, finds the chair.
"""

from __future__ import annotations

import pytest
import viser
from browser_utils import QUERY_INPUT, chromium_available, fast_mapper_config, wait_until

from app.mapping_thread import MappingController
from app.query_panel import NO_SEMANTICS, QueryPanel
from app.sources import SourceSpec, open_frames, source_factory
from app.viewer import ViewerApp, ViewerConfig
from opengs_fusion.mapping.mapper import Mapper
from opengs_fusion.query import QueryConfig
from opengs_fusion.query.judges.factory import MLLMSettings

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.skipif(not chromium_available(), reason="needs /usr/bin/chromium and playwright-python"),
]
VIEWER_READY = "() => !!(window.__viserMutable && window.__viserMutable.nodeRefFromName)"
RUN_ENABLED = """() => { const b = [...document.querySelectorAll('button')]
                           .find(x => x.textContent.trim() === 'Run query');
                         return !!b && !b.disabled && b.getAttribute('data-disabled') === null; }"""


def _type_query(page, text: str) -> None:  # type: ignore[no-untyped-def]
    box = page.locator(QUERY_INPUT.format(label="Query"))
    box.click()
    box.fill(text)
    box.press("Enter")


def _wait_done(panel: QueryPanel, n: int) -> None:
    try:
        wait_until(lambda: panel.worker.completed > n and not panel.worker.busy, 300, "the query")
    except AssertionError as e:
        raise AssertionError(f"{e}; status {panel.status_md.content!r}") from None


def _open(browser, url: str):  # type: ignore[no-untyped-def]
    page = browser.new_page()
    page.goto(url)
    wait_until(lambda: page.evaluate(VIEWER_READY), 60, "the viser client")
    return page


def test_queries_on_a_map_without_semantics_fail_visibly_and_the_next_one_runs(browser) -> None:
    spec = SourceSpec(synthetic=dict(width=64, height=48, num_frames=6))
    src = open_frames(spec)
    cfg = fast_mapper_config()
    ctl = MappingController(source_factory(spec), lambda: Mapper(cfg), first_source=src)
    app = ViewerApp(ctl, None, ViewerConfig(port=0, update_hz=2.0)).start()
    page = _open(browser, app.url)
    try:
        ctl.wait_for(lambda s: s.state == "done", 300)
        wait_until(lambda: page.get_by_text(NO_SEMANTICS, exact=False).count() > 0, 30,
                   "the panel saying so before anyone types")
        for text in ("kettle", "chair"):
            n = app.query.worker.completed
            _type_query(page, text)
            _wait_done(app.query, n)
            assert app.query.worker.completed == n + 1  # the query typed in the page ran, and ended
            shown = f"{text}: {NO_SEMANTICS}"
            wait_until(lambda s=shown: page.get_by_text(s, exact=False).count() > 0, 30, f"the error for {text}")
            wait_until(lambda: page.evaluate(RUN_ENABLED), 30, "the Run button given back")
        assert not app.errors
    finally:
        page.close()
        app.stop()


def test_a_judge_that_errors_shows_the_error_and_the_next_query_runs(browser, query_room) -> None:
    from hand_room import FakeTextEncoder, hand_room_map
    from mllm_server import MLLMServer, Scripted

    hm = hand_room_map(query_room[0])
    results: list[object] = []
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    with MLLMServer([Scripted(401, "no")]) as srv:
        mllm = MLLMSettings(base_url=srv.base_url, model="m", api_key_env="", timeout=5.0, max_retries=0)
        panel = QueryPanel(server, lambda: hm, FakeTextEncoder(), QueryConfig(), results.append, mllm)
        page = _open(browser, f"http://127.0.0.1:{server.get_port()}")
        try:
            panel.judge.value = "openai"  # what choosing it in the dropdown does
            panel.mode.value = "adaptive"
            n = panel.worker.completed
            _type_query(page, "chair")
            _wait_done(panel, n)
            assert srv.requests, "the query reached the judge"
            wait_until(lambda: page.get_by_text("401", exact=False).count() > 0, 30, "the judge's error in the page")
            wait_until(lambda: page.evaluate(RUN_ENABLED), 30, "the Run button given back")
            assert results == []
            panel.mode.value = "fixed"
            panel.threshold.value = 0.6
            n = panel.worker.completed
            _type_query(page, "chair")
            _wait_done(panel, n)
            assert panel.worker.last_error == "" and len(results) == 1 and results[0].objects  # type: ignore[attr-defined]
            wait_until(lambda: page.get_by_text("object(s), thresholds", exact=False).count() > 0, 30,
                       "the next query's result in the page")
            wait_until(lambda: page.evaluate(RUN_ENABLED), 30, "the Run button after the result")
        finally:
            page.close()
            server.stop()
