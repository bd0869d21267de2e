"""``opengs-fusion export-clip``: write a CLIP ONNX model folder (docs/model_folders.md) from open_clip.

The authors use ``--model ViT-B-16 --pretrained laion2b_s34b_b88k``. ``--pretrained`` is a checkpoint file on
disk or an open_clip tag (a tag makes open_clip download through its own cache, which needs internet).
Requires the optional dependency ``open-clip-torch`` (``pip install opengs-fusion[clip]``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default="ViT-B-16", help="open_clip architecture (authors: ViT-B-16)")
    p.add_argument("--pretrained", required=True,
                   help="checkpoint file, or an open_clip tag (authors: laion2b_s34b_b88k; a tag downloads)")
    p.add_argument("--out", required=True, help="output model folder")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset")


def wrap_encoders(model: Any) -> tuple[Any, Any]:
    """torch modules around ``model.encode_image`` (pixel_values [B, 3, S, S] -> [B, D]) and ``model.encode_text``
    (input_ids int64 [B, L] -> [B, D]) for ONNX export."""
    import torch

    class ImageEncoder(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.model = model

        def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
            return self.model.encode_image(pixel_values)

    class TextEncoder(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.model = model

        def forward(self, input_ids: torch.Tensor) -> torch.Tensor:
            return self.model.encode_text(input_ids)

    return ImageEncoder(), TextEncoder()


def open_clip_tokenizer(tok: Any) -> tuple[Any, int, int | None, int | None, int]:
    """(tokenizers.Tokenizer, pad_id, bos_id, eos_id, context_length) from an open_clip tokenizer."""
    from opengs_fusion.semantics.clip_export import clip_bpe_tokenizer

    context_length = int(getattr(tok, "context_length", 77) or 77)
    if hasattr(tok, "encoder") and hasattr(tok, "bpe_ranks"):  # SimpleTokenizer (ViT-B-16 and most models)
        merges = [m for m, _ in sorted(tok.bpe_ranks.items(), key=lambda kv: kv[1])]
        hf = clip_bpe_tokenizer(tok.encoder, merges)
        return hf, 0, int(tok.sot_token_id), int(tok.eot_token_id), context_length
    inner = getattr(tok, "tokenizer", None)  # HFTokenizer wraps a transformers fast tokenizer
    backend = getattr(inner, "backend_tokenizer", None)
    if backend is None:
        raise ValueError(f"unsupported open_clip tokenizer {type(tok).__name__}")
    bos = getattr(inner, "cls_token_id", None) or getattr(inner, "bos_token_id", None)
    eos = getattr(inner, "sep_token_id", None) or getattr(inner, "eos_token_id", None)
    return backend, int(getattr(inner, "pad_token_id", 0) or 0), bos, eos, context_length


def run(args: argparse.Namespace) -> int:
    from opengs_fusion.semantics.base import ModelError
    from opengs_fusion.semantics.open_clip_backend import preprocess_settings, require_open_clip

    try:
        open_clip = require_open_clip()
    except ModelError as e:
        print(f"export-clip: {e}", file=sys.stderr)
        return 2
    import torch

    from opengs_fusion.semantics.clip_export import write_clip_folder
    from opengs_fusion.semantics.clip_onnx import ClipFolderConfig, ClipOnnx

    pretrained = args.pretrained
    if ("/" in pretrained or pretrained.endswith((".bin", ".pt", ".pth", ".safetensors"))) \
            and not Path(pretrained).is_file():
        print(f"export-clip: {pretrained}: checkpoint file not found", file=sys.stderr)
        return 2
    try:
        model, _, _ = open_clip.create_model_and_transforms(args.model, pretrained=pretrained, device="cpu")
        tokenizer, pad_id, bos_id, eos_id, ctx = open_clip_tokenizer(open_clip.get_tokenizer(args.model))
    except Exception as e:  # open_clip raises many types for unknown models/tags/bad files
        print(f"export-clip: cannot load {args.model} / {pretrained} with open_clip ({e})", file=sys.stderr)
        return 2
    model.eval()
    size, mean, std = preprocess_settings(model)
    with torch.no_grad():
        ids = torch.zeros(1, ctx, dtype=torch.int64)
        dim = int(model.encode_text(ids).shape[-1])
    cfg = ClipFolderConfig(image_size=size, mean=tuple(mean[:3]), std=tuple(std[:3]), embed_dim=dim,  # type: ignore
                           context_length=ctx, pad_id=pad_id, bos_id=bos_id, eos_id=eos_id)
    image_module, text_module = wrap_encoders(model)
    out = write_clip_folder(args.out, image_model=image_module, text_model=text_module, tokenizer=tokenizer,
                            config=cfg, opset=args.opset)
    # check the export against torch on one random crop and one prompt
    clip = ClipOnnx(out)
    x = np.random.default_rng(0).standard_normal((1, 3, size, size)).astype(np.float32)
    with torch.no_grad():
        ref = model.encode_image(torch.from_numpy(x)).numpy()
        ref_t = model.encode_text(open_clip.get_tokenizer(args.model)(["a photo of a chair"])).numpy()
    ref = ref / np.linalg.norm(ref, axis=1, keepdims=True)
    ref_t = ref_t / np.linalg.norm(ref_t, axis=1, keepdims=True)
    cos_i = float((clip.encode_images(x) * ref).sum())
    cos_t = float((clip.encode_text(["a photo of a chair"]) * ref_t).sum())
    print(f"export-clip: wrote {out} (S={size}, D={dim}, L={ctx}); cosine vs torch: image {cos_i:.5f}, "
          f"text {cos_t:.5f}")
    if cos_i < 0.999 or cos_t < 0.999:
        print("export-clip: warning: the ONNX model disagrees with torch (check the tokenizer)", file=sys.stderr)
        return 1
    return 0
