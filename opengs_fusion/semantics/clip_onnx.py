"""CLIP image and text encoders run through onnxruntime from a documented model folder.

Folder format (docs/model_folders.md)::

    image_encoder.onnx   input "pixel_values" float32 [B, 3, S, S]  -> output "image_embeds" float32 [B, D]
    text_encoder.onnx    input "input_ids"    int64   [B, L]        -> output "text_embeds"  float32 [B, D]
    tokenizer.json       Hugging Face `tokenizers` file (any model: BPE, WordPiece, WordLevel ...)
    config.json          {"image_size": S, "mean": [3], "std": [3], "embed_dim": D, "context_length": L,
                          "pad_id": 0, "bos_id": int | null, "eos_id": int | null}

Text ids are ``[bos] + tokens + [eos]`` (bos/eos only when given), truncated to L keeping the eos last, then padded
with ``pad_id`` (open_clip convention: pad 0, the eos has the largest id). Embeddings are L2-normalised here.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from opengs_fusion.semantics.base import ModelError, l2_normalize
from opengs_fusion.semantics.onnx_utils import (
    config_json,
    input_meta,
    open_checked_sessions,
    output_meta,
    read_config_json,
    require_model_folder,
)

__all__ = [
    "CONFIG_FILE",
    "IMAGE_FILE",
    "TEXT_FILE",
    "TOKENIZER_FILE",
    "ClipFolderConfig",
    "ClipOnnx",
    "ClipTokenizer",
]

IMAGE_FILE = "image_encoder.onnx"
TEXT_FILE = "text_encoder.onnx"
TOKENIZER_FILE = "tokenizer.json"
CONFIG_FILE = "config.json"


@dataclasses.dataclass
class ClipFolderConfig:
    """``config.json`` of a CLIP model folder.

    Attributes:
        image_size: CLIP input side S in pixels (224 for ViT-B-16).
        mean: per-channel normalisation mean in [0, 1] units (OpenAI: 0.48145466, 0.4578275, 0.40821073).
        std: per-channel normalisation std in [0, 1] units (OpenAI: 0.26862954, 0.26130258, 0.27577711).
        embed_dim: embedding size D (512 for ViT-B-16).
        context_length: token sequence length L (77 for open_clip models).
        pad_id: padding token id (open_clip: 0).
        bos_id: start token id prepended to every text, or None.
        eos_id: end token id appended to every text, or None.
    """

    image_size: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    embed_dim: int
    context_length: int
    pad_id: int = 0
    bos_id: int | None = None
    eos_id: int | None = None

    @classmethod
    def from_json(cls, path: Path) -> ClipFolderConfig:
        """Read and validate; :class:`ModelError` naming ``path`` on any problem."""
        required = ("image_size", "mean", "std", "embed_dim", "context_length")
        raw = read_config_json(path, f"CLIP model folder needs {CONFIG_FILE}", required)
        try:
            cfg = cls(
                image_size=int(raw["image_size"]),
                mean=tuple(float(x) for x in raw["mean"]),  # type: ignore[arg-type]
                std=tuple(float(x) for x in raw["std"]),  # type: ignore[arg-type]
                embed_dim=int(raw["embed_dim"]),
                context_length=int(raw["context_length"]),
                pad_id=int(raw.get("pad_id", 0)),
                bos_id=None if raw.get("bos_id") is None else int(raw["bos_id"]),
                eos_id=None if raw.get("eos_id") is None else int(raw["eos_id"]),
            )
        except (TypeError, ValueError) as e:
            raise ModelError(f"{path}: bad field value ({e})") from e
        if len(cfg.mean) != 3 or len(cfg.std) != 3 or min(cfg.std) <= 0:
            raise ModelError(f"{path}: 'mean' and 'std' must be 3 numbers each, std > 0")
        if cfg.image_size < 1 or cfg.embed_dim < 1 or cfg.context_length < 1:
            raise ModelError(f"{path}: image_size, embed_dim and context_length must be positive")
        specials = int(cfg.bos_id is not None) + int(cfg.eos_id is not None)
        if cfg.context_length <= specials:
            raise ModelError(f"{path}: context_length {cfg.context_length} leaves no room for tokens")
        return cfg

    def to_json(self) -> str:
        return config_json(self)


class ClipTokenizer:
    """``tokenizer.json`` + config -> int64 [B, L] ids (see module docstring for the layout)."""

    def __init__(self, path: Path, config: ClipFolderConfig) -> None:
        from tokenizers import Tokenizer

        if not path.is_file():
            raise ModelError(f"{path}: file not found (CLIP model folder needs {TOKENIZER_FILE})")
        try:
            self._tok = Tokenizer.from_file(str(path))
        except Exception as e:  # tokenizers raises plain Exception subclasses
            raise ModelError(f"{path}: not a Hugging Face tokenizers file ({e})") from e
        self.config = config

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        """int64 [len(texts), context_length] token ids."""
        cfg = self.config
        L = cfg.context_length
        out = np.full((len(texts), L), cfg.pad_id, dtype=np.int64)
        body = L - int(cfg.bos_id is not None) - int(cfg.eos_id is not None)
        for r, enc in enumerate(self._tok.encode_batch(list(texts), add_special_tokens=False)):
            ids = list(enc.ids[:body])
            if cfg.bos_id is not None:
                ids = [cfg.bos_id, *ids]
            if cfg.eos_id is not None:
                ids.append(cfg.eos_id)
            out[r, : len(ids)] = ids
        return out


class ClipOnnx:
    """CLIP from an ONNX model folder (validated on load).

    Args:
        folder: the model folder.
        batch_size: crops per image-encoder call.
        num_threads: onnxruntime intra-op threads (0 = default).
        providers: onnxruntime execution providers.

    Attributes:
        dim: embedding size D; image_size, mean, std: crop preprocessing (from config.json).
    """

    def __init__(self, folder: Path | str, *, batch_size: int = 32, num_threads: int = 0,
                 providers: Sequence[str] | None = None) -> None:
        self.folder = require_model_folder(folder, "CLIP")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.batch_size = int(batch_size)
        self.config = ClipFolderConfig.from_json(self.folder / CONFIG_FILE)
        self.tokenizer = ClipTokenizer(self.folder / TOKENIZER_FILE, self.config)
        self._image_path = self.folder / IMAGE_FILE
        self._text_path = self.folder / TEXT_FILE
        self._image, self._text = open_checked_sessions(
            [(self._image_path, ["pixel_values"], ["image_embeds"]), (self._text_path, ["input_ids"], ["text_embeds"])],
            num_threads,
            providers,
        )
        self.dim = self.config.embed_dim
        self.image_size = self.config.image_size
        self.mean = self.config.mean
        self.std = self.config.std
        self._ids_dtype = np.int32 if input_meta(self._text, "input_ids").type == "tensor(int32)" else np.int64
        self._lock = threading.Lock()
        self._validate_shapes()

    def _validate_shapes(self) -> None:
        S, D, L = self.config.image_size, self.config.embed_dim, self.config.context_length
        shape = input_meta(self._image, "pixel_values").shape
        if len(shape) != 4 or any(isinstance(s, int) and s != want for s, want in zip(shape[1:], (3, S, S))):
            raise ModelError(
                f"{self._image_path}: input 'pixel_values' has shape {shape}, config.json says [B, 3, {S}, {S}]"
            )
        shape = input_meta(self._text, "input_ids").shape
        if len(shape) != 2 or (isinstance(shape[1], int) and shape[1] != L):
            raise ModelError(f"{self._text_path}: input 'input_ids' has shape {shape}, config says [B, {L}]")
        for sess, path, name in ((self._image, self._image_path, "image_embeds"),
                                 (self._text, self._text_path, "text_embeds")):
            oshape = output_meta(sess, name).shape
            if len(oshape) != 2 or (isinstance(oshape[1], int) and oshape[1] != D):
                raise ModelError(f"{path}: output '{name}' has shape {oshape}, config says embed_dim {D}")
        # symbolic sizes: check with one real call each
        d_img = self._run_image(np.zeros((1, 3, S, S), np.float32)).shape
        if d_img != (1, D):
            raise ModelError(f"{self._image_path}: output 'image_embeds' has shape {list(d_img)}, expected [1, {D}]"
                             f" (config.json embed_dim {D})")
        d_txt = self._run_text(self.tokenizer.encode([""])).shape
        if d_txt != (1, D):
            raise ModelError(f"{self._text_path}: output 'text_embeds' has shape {list(d_txt)}, expected [1, {D}]"
                             f" (config.json embed_dim {D})")

    def _run_image(self, x: np.ndarray) -> np.ndarray:
        try:
            return np.asarray(self._image.run(["image_embeds"], {"pixel_values": x})[0], dtype=np.float32)
        except Exception as e:
            raise ModelError(f"{self._image_path}: inference failed ({e})") from e

    def _run_text(self, ids: np.ndarray) -> np.ndarray:
        try:
            out = self._text.run(["text_embeds"], {"input_ids": ids.astype(self._ids_dtype)})[0]
        except Exception as e:
            raise ModelError(f"{self._text_path}: inference failed ({e})") from e
        return np.asarray(out, dtype=np.float32)

    def encode_images(self, pixel_values: np.ndarray) -> np.ndarray:
        """float32 [B, 3, S, S] normalised crops -> float32 [B, D] L2-normalised, in chunks of ``batch_size``."""
        x = np.ascontiguousarray(pixel_values, dtype=np.float32)
        if x.shape[0] == 0:
            return np.zeros((0, self.dim), np.float32)
        with self._lock:
            parts = [self._run_image(x[i : i + self.batch_size]) for i in range(0, x.shape[0], self.batch_size)]
        return l2_normalize(np.concatenate(parts))

    def encode_text(self, texts: list[str]) -> np.ndarray:
        """M strings -> float32 [M, D] L2-normalised."""
        if isinstance(texts, str):
            raise TypeError("encode_text expects a list of strings, not a single string")
        if len(texts) == 0:
            return np.zeros((0, self.dim), np.float32)
        ids = self.tokenizer.encode(texts)
        with self._lock:
            parts = [self._run_text(ids[i : i + self.batch_size]) for i in range(0, len(ids), self.batch_size)]
        return l2_normalize(np.concatenate(parts))
