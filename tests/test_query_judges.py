"""Judges: the OpenAI-compatible client against a real loopback server, the offline judge, the oracle."""

from __future__ import annotations

import base64
import dataclasses
import io
import logging
import socket

import numpy as np
import pytest
from mllm_server import MLLMServer, Scripted
from PIL import Image

from opengs_fusion.map.snapshot import KeyframeInfo
from opengs_fusion.query.judges import (
    JudgeContext,
    JudgeError,
    OfflineJudge,
    OfflineJudgeConfig,
    OpenAIJudge,
    OpenAIJudgeConfig,
    OracleJudge,
)
from opengs_fusion.query.judges.base import pick_best
from opengs_fusion.query.judges.openai import parse_index

KEY_ENV = "OGSF_TEST_MLLM_KEY"
SECRET = "sk-test-0123456789-SECRET-abcdef"


def _kf(labels: np.ndarray | None = None, emb: np.ndarray | None = None, h: int = 40, w: int = 50) -> KeyframeInfo:
    K = np.array([[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]])
    return KeyframeInfo(
        frame_index=0,
        T_wc=np.eye(4),
        K=K,
        width=w,
        height=h,
        region_labels=labels,
        region_embeddings=emb,
        region_confidences=None if emb is None else np.ones(len(emb), np.float32),
    )


def _ctx(masks: list[np.ndarray], kf: KeyframeInfo, seed: np.ndarray | None, q: np.ndarray) -> JudgeContext:
    n = len(masks)
    return JudgeContext(
        thresholds=np.linspace(0.5, 1.0, n),
        keyframe=kf,
        keyframe_index=0,
        masks=masks,
        seed_mask=seed,
        crop=(0, 0, masks[0].shape[1], masks[0].shape[0]),
        scale=1.0,
        query_embedding=q,
    )


def _images(n: int = 5) -> list[np.ndarray]:
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, (24, 32, 3), dtype=np.uint8) for _ in range(n)]


def _cfg(url: str, **kw: object) -> OpenAIJudgeConfig:
    base = dict(base_url=url, model="test-vlm", api_key_env=KEY_ENV, timeout=2.0, max_retries=2, backoff=0.01)
    base.update(kw)
    return OpenAIJudgeConfig(**base)  # type: ignore[arg-type]


def _dummy_ctx(n: int = 5) -> JudgeContext:
    m = [np.zeros((24, 32), bool) for _ in range(n)]
    return _ctx(m, _kf(h=24, w=32), None, np.ones(4, np.float32) / 2)


# ---------------------------------------------------------------- OpenAI-compatible judge


def test_request_shape_and_auth_header(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(KEY_ENV, SECRET)
    imgs = _images(5)
    with MLLMServer([Scripted(200, "The best one is image 4.")]) as srv:
        dec = OpenAIJudge(_cfg(srv.base_url)).pick("trash bin", imgs, _dummy_ctx())
    assert dec.index == 3 and not dec.fallback and "4" in (dec.raw or "")
    (req,) = srv.requests
    assert req.path == "/v1/chat/completions"
    assert req.headers["Authorization"] == f"Bearer {SECRET}"
    body = req.json
    assert body["model"] == "test-vlm"
    (msg,) = body["messages"]
    assert msg["role"] == "user"
    parts = msg["content"]
    assert parts[0]["type"] == "text"
    text = parts[0]["text"]
    assert "'trash bin'" in text and "1, 2, 3, 4, 5" in text and "index" in text
    urls = [p["image_url"]["url"] for p in parts[1:]]
    assert len(urls) == 5 and all(p["type"] == "image_url" for p in parts[1:])
    for url, im in zip(urls, imgs):
        assert url.startswith("data:image/png;base64,")
        decoded = np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))))
        np.testing.assert_array_equal(decoded, im)  # lossless PNG, same order


