"""The live viewer in a real browser: headless Debian Chromium (software WebGL) driven by playwright-python.

One small synthetic room (160x120, 40 frames, about 9k splats) is mapped while a page is open: splat chunks appear
while mapping runs, a typed query + Enter creates object nodes, a gizmo pose committed as the drag's end moves the
object's Gaussians in the map, the Delete button removes them from map and scene, and two pages agree.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from browser_utils import (
    QUERY_INPUT,
    canvas_variance,
    chromium_available,
    fast_mapper_config,
    node_names,
    node_position,
    wait_until,
)
from scipy.spatial.transform import Rotation

from app.mapping_thread import MappingController
from app.query_panel import QueryRequest
from app.sources import SourceSpec, open_frames, source_factory
from app.viewer import ViewerApp, ViewerConfig
from opengs_fusion.mapping.mapper import Mapper
from opengs_fusion.query.engine import QueryResult
from opengs_fusion.semantics.factory import build_semantics, class_names_of

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.skipif(not chromium_available(), reason="needs /usr/bin/chromium and playwright-python"),
]
NOTES_SHOT = Path("/work/notes/viewer_query.png")


@pytest.fixture(scope="module")
def viewer():
    spec = SourceSpec(synthetic=dict(width=160, height=120, num_frames=40))
    src = open_frames(spec)
    ext = build_semantics("oracle", class_names_of(src))
    cfg = fast_mapper_config()
    ctl = MappingController(source_factory(spec), lambda: Mapper(cfg, ext), start_paused=True, first_source=src)
    app = ViewerApp(ctl, ext.text_encoder, ViewerConfig(port=0, update_hz=2.0)).start()
    yield app
    app.stop()


@pytest.fixture(scope="module")
def page(browser, viewer):
    pg = browser.new_page()
    pg.goto(viewer.url)
    wait_until(lambda: pg.evaluate("() => !!(window.__viserMutable && window.__viserMutable.nodeRefFromName)"),
               60, "the viser client")
    return pg


def test_chunks_stream_while_mapping_and_canvas_renders(viewer: ViewerApp, page) -> None:
    assert node_names(page, "/map/chunk_") == []
    viewer.controller.resume()
    seen = wait_until(lambda: node_names(page, "/map/chunk_"), 120, "a /map/chunk_* node")
    st = viewer.controller.status()
    assert seen and st.frames_done < st.total, "chunks should stream while the mapper still runs"
    viewer.controller.wait_for(lambda s: s.state == "done", 300)
    wait_until(lambda: set(node_names(page, "/map/chunk_")) == set(viewer.streamer.chunk_names()), 30,
               "the page to hold every chunk")
    assert wait_until(lambda: canvas_variance(page) > 20.0, 60, "a non-blank canvas")
    assert viewer.errors == []


def test_query_enter_creates_objects(viewer: ViewerApp, page, tmp_path) -> None:
    box = page.locator(QUERY_INPUT.format(label="Query"))
    box.click()
    box.fill("chair")
    box.press("Enter")
    wait_until(lambda: viewer.query.worker.completed >= 1 and not viewer.query.worker.busy, 120, "the query")
    time.sleep(1.0)
    assert viewer.query.worker.completed == 1, "Enter must submit exactly once"
    assert viewer.query.worker.last_error == ""
    live = viewer.objects.live()
    assert live, "the adaptive query found no object"
    want = {vo.name for vo in live}
    wait_until(lambda: want <= set(node_names(page, "/objects/")), 30, "object nodes in the page")
    assert "/heatmap" in node_names(page, "/heatmap")
    assert f"{live[0].name}/box" in node_names(page, f"{live[0].name}/")
    time.sleep(2.0)  # let the splats / heatmap render
    shot = tmp_path / "viewer_query.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 10_000
    try:
        NOTES_SHOT.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, NOTES_SHOT)
    except OSError:
        pass


def test_gizmo_commit_moves_gaussians_in_map(viewer: ViewerApp, page) -> None:
    vo = viewer.objects.live()[0]
    viewer.objects.select(vo.id)
    wait_until(lambda: "/gizmo" in node_names(page, "/gizmo"), 30, "the gizmo in the page")
    hm = viewer.current_map()
    before = hm.snapshot(semantics=False, keyframes=False).gaussians
    sel = np.isin(before.ids, vo.ids)
    c_new = vo.center + np.array([0.0, 0.6, 0.0])
    wxyz = Rotation.from_matrix(vo.R).as_quat()[[3, 0, 1, 2]]
    viewer.objects.commit_pose(vo.id, c_new, wxyz)  # what the gizmo's "end" event commits
    after = hm.snapshot(semantics=False, keyframes=False).gaussians
    sel_after = np.isin(after.ids, vo.ids)
    order_b = np.argsort(before.ids[sel])
    order_a = np.argsort(after.ids[sel_after])
    np.testing.assert_allclose(after.means[sel_after][order_a], before.means[sel][order_b] + [0.0, 0.6, 0.0],
                               atol=1e-4)
    wait_until(lambda: (p := node_position(page, vo.name)) is not None and abs(p[1] - c_new[1]) < 1e-3, 30,
               "the object node at its new position in the page")


def test_delete_button_removes_from_map_and_scene(viewer: ViewerApp, page) -> None:
    vo = viewer.objects.live()[0]
    viewer.objects.select(vo.id)
    n0 = viewer.current_map().stats()["gaussians"]
    page.get_by_role("button", name="Delete object").click()
    wait_until(lambda: vo.name not in node_names(page, "/objects/"), 30, "the object's subtree to leave the page")
    assert vo.id not in viewer.objects.objects
    snap = viewer.current_map().snapshot(semantics=False, keyframes=False)
    assert not np.isin(snap.gaussians.ids, vo.ids).any()
    assert viewer.current_map().stats()["gaussians"] == n0 - len(vo.ids)


def test_two_pages_agree(viewer: ViewerApp, browser, page) -> None:
    page2 = browser.new_page()
    try:
        page2.goto(viewer.url)

        def same() -> bool:
            a = (set(node_names(page, "/map/")), set(node_names(page, "/objects/")))
            b = (set(node_names(page2, "/map/")), set(node_names(page2, "/objects/")))
            return a == b and a[0] == set(viewer.streamer.chunk_names()) and bool(a[1])

        wait_until(same, 60, "both pages to show the same chunks and objects")
        vo = viewer.objects.live()[0]
        p1, p2 = node_position(page, vo.name), node_position(page2, vo.name)
        np.testing.assert_allclose(p1, p2, atol=1e-6)
        np.testing.assert_allclose(p1, vo.center, atol=1e-3)
    finally:
        page2.close()


def test_instruction_box_finds_the_bins_itself_and_a_new_query_finds_none(viewer: ViewerApp, page) -> None:
    # the shown objects are the chair query's: "the bins" is found by a query from the instruction box
    assert "bin" not in {vo.query for vo in viewer.objects.live()}
    n0 = viewer.current_map().stats()["gaussians"]
    box = page.locator(QUERY_INPUT.format(label="Instruction"))
    box.click()
    box.fill("delete the bins")
    box.press("Enter")
    wait_until(lambda: "delete the bins" in viewer.objects.status_md.content, 120, "the instruction to apply")
    status = viewer.objects.status_md.content
    assert "found &#39;the bins&#39;\\: query &#39;bin&#39; found" in status and "using all" in status
    edits = viewer.editor().editor.history.entries[-1].edits
    assert edits and all(e.op.kind == "delete" and e.before.query == "bin" for e in edits)
    gone = np.concatenate([e.before.gaussian_ids for e in edits])
    snap = viewer.current_map().snapshot(semantics=False, keyframes=False)
    assert not np.isin(snap.gaussians.ids, gone).any() and len(snap.gaussians) == n0 - len(gone)
    # the same query now finds nothing, and the panel says so instead of showing boxes
    q = page.locator(QUERY_INPUT.format(label="Query"))
    done = viewer.query.worker.completed
    q.click()
    q.fill("bin")
    q.press("Enter")
    wait_until(lambda: viewer.query.worker.completed > done and not viewer.query.worker.busy, 120, "the bin query")
    assert viewer.query.worker.last_error == "" and viewer.query.worker.last_result.objects == []
    wait_until(lambda: viewer.objects.list_md.content.startswith("no **bin** found in this map"), 30,
               "the 'no bin found' note")
    wait_until(lambda: node_names(page, "/objects/") == [], 30, "no object boxes in the page")


def test_object_list_sorted_by_confidence_and_text_escaped(viewer: ViewerApp) -> None:
    done = viewer.query.worker.completed
    assert viewer.query.submit(QueryRequest("chair", mode="fixed", threshold=0.6))
    wait_until(lambda: viewer.query.worker.completed > done and not viewer.query.worker.busy, 120, "the chair query")
    ranked = viewer.objects.ranked()
    assert ranked and [vo.confidence for vo in ranked] == sorted((vo.confidence for vo in ranked), reverse=True)
    assert {vo.id for vo in ranked} == {vo.id for vo in viewer.objects.live()}
    assert all(0.0 <= vo.confidence <= 1.0 for vo in ranked)
    assert viewer.objects._label_text(ranked[0]) == f"#{ranked[0].id} chair {ranked[0].confidence:.2f}"
    rows = viewer.objects.list_md.content.splitlines()[2:]  # the list, most confident first
    assert [int(r.split("|")[1]) for r in rows] == [vo.id for vo in ranked]
    assert viewer.objects.select_dd.options[1:] == tuple(str(vo.id) for vo in ranked)
    empty = QueryResult("<img src=x onerror=alert(1)>", "fixed", [], np.zeros(0, np.float32),
                        np.zeros(0, np.float32), {})
    viewer.objects.set_result(empty)
    assert "<img" not in viewer.objects.list_md.content and "&lt;img" in viewer.objects.list_md.content
