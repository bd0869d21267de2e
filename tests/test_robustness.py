"""Bounded work and nothing lost: edit caps, a linear grammar, edited Gaussians frozen against the running mapper."""

from __future__ import annotations

import time

import numpy as np
import pytest

from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource
from opengs_fusion.edit import EditError, EditOp, Editor, ObjectRegistry, parse_instruction
from opengs_fusion.edit.grammar import MAX_INSTRUCTION_CHARS, MAX_OPERATIONS
from opengs_fusion.map.gaussians import PARAMS
from opengs_fusion.mapping.mapper import Mapper, MapperConfig
from opengs_fusion.query.objects import QueryObject, fit_oriented_box


def test_instruction_length_cap_is_a_clear_error():
    with pytest.raises(EditError, match="instruction too long"):
        parse_instruction("move the chair 1 m left " + "x" * MAX_INSTRUCTION_CHARS)
    assert parse_instruction("move the chair 1 m left")[0].kind == "translate"


def test_operation_count_cap_in_the_grammar_and_in_the_editor():
    many = " and ".join(["delete the chair"] * (MAX_OPERATIONS + 1))
    with pytest.raises(EditError, match="too many operations"):
        parse_instruction(many)
    assert len(parse_instruction(" and ".join(["delete the chair"] * MAX_OPERATIONS))) == MAX_OPERATIONS
    # the same cap holds for ops from elsewhere (an LLM answer)
    mapper = Mapper(MapperConfig())
    ops = [EditOp("delete", "the chair")] * (MAX_OPERATIONS + 1)
    with pytest.raises(EditError, match="too many operations"):
        Editor(mapper.map, ObjectRegistry()).apply(ops)


def test_trailing_punctuation_strip_is_linear():
    """A long run of "!" that is not at the end cost quadratic time with the old ``[!?.]+$`` regex."""
    from opengs_fusion.edit.grammar import _normalize

    t0 = time.perf_counter()
    assert _normalize("delete the chair " + "!" * 200_000 + " x").endswith("x")  # the old regex: minutes
    assert time.perf_counter() - t0 < 0.5
    assert parse_instruction("delete the chair!!!?.")[0].target == "the chair"


def _rows(mapper: Mapper, ids: np.ndarray) -> dict[str, np.ndarray]:
    r = mapper.map.capture_rows(ids)
    return {"ids": r.ids, **{f"p.{k}": r.params[k] for k in PARAMS}, **{f"m.{k}": r.exp_avg[k] for k in PARAMS}}


