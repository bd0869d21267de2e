"""MiniLM text encoder, the label oracle, mask post-processing, factory, tokenizer conversion and export-clip."""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import pytest
from scipy import ndimage

from opengs_fusion.datasets.base import Frame
from opengs_fusion.semantics.automask import (
    AutoMaskConfig,
    filter_masks,
    nms,
    paint_largest_first,
    stability_score,
)
from opengs_fusion.semantics.base import ModelError, RegionExtractor, TextEncoder
from opengs_fusion.semantics.factory import build_extractor, build_text_encoder
from opengs_fusion.semantics.minilm import MiniLMTextEncoder
from opengs_fusion.semantics.open_clip_backend import open_clip_available
from opengs_fusion.semantics.oracle import OracleConfig, OracleExtractor

CLASSES = ["sofa", "chair", "table", "bin", "lamp", "bookshelf", "bed", "monitor", "plant", "cabinet", "rug",
           "picture", "stool", "box", "vase", "wall", "floor", "ceiling"]
NAMES = ["none", *CLASSES]


@pytest.fixture(scope="module")
def minilm() -> MiniLMTextEncoder:
    return MiniLMTextEncoder()


# ----------------------------------------------------------------------------------------------------------- MiniLM


@pytest.mark.slow
def test_minilm_synonyms_rank_first(minilm: MiniLMTextEncoder) -> None:
    cls = minilm.encode_text(CLASSES)
    q = minilm.encode_text(["couch", "trash can", "armchair"])
    assert cls.shape == (18, 384) and cls.dtype == np.float32 and minilm.dim == 384
    np.testing.assert_allclose(np.linalg.norm(cls, axis=1), 1.0, atol=1e-5)
    best = [CLASSES[i] for i in (q @ cls.T).argmax(axis=1)]
    assert best == ["sofa", "bin", "chair"]
    assert minilm.encode_text([]).shape == (0, 384)


# ----------------------------------------------------------------------------------------------------------- oracle


def room_frame(index: int = 0, shift: int = 0) -> Frame:
    """60 x 80 view: wall (top), floor (bottom), a sofa with a chair touching it, a bin, a small vase."""
    h, w = 60, 80
    inst = np.zeros((h, w), np.int32)
    cls = np.zeros((h, w), np.int32)

    def put(iid: int, name: str, v0: int, v1: int, u0: int, u1: int) -> None:
        inst[v0:v1, u0 + shift : u1 + shift] = iid
        cls[v0:v1, u0 + shift : u1 + shift] = NAMES.index(name)

    put(1, "wall", 0, 30, -shift, w)
    put(2, "floor", 30, 60, -shift, w)
    put(11, "sofa", 20, 45, 5, 35)
    put(12, "chair", 22, 42, 35, 50)
    put(13, "bin", 40, 52, 60, 68)
    put(14, "vase", 10, 14, 70, 73)
    inst[0:2, 0:3] = 0  # a few unlabelled pixels
    cls[0:2, 0:3] = 0
    return Frame(rgb=np.zeros((h, w, 3), np.uint8), depth=np.ones((h, w), np.float32), K=np.eye(3), T_wc=np.eye(4),
                 index=index, instance_mask=inst, class_mask=cls)


def oracle(minilm: MiniLMTextEncoder, **kw) -> OracleExtractor:
    return OracleExtractor(NAMES, OracleConfig(**kw), text_encoder=minilm)


def region_instances(rs, frame: Frame) -> list[int]:
    """Majority instance id of each region."""
    out = []
    for k in range(1, rs.num_regions + 1):
        ids, counts = np.unique(frame.instance_mask[rs.label_map == k], return_counts=True)
        out.append(int(ids[counts.argmax()]))
    return out


