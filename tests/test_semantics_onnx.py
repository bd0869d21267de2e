"""The ONNX path end to end: tiny CLIP and SAM folders built here, a hand-made frame, malformed folders."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_models import (
    COLOURS,
    RAMP,
    RECTS,
    WORDS,
    TinyClipImage,
    TinyClipText,
    build_tiny_clip,
    build_tiny_sam,
    synthetic_rgb,
)

from opengs_fusion.datasets.base import Frame
from opengs_fusion.semantics.automask import point_grid
from opengs_fusion.semantics.base import ModelError, RegionExtractor, TextEncoder
from opengs_fusion.semantics.clip_onnx import ClipOnnx
from opengs_fusion.semantics.crops import masked_square_crop, region_pixel_values
from opengs_fusion.semantics.factory import build_extractor, build_text_encoder
from opengs_fusion.semantics.sam_onnx import SamOnnx
from opengs_fusion.semantics.segment_clip import SegmentClipExtractor


@pytest.fixture(scope="module")
def clip(tiny_model_folders: dict[str, Path]) -> ClipOnnx:
    return ClipOnnx(tiny_model_folders["clip"])


@pytest.fixture(scope="module")
def sam(tiny_model_folders: dict[str, Path]) -> SamOnnx:
    return SamOnnx(tiny_model_folders["sam"])


def make_frame() -> Frame:
    rgb = synthetic_rgb()
    h, w = rgb.shape[:2]
    return Frame(rgb=rgb, depth=np.ones((h, w), np.float32), K=np.eye(3), T_wc=np.eye(4), index=3)


def rect_mask(name: str, shape: tuple[int, int] = (48, 64)) -> np.ndarray:
    (v0, v1, u0, u1), _ = RECTS[name]
    m = np.zeros(shape, bool)
    m[v0:v1, u0:u1] = True
    return m


# ---------------------------------------------------------------------------------------------------------- crops


def test_masked_square_crop_matches_reference() -> None:
    rng = np.random.default_rng(0)
    rgb = rng.integers(1, 255, size=(20, 30, 3), dtype=np.uint8)
    mask = np.zeros((20, 30), bool)
    mask[4:10, 5:17] = True  # 6 x 12 box
    mask[4, 5] = False  # a pixel inside the box but outside the mask
    crop = masked_square_crop(rgb, mask, size=12)  # side 12: no resize, exact reference
    ref = np.zeros((12, 12, 3), np.uint8)
    ref[3:9] = rgb[4:10, 5:17] * mask[4:10, 5:17, None]
    np.testing.assert_array_equal(crop, ref)
    assert crop[3, 0].sum() == 0  # the masked-out pixel is zero
    assert masked_square_crop(rgb, mask, size=32).shape == (32, 32, 3)


def test_region_pixel_values_normalised(clip: ClipOnnx) -> None:
    rgb = np.full((10, 10, 3), 255, np.uint8)
    pv = region_pixel_values(rgb, np.ones((1, 10, 10), bool), clip.image_size, clip.mean, clip.std)
    assert pv.shape == (1, 3, clip.image_size, clip.image_size) and pv.dtype == np.float32
    np.testing.assert_allclose(pv[0, :, 5, 5], (1.0 - np.array(clip.mean)) / np.array(clip.std), rtol=1e-5)


# ----------------------------------------------------------------------------------------------------------- CLIP


def test_clip_folder_roundtrip_matches_torch(clip: ClipOnnx) -> None:
    rng = np.random.default_rng(1)
    x = rng.standard_normal((5, 3, 32, 32)).astype(np.float32)
    with torch.no_grad():
        ref = TinyClipImage(16)(torch.from_numpy(x)).numpy()
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    np.testing.assert_allclose(clip.encode_images(x), ref, atol=1e-5)
    ids = clip.tokenizer.encode(["red blue", "green"])
    with torch.no_grad():
        ref_t = TinyClipText(16)(torch.from_numpy(ids)).numpy()
    ref_t /= np.linalg.norm(ref_t, axis=1, keepdims=True)
    np.testing.assert_allclose(clip.encode_text(["red blue", "green"]), ref_t, atol=1e-5)


def test_tokenizer_layout(clip: ClipOnnx) -> None:
    ids = clip.tokenizer.encode(["Red blue", " ".join(["green"] * 20)])
    red, blue, green = WORDS.index("red"), WORDS.index("blue"), WORDS.index("green")
    assert ids.dtype == np.int64 and ids.shape == (2, 8)
    assert ids[0].tolist() == [2, red, blue, 3, 0, 0, 0, 0]  # bos, tokens, eos, pad
    assert ids[1].tolist() == [2] + [green] * 6 + [3]  # truncated, eos kept last


def test_batched_image_encoding_is_batch_size_invariant(tiny_model_folders: dict[str, Path]) -> None:
    x = np.random.default_rng(2).standard_normal((7, 3, 32, 32)).astype(np.float32)
    a = ClipOnnx(tiny_model_folders["clip"], batch_size=1).encode_images(x)
    b = ClipOnnx(tiny_model_folders["clip"], batch_size=3).encode_images(x)
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert a.shape == (7, 16)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)


def test_clip_crops_find_their_colour(clip: ClipOnnx) -> None:
    rgb = synthetic_rgb()
    names = ["red", "green", "yellow"]
    pv = region_pixel_values(rgb, np.stack([rect_mask(n) for n in names]), 32, clip.mean, clip.std)
    sims = clip.encode_images(pv) @ clip.encode_text(list(COLOURS)).T
    assert [list(COLOURS)[i] for i in sims.argmax(axis=1)] == names


# ------------------------------------------------------------------------------------------------------------ SAM


def test_segment_everything_filters_and_dedups(sam: SamOnnx) -> None:
    rgb = synthetic_rgb()
    assert sam.decoder_batch is None  # dynamic batch axis: points go 64 at a time
    masks, scores = sam.segment(rgb)
    # 256 prompts -> background (holes filled), red, green, blue (holes filled), yellow; the ramp is unstable
    assert masks.shape == (5, 48, 64) and masks.dtype == bool
    assert np.all((scores > 0.88) & (scores <= 1.0))
    v0, v1, u0, u1 = RAMP
    assert not masks[:, v0:v1, u0:u1].any()
    for name in RECTS:
        ious = (masks & rect_mask(name)).sum((1, 2)) / (masks | rect_mask(name)).sum((1, 2))
        if name == "blue":  # the blue mask encloses the yellow rectangle
            filled = rect_mask("blue")
            assert np.any(np.all(masks == filled, axis=(1, 2)))
        else:
            assert ious.max() == 1.0


def test_ramp_prompt_is_rejected_for_stability(sam: SamOnnx) -> None:
    from opengs_fusion.semantics.automask import stability_score

    rgb = synthetic_rgb()
    emb = sam.embed(rgb)
    logits, iou = sam.decode(emb, np.array([[40.0, 45.0], [10.0, 10.0]], np.float32), (48, 64))
    stab = stability_score(logits, 0.0, 1.0)
    assert stab[0] < 0.95 <= stab[1]  # ramp: wide band of logits in (-1, 1); red rectangle: crisp
    assert iou[1] > 0.99


@pytest.mark.slow
def test_static_batch_decoder_gives_same_masks(tiny_model_folders: dict[str, Path], sam: SamOnnx) -> None:
    from opengs_fusion.semantics.automask import AutoMaskConfig

    cfg = AutoMaskConfig(points_per_side=8)
    static = SamOnnx(tiny_model_folders["sam_static"], cfg)
    assert static.decoder_batch == 1
    m1, s1 = static.segment(synthetic_rgb())
    m2, s2 = SamOnnx(tiny_model_folders["sam"], cfg).segment(synthetic_rgb())
    assert len(m1) == len(m2) >= 4
    np.testing.assert_array_equal(m1, m2)
    np.testing.assert_allclose(s1, s2, atol=1e-6)


def test_point_grid_matches_sam_layout() -> None:
    pts = point_grid(2, 64, 48)
    np.testing.assert_allclose(pts, [[16, 12], [48, 12], [16, 36], [48, 36]])


# ---------------------------------------------------------------------------------------------- extractor (SAM+CLIP)


def test_segment_clip_extractor_end_to_end(tiny_model_folders: dict[str, Path]) -> None:
    ex = build_extractor("onnx", clip_dir=tiny_model_folders["clip"], sam_dir=tiny_model_folders["sam"])
    assert isinstance(ex, SegmentClipExtractor) and isinstance(ex, RegionExtractor)
    assert isinstance(ex.text_encoder, TextEncoder) and ex.dim == ex.text_encoder.dim == 16
    frame = make_frame()
    rs = ex.extract(frame)
    rs.validate()
    assert rs.num_regions == 5 and rs.dim == 16
    lab = rs.label_map
    assert lab.shape == (48, 64) and lab.dtype == np.int32
    # each rectangle is exactly one region; the small yellow one stays on top of the enclosing blue one
    labels = {}
    for name in RECTS:
        own = rect_mask(name) & ~rect_mask("yellow") if name == "blue" else rect_mask(name)
        vals = np.unique(lab[own])
        assert len(vals) == 1 and vals[0] > 0
        labels[name] = int(vals[0])
    assert len(set(labels.values())) == 4
    v0, v1, u0, u1 = RAMP
    assert np.all(lab[v0:v1, u0:u1] == 0)  # filtered prompts leave no region
    assert lab[1, 1] not in labels.values() and lab[1, 1] > 0  # background region
    # embeddings: unit float16, each rectangle's region is nearest to its colour word
    assert rs.embeddings.dtype == np.float16
    np.testing.assert_allclose(np.linalg.norm(rs.embeddings.astype(np.float32), axis=1), 1.0, atol=2e-3)
    text = ex.text_encoder.encode_text(list(COLOURS))
    sims = rs.embeddings.astype(np.float32) @ text.T
    for name, k in labels.items():
        assert list(COLOURS)[int(sims[k - 1].argmax())] == name
    assert rs.confidences.dtype == np.float32
    assert np.all((rs.confidences > 0.88) & (rs.confidences <= 1.0))
    # query side through the factory: same family, same space
    te = build_text_encoder("onnx", clip_dir=tiny_model_folders["clip"])
    np.testing.assert_allclose(te.encode_text(["red"]), ex.text_encoder.encode_text(["red"]), atol=1e-6)


def test_extractor_with_no_regions(tiny_model_folders: dict[str, Path], clip: ClipOnnx) -> None:
    from opengs_fusion.semantics.automask import AutoMaskConfig

    strict = SamOnnx(tiny_model_folders["sam"], AutoMaskConfig(points_per_side=4, pred_iou_thresh=1.01))
    rs = SegmentClipExtractor(strict, clip).extract(make_frame())
    rs.validate()
    assert rs.num_regions == 0 and rs.embeddings.shape == (0, 16) and not rs.label_map.any()


# ------------------------------------------------------------------------------------------- malformed folders


def copy_folder(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_clip_missing_file_names_it(tiny_model_folders: dict[str, Path], tmp_path: Path) -> None:
    for name in ("tokenizer.json", "text_encoder.onnx", "config.json", "image_encoder.onnx"):
        bad = copy_folder(tiny_model_folders["clip"], tmp_path / name.replace(".", "_"))
        (bad / name).unlink()
        with pytest.raises(ModelError, match=name.replace(".", r"\.")):
            ClipOnnx(bad)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_clip_wrong_input_name(tiny_model_folders: dict[str, Path], tmp_path: Path) -> None:
    bad = copy_folder(tiny_model_folders["clip"], tmp_path / "bad")
    torch.onnx.export(TinyClipImage(16), (torch.zeros(1, 3, 32, 32),), str(bad / "image_encoder.onnx"),
                      input_names=["pixels"], output_names=["image_embeds"], dynamo=False)
    with pytest.raises(ModelError, match=r"image_encoder\.onnx.*'pixel_values'"):
        ClipOnnx(bad)


def test_clip_wrong_embedding_size(tmp_path: Path) -> None:
    build_tiny_clip(tmp_path / "bad", dim=16, out_dim=8)  # image encoder gives D=8, config says 16
    with pytest.raises(ModelError, match=r"image_encoder\.onnx.*embed_dim 16"):
        ClipOnnx(tmp_path / "bad")


def test_clip_bad_config(tiny_model_folders: dict[str, Path], tmp_path: Path) -> None:
    bad = copy_folder(tiny_model_folders["clip"], tmp_path / "bad")
    cfg = json.loads((bad / "config.json").read_text())
    del cfg["context_length"]
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ModelError, match=r"config\.json.*context_length"):
        ClipOnnx(bad)
    (bad / "config.json").write_text("{not json")
    with pytest.raises(ModelError, match=r"config\.json"):
        ClipOnnx(bad)


@pytest.mark.slow
def test_sam_malformed(tiny_model_folders: dict[str, Path], tmp_path: Path) -> None:
    bad = copy_folder(tiny_model_folders["sam"], tmp_path / "nodec")
    (bad / "decoder.onnx").unlink()
    with pytest.raises(ModelError, match=r"decoder\.onnx"):
        SamOnnx(bad)
    wrong = build_tiny_sam(tmp_path / "wrongname", encoder_input="img")
    with pytest.raises(ModelError, match=r"encoder\.onnx.*'image'"):
        SamOnnx(wrong)
    with pytest.raises(ModelError, match="not found"):
        SamOnnx(tmp_path / "does_not_exist")


def test_factory_needs_model_dirs(tiny_model_folders: dict[str, Path]) -> None:
    with pytest.raises(ValueError, match="sam_dir"):
        build_extractor("onnx", clip_dir=tiny_model_folders["clip"])
    with pytest.raises(ValueError, match="clip_dir"):
        build_extractor("onnx", sam_dir=tiny_model_folders["sam"])
    with pytest.raises(ValueError, match="unknown extractor kind"):
        build_extractor("sam3")
