"""Optional open_clip backend: CLIP run with torch from a checkpoint file on disk (never downloads).

Used only when the ``open_clip`` package is importable (``pip install open-clip-torch``) and ``pretrained`` is an
existing checkpoint file. The authors use ViT-B-16 with the laion2b_s34b_b88k weights.
"""

from __future__ import annotations

import importlib.util
import threading
from pathlib import Path
from typing import Any

import numpy as np

from opengs_fusion.semantics.base import ModelError, l2_normalize

OPENAI_MEAN = (0.48145466, 0.4578275, 0.40821073)
OPENAI_STD = (0.26862954, 0.26130258, 0.27577711)
AUTHORS_MODEL = "ViT-B-16"
AUTHORS_PRETRAINED = "laion2b_s34b_b88k"


def open_clip_available() -> bool:
    """True when the ``open_clip`` package can be imported."""
    return importlib.util.find_spec("open_clip") is not None


def require_open_clip() -> Any:
    """Import open_clip or raise :class:`ModelError` with the install hint."""
    if not open_clip_available():
        raise ModelError("open_clip: package not installed (pip install open-clip-torch, or opengs-fusion[clip])")
    import open_clip

    return open_clip


def preprocess_settings(model: Any) -> tuple[int, tuple[float, ...], tuple[float, ...]]:
    """(image side S, mean, std) of an open_clip model (OpenAI defaults when the model does not say)."""
    visual = model.visual
    size = getattr(visual, "image_size", 224)
    size = int(size[0] if isinstance(size, (tuple, list)) else size)
    cfg = getattr(visual, "preprocess_cfg", None) or {}
    mean = tuple(float(x) for x in (cfg.get("mean") or getattr(visual, "image_mean", None) or OPENAI_MEAN))
    std = tuple(float(x) for x in (cfg.get("std") or getattr(visual, "image_std", None) or OPENAI_STD))
    return size, mean, std


class OpenClipModel:
    """open_clip CLIP image/text model (same interface as :class:`~opengs_fusion.semantics.clip_onnx.ClipOnnx`).

    Args:
        model_name: open_clip architecture, e.g. "ViT-B-16".
        pretrained: path of a checkpoint file on disk (.bin/.pt/.safetensors).
        device: torch device string.
        batch_size: crops per forward pass.
    """

    def __init__(self, model_name: str = AUTHORS_MODEL, pretrained: str | Path = "", *, device: str = "cpu",
                 batch_size: int = 32) -> None:
        open_clip = require_open_clip()
        path = Path(pretrained)
        if not str(pretrained) or not path.is_file():
            raise ModelError(f"{path}: open_clip checkpoint file not found (this backend never downloads; export "
                             "or copy the weights first)")
        import torch

        self._torch = torch
        try:
            model, _, _ = open_clip.create_model_and_transforms(model_name, pretrained=str(path), device=device)
        except Exception as e:  # open_clip raises RuntimeError/KeyError for bad checkpoints
            raise ModelError(f"{path}: open_clip cannot load {model_name} from this checkpoint ({e})") from e
        self.model = model.eval()
        self.tokenizer = open_clip.get_tokenizer(model_name)
        self.device = device
        self.batch_size = int(batch_size)
        self.image_size, self.mean, self.std = preprocess_settings(model)
        with torch.no_grad():
            self.dim = int(self.model.encode_text(self.tokenizer(["a"]).to(device)).shape[-1])
        self._lock = threading.Lock()

    def encode_images(self, pixel_values: np.ndarray) -> np.ndarray:
        """float32 [B, 3, S, S] normalised crops -> float32 [B, D] L2-normalised."""
        torch = self._torch
        if len(pixel_values) == 0:
            return np.zeros((0, self.dim), np.float32)
        outs = []
        with self._lock, torch.no_grad():
            for i in range(0, len(pixel_values), self.batch_size):
                x = torch.from_numpy(np.ascontiguousarray(pixel_values[i : i + self.batch_size])).to(self.device)
                outs.append(self.model.encode_image(x).float().cpu().numpy())
        return l2_normalize(np.concatenate(outs))

    def encode_text(self, texts: list[str]) -> np.ndarray:
        """M strings -> float32 [M, D] L2-normalised."""
        torch = self._torch
        if len(texts) == 0:
            return np.zeros((0, self.dim), np.float32)
        with self._lock, torch.no_grad():
            out = self.model.encode_text(self.tokenizer(list(texts)).to(self.device)).float().cpu().numpy()
        return l2_normalize(out)