@pytest.mark.slow
def test_oracle_exact_is_ground_truth(minilm: MiniLMTextEncoder) -> None:
    frame = room_frame()
    ex = OracleExtractor(NAMES, OracleConfig.exact(), text_encoder=minilm)
    assert isinstance(ex, RegionExtractor) and ex.text_encoder is minilm and ex.dim == 384
    rs = ex.extract(frame)
    rs.validate()
    inst = region_instances(rs, frame)
    assert sorted(inst) == [1, 2, 11, 12, 13, 14]
    for k, iid in enumerate(inst, start=1):
        np.testing.assert_array_equal(rs.label_map == k, frame.instance_mask == iid)
    cls_of = {1: "wall", 2: "floor", 11: "sofa", 12: "chair", 13: "bin", 14: "vase"}
    text = minilm.encode_text([cls_of[i] for i in inst])
    np.testing.assert_allclose((rs.embeddings.astype(np.float32) * text).sum(1), 1.0, atol=2e-3)
    np.testing.assert_array_equal(rs.confidences, 1.0)
    assert np.all(rs.label_map[0:2, 0:3] == 0)


@pytest.mark.slow
def test_oracle_default_regions_match_instances(minilm: MiniLMTextEncoder) -> None:
    frame = room_frame(index=5)
    rs = oracle(minilm).extract(frame)
    rs.validate()
    assert rs.embeddings.dtype == np.float16 and rs.confidences.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(rs.embeddings.astype(np.float32), axis=1), 1.0, atol=2e-3)
    assert np.all((rs.confidences > 0) & (rs.confidences <= 1))
    inst = region_instances(rs, frame)
    assert sorted(inst) == [1, 2, 11, 12, 13, 14]
    # bleed only moves borders: pixels further than bleed_px from any instance boundary keep their instance
    exact = OracleExtractor(NAMES, OracleConfig.exact(), text_encoder=minilm).extract(frame).label_map
    edges = np.zeros(exact.shape, bool)
    edges[:, 1:] |= exact[:, 1:] != exact[:, :-1]
    edges[1:, :] |= exact[1:, :] != exact[:-1, :]
    far = ndimage.distance_transform_cdt(~edges, metric="taxicab") > OracleConfig().bleed_px + 1
    remap = np.zeros(exact.max() + 1, np.int64)
    for k, iid in enumerate(inst, start=1):
        remap[k] = iid
    assert np.array_equal(remap[rs.label_map][far], frame.instance_mask[far])
    assert not np.array_equal(remap[rs.label_map], np.where(exact > 0, frame.instance_mask, 0))  # some bleed
    # the small vase is less confident than the sofa; truncated wall less than the sofa
    conf = dict(zip(inst, rs.confidences))
    assert conf[14] < conf[11] and conf[1] < conf[11]
    # embeddings stay closest (on average) to their own class text, at CLIP-like similarity levels
    names = {1: "wall", 2: "floor", 11: "sofa", 12: "chair", 13: "bin", 14: "vase"}
    text = minilm.encode_text(CLASSES)
    sims = rs.embeddings.astype(np.float32) @ text.T
    own = np.array([sims[k, CLASSES.index(names[i])] for k, i in enumerate(inst)])
    assert np.all((own > 0.35) & (own < 0.97))
    others = (sims.sum(axis=1) - own) / (len(CLASSES) - 1)
    # small objects take on their surroundings (the bin on the floor is only a little closer to "bin" than to the
    # other classes on average), large ones keep a clear margin and rank their own class first
    assert np.all(own > others + 0.05)
    large = [k for k, i in enumerate(inst) if names[i] in ("wall", "floor", "sofa")]
    assert np.all(own[large] > others[large] + 0.2)
    assert all(CLASSES[int(np.argmax(sims[k]))] == names[inst[k]] for k in large)


