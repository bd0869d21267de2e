"""Write a CLIP ONNX model folder (the format read by :class:`~opengs_fusion.semantics.clip_onnx.ClipOnnx`).

Used by ``opengs-fusion export-clip`` (open_clip models) and by the tests (tiny torch models). Torch is imported
lazily so that reading model folders never needs it.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from opengs_fusion.semantics.clip_onnx import CONFIG_FILE, IMAGE_FILE, TEXT_FILE, TOKENIZER_FILE, ClipFolderConfig

CLIP_SPLIT_PATTERN = r"""'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+"""
"""Word-splitting regex of OpenAI/open_clip's SimpleTokenizer (special-token alternatives removed)."""


def clip_bpe_tokenizer(encoder: Mapping[str, int], merges: Sequence[tuple[str, str]], unk_token: str | None = None
                       ) -> Any:
    """A Hugging Face ``tokenizers.Tokenizer`` equivalent to open_clip's SimpleTokenizer.

    Mirrors transformers' CLIP conversion: NFC + whitespace collapse + lowercase, split by
    :data:`CLIP_SPLIT_PATTERN`, byte-level alphabet, BPE with end-of-word suffix ``</w>``. Special tokens are not
    added by the tokenizer (the model folder's config.json gives bos_id/eos_id).

    Args:
        encoder: token (byte-level unicode string, word-final tokens end in ``</w>``) -> id.
        merges: BPE merges in rank order.
        unk_token: optional unknown token (must be in ``encoder``).
    """
    from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers

    bpe = models.BPE(vocab=dict(encoder), merges=[tuple(m) for m in merges], end_of_word_suffix="</w>",
                     continuing_subword_prefix="", unk_token=unk_token, fuse_unk=False)
    tok = Tokenizer(bpe)
    tok.normalizer = normalizers.Sequence(
        [normalizers.NFC(), normalizers.Replace(Regex(r"\s+"), " "), normalizers.Lowercase()]
    )
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(CLIP_SPLIT_PATTERN), behavior="removed", invert=True),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
    ])
    tok.decoder = decoders.ByteLevel()
    return tok


def write_clip_folder(out: Path | str, *, image_model: Any, text_model: Any, tokenizer: Any,
                      config: ClipFolderConfig, opset: int = 17) -> Path:
    """Export two torch modules and a tokenizer as a CLIP model folder.

    Args:
        out: folder to create (existing files of the folder format are overwritten).
        image_model: ``torch.nn.Module``, forward(pixel_values float32 [B, 3, S, S]) -> [B, D].
        text_model: ``torch.nn.Module``, forward(input_ids int64 [B, L]) -> [B, D].
        tokenizer: ``tokenizers.Tokenizer`` (saved as tokenizer.json).
        config: written as config.json (S, mean, std, D, L, pad/bos/eos ids).
        opset: ONNX opset.
    Returns:
        the folder path.
    """
    import torch

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    S, L = config.image_size, config.context_length
    image_model.eval()
    text_model.eval()
    pixel = torch.zeros(2, 3, S, S, dtype=torch.float32)
    ids = torch.zeros(2, L, dtype=torch.int64)
    if config.bos_id is not None:
        ids[:, 0] = config.bos_id
    if config.eos_id is not None:
        ids[:, 1] = config.eos_id
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(image_model, (pixel,), str(out / IMAGE_FILE), input_names=["pixel_values"],
                          output_names=["image_embeds"], dynamic_axes={"pixel_values": {0: "batch"},
                                                                       "image_embeds": {0: "batch"}},
                          opset_version=opset, dynamo=False)
        torch.onnx.export(text_model, (ids,), str(out / TEXT_FILE), input_names=["input_ids"],
                          output_names=["text_embeds"], dynamic_axes={"input_ids": {0: "batch"},
                                                                      "text_embeds": {0: "batch"}},
                          opset_version=opset, dynamo=False)
    tokenizer.save(str(out / TOKENIZER_FILE))
    (out / CONFIG_FILE).write_text(config.to_json())
    return out