def _equal(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_edited_gaussians_are_frozen_while_mapping_goes_on_and_undo_is_exact():
    """Move an object mid-run: the mapper's later iterations and prunes leave it where the edit put it, and undo
    (after those prunes) restores the pre-edit rows bit-for-bit; the freeze survives a checkpoint."""
    src = SyntheticSource(SyntheticConfig(num_frames=300, width=64, height=48))
    cfg = MapperConfig(keyframe_every=2, keyframe_rotation_deg=360.0, keyframe_translation=100.0,
                       iters_new=3, iters_window=3)  # fmt: skip
    mapper = Mapper(cfg)
    for i in range(4):
        mapper.step(src.frame(i))
    g = mapper.map.snapshot(semantics=False, keyframes=False).gaussians
    ids = g.ids[:40]
    reg = ObjectRegistry()
    reg.add(QueryObject(id=0, query="chair", gaussian_ids=ids, voxel_ids=np.unique(g.voxel_ids[:40]),
                        box=fit_oriented_box(g.means[:40]), score=0.9, threshold=0.6, threshold_source="fixed"))
    before = _rows(mapper, ids)
    ed = Editor(mapper.map, reg)
    ed.apply(parse_instruction("move the chair 10 cm up"))
    moved = _rows(mapper, ids)
    assert not _equal(before, moved)
    others = g.ids[40:]
    others_before = _rows(mapper, others)
    for i in range(4, 10):
        mapper.step(src.frame(i))
    assert _equal(_rows(mapper, ids), moved), "the mapper changed or pruned edited Gaussians"
    assert not _equal(_rows(mapper, others), others_before), "the rest of the map was not optimised at all"
    ed.undo()
    assert _equal(_rows(mapper, ids), before)
    ed.redo()
    assert _equal(_rows(mapper, ids), moved)
    from opengs_fusion.map.hybrid import HybridMap

    h2 = HybridMap(mapper.map.tsdf_config)
    h2.load_state(mapper.map.export_state())
    assert np.array_equal(h2.frozen_ids, np.sort(ids))


# ---------------------------------------------------------------------------------------------------------------
# The MLLM judge: bounded requests, a parser that falls back


def _judge(url: str, **kw: object):  # type: ignore[no-untyped-def]
    from opengs_fusion.query.judges import OpenAIJudge, OpenAIJudgeConfig

    cfg = dict(base_url=url, model="m", api_key_env="", timeout=5.0, max_retries=2, backoff=0.01)
    cfg.update(kw)
    return OpenAIJudge(OpenAIJudgeConfig(**cfg))  # type: ignore[arg-type]


def _ctx_images(n: int = 5):  # type: ignore[no-untyped-def]
    from opengs_fusion.map.snapshot import KeyframeInfo
    from opengs_fusion.query.judges import JudgeContext

    kf = KeyframeInfo(0, np.eye(4), np.eye(3), 32, 24)
    ctx = JudgeContext(thresholds=np.linspace(0.3, 0.7, n), keyframe=kf, keyframe_index=0,
                       masks=[np.zeros((24, 32), bool)] * n, seed_mask=None, crop=(0, 0, 32, 24), scale=1.0,
                       query_embedding=np.ones(4, np.float32) / 2)
    return ctx, [np.zeros((24, 32, 3), np.uint8)] * n


def test_parser_survives_huge_digit_runs_and_deep_json():
    from opengs_fusion.query.judges.openai import _parse_body, parse_index

    assert parse_index("9" * 5000 + " so image 3", 5) == (2, False)
    assert parse_index("1" * 100_000, 5) == (2, True)
    assert _parse_body(b"[" * 200_000 + b"]" * 200_000).startswith("[")  # too deep for json: the text itself
    assert _parse_body(b'{"choices": [{"message": {"content": "' + b"7" * 10_000 + b' 2"}}]}').endswith("2")


def test_deeply_nested_body_and_oversized_body_from_a_real_server():
    from mllm_server import MLLMServer, Scripted

    from opengs_fusion.query.judges import JudgeError

    ctx, ims = _ctx_images()
    with MLLMServer([Scripted(200, body=b'{"a":' * 50_000 + b"1" + b"}" * 50_000)]) as srv:
        dec = _judge(srv.base_url).pick("bin", ims, ctx)
    assert dec.fallback and dec.index == 2
    with MLLMServer([Scripted(200, body=b"x" * 4096)]) as srv:
        with pytest.raises(JudgeError, match="at most 1000"):
            _judge(srv.base_url, max_response_bytes=1000).pick("bin", ims, ctx)


class _TrickleServer:
    """A loopback HTTP server whose 200 response body arrives one byte every ``gap`` seconds (a slowloris)."""

    def __init__(self, gap: float = 0.1, size: int = 1000) -> None:
        import http.server
        import threading

        outer = self

        class H(http.server.BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802
                self.rfile.read(int(self.headers.get("content-length", 0)))
                self.send_response(200)
                self.send_header("content-length", str(size))
                self.end_headers()
                for _ in range(size):
                    if outer.closing:
                        return
                    self.wfile.write(b" ")
                    self.wfile.flush()
                    time.sleep(gap)

            def log_message(self, *a: object) -> None:
                pass

        self.closing = False
        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), H)
        self.httpd.daemon_threads = True
        self.base_url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self._t = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self) -> _TrickleServer:
        self._t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.closing = True
        self.httpd.shutdown()
        self.httpd.server_close()


def test_a_slow_body_cannot_outlast_the_deadline():
    """Each byte arrives well within the read timeout, so only the per-query deadline stops the read."""
    from opengs_fusion.query.judges import JudgeError

    ctx, ims = _ctx_images()
    with _TrickleServer(gap=0.05) as srv:
        t0 = time.monotonic()
        with pytest.raises(JudgeError, match="deadline of 1 s"):
            _judge(srv.base_url, timeout=5.0, deadline_s=1.0).pick("bin", ims, ctx)
        assert time.monotonic() - t0 < 3.0