@pytest.mark.slow
def test_oracle_deterministic_per_seed_and_view(minilm: MiniLMTextEncoder) -> None:
    a = oracle(minilm, seed=3).extract(room_frame(index=7))
    b = oracle(minilm, seed=3).extract(room_frame(index=7))
    np.testing.assert_array_equal(a.embeddings, b.embeddings)
    np.testing.assert_array_equal(a.label_map, b.label_map)
    np.testing.assert_array_equal(a.confidences, b.confidences)
    c = oracle(minilm, seed=4).extract(room_frame(index=7))
    assert not np.array_equal(a.embeddings, c.embeddings)
    d = oracle(minilm, seed=3).extract(room_frame(index=8))  # another view: other noise and bleed
    assert not np.array_equal(a.embeddings, d.embeddings)
    # the per-instance atypicality is fixed across views: same instance, two views, closer than two seeds
    ea, ed, ec = (x.embeddings.astype(np.float32) for x in (a, d, c))
    assert np.mean((ea * ed).sum(1)) > np.mean((ea * ec).sum(1))


@pytest.mark.slow
def test_oracle_context_mixing_pulls_towards_neighbours(minilm: MiniLMTextEncoder) -> None:
    frame = room_frame(index=1)
    quiet = dict(view_noise=0.0, bleed_px=0, atypicality=0.0, confusion=0.0)
    plain = oracle(minilm, context_mix=0.0, **quiet).extract(frame)
    mixed = oracle(minilm, context_mix=0.5, context_jitter=0.0, **quiet).extract(frame)
    inst = region_instances(plain, frame)
    chair = inst.index(12)
    vase = inst.index(14)  # touches only the wall
    sofa_text = minilm.encode_text(["sofa"])[0]
    chair_text = minilm.encode_text(["chair"])[0]
    e_plain = plain.embeddings[chair].astype(np.float32)
    e_mixed = mixed.embeddings[chair].astype(np.float32)
    assert e_mixed @ sofa_text > e_plain @ sofa_text + 0.05
    assert e_mixed @ chair_text < e_plain @ chair_text - 0.05
    wall_text = minilm.encode_text(["wall"])[0]
    assert mixed.embeddings[vase].astype(np.float32) @ wall_text > plain.embeddings[vase].astype(np.float32) @ wall_text


@pytest.mark.slow
def test_oracle_class_spread_and_config_checks(minilm: MiniLMTextEncoder) -> None:
    ex = oracle(minilm)
    spreads = [ex.class_atypicality(c) for c in range(1, len(NAMES))]
    assert max(spreads) - min(spreads) > 0.3  # class-dependent ambiguity
    other, w = ex.class_confuser(NAMES.index("stool"))
    assert 0 <= w <= ex.config.confusion and NAMES[other] != "stool"
    # stratified draws: the r-th smallest confusion weight of the room lies in the r-th of n equal strata
    n = len(NAMES) - 1
    weights = np.sort([ex.class_confuser(c)[1] for c in range(1, len(NAMES))]) / ex.config.confusion
    assert np.all((weights >= np.arange(n) / n) & (weights < (np.arange(n) + 1) / n))
    plain = oracle(minilm, stratified=False)
    assert plain.class_confuser(3) != ex.class_confuser(3) and plain.class_confuser(3) == plain.class_confuser(3)
    with pytest.raises(ValueError, match="instance_mask"):
        ex.extract(dataclasses.replace(room_frame(), instance_mask=None))
    bad = room_frame()
    bad.class_mask[5, 5] = 99
    with pytest.raises(ValueError, match="class_mask"):
        ex.extract(bad)
    with pytest.raises(ValueError, match="context_mix"):
        OracleConfig(context_mix=1.5)


# ----------------------------------------------------------------------------------------------- mask utilities


def test_stability_score_reference() -> None:
    logits = np.array([[[2.0, 0.5, -0.5, -2.0]], [[3.0, 3.0, 0.2, -3.0]]], np.float32)  # [2, 1, 4]
    np.testing.assert_allclose(stability_score(logits, 0.0, 1.0), [1 / 3, 2 / 3], rtol=1e-6)


