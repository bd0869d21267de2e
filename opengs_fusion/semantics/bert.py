"""A BERT sentence encoder in plain torch: tokenizer.json + model.safetensors -> mean-pooled, L2-normalised rows.

The packaged all-MiniLM-L6-v2 is a 6-layer BERT (384 wide, 12 heads) followed by mean pooling over the tokens and
L2 normalisation (its ``modules.json``). Loading it through sentence-transformers imports transformers, scikit-learn
and much of scipy: about 5 s before the first query of every process (a CLI command, a batch worker). This module
runs the same forward pass with the folder's own weights and tokenizer (the ``tokenizers`` and ``safetensors``
packages, both fast to import); tests/test_semantics_bert.py checks it against sentence-transformers. Folders it
cannot read as such a model (another architecture or pooling) are left to sentence-transformers
(:func:`opengs_fusion.semantics.minilm.load_minilm`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from opengs_fusion.semantics.base import ModelError


def is_bert_mean_folder(folder: Path) -> bool:
    """Whether ``folder`` is a sentence-transformers folder this module runs: a BERT with absolute positions, mean
    pooling (and optionally Normalize), a ``tokenizer.json`` and ``model.safetensors``."""
    try:
        cfg = json.loads((folder / "config.json").read_text())
        modules = json.loads((folder / "modules.json").read_text())
        pooling = json.loads((folder / "1_Pooling" / "config.json").read_text())
    except (OSError, ValueError):
        return False
    kinds = [m.get("type", "").rsplit(".", 1)[-1] for m in modules]
    return (cfg.get("model_type") == "bert" and cfg.get("position_embedding_type", "absolute") == "absolute"
            and cfg.get("hidden_act") == "gelu" and kinds[:2] == ["Transformer", "Pooling"]
            and set(kinds[2:]) <= {"Normalize"} and pooling.get("pooling_mode_mean_tokens") is True
            and not any(pooling.get(k) for k in ("pooling_mode_cls_token", "pooling_mode_max_tokens",
                                                 "pooling_mode_mean_sqrt_len_tokens"))
            and (folder / "tokenizer.json").is_file() and (folder / "model.safetensors").is_file())


class BertSentenceEncoder:
    """``encode(texts) -> float32 [M, D]``: BERT token states, mean over the real tokens, L2-normalised.

    Attributes:
        dim: embedding size D (``hidden_size``). max_length: tokens per text, [CLS] and [SEP] included (the
            folder's ``max_seq_length``; longer texts are truncated, as sentence-transformers does).
    """

    def __init__(self, folder: Path | str) -> None:
        from safetensors.torch import load_file
        from tokenizers import Tokenizer

        folder = Path(folder)
        if not is_bert_mean_folder(folder):
            raise ModelError(f"{folder}: not a BERT mean-pooling sentence-transformers folder")
        cfg = json.loads((folder / "config.json").read_text())
        st = folder / "sentence_bert_config.json"
        self.max_length = int(json.loads(st.read_text()).get("max_seq_length", 512)) if st.is_file() else 512
        self.max_length = min(self.max_length, int(cfg["max_position_embeddings"]))
        self.dim = int(cfg["hidden_size"])
        self.heads = int(cfg["num_attention_heads"])
        self.layers = int(cfg["num_hidden_layers"])
        self.eps = float(cfg.get("layer_norm_eps", 1e-12))
        self.tokenizer = Tokenizer.from_file(str(folder / "tokenizer.json"))
        self.tokenizer.enable_truncation(self.max_length)
        self.tokenizer.no_padding()
        w = load_file(str(folder / "model.safetensors"))
        self.w = {k.removeprefix("bert."): v.float() for k, v in w.items()}
        missing = [k for k in ("embeddings.word_embeddings.weight", "encoder.layer.0.attention.self.query.weight")
                   if k not in self.w]
        if missing:
            raise ModelError(f"{folder / 'model.safetensors'}: missing weights {missing}")

    def _ln(self, x: torch.Tensor, name: str) -> torch.Tensor:
        return torch.nn.functional.layer_norm(x, (self.dim,), self.w[f"{name}.weight"], self.w[f"{name}.bias"],
                                              self.eps)

    def _dense(self, x: torch.Tensor, name: str) -> torch.Tensor:
        return torch.nn.functional.linear(x, self.w[f"{name}.weight"], self.w[f"{name}.bias"])

    def _layer(self, x: torch.Tensor, bias: torch.Tensor, i: int) -> torch.Tensor:
        p = f"encoder.layer.{i}"
        B, T, _ = x.shape
        hd = self.dim // self.heads

        def heads(name: str) -> torch.Tensor:
            return self._dense(x, f"{p}.attention.self.{name}").view(B, T, self.heads, hd).transpose(1, 2)

        q, k, v = heads("query"), heads("key"), heads("value")
        att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(hd) + bias, dim=-1)
        ctx = (att @ v).transpose(1, 2).reshape(B, T, self.dim)
        x = self._ln(x + self._dense(ctx, f"{p}.attention.output.dense"), f"{p}.attention.output.LayerNorm")
        h = torch.nn.functional.gelu(self._dense(x, f"{p}.intermediate.dense"))
        return self._ln(x + self._dense(h, f"{p}.output.dense"), f"{p}.output.LayerNorm")

    @torch.no_grad()
    def encode(self, texts: list[str], batch_size: int = 64) -> np.ndarray:
        """float32 [M, D] unit rows for M texts (batches of ``batch_size``, each padded to its longest text)."""
        out = []
        for s in range(0, len(texts), batch_size):
            enc = self.tokenizer.encode_batch(list(texts[s:s + batch_size]))
            T = max(len(e.ids) for e in enc)
            ids = torch.zeros((len(enc), T), dtype=torch.long)
            mask = torch.zeros((len(enc), T), dtype=torch.float32)
            for r, e in enumerate(enc):
                ids[r, :len(e.ids)] = torch.tensor(e.ids)
                mask[r, :len(e.ids)] = 1.0
            pos = torch.arange(T).unsqueeze(0)
            x = (self.w["embeddings.word_embeddings.weight"][ids] + self.w["embeddings.position_embeddings.weight"][pos]
                 + self.w["embeddings.token_type_embeddings.weight"][torch.zeros_like(ids)])
            x = self._ln(x, "embeddings.LayerNorm")
            bias = ((1.0 - mask) * torch.finfo(torch.float32).min)[:, None, None, :]  # padded keys get no weight
            for i in range(self.layers):
                x = self._layer(x, bias, i)
            pooled = (x * mask[..., None]).sum(1) / mask.sum(1, keepdim=True).clamp(min=1e-9)
            out.append(torch.nn.functional.normalize(pooled, dim=1).numpy())
        return np.concatenate(out).astype(np.float32) if out else np.zeros((0, self.dim), np.float32)


__all__ = ["BertSentenceEncoder", "is_bert_mean_folder"]
