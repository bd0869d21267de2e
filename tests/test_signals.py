"""Ctrl-C / SIGTERM save what was done: ``map`` and ``serve`` leave a loadable checkpoint (``serve``'s holds the
last edit made while mapping ran)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from app.autosave import AutosaveConfig, Autosaver
from app.commands import serve_until_stopped
from app.mapping_thread import MappingController
from app.sources import SourceSpec, open_frames, source_factory
from app.viewer import ViewerApp, ViewerConfig
from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource, write_synthetic
from opengs_fusion.edit import EditOp
from opengs_fusion.io.checkpoint import load_checkpoint
from opengs_fusion.mapping.mapper import Mapper, MapperConfig
from opengs_fusion.query.objects import QueryObject, fit_oriented_box

ROOT = Path(__file__).resolve().parents[1]
LIGHT = MapperConfig(keyframe_every=4, keyframe_translation=100.0, keyframe_rotation_deg=360.0, iters_new=2,
                     iters_window=1)


@pytest.fixture(scope="module")
def long_room(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("room") / "room"
    write_synthetic(SyntheticSource(SyntheticConfig(num_frames=400, width=64, height=48)), out)
    return out


class _Lines:
    """Collects a pipe's text in a thread (so the test can wait for a line without blocking on the pipe)."""

    def __init__(self, pipe) -> None:  # type: ignore[no-untyped-def]
        self.text = ""
        self._t = threading.Thread(target=self._read, args=(pipe,), daemon=True)
        self._t.start()

    def _read(self, pipe) -> None:  # type: ignore[no-untyped-def]
        for chunk in iter(lambda: pipe.read(1), ""):
            self.text += chunk

    def wait_for(self, pattern: str, timeout: float) -> re.Match:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = re.search(pattern, self.text)
            if m:
                return m
            time.sleep(0.1)
        raise AssertionError(f"{pattern!r} not seen in {timeout} s; output:\n{self.text[-2000:]}")


def _spawn(*argv: str) -> tuple[subprocess.Popen, _Lines, _Lines]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen([sys.executable, "-m", "opengs_fusion.cli", *argv], cwd=ROOT, env=env, text=True,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    return p, _Lines(p.stdout), _Lines(p.stderr)


@pytest.mark.slow
def test_sigint_during_map_saves_a_resumable_checkpoint(long_room: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    p, so, se = _spawn("map", "--data", str(long_room), "--format", "synthetic", "--out", str(out),
                       "--iters", "3")
    try:
        se.wait_for(r"mapping:.*\| ?([5-9]|\d\d+)/400", 600)  # a few frames mapped
        p.send_signal(signal.SIGINT)
        assert p.wait(120) == 130, se.text[-2000:]
    finally:
        p.kill()
    assert "interrupted by SIGINT" in so.text
    ck = load_checkpoint(out / "map.ckpt")
    seen = int(ck.mapper_state["frames_seen"])
    assert 5 <= seen < 400 and ck.hmap.stats()["gaussians"] > 0
    assert (out / "mesh.ply").is_file() and (out / "summary.json").is_file()


@pytest.mark.slow
def test_sigterm_during_serve_saves_a_loadable_checkpoint(long_room: Path, tmp_path: Path) -> None:
    ckpt = tmp_path / "live.ckpt"
    p, so, se = _spawn("serve", "--data", str(long_room), "--format", "synthetic", "--semantics", "none",
                       "--port", "0", "--export-dir", str(tmp_path), "--checkpoint", str(ckpt),
                       "--autosave-s", "0", "--resize", "48x36", "--iters-new", "1", "--iters-window", "0")
    try:
        so.wait_for(r"OpenGS-Fusion viewer: http", 600)
        time.sleep(4.0)
        p.send_signal(signal.SIGTERM)
        assert p.wait(120) == 130, se.text[-2000:]
    finally:
        p.kill()
    assert "map saved to" in se.text
    ck = load_checkpoint(ckpt)
    assert ck.hmap.stats()["gaussians"] > 0 and ck.hmap.keyframes[0].width == 48  # --resize was applied
    assert ck.extra["format"] == "synthetic"


@pytest.mark.slow
def test_sigint_during_serve_keeps_the_last_edit(tmp_path: Path) -> None:
    """SIGINT to this process while the mapper runs and right after an edit: the checkpoint written on the way out
    holds the edited (frozen) Gaussians where the edit put them, and the mapper state agrees with the map."""
    spec = SourceSpec(synthetic=dict(width=64, height=48, num_frames=400))
    src = open_frames(spec)
    ctl = MappingController(source_factory(spec), lambda: Mapper(LIGHT), first_source=src)
    app = ViewerApp(ctl, None, ViewerConfig(port=0, update_hz=2.0, export_dir=tmp_path))
    saver = Autosaver(ctl, AutosaveConfig(path=tmp_path / "map.ckpt", period_s=0))
    saver.add_gui(app.server)
    app.start()
    ctl.wait_for(lambda s: s.frames_done >= 5, 240)
    g = ctl.hybrid_map.snapshot(semantics=False, keyframes=False).gaussians
    ids = g.ids[:30]
    ed = app.editor()
    obj = QueryObject(id=0, query="thing", gaussian_ids=ids, voxel_ids=np.unique(g.voxel_ids[:30]),
                      box=fit_oriented_box(g.means[:30]), score=1.0, threshold=0.5, threshold_source="fixed")
    (oid,) = ed.replace_objects([obj])
    ed.apply([EditOp("translate", f"object {oid}", vector=(0.0, 0.0, 0.5))])
    edited = ctl.hybrid_map.capture_rows(ids).params["means"]
    np.testing.assert_allclose(edited, g.means[:30] + [0, 0, 0.5], atol=1e-5)
    timer = threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    assert serve_until_stopped(app, saver) == 130
    assert not ctl.running
    ck = load_checkpoint(tmp_path / "map.ckpt")
    got = ck.hmap.capture_rows(ids)
    assert np.array_equal(np.sort(got.ids), np.sort(ids))
    np.testing.assert_array_equal(got.params["means"], edited)
    assert int(ck.mapper_state["frames_seen"]) == ck.hmap.stats()["frames"]