def test_filter_nms_and_painting() -> None:
    h, w = 20, 20
    big = np.zeros((h, w), bool)
    big[2:18, 2:18] = True
    dup = big.copy()
    dup[2, 2] = False  # near duplicate of big (box IoU 1.0)
    small = np.zeros((h, w), bool)
    small[5:9, 5:9] = True
    weak = np.zeros((h, w), bool)
    weak[0:3, 15:20] = True
    logits = np.stack([np.where(m, 5.0, -5.0) for m in (big, dup, small, weak)]).astype(np.float32)
    iou = np.array([0.95, 0.97, 0.9, 0.5], np.float32)
    masks, scores = filter_masks(logits, iou, AutoMaskConfig())
    assert len(masks) == 2  # weak: low predicted IoU; big: suppressed by its better-scored duplicate
    np.testing.assert_array_equal(masks[0], dup)
    np.testing.assert_array_equal(masks[1], small)
    np.testing.assert_allclose(scores, [0.97, 0.9])
    assert nms(np.stack([big, dup, small]), np.array([0.9, 0.8, 0.7]), 0.7, by="mask").tolist() == [0, 2]
    lab, kept = paint_largest_first(np.stack([small, big, small & False]))
    assert kept.tolist() == [0, 1]  # the empty mask owns no pixel
    assert lab[6, 6] == 1 and lab[15, 15] == 2 and lab[0, 0] == 0  # small painted over big


# ------------------------------------------------------------------------------------------------------- factory


def test_factory_oracle(minilm: MiniLMTextEncoder) -> None:
    ex = build_extractor("oracle", class_names=NAMES, oracle_config=OracleConfig(seed=2))
    assert isinstance(ex, OracleExtractor) and ex.config.seed == 2
    te = build_text_encoder("oracle")
    assert isinstance(te, TextEncoder) and te.dim == 384
    np.testing.assert_allclose(te.encode_text(["couch"]), ex.text_encoder.encode_text(["couch"]), atol=1e-6)
    with pytest.raises(ValueError, match="class_names"):
        build_extractor("oracle")


@pytest.mark.skipif(open_clip_available(), reason="open_clip is installed")
def test_open_clip_missing_is_a_clear_error(tmp_path) -> None:
    ckpt = tmp_path / "model.bin"
    ckpt.write_bytes(b"")
    with pytest.raises(ModelError, match="open-clip-torch"):
        build_text_encoder("open_clip", clip_dir=ckpt)
    from opengs_fusion.commands import export_clip

    p = argparse.ArgumentParser()
    export_clip.add_arguments(p)
    args = p.parse_args(["--pretrained", str(ckpt), "--out", str(tmp_path / "out")])
    assert args.model == "ViT-B-16"
    assert export_clip.run(args) == 2
    assert not (tmp_path / "out").exists()


def test_open_clip_backend_with_local_checkpoint() -> None:
    import os

    ckpt = os.environ.get("OPENGS_OPEN_CLIP_CKPT")
    if not open_clip_available() or not ckpt or not os.path.isfile(ckpt):
        pytest.skip("open_clip and a local checkpoint (OPENGS_OPEN_CLIP_CKPT) are needed")
    te = build_text_encoder("open_clip", clip_dir=ckpt)
    e = te.encode_text(["a photo of a chair", "a photo of a sofa"])
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)


def test_clip_bpe_tokenizer_matches_clip_rules() -> None:
    from tokenizers.pre_tokenizers import ByteLevel

    from opengs_fusion.semantics.clip_export import clip_bpe_tokenizer

    alphabet = sorted(ByteLevel.alphabet())
    vocab = {c: i for i, c in enumerate(alphabet)}
    vocab.update({c + "</w>": len(alphabet) + i for i, c in enumerate(alphabet)})
    merges = [("r", "e"), ("re", "d</w>"), ("c", "h"), ("ch", "air</w>"), ("a", "i"), ("ai", "r</w>")]
    for a, b in merges:
        vocab.setdefault(a + b, len(vocab))
    tok = clip_bpe_tokenizer(vocab, merges)
    enc = tok.encode("  RED\tchair!", add_special_tokens=False)
    assert enc.tokens == ["red</w>", "chair</w>", "!</w>"]
    assert enc.ids == [vocab["red</w>"], vocab["chair</w>"], vocab["!</w>"]]
