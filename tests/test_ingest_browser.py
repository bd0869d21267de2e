"""Live input end to end: ``opengs-fusion serve --ingest`` on the loopback, ``opengs-fusion stream`` pushing 100
frames of the synthetic room at 30 Hz, the map growing in a real headless Chromium, the counters adding up, the
live map equal to the map of the same frames read from disk; then ``view`` of the saved map and ``serve --resume``
into it. Every server is a real subprocess on free ports and is stopped with SIGTERM (it saves and exits).
"""

from __future__ import annotations

import json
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
from browser_utils import chromium_available, node_names, wait_until

from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource, write_synthetic

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.skipif(not chromium_available(), reason="needs /usr/bin/chromium and playwright-python"),
]
TOKEN = "e2e-ingest-token-91c"
FRAMES = 100
# the light mapper of the viewer tests, the same on both sides: a keyframe every 4 frames, 1 + 2 iterations
MAPPER_FLAGS = ["--keyframe-every", "4", "--iters-new", "1", "--iters-window", "2"]
OFFLINE_FLAGS = ["--keyframe-every", "4", "--iters", "3"]  # map's --iters 3 splits into 1 new + 2 window


class Proc:
    """A CLI subprocess whose stdout / stderr lines are collected by a thread."""

    def __init__(self, *args: str) -> None:
        env = {**os.environ, "OPENGS_INGEST_TOKEN": TOKEN, "PYTHONUNBUFFERED": "1"}
        self.p = subprocess.Popen([sys.executable, "-m", "opengs_fusion.cli", *args], stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, env=env)
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.append(line.rstrip())

    def find(self, pattern: str, timeout: float = 180.0) -> str:
        rx = re.compile(pattern)

        def hit() -> str | None:
            if self.p.poll() is not None and not any(rx.search(x) for x in self.lines):
                raise AssertionError(f"process exited {self.p.returncode}:\n" + "\n".join(self.lines[-30:]))
            return next((m.group(1) for x in self.lines if (m := rx.search(x))), None)

        return str(wait_until(hit, timeout, pattern))

    def stop(self, timeout: float = 120.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
        try:
            return self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            raise


def serve(*extra: str) -> tuple[Proc, str, str]:
    """A ``serve --ingest`` subprocess on free ports: (process, viewer URL, ingest URL)."""
    proc = Proc("serve", "--ingest", "--ingest-port", "0", "--port", "0", "--autosave-s", "0", *MAPPER_FLAGS, *extra)
    ingest = proc.find(r"^ingest: (ws://127\.0\.0\.1:\d+/ingest)$")
    viewer = proc.find(r"OpenGS-Fusion viewer: (http://\S+)")
    return proc, viewer, ingest


def page_text(page) -> str:  # type: ignore[no-untyped-def]
    return str(page.evaluate("() => document.body.innerText"))


def open_page(browser, url: str):  # type: ignore[no-untyped-def]
    pg = browser.new_page()
    pg.goto(url)
    wait_until(lambda: pg.evaluate("() => !!(window.__viserMutable && window.__viserMutable.nodeRefFromName)"),
               60, "the viser client")
    return pg


@pytest.fixture(scope="module")
def room(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("ingest") / "room"
    write_synthetic(SyntheticSource(SyntheticConfig(width=160, height=120, num_frames=FRAMES)), root)
    return root


@pytest.fixture(scope="module")
def live_run(room: Path, browser) -> dict:  # type: ignore[no-untyped-def]
    """Serve --ingest, stream the room at 30 Hz while a page watches, SIGTERM; what was seen on the way."""
    out = room.parent / "live"
    proc, viewer, ingest = serve("--class-names", str(room / "meta.json"), "--queue-frames", "128", "--no-hurry",
                                 "--export-dir", str(out))
    seen: dict = {"chunks": [], "out": out}
    try:
        page = open_page(browser, viewer)
        seen["chunks_before"] = len(node_names(page, "/map/chunk_"))
        stream = Proc("stream", str(room), "--to", ingest, "--rate", "30")
        t0 = time.monotonic()
        while not re.search(rf"integrated {FRAMES} ", page_text(page)):
            assert time.monotonic() - t0 < 300, page_text(page)[-500:]
            seen["chunks"].append(len(node_names(page, "/map/chunk_")))
            time.sleep(0.5)
        seen["stream_rc"] = stream.p.wait(60)
        seen["stream_lines"] = stream.lines
        seen["stream_s"] = time.monotonic() - t0
        seen["text"] = page_text(page)
        seen["chunks_final"] = len(node_names(page, "/map/chunk_"))
        page.close()
    finally:
        seen["serve_rc"] = proc.stop()
        seen["serve_lines"] = proc.lines
    return seen


def test_stream_grows_the_map_in_the_viewer(live_run: dict) -> None:
    assert live_run["stream_rc"] == 0, live_run["stream_lines"]
    assert any(f"streamed {FRAMES} frames (0 refused)" in x for x in live_run["stream_lines"])
    growing = [n for n in live_run["chunks"] if n > 0]
    assert live_run["chunks_before"] == 0
    assert growing and growing[0] < live_run["chunks_final"], "the page should show the map growing"
    assert all(b >= a for a, b in zip(growing, growing[1:])), growing
    text = live_run["text"]
    assert f"ingest: received {FRAMES} · integrated {FRAMES} · dropped 0 · lost 0" in text
    assert "latency p50" in text


def test_counters_add_up_in_the_summary(live_run: dict) -> None:
    assert live_run["serve_rc"] == 130  # SIGTERM: saved, then exit 130
    summary = json.loads((live_run["out"] / "summary.json").read_text())
    ing = summary["ingest"]
    assert ing["received"] == ing["integrated"] + ing["dropped"] == FRAMES
    assert ing["lost"] == ing["rejected"] == ing["queued"] == 0 and ing["sequences"] == ["room"]
    assert ing["latency_frames"] == FRAMES and ing["latency_p95_ms"] >= ing["latency_p50_ms"] > 0
    assert summary["frames"] == FRAMES and summary["gaussians"] > 0


def test_live_map_equals_the_map_read_from_disk(live_run: dict, room: Path) -> None:
    from opengs_fusion.io.checkpoint import load_checkpoint

    off = room.parent / "offline"
    done = subprocess.run([sys.executable, "-m", "opengs_fusion.cli", "map", "--data", str(room), "--format",
                           "synthetic", "--out", str(off), "--semantics", "oracle", "--no-progress", *OFFLINE_FLAGS],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    a = load_checkpoint(live_run["out"] / "map.ckpt")
    b = load_checkpoint(off / "map.ckpt")
    sa, sb = a.hmap.stats(), b.hmap.stats()
    for k in ("keyframes", "gaussians", "semantic_voxels", "tsdf_blocks"):
        assert abs(sa[k] - sb[k]) <= 0.01 * sb[k], (k, sa, sb)
    ga, gb = a.hmap.snapshot().gaussians, b.hmap.snapshot().gaussians
    if len(ga.means) == len(gb.means):
        np.testing.assert_allclose(ga.means, gb.means, atol=1e-3)
        np.testing.assert_allclose(ga.colors, gb.colors, atol=1e-2)
    assert a.mapper_state["frames_seen"] == b.mapper_state["frames_seen"] == FRAMES


def test_view_shows_the_saved_map_without_mapping(live_run: dict, browser) -> None:  # type: ignore[no-untyped-def]
    # exported into the live run's own folder: viewing without edits must leave its checkpoint and summary as they are
    out = live_run["out"]
    summary, ckpt = (out / "summary.json").read_bytes(), (out / "map.ckpt").stat().st_mtime_ns
    assert json.loads(summary)["ingest"]["integrated"] > 0
    proc = Proc("view", str(out), "--port", "0", "--export-dir", str(out))
    try:
        url = proc.find(r"OpenGS-Fusion viewer: (http://\S+)")
        assert any("saved map, no mapping" in x for x in proc.lines)
        page = open_page(browser, url)
        wait_until(lambda: len(node_names(page, "/map/chunk_")) > 0, 120, "the saved map's chunks")
        assert page.get_by_role("button", name="Pause").count() == 0 or not page.get_by_role(
            "button", name="Pause").first.is_visible()
        from opengs_fusion.io.checkpoint import read_manifest

        assert read_manifest(live_run["out"] / "map.ckpt")  # the map file view read is intact
        wait_until(lambda: "Gaussians" in page_text(page) and "saved map" in page_text(page), 60, "the map's stats")
        assert "frame 0/0" not in page_text(page)  # nothing is mapped: no frame counter, no FPS
        assert "ingest:" not in page_text(page)
        page.close()
    finally:
        assert proc.stop() == 130
    assert (out / "summary.json").read_bytes() == summary and (out / "map.ckpt").stat().st_mtime_ns == ckpt
    wait_until(lambda: any("map unchanged" in x for x in proc.lines), 10, "the 'map unchanged' line")
    assert not any("map saved to" in x for x in proc.lines)


def test_serve_resume_continues_into_the_saved_map(live_run: dict, room: Path) -> None:
    from opengs_fusion.io.checkpoint import load_checkpoint

    out = room.parent / "resumed"
    # autosave every second: summary.json (written with each save) shows the counters while it runs
    proc, _viewer, ingest = serve("--resume", str(live_run["out"]), "--class-names", str(room / "meta.json"),
                                  "--export-dir", str(out), "--autosave-s", "1")
    try:
        assert any(f"after {FRAMES} frames" in x for x in proc.lines)
        stream = subprocess.run([sys.executable, "-m", "opengs_fusion.cli", "stream", str(room), "--to", ingest,
                                 "--token", TOKEN, "--max-frames", "8", "--rate", "0"], capture_output=True,
                                text=True, timeout=300)
        assert stream.returncode == 0, stream.stderr

        def integrated() -> int:
            try:
                return int(json.loads((out / "summary.json").read_text())["ingest"]["integrated"])
            except (OSError, ValueError, KeyError):
                return 0

        wait_until(lambda: integrated() == 8, 180, "the 8 streamed frames mapped into the resumed map")
    finally:
        rc = proc.stop()
    assert rc == 130
    ck = load_checkpoint(out / "map.ckpt")
    assert ck.mapper_state["frames_seen"] == FRAMES + 8
    assert ck.hmap.stats()["keyframes"] > load_checkpoint(live_run["out"] / "map.ckpt").hmap.stats()["keyframes"]
