"""Tiny ONNX models with the real CLIP / SAM folder interfaces, built by the tests themselves.

* Tiny CLIP: the image encoder embeds the mean colour of the non-black pixels of a crop (undoing the CLIP
  normalisation inside the graph); the text encoder sums per-word colour vectors ("red" -> (1, 0, 0)); both go
  through the same fixed orthonormal projection to D dims, so cos(image, text) = cos(colours) and "red" finds the
  red region.
* Tiny SAM: the encoder passes the normalised image through; the decoder floods the region of similar colour that
  is connected to the prompt point (geodesic dilation with max-pooling, unrolled in the graph), fills its holes
  (so an enclosing region overlaps what it encloses), and returns logits ``k * (thr - colour distance)`` inside
  the flood, so colour ramps give unstable masks; its predicted IoU is the colour homogeneity of the flood.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from opengs_fusion.semantics.clip_export import write_clip_folder
from opengs_fusion.semantics.clip_onnx import ClipFolderConfig
from opengs_fusion.semantics.sam_onnx import SamFolderConfig

COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (1.0, 0.0, 0.0),
    "green": (0.0, 1.0, 0.0),
    "blue": (0.0, 0.0, 1.0),
    "yellow": (1.0, 1.0, 0.0),
    "grey": (1.0, 1.0, 1.0),
}
WORDS = ["[PAD]", "[UNK]", "[BOS]", "[EOS]", *COLOURS, "a", "photo", "of", "thing"]
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def projection(dim: int, seed: int = 0) -> torch.Tensor:
    """float32 [3, dim] with orthonormal rows (cosines are preserved)."""
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(dim, 3, generator=g))
    return q.T.contiguous()


class TinyClipImage(torch.nn.Module):
    def __init__(self, dim: int, out_dim: int | None = None) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(CLIP_STD).view(1, 3, 1, 1))
        self.register_buffer("proj", projection(out_dim or dim))

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        x = pixel_values * self.std + self.mean
        w = (x.sum(dim=1, keepdim=True) > 0.05).float()
        colour = (x * w).sum(dim=(2, 3)) / (w.sum(dim=(2, 3)) + 1e-6)
        return colour @ self.proj


class TinyClipText(torch.nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        table = torch.zeros(len(WORDS), 3)
        for i, w in enumerate(WORDS):
            if w in COLOURS:
                table[i] = torch.tensor(COLOURS[w])
        self.register_buffer("table", table)
        self.register_buffer("proj", projection(dim))

    def forward(self, input_ids: torch.Tensor) -> torch.Tensor:
        return self.table[input_ids].sum(dim=1) @ self.proj + 1e-4


def tiny_tokenizer():
    """A WordLevel ``tokenizers.Tokenizer`` over :data:`WORDS` (lowercase, whitespace split)."""
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers

    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(WORDS)}, unk_token="[UNK]"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    return tok


def build_tiny_clip(folder: Path, dim: int = 16, image_size: int = 32, context_length: int = 8,
                    out_dim: int | None = None) -> Path:
    """Write a tiny CLIP model folder; ``out_dim`` != dim makes the image encoder disagree with config.json."""
    cfg = ClipFolderConfig(image_size=image_size, mean=CLIP_MEAN, std=CLIP_STD, embed_dim=dim,
                           context_length=context_length, pad_id=0, bos_id=2, eos_id=3)
    return write_clip_folder(folder, image_model=TinyClipImage(dim, out_dim), text_model=TinyClipText(dim),
                             tokenizer=tiny_tokenizer(), config=cfg)


class TinySamEncoder(torch.nn.Module):
    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return image * 1.0


class TinySamDecoder(torch.nn.Module):
    """Colour flood fill around the first prompt point (see module docstring)."""

    def __init__(self, size: int, mean, std, thr: float = 0.25, k: float = 20.0, iters: int = 48) -> None:
        super().__init__()
        self.size, self.thr, self.k, self.iters = size, thr, k, iters
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1))
        yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
        self.register_buffer("yy", yy.float())
        self.register_buffer("xx", xx.float())

    def forward(self, image_embeddings, point_coords, point_labels, mask_input, has_mask_input, orig_im_size):
        S = self.size
        img = (image_embeddings * self.std + self.mean) / 255.0  # [1, 3, S, S]
        p = point_coords[:, 0, :]  # [B, 2] (x, y)
        px = torch.clamp(torch.floor(p[:, 0]), 0, S - 1)
        py = torch.clamp(torch.floor(p[:, 1]), 0, S - 1)
        idx = (py * S + px).long()
        colour = torch.index_select(img.reshape(3, S * S), 1, idx).T  # [B, 3]
        dist = torch.sqrt(((img - colour[:, :, None, None]) ** 2).sum(dim=1, keepdim=True) + 1e-12)  # [B,1,S,S]
        scale = S / torch.max(orig_im_size)
        hp = torch.floor(orig_im_size[0] * scale + 0.5)
        wp = torch.floor(orig_im_size[1] * scale + 0.5)
        valid = ((self.yy < hp) & (self.xx < wp)).float()[None, None]
        similar = (dist < self.thr).float() * valid
        reach = ((self.yy[None, None] == py[:, None, None, None]) & (self.xx[None, None] == px[:, None, None, None]))
        reach = reach.float()
        for _ in range(self.iters):
            reach = F.max_pool2d(reach, 5, 1, 2) * similar
        border = ((self.yy == 0) | (self.xx == 0) | (self.yy == hp - 1) | (self.xx == wp - 1)).float()[None, None]
        out = border * valid * (1 - reach)
        for _ in range(self.iters):
            out = F.max_pool2d(out, 5, 1, 2) * (1 - reach) * valid
        filled = valid * (1 - out)
        logits = reach * self.k * (self.thr - dist) + (1 - reach) * (filled * 8.0 - 4.0)
        homog = (reach * torch.exp(-((dist / 0.15) ** 2))).sum(dim=(2, 3)) / (reach.sum(dim=(2, 3)) + 1e-6)
        iou = 0.6 + 0.4 * homog  # [B, 1]
        unused = 0.0 * (point_labels.sum() + mask_input.sum() + has_mask_input.sum())
        logits = logits + unused
        up = F.interpolate(logits, size=(S, S), mode="bilinear", align_corners=False)
        up = up[..., : hp.long(), : wp.long()]
        h, w = orig_im_size.long()[0], orig_im_size.long()[1]
        masks = F.interpolate(up, size=(h, w), mode="bilinear", align_corners=False)
        low = F.avg_pool2d(logits, 4)
        return masks, iou, low


def build_tiny_sam(folder: Path, image_size: int = 64, dynamic_batch: bool = True,
                   encoder_input: str = "image") -> Path:
    """Write a tiny SAM model folder (encoder.onnx, decoder.onnx, config.json)."""
    folder.mkdir(parents=True, exist_ok=True)
    cfg = SamFolderConfig(image_size=image_size, mask_input_size=image_size // 4)
    S = image_size
    enc_args = (torch.zeros(1, 3, S, S),)
    dec = TinySamDecoder(S, cfg.mean, cfg.std)
    b = 2 if dynamic_batch else 1
    dec_args = (torch.zeros(1, 3, S, S), torch.full((b, 2, 2), 3.0), torch.ones(b, 2),
                torch.zeros(1, 1, S // 4, S // 4), torch.zeros(1), torch.tensor([48.0, 64.0]))
    dec_in = ["image_embeddings", "point_coords", "point_labels", "mask_input", "has_mask_input", "orig_im_size"]
    dyn = {"point_coords": {1: "num_points"}, "point_labels": {1: "num_points"},
           "masks": {2: "h", 3: "w"}}
    if dynamic_batch:
        dyn["point_coords"][0] = "batch"
        dyn["point_labels"][0] = "batch"
        dyn["masks"][0] = "batch"
        dyn["iou_predictions"] = {0: "batch"}
        dyn["low_res_masks"] = {0: "batch"}
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(TinySamEncoder(), enc_args, str(folder / "encoder.onnx"), input_names=[encoder_input],
                          output_names=["image_embeddings"], opset_version=17, dynamo=False)
        torch.onnx.export(dec, dec_args, str(folder / "decoder.onnx"), input_names=dec_in,
                          output_names=["masks", "iou_predictions", "low_res_masks"], dynamic_axes=dyn,
                          opset_version=17, dynamo=False)
    (folder / "config.json").write_text(cfg.to_json())
    return folder


def write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data))


# the synthetic test image (W = 64, H = 48): dark background, three rectangles, yellow inside blue, a colour ramp
RECTS = {
    "red": ((5, 20, 4, 22), (230, 30, 30)),
    "green": ((26, 40, 4, 26), (30, 200, 40)),
    "blue": ((5, 38, 32, 60), (30, 40, 220)),
    "yellow": ((14, 26, 40, 52), (230, 220, 30)),
}
RAMP = (43, 48, 30, 64)


def synthetic_rgb() -> np.ndarray:
    """uint8 [48, 64, 3] test image."""
    rgb = np.full((48, 64, 3), 20, np.uint8)
    for (v0, v1, u0, u1), col in RECTS.values():
        rgb[v0:v1, u0:u1] = col
    v0, v1, u0, u1 = RAMP
    ramp = np.linspace(50, 230, u1 - u0)
    rgb[v0:v1, u0:u1, 0] = ramp[None, :].astype(np.uint8)
    rgb[v0:v1, u0:u1, 1] = 0
    rgb[v0:v1, u0:u1, 2] = 128
    return rgb
