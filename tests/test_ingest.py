"""Live input with real components: the wire protocol, the ingest endpoint on 127.0.0.1 (port 0), the client, the
bounded queue feeding a real mapper thread, the ``stream`` command.

Bad inputs (wrong token, corrupt PNG, colour/depth size mismatch, a client gone mid-message, a wrong depth scale,
an oversized message, a text message, a wrong protocol version) each get a clear message and the mapper goes on
mapping the frames it had and the ones that come after.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import socket
import struct
import time

import numpy as np
import pytest
from websockets.sync.client import connect

from app.mapping_thread import MappingController
from opengs_fusion.cli import main
from opengs_fusion.datasets.base import Frame
from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource
from opengs_fusion.ingest import protocol as P
from opengs_fusion.ingest.client import IngestClient, IngestError, IngestRejected
from opengs_fusion.ingest.queue import FrameQueue, QueueConfig
from opengs_fusion.ingest.server import IngestConfig, IngestServer
from opengs_fusion.mapping.mapper import Mapper, MapperConfig

TOKEN = "test-token-5f1e"


def fast_config(**kw: object) -> MapperConfig:
    return MapperConfig(keyframe_every=4, keyframe_translation=100.0, keyframe_rotation_deg=360.0, iters_new=2,
                        iters_window=1, **kw)


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    """16 frames of the synthetic room at 80x60 (posed, with instance / class masks)."""
    return list(SyntheticSource(SyntheticConfig(width=80, height=60, num_frames=16)))


@dataclasses.dataclass
class Live:
    queue: FrameQueue
    server: IngestServer
    controller: MappingController

    def wait_integrated(self, n: int, timeout: float = 120.0) -> None:
        end = time.monotonic() + timeout
        while self.queue.counters().integrated < n:
            assert time.monotonic() < end, f"integrated {self.queue.counters()} < {n}"
            assert self.controller.status().state in ("running", "waiting", "paused"), self.controller.status().error
            time.sleep(0.05)


@pytest.fixture()
def live():
    """An endpoint on a free loopback port, its queue feeding a running mapper thread (geometry only)."""
    queue = FrameQueue(QueueConfig(capacity=64, hurry_backlog=None, interleave=False))
    server = IngestServer(queue, IngestConfig(port=0, token=TOKEN)).start()
    ctl = MappingController(lambda: queue, lambda: Mapper(fast_config()), first_source=queue).start()
    yield Live(queue, server, ctl)
    server.stop()
    ctl.stop()


# ---------------------------------------------------------------------------------------------------------------
# Protocol
@pytest.mark.parametrize("depth_format", ["png", "raw16"])
def test_frame_round_trip_is_lossless_with_png(frames: list[Frame], depth_format: str) -> None:
    f = frames[3]
    msg = P.unpack(P.pack(P.encode_frame(f, depth_scale=5000.0, depth_format=depth_format, seq=7)))
    g = P.decode_frame(msg, index=42)
    assert g.index == 42 and g.timestamp == f.timestamp
    np.testing.assert_array_equal(g.rgb, f.rgb)
    np.testing.assert_allclose(g.depth, f.depth, atol=0.5 / 5000 + 1e-6)  # one raw step at most
    np.testing.assert_array_equal(g.K, f.K)
    np.testing.assert_array_equal(g.T_wc, f.T_wc)
    np.testing.assert_array_equal(g.instance_mask, f.instance_mask)
    np.testing.assert_array_equal(g.class_mask, f.class_mask)


def test_jpeg_colour_and_unposed_frames_decode(frames: list[Frame]) -> None:
    f = dataclasses.replace(frames[0], T_wc=None, instance_mask=None, class_mask=None)
    g = P.decode_frame(P.encode_frame(f, color_format="jpeg"), 0)
    assert g.T_wc is None and g.instance_mask is None
    assert np.abs(g.rgb.astype(int) - f.rgb.astype(int)).mean() < 12  # lossy, close


@pytest.mark.parametrize(("change", "code", "words"), [
    ({"color": b"\x89PNG\r\n\x1a\n" + b"garbage" * 10}, "decode", "not a readable image"),
    ({"depth_scale": 0}, "depth", "depth scale"),
    ({"depth_scale": 5.0}, "depth", "depth scale is probably wrong"),
    ({"K": [1.0, 2.0]}, "intrinsics", "'K'"),
    ({"T_wc": [float("nan")] * 16}, "pose", "finite"),
    ({"T_wc": [2.0] * 16}, "pose", "not a rigid"),
    ({"timestamp": "soon"}, "bad_message", "timestamp"),
    ({"depth_format": "raw16"}, "size", "raw16 depth must be"),
])
def test_bad_fields_give_their_reason(frames: list[Frame], change: dict, code: str, words: str) -> None:
    msg = {**P.encode_frame(frames[0], depth_scale=1000.0), **change}
    with pytest.raises(P.ProtocolError) as e:
        P.decode_frame(msg, 0)
    assert e.value.code == code and words in e.value.message


def test_pixel_limit_is_the_loaders_and_checked_before_decoding(frames: list[Frame]) -> None:
    from opengs_fusion.datasets.base import MAX_IMAGE_PIXELS

    assert P.Limits().max_pixels == MAX_IMAGE_PIXELS
    with pytest.raises(P.ProtocolError, match="over the limit of 1000") as e:
        P.decode_frame(P.encode_frame(frames[0]), 0, P.Limits(max_pixels=1000))
    assert e.value.code == "pixels"


def test_hello_checks_version_and_type() -> None:
    assert P.check_hello(P.hello("t")) == "t"
    with pytest.raises(P.ProtocolError, match="version 99 is not supported"):
        P.check_hello({**P.hello("t"), "version": 99})
    with pytest.raises(P.ProtocolError, match="first message must be a 'hello'"):
        P.check_hello({"type": "frame"})
    with pytest.raises(P.ProtocolError, match="text message"):
        P.unpack("hello")


# ---------------------------------------------------------------------------------------------------------------
# Queue
def test_full_queue_drops_oldest_non_keyframe_candidates(frames: list[Frame]) -> None:
    q = FrameQueue(QueueConfig(capacity=4, keyframe_every=4, keyframe_translation=100.0,
                               keyframe_rotation_deg=360.0))
    for i in range(12):
        q.put(dataclasses.replace(frames[i], index=i))
    c = q.counters()
    assert c.received == 12 and c.dropped == 8 and c.queued == 4 and c.balanced
    kept = []
    while (f := q.get(0.01)) is not None:
        kept.append(f.index)
        q.mapped(f)
    # candidates are 0, 4, 8 (every 4th frame): they survive, plus the newest frame
    assert kept == [0, 4, 8, 11]
    assert q.counters().integrated == 4 and q.counters().balanced


def test_closed_queue_ends_iteration_after_its_frames(frames: list[Frame]) -> None:
    q = FrameQueue()
    q.put(frames[0])
    q.close()
    assert [f.index for f in q] == [frames[0].index]
    with pytest.raises(RuntimeError, match="closed"):
        q.put(frames[1])


# ---------------------------------------------------------------------------------------------------------------
# Endpoint + client + mapper
def test_client_frames_reach_the_map(live: Live, frames: list[Frame]) -> None:
    with IngestClient(live.server.url, TOKEN, depth_scale=5000.0, sequence="room") as c:
        acks = [c.send(f) for f in frames[:6]]
    assert [a.frame for a in acks] == list(range(6)) and acks[-1].seq == 6
    live.wait_integrated(6)
    st = live.controller.status()
    assert st.frames_done == 6 and st.keyframes == 2 and st.gaussians > 0
    assert live.queue.counters().sequences == ("room",)
    assert live.server.url.startswith("ws://127.0.0.1:") and live.server.url.endswith("/ingest")


def test_idle_stream_reports_waiting_with_no_rate_then_running_again(frames: list[Frame]) -> None:
    """A live source that stops sending (without closing) is "waiting" with 0 FPS, not "running" at the last
    window's rate; the next frame makes it "running" again."""
    queue = FrameQueue(QueueConfig(capacity=16, hurry_backlog=None, interleave=False))
    ctl = MappingController(lambda: queue, lambda: Mapper(fast_config()), first_source=queue,
                            idle_after_s=0.3).start()
    try:
        for f in frames[:3]:
            queue.put(f)
        st = ctl.wait_for(lambda s: s.frames_done == 3, 120)
        st = ctl.wait_for(lambda s: s.state == "waiting", 10)
        assert st.fps == 0.0 and st.mean_fps > 0 and st.frames_done == 3
        queue.put(frames[3])
        st = ctl.wait_for(lambda s: s.frames_done == 4, 60)  # polled every 20 ms: seen well within 0.3 s
        assert st.state == "running" and st.fps > 0
    finally:
        ctl.stop()