def test_cancel_is_checked_between_retries():
    import threading

    from mllm_server import MLLMServer, Scripted

    from opengs_fusion.query import QueryCancelled

    ctx, ims = _ctx_images()
    cancel = threading.Event()
    with MLLMServer([Scripted(503, "busy")]) as srv:
        judge = _judge(srv.base_url, max_retries=5, backoff=1.0)
        judge.cancel = cancel
        threading.Timer(0.3, cancel.set).start()
        t0 = time.monotonic()
        with pytest.raises(QueryCancelled):
            judge.pick("bin", ims, ctx)
        assert time.monotonic() - t0 < 1.0  # not the 1 + 2 + 4 + ... s of backoff
    assert len(srv.requests) == 1


# ---------------------------------------------------------------------------------------------------------------
# Threads that fail loudly


def test_a_failing_query_shows_its_error_and_the_next_query_runs():
    """The race of issue 15: without semantics the worker fails at once, before submit() returned; the panel must
    still end with the error and Run enabled (a map without semantics says so before anyone types)."""
    import viser

    from app.query_panel import NO_SEMANTICS, QueryPanel, QueryRequest
    from opengs_fusion.query import QueryConfig

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        panel = QueryPanel(server, lambda: None, None, QueryConfig(), lambda r: None)
        assert NO_SEMANTICS in panel.status_md.content
        for text in ("kettle", "chair"):
            n = panel.worker.completed
            assert panel.submit(QueryRequest(text))
            assert panel.worker.wait(30) and panel.worker.completed == n + 1
            assert "queries are unavailable" in panel.status_md.content and text in panel.status_md.content
            assert panel.run_btn.disabled is False
        assert not panel.submit(QueryRequest("x" * 1000)) and "query too long" in panel.status_md.content
    finally:
        server.stop()


@pytest.mark.slow
def test_a_judge_that_errors_shows_the_error_and_the_next_query_runs(query_room, monkeypatch: pytest.MonkeyPatch):
    """A map with semantics (the hand-built room) and an MLLM endpoint that refuses (HTTP 401): the adaptive query
    ends with the error in the panel, the form is given back, and the next (fixed-threshold) query finds the
    chair."""
    import viser
    from hand_room import FakeTextEncoder, hand_room_map
    from mllm_server import MLLMServer, Scripted

    import app.query_panel as qp
    from opengs_fusion.query import QueryConfig

    hm = hand_room_map(query_room[0])
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        panel = qp.QueryPanel(server, lambda: hm, FakeTextEncoder(), QueryConfig(), lambda r: None)
        with MLLMServer([Scripted(401, "no")]) as srv:
            monkeypatch.setattr(qp, "make_judge", lambda req, *_: _judge(srv.base_url))
            assert panel.submit(qp.QueryRequest("chair", mode="adaptive"))
            assert panel.worker.wait(300)
        assert "401" in panel.status_md.content and panel.run_btn.disabled is False
        monkeypatch.undo()
        assert panel.submit(qp.QueryRequest("chair", mode="fixed", threshold=0.6))
        assert panel.worker.wait(300) and panel.worker.last_error == ""
        assert len(panel.worker.last_result.objects) >= 1
    finally:
        server.stop()


def test_the_mapping_state_never_stays_running_after_its_thread_died():
    """A BaseException in the mapping thread (here the frame iterator raising SystemExit) ends it; the status says
    "error" with a message, not "running"."""
    from app.mapping_thread import MappingController

    class Dying(SyntheticSource):
        def __iter__(self):  # type: ignore[no-untyped-def]
            yield self.frame(0)
            raise SystemExit("the source pulled the plug")

    src = Dying(SyntheticConfig(num_frames=10, width=32, height=24))
    cfg = MapperConfig(iters_new=1, iters_window=0)
    ctl = MappingController(lambda: src, lambda: Mapper(cfg)).start()
    st = ctl.wait_for(lambda s: s.state not in ("starting", "running"), 120)
    assert st.state == "error" and "pulled the plug" in st.error
    assert not ctl.running


def test_records_are_bounded():
    from app.bounded import BoundedList

    b: BoundedList[int] = BoundedList(3)
    assert b == []
    for i in range(10):
        b.append(i)
    assert b == [7, 8, 9] and b.dropped == 7