def test_no_key_no_authorization_header(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(KEY_ENV, raising=False)
    with MLLMServer([Scripted(200, "2")]) as srv:
        dec = OpenAIJudge(_cfg(srv.base_url)).pick("chair", _images(3), _dummy_ctx(3))
    assert dec.index == 1
    assert "Authorization" not in srv.requests[0].headers


def test_retries_on_500_and_429_then_succeeds(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(KEY_ENV, SECRET)
    script = [Scripted(500, "x"), Scripted(429, "x"), Scripted(200, "5")]
    with MLLMServer(script) as srv:
        dec = OpenAIJudge(_cfg(srv.base_url, max_retries=3)).pick("bin", _images(5), _dummy_ctx())
    assert len(srv.requests) == 3 and dec.index == 4 and not dec.fallback


def test_no_retry_on_4xx(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(KEY_ENV, SECRET)
    with MLLMServer([Scripted(401, "no"), Scripted(200, "1")]) as srv:
        with pytest.raises(JudgeError) as ei:
            OpenAIJudge(_cfg(srv.base_url)).pick("bin", _images(5), _dummy_ctx())
    assert len(srv.requests) == 1
    assert "401" in str(ei.value) and "\n" not in str(ei.value) and SECRET not in str(ei.value)


def test_retries_exhausted_raises(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(KEY_ENV, SECRET)
    with MLLMServer([Scripted(503, "busy")]) as srv:
        with pytest.raises(JudgeError, match="503"):
            OpenAIJudge(_cfg(srv.base_url, max_retries=2)).pick("bin", _images(5), _dummy_ctx())
    assert len(srv.requests) == 3


def test_timeout_on_hanging_handler(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(KEY_ENV, SECRET)
    with MLLMServer([Scripted(200, "1", delay=30.0)]) as srv:
        with pytest.raises(JudgeError, match="timeout"):
            OpenAIJudge(_cfg(srv.base_url, timeout=0.2, max_retries=1)).pick("bin", _images(5), _dummy_ctx())
    assert len(srv.requests) == 2  # first try + one retry


@pytest.mark.parametrize(
    "answer,body",
    [("I cannot tell.", None), ("Image 9 looks best", None), (None, b"<html>not json</html>"), (None, b'{"x": 1}')],
)
def test_garbage_answers_fall_back_to_middle(monkeypatch: pytest.MonkeyPatch, answer: str, body: bytes) -> None:
    monkeypatch.setenv(KEY_ENV, SECRET)
    with MLLMServer([Scripted(200, answer, body=body)]) as srv:
        dec = OpenAIJudge(_cfg(srv.base_url)).pick("bin", _images(5), _dummy_ctx())
    assert dec.fallback and dec.index == 2


def test_parse_index_first_in_range() -> None:
    assert parse_index("Out of 5 images, image 3", 5) == (4, False)  # "5" comes first and is in range
    assert parse_index("image 0 or 7, no: 2", 5) == (1, False)
    assert parse_index("", 4) == (2, True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unreachable_port_one_line_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(KEY_ENV, SECRET)
    url = f"http://127.0.0.1:{_free_port()}/v1"
    with pytest.raises(JudgeError) as ei:
        OpenAIJudge(_cfg(url, max_retries=1)).pick("bin", _images(2), _dummy_ctx(2))
    msg = str(ei.value)
    assert "\n" not in msg and "connect" in msg and SECRET not in msg
    assert ei.value.__cause__ is None and ei.value.__suppress_context__


def test_key_never_logged_nor_in_errors_nor_repr(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setenv(KEY_ENV, SECRET)
    caplog.set_level(logging.DEBUG)
    for name in ("httpx", "httpcore", "opengs_fusion"):
        logging.getLogger(name).setLevel(logging.DEBUG)
    errors: list[str] = []
    with MLLMServer([Scripted(500, "x"), Scripted(200, "garbage"), Scripted(403, "no")]) as srv:
        judge = OpenAIJudge(_cfg(srv.base_url))
        judge.pick("bin", _images(3), _dummy_ctx(3))
        try:
            judge.pick("bin", _images(3), _dummy_ctx(3))
        except JudgeError as e:
            errors.append(repr(e) + str(e))
    try:
        OpenAIJudge(_cfg(f"http://127.0.0.1:{_free_port()}/v1", max_retries=0)).pick("bin", _images(2), _dummy_ctx(2))
    except JudgeError as e:
        errors.append(repr(e) + str(e))
    assert len(errors) == 2
    assert any(r.name.startswith(("httpx", "httpcore")) for r in caplog.records)  # the loggers were really on
    logged = "\n".join(r.getMessage() + repr(r.args) for r in caplog.records) + caplog.text
    assert SECRET not in logged
    assert all(SECRET not in e for e in errors)
    assert SECRET not in repr(judge) and SECRET not in repr(judge.config) and SECRET not in str(vars(judge))


# ---------------------------------------------------------------- offline judge


def _box_mask(h: int, w: int, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
    m = np.zeros((h, w), bool)
    m[y0:y1, x0:x1] = True
    return m


def test_offline_judge_prefers_candidate_matching_region() -> None:
    h, w = 40, 50
    labels = np.zeros((h, w), np.int32)
    labels[10:30, 15:35] = 1  # the bin
    labels[:, 35:] = 2  # the wall next to it
    labels[30:, :35] = 3  # the floor
    emb = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0.3, 0, 1, 0]], np.float16)
    q = np.array([0.95, 0.1, 0.0, 0.0], np.float32)
    masks = [
        _box_mask(h, w, 5, 40, 10, 50),  # 0.5: spills onto wall and floor
        _box_mask(h, w, 8, 32, 13, 37),  # 0.625: slight spill
        _box_mask(h, w, 10, 30, 15, 35),  # 0.75: exactly the region
        _box_mask(h, w, 14, 26, 19, 31),  # 0.875: holes
        _box_mask(h, w, 18, 22, 23, 27),  # 1.0: almost nothing
    ]
    seed = _box_mask(h, w, 15, 25, 20, 30)
    dec = OfflineJudge().pick("bin", [], _ctx(masks, _kf(labels, emb, h, w), seed, q))
    assert dec.index == 2 and not dec.fallback
    # the regions can be at another resolution than the masks (keyframe vs scaled render)
    big = np.kron(labels, np.ones((2, 2), np.int32))
    dec2 = OfflineJudge().pick("bin", [], _ctx(masks, _kf(big, emb, 2 * h, 2 * w), seed, q))
    assert dec2.index == 2


def test_offline_judge_ties_go_to_lower_threshold_and_fallback_without_regions() -> None:
    h, w = 30, 30
    m = _box_mask(h, w, 5, 25, 5, 25)
    scattered = m.copy()
    scattered[0:2, 0:30] = True  # spill far away: bounding box grows, solidity drops
    masks = [scattered, m, m.copy(), _box_mask(h, w, 10, 20, 10, 20)]
    seed = _box_mask(h, w, 8, 22, 8, 22)
    ctx = _ctx(masks, _kf(None, None, h, w), seed, np.ones(4, np.float32))
    dec = OfflineJudge().pick("x", [], ctx)
    # full coverage, solid; tie between 1 and 2 -> the more inclusive (lower) threshold; no regions -> no agreement
    assert dec.fallback and dec.index == 1 and dec.agreement is None
    old_rule = OfflineJudge(OfflineJudgeConfig(tie_tolerance=-1.0)).pick("x", [], ctx)
    assert old_rule.index == 2


def test_pick_best_tolerance() -> None:
    s = np.array([0.50, 0.79, 0.80, 0.30])
    assert pick_best(s) == 2  # no tolerance: the best
    assert pick_best(s, 0.02) == 1  # 0.79 is within 0.02 of 0.80: the lower threshold wins
    assert pick_best(s, 0.5) == 0
    assert pick_best(np.array([0.4, 0.4]), -1.0) == 1  # exclusive rule: exact ties to the higher threshold


def test_offline_judge_agreement_and_map_reference() -> None:
    h, w = 40, 50
    labels = np.zeros((h, w), np.int32)
    labels[10:30, 15:35] = 1  # a region that is this view's best match for the query, but a poor one for the map
    labels[30:, :] = 2
    emb = np.array([[0.6, 0.8, 0, 0], [0, 0, 1, 0]], np.float16)
    q = np.array([1.0, 0.0, 0.0, 0.0], np.float32)
    masks = [_box_mask(h, w, 5, 40, 10, 50), _box_mask(h, w, 10, 30, 15, 35), _box_mask(h, w, 14, 26, 19, 31)]
    seed = _box_mask(h, w, 15, 25, 20, 30)
    ctx = _ctx(masks, _kf(labels, emb, h, w), seed, q)
    dec = OfflineJudge().pick("x", [], ctx)  # no map reference: the view's best region is the target
    assert dec.index == 1 and not dec.fallback and dec.agreement == pytest.approx(1.0)
    # elsewhere in the map a region matches the query with cosine 0.95: 0.6 is not a match at all -> agreement 0
    far = dataclasses.replace(ctx, query_reference=0.95)
    dec2 = OfflineJudge().pick("x", [], far)
    assert dec2.fallback and dec2.agreement == 0.0
    near = dataclasses.replace(ctx, query_reference=0.65)  # within the 0.12 reference margin
    assert OfflineJudge().pick("x", [], near).agreement == pytest.approx(1.0)
    # 0.15 below the map's best: outside the reference margin, inside the weak margin (0.2). The view's own best
    # match lies on the cluster but weakly: no evidence either way (it neither confirms nor rejects the cluster)
    weak = dataclasses.replace(ctx, query_reference=0.75)
    dec3 = OfflineJudge().pick("x", [], weak)
    assert dec3.fallback and dec3.agreement is None
    strict = OfflineJudge(OfflineJudgeConfig(weak_margin=None)).pick("x", [], weak)
    assert strict.fallback and strict.agreement == 0.0
    # the same view where another region, off the footprint, is the view's best match: evidence against
    emb2 = np.array([[0.6, 0.8, 0, 0], [0.7, 0, 0.71414, 0]], np.float16)
    other = dataclasses.replace(weak, keyframe=_kf(labels, emb2, h, w))
    assert OfflineJudge().pick("x", [], other).agreement == 0.0


# ---------------------------------------------------------------- oracle judge


def test_oracle_judge_picks_highest_iou_with_gt() -> None:
    h, w = 30, 30
    gt = _box_mask(h, w, 5, 20, 5, 20)
    masks = [_box_mask(h, w, 0, 30, 0, 30), _box_mask(h, w, 5, 21, 5, 21), _box_mask(h, w, 8, 12, 8, 12)]
    seen: list[int] = []

    def gt_fn(ctx: JudgeContext) -> np.ndarray:
        seen.append(ctx.keyframe_index)
        return gt

    dec = OracleJudge(gt_fn).pick("x", [], _ctx(masks, _kf(None, None, h, w), None, np.ones(4, np.float32)))
    assert dec.index == 1 and not dec.fallback and seen == [0]
    assert dec.agreement == pytest.approx(225 / 256)
    none = OracleJudge(lambda ctx: None).pick("x", [], _ctx(masks, _kf(None, None, h, w), None, np.ones(4)))
    assert none.fallback and none.index == 1 and none.agreement == 0.0


def test_tolerant_iou_forgives_the_border_only_and_abstention_on_ties() -> None:
    from opengs_fusion.query.judges.base import all_tied, iou, tolerant_iou

    h, w = 40, 40
    target = _box_mask(h, w, 10, 30, 10, 30)
    overhang = _box_mask(h, w, 8, 32, 8, 32)  # 2 px larger all round: rendered Gaussians overhang the silhouette
    spill = target | _box_mask(h, w, 10, 30, 30, 40)  # a real spill onto the neighbour
    assert iou(overhang, target) < 0.75
    assert tolerant_iou(overhang, target, 2) == pytest.approx(1.0)
    assert tolerant_iou(spill, target, 2) < 0.75  # far spill still counts
    assert tolerant_iou(overhang, target, 0) == pytest.approx(iou(overhang, target))
    # every candidate identical (a wall filling the view) -> the judge abstains; distinct ones -> it votes
    full = np.ones((h, w), bool)
    labels = np.ones((h, w), np.int32)
    emb = np.array([[1, 0, 0, 0]], np.float16)
    q = np.array([1.0, 0, 0, 0], np.float32)
    dec = OfflineJudge().pick("wall", [], _ctx([full, full.copy(), full.copy()], _kf(labels, emb, h, w), full, q))
    assert dec.abstain and all_tied(np.array([0.5, 0.51]), 0.02) and not all_tied(np.array([0.5, 0.6]), 0.02)
    masks = [full, target, _box_mask(h, w, 15, 25, 15, 25)]
    labels2 = target.astype(np.int32)
    dec2 = OfflineJudge().pick("x", [], _ctx(masks, _kf(labels2, emb, h, w), target, q))
    assert dec2.index == 1 and not dec2.abstain
