"""The viewer app's controller logic with a real ViserServer on port 0 (no browser).

Chunking resends only changed chunks; the mapper thread pauses, steps, resumes and restarts; queries run in a
worker thread; edits from the objects panel move / scale / delete the Gaussians in the map exactly and undo.
"""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.chunks import ChunkTracker, chunk_name, covariances, splat_data, split_chunks
from app.colormaps import apply_turbo, turbo_table
from app.editing import pose_ops
from app.mapping_thread import MappingController
from app.query_panel import QueryRequest, histogram_scales, similarity_histogram
from app.sources import SourceSpec, open_frames, source_factory
from app.viewer import ViewerApp, ViewerConfig
from opengs_fusion.map.snapshot import GaussianArrays
from opengs_fusion.mapping.mapper import Mapper, MapperConfig
from opengs_fusion.semantics.factory import build_semantics, class_names_of

SMALL = dict(width=160, height=120, num_frames=40)


def fast_mapper_config() -> MapperConfig:
    """A light mapper for tests: a keyframe every 4 frames, few iterations, denser sampling (about 9k Gaussians)."""
    return MapperConfig(keyframe_every=4, keyframe_translation=100.0, keyframe_rotation_deg=360.0, iters_new=2,
                        iters_window=1, downsample=4)


def random_gaussians(n: int, rng: np.random.Generator, lo: float = -3.0, hi: float = 3.0) -> GaussianArrays:
    q = rng.normal(size=(n, 4)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return GaussianArrays(
        ids=np.arange(n, dtype=np.int64), means=rng.uniform(lo, hi, (n, 3)).astype(np.float32), quats=q,
        scales=rng.uniform(0.01, 0.05, (n, 3)).astype(np.float32),
        opacities=rng.uniform(0.1, 0.9, n).astype(np.float32),
        colors=rng.uniform(0, 1, (n, 3)).astype(np.float32), voxel_ids=np.zeros(n, np.int64),
        keyframes=np.zeros(n, np.int32),
    )


def replace(g: GaussianArrays, **kw: np.ndarray) -> GaussianArrays:
    d = {f: getattr(g, f) for f in ("ids", "means", "quats", "scales", "opacities", "colors", "voxel_ids",
                                    "keyframes")}
    d.update(kw)
    return GaussianArrays(**d)


# ---------------------------------------------------------------------------------------------------------------
# Pure pieces
def test_covariances_match_scipy_reference() -> None:
    rng = np.random.default_rng(0)
    g = random_gaussians(50, rng)
    R = Rotation.from_quat(g.quats[:, [1, 2, 3, 0]]).as_matrix()  # scipy is (x, y, z, w)
    ref = R @ (np.eye(3)[None] * (g.scales.astype(np.float64) ** 2)[:, None, :]) @ np.transpose(R, (0, 2, 1))
    np.testing.assert_allclose(covariances(g.quats, g.scales), ref, atol=1e-8)
    # local frame: centres and covariances rotate back
    Rw = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    t = np.array([1.0, 2.0, 0.5])
    loc = splat_data(g, Rw, t)
    np.testing.assert_allclose(loc.centers @ Rw.T + t, g.means, atol=1e-5)
    np.testing.assert_allclose(Rw @ loc.covariances @ Rw.T, ref, atol=1e-7)


def test_split_chunks_partitions_by_grid_cell() -> None:
    rng = np.random.default_rng(1)
    g = random_gaussians(400, rng)
    parts = split_chunks(g, 2.0)
    assert sum(len(p) for p in parts.values()) == 400
    for key, p in parts.items():
        assert np.all(np.floor(p.means / 2.0).astype(int) == np.array(key))
    assert chunk_name((-1, 0, 2)) == "/map/chunk_n1_0_2"


def test_chunk_tracker_resends_only_changed_chunks() -> None:
    rng = np.random.default_rng(2)
    g = random_gaussians(300, rng)
    tr = ChunkTracker(2.0)
    first = tr.update(g)
    n_chunks = len(first.changed)
    assert n_chunks == len(split_chunks(g, 2.0)) and not first.removed
    again = tr.update(g)
    assert again.changed == {} and again.unchanged == n_chunks and not again.removed
    # change one Gaussian's colour: exactly its chunk is resent
    colors = g.colors.copy()
    colors[17] = [1.0, 0.0, 0.0]
    diff = tr.update(replace(g, colors=colors))
    key = tuple(int(v) for v in np.floor(g.means[17] / 2.0))
    assert list(diff.changed) == [chunk_name(key)] and diff.unchanged == n_chunks - 1
    # hide every Gaussian of that chunk: the chunk is removed, the others untouched
    in_chunk = np.all(np.floor(g.means / 2.0) == np.array(key), axis=1)
    hidden = tr.update(replace(g, colors=colors), hidden_ids=g.ids[in_chunk])
    assert hidden.removed == [chunk_name(key)] and hidden.changed == {}


def test_chunk_tracker_skips_drift_below_the_tolerance_until_it_adds_up() -> None:
    rng = np.random.default_rng(3)
    g = random_gaussians(300, rng)
    tr = ChunkTracker(2.0)
    n_chunks = len(tr.update(g).changed)
    # optimisation nudges every Gaussian by 2 mm and a colour step: invisible, nothing is resent
    step = np.array([0.002, 0.0, 0.0], np.float32)
    nudged = replace(g, means=g.means + step, colors=np.clip(g.colors + 1.0 / 255.0, 0.0, 1.0))
    assert tr.update(nudged).changed == {}
    # the same drift again and again: compared with what was sent, it passes 5 mm on the third step
    assert tr.update(replace(g, means=g.means + 2 * step)).changed == {}
    moved = tr.update(replace(g, means=g.means + 3 * step))
    assert len(moved.changed) >= n_chunks - 2  # (a Gaussian that crossed a cell border moves chunks)
    sent = moved.changed[next(iter(moved.changed))]
    np.testing.assert_allclose(sent.centers - 3 * step, g.means[np.isin(g.ids, sent.ids)], atol=1e-6)
    # a Gaussian's shape changing by a third is visible
    scales = g.scales.copy()
    tr2 = ChunkTracker(2.0)
    tr2.update(g)
    scales[5] *= 1.35
    assert len(tr2.update(replace(g, scales=scales)).changed) == 1


def test_chunk_tracker_sends_growth_at_once_and_small_changes_within_the_staleness_bound() -> None:
    rng = np.random.default_rng(4)
    g = random_gaussians(1000, rng, lo=0.1, hi=1.9)  # one chunk
    g.opacities[:5] = 0.08  # faded: pruning will take them
    now = [0.0]
    tr = ChunkTracker(2.0, clock=lambda: now[0])
    assert len(tr.update(g).changed) == 1
    # pruning removes the 5 faded Gaussians (0.5 %) and 5 others change colour: not resent yet ...
    keep = np.ones(len(g), bool)
    keep[:5] = False
    colors = g.colors.copy()
    colors[10:15] = 1.0 - colors[10:15]
    small = replace(g, colors=colors).select(keep)
    now[0] = 1.0
    assert tr.update(small).changed == {}
    # ... but within max_stale_s of the last send
    now[0] = 5.5
    assert list(tr.update(small).changed) == ["/map/chunk_0_0_0"]
    # one new Gaussian in the chunk is sent at once
    one = random_gaussians(1, np.random.default_rng(5), lo=0.1, hi=1.9)
    more = GaussianArrays(**{f: np.concatenate([getattr(small, f), getattr(one, f) + (5000 if f == "ids" else 0)])
                             for f in ("ids", "means", "quats", "scales", "opacities", "colors", "voxel_ids",
                                       "keyframes")})
    now[0] = 5.6
    assert len(tr.update(small).changed) == 0
    assert len(tr.update(more).changed) == 1
    # many changes at once (an edit recolouring 5 % of the chunk) are sent at once
    colors = more.colors.copy()
    colors[:50] = 1.0 - colors[:50]
    assert len(tr.update(replace(more, colors=colors)).changed) == 1
    # one opaque Gaussian deleted (an edit) or hidden (shown with its object) is sent at once
    opaque = int(np.flatnonzero(more.opacities >= 0.5)[0])
    assert len(tr.update(replace(more, colors=colors), hidden_ids=more.ids[[opaque]]).changed) == 1


def test_turbo_and_histogram() -> None:
    lut = turbo_table()
    assert lut.shape == (256, 3)
    # Turbo: blue dominates low values, green the middle, red high values
    assert np.argmax(lut[40]) == 2 and np.argmax(lut[128]) == 1 and np.argmax(lut[230]) == 0
    c = apply_turbo(np.array([0.0, 1.0, np.nan]))
    assert c.dtype == np.uint8 and c.shape == (3, 3) and np.array_equal(c[2], c[0])
    centres, counts, marks = similarity_histogram(np.array([0.1, 0.1, 0.9]), [0.9])
    assert counts.sum() == 3 and np.nanmax(marks) == counts.max() and np.isfinite(marks).sum() == 1
    # fixed scales: x is the similarity (not uPlot's time axis); y is not ranged over the markers' NaN (a real
    # Chromium drew an empty plot with automatic scales)
    scales = histogram_scales(counts)
    assert scales["x"] == {"time": False, "auto": False, "range": (0.0, 1.0)}
    assert scales["y"]["auto"] is False and scales["y"]["range"] == (0.0, 1.1 * counts.max())
    assert histogram_scales(np.zeros(4))["y"]["range"] == (0.0, 1.0)


def test_pose_ops_compose_to_the_gizmo_transform() -> None:
    from opengs_fusion.edit.operations import world_transform
    from opengs_fusion.query.objects import fit_oriented_box

    rng = np.random.default_rng(3)
    pts = rng.normal(size=(50, 3)) * [0.4, 0.2, 0.3] + [1.0, 2.0, 0.5]
    box = fit_oriented_box(pts)
    R_new = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix() @ box.rotation
    c_new = box.center + np.array([0.3, -0.2, 1.0])
    ops = pose_ops(4, box.center, box.rotation, c_new, R_new)
    assert [op.kind for op in ops] == ["rotate", "translate"] and all(op.target == "object 4" for op in ops)
    x = pts.copy()
    for op in ops:  # the edit module pivots each op about the (moving) box centre
        A, t, piv = world_transform(op, box)
        x = (x - piv) @ A.T + piv + t
        box = dataclasses.replace(box, center=box.center + t)
    expect = (pts - fit_oriented_box(pts).center) @ (R_new @ fit_oriented_box(pts).rotation.T).T + c_new
    np.testing.assert_allclose(x, expect, atol=1e-9)
    assert pose_ops(4, box.center, R_new, box.center, R_new) == []


# ---------------------------------------------------------------------------------------------------------------
# The mapper thread
@pytest.mark.slow
def test_mapping_controller_pause_step_resume_restart() -> None:
    spec = SourceSpec(synthetic=dict(width=64, height=48, num_frames=12))
    cfg = MapperConfig(keyframe_every=6, keyframe_translation=100.0, keyframe_rotation_deg=360.0, iters_new=1,
                       iters_window=0)
    ctl = MappingController(source_factory(spec), lambda: Mapper(cfg, None), start_paused=True)
    assert not ctl.running and ctl.is_current(None)  # no generation before start
    ctl.start()
    try:
        assert ctl.running
        ctl.wait_for(lambda s: s.state == "paused" and s.generation == 1, 120)
        time.sleep(0.3)
        assert ctl.status().frames_done == 0
        ctl.step(2)
        ctl.wait_for(lambda s: s.frames_done == 2, 120)
        time.sleep(0.3)
        s = ctl.status()
        assert s.frames_done == 2 and s.state == "paused" and s.total == 12
        assert len(ctl.trajectory()) == 2 and ctl.camera() is not None
        map1 = ctl.hybrid_map
        assert map1 is not None and map1.stats()["frames"] == 2 and ctl.is_current(map1)
        ctl.resume()
        s = ctl.wait_for(lambda s: s.state == "done", 180)
        assert s.frames_done == 12 and s.progress == 100.0 and s.keyframes == 2 and s.gaussians > 0
        assert s.mean_fps > 0 and s.rss_mb > 0
        snap = map1.snapshot(semantics=False, keyframes=False)
        assert snap.frames_integrated == 12 and len(snap.gaussians) == s.gaussians
        ctl.pause()
        ctl.restart()
        ctl.wait_for(lambda s: s.generation == 2, 120)
        assert ctl.hybrid_map is not map1 and ctl.status().frames_done == 0
        assert not ctl.is_current(map1) and ctl.is_current(ctl.hybrid_map)  # how the app notices a restart
        ctl.resume()
        s = ctl.wait_for(lambda s: s.state == "done" and s.generation == 2, 180)
        assert s.frames_done == 12
    finally:
        ctl.stop()
    assert ctl.status().state == "stopped" and not ctl.running


def test_mapping_controller_reports_bad_source() -> None:
    def bad_source() -> object:
        raise ValueError("data/broken: no frames")

    ctl = MappingController(bad_source, lambda: Mapper(MapperConfig(), None)).start()  # type: ignore[arg-type]
    try:
        s = ctl.wait_for(lambda s: s.state == "error", 10)
        assert "no frames" in s.error
    finally:
        ctl.stop()


# ---------------------------------------------------------------------------------------------------------------
# The app with a real server (no browser)
@pytest.fixture(scope="module")
def mapped_app():
    spec = SourceSpec(synthetic=SMALL)
    src = open_frames(spec)
    ext = build_semantics("oracle", class_names_of(src))
    cfg = fast_mapper_config()
    ctl = MappingController(source_factory(spec), lambda: Mapper(cfg, ext), first_source=src)
    app = ViewerApp(ctl, ext.text_encoder, ViewerConfig(port=0, update_hz=5.0)).start()
    try:
        ctl.wait_for(lambda s: s.state == "done", 300)
        assert app.wait_shown(60), "the viewer never showed the mapped room"
        yield app
    finally:
        app.stop()


def _wait_query(app: ViewerApp, req: QueryRequest) -> None:
    n = app.query.worker.completed
    assert app.query.submit(req)
    assert app.query.worker.wait(120)
    assert app.query.worker.completed == n + 1


@pytest.mark.slow
def test_app_streams_chunks_and_skips_unchanged(mapped_app: ViewerApp) -> None:
    app = mapped_app
    hm = app.current_map()
    snap = hm.snapshot(semantics=False, keyframes=False)
    names = app.streamer.chunk_names()
    assert names and all(n.startswith("/map/chunk_") for n in names)
    assert set(names) == set(app.streamer.tracker.sent)
    # what the chunks hold is the whole map
    assert sum(len(p) for p in split_chunks(snap.gaussians, app.config.chunk_size).values()) == len(snap.gaussians)
    assert len(split_chunks(snap.gaussians, app.config.chunk_size)) == len(names)
    # the viewer's copy of what it shows (the soak benchmark counts it next to the map): viser's 32-byte record
    # per splat, and the tracker's centres, covariances, colours, opacities and ids
    tracker = sum(d.centers.nbytes + d.covariances.nbytes + d.rgbs.nbytes + d.opacities.nbytes + d.ids.nbytes
                  for d in app.streamer.tracker.sent.values())
    assert app.streamer.held_bytes() >= tracker + 32 * len(snap.gaussians) > 0
    sent = app.streamer.stats.chunks_sent
    for _ in range(3):
        app.request_update()
        app.tick()
    assert app.streamer.stats.chunks_sent == sent  # map unchanged: nothing resent
    assert app.streamer.stats.chunks_skipped >= 3 * len(names)
    assert "Gaussians" in app.stats_md.content and app.progress.value == pytest.approx(100.0)
    assert app.errors == []


@pytest.mark.slow
def test_query_worker_objects_and_heatmap(mapped_app: ViewerApp) -> None:
    app = mapped_app
    _wait_query(app, QueryRequest("chair", mode="fixed", threshold=0.6))
    assert app.query.worker.last_error == ""
    res = app.query.worker.last_result
    assert res is not None and res.objects
    live = app.objects.live()
    assert [vo.id for vo in live] == [o.id for o in res.objects]
    heat = app.query.heatmap
    assert heat is not None and len(heat.points) == len(res.similarity)  # one point per semantic voxel
    assert app.query.worker.last_snapshot is None  # the map copy the query ran on is not kept
    # the objects' Gaussians left the chunks and are shown under /objects/<id>/splats
    app.request_update()
    app.tick()
    hidden = np.concatenate([vo.ids for vo in live])
    snap = app.current_map().snapshot(semantics=False, keyframes=False)
    assert len(app.streamer._object_handles) == len(live)
    shown = sum(len(h.centers) for h in app.streamer._chunk_handles.values())
    assert shown == len(snap.gaussians) - np.isin(snap.gaussians.ids, hidden).sum()
    # a busy worker refuses a second query; cancel stops the adaptive one
    assert app.query.submit(QueryRequest("sofa", mode="adaptive"))
    assert app.query.busy and not app.query.submit(QueryRequest("table", mode="fixed"))
    app.query.cancel()
    assert app.query.worker.wait(120)
    assert app.query.worker.last_error in ("cancelled", "")
    # an empty map / no semantics error is one line in the panel, never a crash
    _wait_query(app, QueryRequest("chair", mode="nonsense"))
    assert "unknown query mode" in app.query.worker.last_error


@pytest.mark.slow
def test_edit_commit_moves_gaussians_exactly_and_undoes(mapped_app: ViewerApp) -> None:
    app = mapped_app
    _wait_query(app, QueryRequest("chair", mode="fixed", threshold=0.6))
    vo = app.objects.live()[0]
    hm = app.current_map()
    before = hm.snapshot(semantics=False, keyframes=False).gaussians
    sel = np.isin(before.ids, vo.ids)
    sent_chunks = app.streamer.stats.chunks_sent
    # the gizmo's end pose: 0.5 m along x and 90 degrees about z
    R_new = Rotation.from_euler("z", 90, degrees=True).as_matrix() @ vo.R
    c_old = vo.center.copy()
    c_new = c_old + np.array([0.5, 0.0, 0.0])
    wxyz = Rotation.from_matrix(R_new).as_quat()[[3, 0, 1, 2]]
    assert app.objects.commit_pose(vo.id, c_new, wxyz) is not None
    after = hm.snapshot(semantics=False, keyframes=False).gaussians
    rows = {int(i): k for k, i in enumerate(after.ids)}
    idx = np.array([rows[int(i)] for i in before.ids[sel]])
    Rz = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    expect = (before.means[sel] - c_old) @ Rz.T + c_new
    np.testing.assert_allclose(after.means[idx], expect, atol=1e-4)
    # Gaussian rotations turn with the object: covariances R Sigma R^T
    np.testing.assert_allclose(covariances(after.quats[idx], after.scales[idx]),
                               Rz @ covariances(before.quats[sel], before.scales[sel]) @ Rz.T, atol=1e-6)
    others = np.array([rows[int(i)] for i in before.ids[~sel]])
    np.testing.assert_array_equal(after.means[others], before.means[~sel])
    np.testing.assert_allclose(np.asarray(app.objects._frames[vo.id].position), c_new)
    moved = app.objects.objects[vo.id]
    np.testing.assert_allclose(moved.center, c_new, atol=1e-9)
    np.testing.assert_allclose(moved.R, R_new, atol=1e-9)
    app.request_update()
    app.tick()
    assert app.streamer.stats.chunks_sent == sent_chunks  # the moved object is its own node: no chunk resent
    # scale x2 along the box's first axis
    app.objects.scale(vo.id, np.array([2.0, 1.0, 1.0]))
    scaled = hm.snapshot(semantics=False, keyframes=False).gaussians
    local_before = (after.means[idx] - moved.center) @ moved.R
    local_after = (scaled.means[idx] - moved.center) @ moved.R
    np.testing.assert_allclose(local_after, local_before * np.array([2.0, 1.0, 1.0]), atol=1e-4)
    np.testing.assert_allclose(app.objects.objects[vo.id].size, moved.size * [2.0, 1.0, 1.0])
    # undo twice -> original means; redo -> moved again
    app.objects.undo()
    app.objects.undo()
    back = hm.snapshot(semantics=False, keyframes=False).gaussians
    np.testing.assert_array_equal(back.means[idx], before.means[sel])  # undo restores the rows exactly
    np.testing.assert_allclose(app.objects.objects[vo.id].center, c_old)
    app.objects.redo()
    np.testing.assert_allclose(hm.snapshot(semantics=False, keyframes=False).gaussians.means[idx], expect, atol=1e-4)
    app.objects.undo()
    # a language instruction through the edit module's grammar (world directions: left = -x)
    app.objects.apply_instruction(f"move object {vo.id} 1 m to the left")
    inst = hm.snapshot(semantics=False, keyframes=False).gaussians
    np.testing.assert_allclose(inst.means[idx], before.means[sel] + np.array([-1.0, 0.0, 0.0]), atol=1e-4)
    app.objects.apply_instruction("Undo")  # typed in the instruction box, as the CLI's "edit MAP undo"
    np.testing.assert_allclose(hm.snapshot(semantics=False, keyframes=False).gaussians.means[idx],
                               before.means[sel], atol=1e-4)
    app.objects.apply_instruction("redo")
    app.objects.undo()


@pytest.mark.slow
def test_delete_removes_from_map_and_scene_and_undo_restores(mapped_app: ViewerApp) -> None:
    app = mapped_app
    _wait_query(app, QueryRequest("sofa", mode="fixed", threshold=0.6))
    vo = app.objects.live()[0]
    hm = app.current_map()
    n0 = hm.stats()
    app.objects.select(vo.id)
    assert app.objects._gizmo is not None
    app.objects.delete(vo.id)
    snap = hm.snapshot(semantics=False, keyframes=False)
    assert not np.isin(snap.gaussians.ids, vo.ids).any()
    assert hm.stats()["gaussians"] == n0["gaussians"] - len(vo.ids)
    assert vo.id not in app.objects._frames and app.objects._gizmo is None
    app.request_update()
    app.tick()
    assert f"{vo.name}/splats" not in app.streamer._object_handles
    app.objects.undo()
    s1 = hm.stats()
    assert s1["gaussians"] == n0["gaussians"] and s1["semantic_voxels"] == n0["semantic_voxels"]
    assert np.isin(vo.ids, hm.snapshot(semantics=False, keyframes=False).gaussians.ids).all()
    assert vo.id in app.objects._frames


@pytest.mark.slow
def test_exports_write_readable_files(mapped_app: ViewerApp, tmp_path) -> None:
    from opengs_fusion.io.ply import read_splats_ply

    app = mapped_app
    app.config.export_dir = tmp_path
    _wait_query(app, QueryRequest("chair", mode="fixed", threshold=0.6))
    (p,) = app.export("map")
    assert len(read_splats_ply(p)) == app.current_map().stats()["gaussians"]
    objs = app.export("objects")
    assert len(objs) == len(app.objects.live()) and all(f.stat().st_size > 0 for f in objs)
    (j,) = app.export("json")
    doc = json.loads(j.read_text())
    assert [o["id"] for o in doc["objects"]] == [vo.id for vo in app.objects.live()]
    (m,) = app.export("mesh")
    assert m.stat().st_size > 1000


@pytest.mark.slow
def test_mesh_toggle_shows_and_hides_the_tsdf_mesh(mapped_app: ViewerApp) -> None:
    app = mapped_app
    n = len(app.current_map().extract_mesh().triangles)
    assert n > 0

    def until(pred, timeout: float = 15.0) -> bool:
        # the app's own update thread ticks too: poll instead of assuming our tick is the one that acts
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            app.tick()
            if pred():
                return True
            time.sleep(0.05)
        return False

    app.mesh_cb.value = True
    assert until(lambda: app.streamer.mesh_triangles == n)
    app.mesh_cb.value = False
    assert until(lambda: app.streamer.mesh_triangles == 0)


def test_cli_serve_bad_format_is_one_line_error(capsys) -> None:
    from opengs_fusion.cli import main

    assert main(["serve", "--data", ".", "--format", "nope", "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "unknown dataset format" in err
