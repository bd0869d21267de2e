"""The viewer's objects and edit history are saved with the map and come back with it.

A query result shown in the viewer and the edits made on it are saved with the checkpoint (``Autosaver`` with the
viewer's editor); ``view MAP`` (a controller without frames on the loaded map) shows the objects again and can undo
the saved edit, and ``opengs-fusion edit MAP undo`` steps it back on the command line.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.autosave import AutosaveConfig, Autosaver
from app.commands import _NoFrames, saved_objects
from app.mapping_thread import MappingController
from app.sources import SourceSpec, open_frames, source_factory
from app.viewer import ViewerApp, ViewerConfig
from opengs_fusion.cli import main
from opengs_fusion.edit import EditOp
from opengs_fusion.io.checkpoint import load_checkpoint
from opengs_fusion.mapping.mapper import Mapper, MapperConfig
from opengs_fusion.query.objects import QueryObject, fit_oriented_box

LIGHT = MapperConfig(keyframe_every=4, keyframe_translation=100.0, keyframe_rotation_deg=360.0, iters_new=2,
                     iters_window=0)


def _object(hm, rows: slice, name: str) -> QueryObject:  # noqa: ANN001 - a HybridMap
    g = hm.snapshot(semantics=False, keyframes=False).gaussians
    return QueryObject(id=0, query=name, gaussian_ids=g.ids[rows], voxel_ids=np.unique(g.voxel_ids[rows]),
                       box=fit_oriented_box(g.means[rows]), score=0.9, threshold=0.5, threshold_source="fixed")


@pytest.mark.slow
def test_objects_and_undo_history_survive_a_save_and_a_view(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    spec = SourceSpec(synthetic=dict(width=64, height=48, num_frames=12))
    src = open_frames(spec)
    ctl = MappingController(source_factory(spec), lambda: Mapper(LIGHT), first_source=src)
    app = ViewerApp(ctl, None, ViewerConfig(port=0, update_hz=4.0, export_dir=tmp_path))
    ckpt = tmp_path / "map.ckpt"
    saver = Autosaver(ctl, AutosaveConfig(path=ckpt, period_s=0), editor=app.editor)
    app.start()
    try:
        ctl.wait_for(lambda s: s.state == "done", 240)
        hm = ctl.hybrid_map
        before = hm.snapshot(semantics=False, keyframes=False).gaussians
        ids = before.ids[:40]
        ed = app.editor()
        (oid,) = ed.replace_objects([_object(hm, slice(0, 40), "box")])
        assert saver.save("manual") == ckpt
        assert saver.save("manual") is None  # nothing changed since
        ed.replace_objects([_object(hm, slice(0, 40), "crate")])  # a new query result: the map is unchanged
        assert saver.save("manual") == ckpt
        ed.apply([EditOp("translate", f"object {ed.objects()[0].id}", vector=(0.0, 0.0, 0.5))], "lift the crate")
        assert saver.save("manual") == ckpt
    finally:
        app.stop()

    ck = load_checkpoint(ckpt)
    reg, hist = saved_objects(ck)
    assert [o.query for o in reg] == ["crate"] and hist.cursor == 1
    assert hist.entries[0].instruction == "lift the crate"
    moved = ck.hmap.capture_rows(ids).params["means"]
    np.testing.assert_allclose(moved, before.means[:40] + [0, 0, 0.5], atol=1e-5)

    # `view MAP`: a controller without frames on the loaded map; the saved objects are shown and undo works
    mapper = Mapper(ck.mapper_config or LIGHT, None, hybrid_map=ck.hmap)
    ctl2 = MappingController(_NoFrames, lambda: mapper, first_source=_NoFrames(), refine_at_end=False)
    view = ViewerApp(ctl2, None, ViewerConfig(port=0, update_hz=4.0, export_dir=tmp_path, mapping_controls=False))
    view.load_objects(reg, hist)
    saver2 = Autosaver(ctl2, AutosaveConfig(path=tmp_path / "viewed.ckpt", period_s=0), editor=view.editor)
    view.start()
    try:
        ctl2.wait_for(lambda s: s.state == "done", 60)
        assert view.wait_shown(30)
        saver2.mark_saved(ck.hmap, reg, hist)
        assert saver2.save("exit") is None  # loaded and unchanged: nothing to write
        assert [vo.query for vo in view.objects.live()] == ["crate"]
        view.editor().undo()
        np.testing.assert_allclose(ck.hmap.capture_rows(ids).params["means"], before.means[:40], atol=1e-5)
        assert saver2.save("exit") == tmp_path / "viewed.ckpt"
    finally:
        view.stop()
    assert saved_objects(load_checkpoint(tmp_path / "viewed.ckpt"))[1].cursor == 0

    # the command line steps the same saved history back
    capsys.readouterr()
    assert main(["edit", str(ckpt), "undo"]) == 0
    assert "undo: lift the crate" in capsys.readouterr().out
    np.testing.assert_allclose(load_checkpoint(ckpt).hmap.capture_rows(ids).params["means"], before.means[:40],
                               atol=1e-5)