def test_wrong_token_refused_and_not_logged(live: Live, frames: list[Frame], caplog) -> None:
    caplog.set_level(logging.DEBUG)
    wrong = "not-the-token-b7c2"
    with pytest.raises(IngestError, match="wrong token"):
        IngestClient(live.server.url, wrong)
    assert "wrong token" in caplog.text
    assert wrong not in caplog.text and TOKEN not in caplog.text
    with IngestClient(live.server.url, TOKEN) as c:  # the server still serves good clients
        c.send(frames[0])
    live.wait_integrated(1)


def test_corrupt_png_and_size_mismatch_are_refused_and_mapping_goes_on(live: Live, frames: list[Frame]) -> None:
    with IngestClient(live.server.url, TOKEN, depth_scale=5000.0) as c:
        c.send(frames[0])
        bad = P.encode_frame(frames[1], depth_scale=5000.0, seq=100)
        png = bytearray(bad["color"])
        png[len(png) // 2:] = b"\x00" * (len(png) - len(png) // 2)  # truncated / zeroed image data
        with pytest.raises(IngestRejected, match="color") as e:
            c.send_message({**bad, "color": bytes(png)})
        assert e.value.code == "decode" and e.value.seq == 100
        small = dataclasses.replace(frames[2], rgb=frames[2].rgb[:30, :40])
        msg = P.encode_frame(frames[2], depth_scale=5000.0)
        msg["color"] = P.encode_color(small.rgb)
        with pytest.raises(IngestRejected, match="colour is 40x30 but depth is 80x60") as e:
            c.send_message(msg)
        assert e.value.code == "size"
        c.send(frames[3])  # the same connection goes on
    live.wait_integrated(2)
    c_ = live.queue.counters()
    assert c_.rejected == 2 and c_.received == 2 and live.controller.status().state in ("running", "waiting")


def test_client_gone_mid_message_keeps_what_it_sent(live: Live, frames: list[Frame], caplog) -> None:
    caplog.set_level(logging.INFO)
    with IngestClient(live.server.url, TOKEN, depth_scale=5000.0) as c:
        c.send(frames[0])
    conn = connect(live.server.url)
    conn.send(P.pack(P.hello(TOKEN)))
    assert P.unpack(conn.recv(timeout=10))["type"] == "welcome"
    conn.send(P.pack(P.encode_frame(frames[1], depth_scale=5000.0)))
    conn.recv(timeout=10)
    # a binary WebSocket frame announcing 100 kB, 1 kB of it sent, then the socket closed without a close frame
    header = bytes([0x82, 0x80 | 127]) + struct.pack("!Q", 100_000) + os.urandom(4)
    conn.socket.sendall(header + b"\x00" * 1000)
    conn.socket.shutdown(socket.SHUT_RDWR)
    conn.socket.close()
    deadline = time.monotonic() + 10
    while "disconnected" not in caplog.text and time.monotonic() < deadline:
        time.sleep(0.05)
    assert "disconnected" in caplog.text and "what it sent before is kept" in caplog.text
    live.wait_integrated(2)
    with IngestClient(live.server.url, TOKEN, depth_scale=5000.0) as c:
        c.send(frames[2])
    live.wait_integrated(3)
    deadline = time.monotonic() + 10
    while live.queue.counters().clients and time.monotonic() < deadline:  # the server sees the close a bit later
        time.sleep(0.05)
    assert live.queue.counters().received == 3 and live.queue.counters().clients == 0


def test_oracle_server_refuses_frames_without_labels(frames: list[Frame]) -> None:
    queue = FrameQueue(class_names=["none", "chair"])
    server = IngestServer(queue, IngestConfig(port=0, token=TOKEN)).start()
    try:
        with IngestClient(server.url, TOKEN, depth_scale=5000.0) as c:
            unlabelled = dataclasses.replace(frames[0], instance_mask=None, class_mask=None)
            with pytest.raises(IngestRejected, match="label-oracle semantics"):
                c.send(unlabelled)
            assert c.send(frames[0]).frame >= 0
        assert queue.counters().received == 1 and queue.counters().rejected == 1
    finally:
        server.stop()


def _welcomed(url: str):  # type: ignore[no-untyped-def]
    conn = connect(url, max_size=2**20, compression=None)
    conn.send(P.pack(P.hello(TOKEN)))
    assert P.unpack(conn.recv(timeout=10))["type"] == "welcome"
    return conn


@pytest.mark.parametrize("threads", [0, 3])
def test_pipelined_frames_are_answered_and_queued_in_arrival_order(frames: list[Frame], threads: int) -> None:
    """16 messages in flight at once (more than the server's window), a corrupt one and a text one among them:
    one reply per message, in the order sent; the queue holds the good frames in that order with rising indices,
    decoded on the pool (3 threads) or in the connection's thread (0)."""
    queue = FrameQueue(QueueConfig(capacity=64))
    server = IngestServer(queue, IngestConfig(port=0, token=TOKEN, decode_threads=threads)).start()
    assert server.config.window == (2 if threads == 0 else 6)
    try:
        conn = _welcomed(server.url)
        bad = {5, 11}
        for k, f in enumerate(frames):
            msg = P.encode_frame(f, depth_scale=5000.0, seq=k)
            if k == 5:
                msg["color"] = b"\x89PNG\r\n\x1a\n" + b"garbage" * 10
            conn.send("not msgpack" if k == 11 else P.pack(msg))
        replies = [P.unpack(conn.recv(timeout=30)) for _ in frames]
        conn.close()
        assert [r["type"] for r in replies] == ["error" if k in bad else "ack" for k in range(len(frames))]
        assert [r["seq"] for r in replies if r["type"] == "ack"] == [k for k in range(len(frames)) if k not in bad]
        assert replies[5]["seq"] == 5 and replies[5]["code"] == "decode" and replies[11]["code"] == "bad_message"
        indices = [r["frame"] for r in replies if r["type"] == "ack"]
        assert indices == sorted(indices) and len(set(indices)) == len(indices)
        got = []
        while (f := queue.get(0.01)) is not None:
            got.append((f.index, f.timestamp))
            queue.mapped(f)
        assert got == [(i, frames[k].timestamp) for i, k in zip(indices, (k for k in range(16) if k not in bad))]
        c = queue.counters()
        assert c.received == 14 and c.rejected == 2 and c.balanced
    finally:
        server.stop()


def test_pipelining_client_that_leaves_keeps_its_frames(frames: list[Frame]) -> None:
    """A client that sends 16 frames and closes without reading a reply: every frame it sent is queued."""
    queue = FrameQueue(QueueConfig(capacity=64))
    server = IngestServer(queue, IngestConfig(port=0, token=TOKEN, decode_threads=2)).start()
    try:
        conn = _welcomed(server.url)
        for k, f in enumerate(frames):
            conn.send(P.pack(P.encode_frame(f, depth_scale=5000.0, seq=k)))
        conn.close()
        end = time.monotonic() + 30
        while (queue.counters().received < len(frames) or queue.counters().clients) and time.monotonic() < end:
            time.sleep(0.02)
        c = queue.counters()
        assert c.received == len(frames) and c.clients == 0 and c.rejected == 0
        with IngestClient(server.url, TOKEN, depth_scale=5000.0) as client:  # the server goes on
            assert client.send(frames[0]).frame == len(frames)
    finally:
        server.stop()
    with pytest.raises(ValueError, match="decode_threads"):
        IngestConfig(token=TOKEN, decode_threads=-1)


def test_oversized_text_and_version_messages(frames: list[Frame]) -> None:
    queue = FrameQueue()
    server = IngestServer(queue, IngestConfig(port=0, token=TOKEN,
                                              limits=P.Limits(max_message_bytes=20_000))).start()
    try:
        with IngestClient(server.url, TOKEN) as c:
            big = P.encode_frame(frames[0])
            big["color"] = os.urandom(30_000)
            with pytest.raises(IngestError, match="closed the connection"):
                c.send_message(big)
        conn = connect(server.url)
        conn.send(P.pack({**P.hello(TOKEN), "version": 2}))
        reply = P.unpack(conn.recv(timeout=10))
        assert reply["code"] == "version" and "speaks version 1" in reply["message"]
        conn.close()
        with IngestClient(server.url, TOKEN) as c:
            c._conn.send("a text message")
            reply = P.unpack(c._conn.recv(timeout=10))
            assert reply["type"] == "error" and reply["code"] == "bad_message"
            assert c.send(frames[0]).frame >= 0
        with pytest.raises(ValueError, match="needs a token"):
            IngestServer(queue, IngestConfig(token=""))
    finally:
        server.stop()


def test_slow_mapper_drops_bounded_and_counters_add_up(frames: list[Frame]) -> None:
    """A paused mapper (slower than any camera): the queue holds ``capacity`` frames, the rest are dropped, the
    candidates kept; once resumed every held frame is integrated and received = integrated + dropped."""
    queue = FrameQueue(QueueConfig(capacity=5, keyframe_every=4))
    server = IngestServer(queue, IngestConfig(port=0, token=TOKEN)).start()
    ctl = MappingController(lambda: queue, lambda: Mapper(fast_config()), first_source=queue,
                            start_paused=True).start()
    try:
        with IngestClient(server.url, TOKEN, depth_scale=5000.0) as c:
            acks = [c.send(f) for f in frames]
        assert max(a.queued for a in acks) == 5 and acks[-1].dropped == len(frames) - 5
        ctl.resume()
        end = time.monotonic() + 120
        while queue.counters().integrated < 5:
            assert time.monotonic() < end
            time.sleep(0.05)
        c_ = queue.counters()
        assert c_.received == c_.integrated + c_.dropped == len(frames) and c_.peak_queued == 5
        assert ctl.status().frames_done == 5
    finally:
        server.stop()
        ctl.stop()


def test_hurry_skips_window_iterations(frames: list[Frame]) -> None:
    counts: list[int] = []

    class Counting(Mapper):
        def optimise(self, keyframe_indices, scales=None):  # type: ignore[no-untyped-def]
            counts.append(len(keyframe_indices))
            return super().optimise(keyframe_indices, scales)

    m = Counting(fast_config())
    assert m.step(frames[0]).keyframe and counts == [3]
    for f in frames[1:4]:
        m.step(f)
    info = m.step(frames[4], hurry=True)
    assert info.keyframe and info.hurried and counts == [3, 2]  # iters_new only


def test_frames_arriving_during_a_keyframe_are_integrated_between_its_iterations(frames: list[Frame]) -> None:
    """8 frames wait when the mapper starts: the first becomes a keyframe, the other 7 are TSDF-integrated after
    its first optimisation iteration (never keyframes themselves), so the TSDF is not held up by the optimiser."""
    queue = FrameQueue(QueueConfig(capacity=16))
    for f in frames[:8]:
        queue.put(f)
    ctl = MappingController(lambda: queue, lambda: Mapper(fast_config()), first_source=queue).start()
    try:
        end = time.monotonic() + 120
        while queue.counters().integrated < 8:
            assert time.monotonic() < end, queue.counters()
            time.sleep(0.05)
        c = queue.counters()
        st = ctl.wait_for(lambda s: s.frames_done == 8, 30)
        assert st.keyframes == 1 and c.balanced and c.dropped == 0
        assert c.hurried == 8  # the keyframe itself hurried too (7 waiting >= hurry_backlog 4)
        assert ctl.mapper.frames_seen == 8 and len(ctl.mapper.trajectory) == 8
    finally:
        ctl.stop()


# ---------------------------------------------------------------------------------------------------------------
# The stream command
def test_stream_command_pushes_a_dataset_folder(tmp_path, monkeypatch, capsys) -> None:
    from opengs_fusion.datasets.synthetic import write_synthetic

    room = tmp_path / "room"
    write_synthetic(SyntheticSource(SyntheticConfig(width=80, height=60, num_frames=6)), room)
    queue = FrameQueue(QueueConfig(capacity=64))
    server = IngestServer(queue, IngestConfig(port=0, token=TOKEN)).start()
    try:
        monkeypatch.setenv("OPENGS_INGEST_TOKEN", TOKEN)
        assert main(["stream", str(room), "--to", server.url, "--rate", "0"]) == 0
        assert "streamed 6 frames (0 refused)" in capsys.readouterr().out
        c = queue.counters()
        assert c.received == 6 and c.sequences == ("room",)
        f = queue.get(0.1)
        assert f is not None and f.instance_mask is not None and f.T_wc is not None
        # a rate the 6 frames cannot keep (each waits for its reply): the run says it fell short
        assert main(["stream", str(room), "--to", server.url, "--rate", "100000"]) == 0
        assert "short of --rate 100000" in capsys.readouterr().err
        monkeypatch.setenv("OPENGS_INGEST_TOKEN", "wrong")
        assert main(["stream", str(room), "--to", server.url]) == 2
        assert "wrong token" in capsys.readouterr().err
        monkeypatch.delenv("OPENGS_INGEST_TOKEN")
        assert main(["stream", str(room), "--to", server.url]) == 2
        err = capsys.readouterr().err
        assert "pass --token or set OPENGS_INGEST_TOKEN" in err and "(no frame sent)" in err
    finally:
        server.stop()
    assert main(["stream", str(room), "--to", server.url, "--token", TOKEN]) == 2
    assert "cannot connect" in capsys.readouterr().err


def test_serve_flag_rules(tmp_path, capsys) -> None:
    assert main(["serve", "--ingest", "--data", str(tmp_path), "--format", "synthetic"]) == 2
    assert "drop --data" in capsys.readouterr().err
    assert main(["serve"]) == 2
    assert "--ingest for live input" in capsys.readouterr().err
    assert main(["serve", "--ingest", "--semantics", "oracle"]) == 2
    assert "needs --class-names" in capsys.readouterr().err
    assert main(["view", str(tmp_path)]) == 2
    assert "has no map.ckpt" in capsys.readouterr().err


def test_ingest_decode_threads_flag() -> None:
    import argparse

    from app.live import add_ingest_arguments, make_ingest

    p = argparse.ArgumentParser()
    add_ingest_arguments(p)
    p.add_argument("--keyframe-every", type=int, default=None)
    _, server, _ = make_ingest(p.parse_args(["--ingest", "--ingest-token", TOKEN]))
    assert server.config.decode_threads == min(4, os.cpu_count() or 1)
    _, server, _ = make_ingest(p.parse_args(["--ingest", "--ingest-token", TOKEN, "--ingest-decode-threads", "3"]))
    assert server.config.decode_threads == 3 and server.config.window == 6
    with pytest.raises(ValueError, match="--ingest-decode-threads"):
        make_ingest(p.parse_args(["--ingest", "--ingest-token", TOKEN, "--ingest-decode-threads", "-1"]))
