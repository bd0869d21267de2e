"""SAM-family segmenter (SAM, MobileSAM) run through onnxruntime: "segment everything" from a point grid.

Folder format (docs/model_folders.md)::

    encoder.onnx   input "image" float32 [1, 3, S, S] (resized longest side = S, normalised, zero-padded
                   bottom-right) -> output "image_embeddings" (e.g. [1, 256, 64, 64])
    decoder.onnx   the standard segment-anything ONNX decoder (scripts/export_onnx_model.py):
                   inputs  "image_embeddings", "point_coords" float32 [B, N, 2] (x, y in the resized S frame),
                           "point_labels" float32 [B, N], "mask_input" float32 [1, 1, 4*E, 4*E],
                           "has_mask_input" float32 [1], "orig_im_size" float32 [2] (H, W)
                   outputs "masks" float32 [B, C, H, W] logits, "iou_predictions" float32 [B, C],
                           "low_res_masks" float32 [B, C, 4*E, 4*E]
    config.json    {"image_size": S, "mean": [3], "std": [3]} in 0-255 units (SAM: 1024,
                   [123.675, 116.28, 103.53], [58.395, 57.12, 57.375]); optional "mask_input_size" (default S/4)
                   and "pad_point" (default true: append the (0, 0) label -1 padding point, as SAM's ONNX example
                   does when no box is given).

If the decoder's batch axis (dim 0 of "point_coords") is dynamic, prompts go ``points_per_batch`` at a time;
a fixed batch (the official export has B = 1) is fed one prompt per call. With C = 4 outputs (multimask export),
the first (single-mask token) is dropped as SamAutomaticMaskGenerator does; otherwise all C masks are candidates.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from opengs_fusion.semantics.automask import AutoMaskConfig, filter_masks, nms, point_grid
from opengs_fusion.semantics.base import ModelError
from opengs_fusion.semantics.onnx_utils import (
    config_json,
    input_meta,
    open_checked_sessions,
    read_config_json,
    require_model_folder,
)

ENCODER_FILE = "encoder.onnx"
DECODER_FILE = "decoder.onnx"
CONFIG_FILE = "config.json"
DECODER_INPUTS = ("image_embeddings", "point_coords", "point_labels", "mask_input", "has_mask_input", "orig_im_size")
DECODER_OUTPUTS = ("masks", "iou_predictions", "low_res_masks")


@dataclasses.dataclass
class SamFolderConfig:
    """``config.json`` of a SAM model folder.

    Attributes:
        image_size: encoder input side S (1024 for SAM and MobileSAM).
        mean, std: per-channel normalisation in 0-255 units.
        mask_input_size: side of "mask_input" (default S / 4 = 256).
        pad_point: append SAM's padding point ((0, 0), label -1) to each prompt.
    """

    image_size: int = 1024
    mean: tuple[float, float, float] = (123.675, 116.28, 103.53)
    std: tuple[float, float, float] = (58.395, 57.12, 57.375)
    mask_input_size: int = 256
    pad_point: bool = True

    @classmethod
    def from_json(cls, path: Path) -> SamFolderConfig:
        """Read and validate; :class:`ModelError` naming ``path``."""
        raw = read_config_json(path, f"SAM model folder needs {CONFIG_FILE}", ("image_size", "mean", "std"))
        try:
            s = int(raw["image_size"])
            cfg = cls(image_size=s, mean=tuple(float(x) for x in raw["mean"]),  # type: ignore[arg-type]
                      std=tuple(float(x) for x in raw["std"]),  # type: ignore[arg-type]
                      mask_input_size=int(raw.get("mask_input_size", s // 4)),
                      pad_point=bool(raw.get("pad_point", True)))
        except (TypeError, ValueError) as e:
            raise ModelError(f"{path}: bad field value ({e})") from e
        if len(cfg.mean) != 3 or len(cfg.std) != 3 or min(cfg.std) <= 0 or cfg.image_size < 1:
            raise ModelError(f"{path}: need image_size > 0 and 3-value mean/std with std > 0")
        return cfg

    def to_json(self) -> str:
        return config_json(self)


def resized_size(height: int, width: int, side: int) -> tuple[int, int]:
    """SAM's ResizeLongestSide target (h, w): longest side = ``side``, rounded half up."""
    scale = side / max(height, width)
    return int(height * scale + 0.5), int(width * scale + 0.5)


class SamOnnx:
    """SAM encoder + decoder from an ONNX model folder (validated on load).

    Args:
        folder: the model folder.
        config: automatic mask generation settings (grid, thresholds, NMS).
        num_threads: onnxruntime intra-op threads (0 = default).
        providers: onnxruntime execution providers.
    """

    def __init__(self, folder: Path | str, config: AutoMaskConfig | None = None, *, num_threads: int = 0,
                 providers: Sequence[str] | None = None) -> None:
        self.folder = require_model_folder(folder, "SAM")
        self.config = config or AutoMaskConfig()
        self.model_config = SamFolderConfig.from_json(self.folder / CONFIG_FILE)
        self._enc_path = self.folder / ENCODER_FILE
        self._dec_path = self.folder / DECODER_FILE
        self._enc, self._dec = open_checked_sessions(
            [(self._enc_path, ["image"], ["image_embeddings"]), (self._dec_path, DECODER_INPUTS, DECODER_OUTPUTS)],
            num_threads,
            providers,
        )
        shape = input_meta(self._dec, "point_coords").shape
        if len(shape) != 3:
            raise ModelError(f"{self._dec_path}: input 'point_coords' must be [B, N, 2], has shape {shape}")
        self.decoder_batch = int(shape[0]) if isinstance(shape[0], int) else None
        """Fixed decoder batch size, or None when the batch axis is dynamic."""
        self._lock = threading.Lock()

    def preprocess(self, rgb: np.ndarray) -> np.ndarray:
        """uint8 [H, W, 3] -> float32 [1, 3, S, S]: resize longest side to S (bilinear), normalise, pad."""
        S = self.model_config.image_size
        h, w = resized_size(rgb.shape[0], rgb.shape[1], S)
        img = np.asarray(Image.fromarray(rgb).resize((w, h), Image.BILINEAR), dtype=np.float32)
        img = (img - np.asarray(self.model_config.mean, np.float32)) / np.asarray(self.model_config.std, np.float32)
        out = np.zeros((1, 3, S, S), np.float32)
        out[0, :, :h, :w] = img.transpose(2, 0, 1)
        return out

    def embed(self, rgb: np.ndarray) -> np.ndarray:
        """Image embeddings of one image (encoder output, model-specific shape)."""
        try:
            return self._enc.run(["image_embeddings"], {"image": self.preprocess(rgb)})[0]
        except Exception as e:
            raise ModelError(f"{self._enc_path}: inference failed ({e})") from e

    def decode(self, embeddings: np.ndarray, points_xy: np.ndarray, orig_hw: tuple[int, int]
               ) -> tuple[np.ndarray, np.ndarray]:
        """Decode single-point prompts.

        Args:
            embeddings: encoder output.
            points_xy: float32 [P, 2] (x, y) in original-image pixels.
            orig_hw: (H, W) of the original image.
        Returns:
            (logits float32 [P*C', H, W], iou float32 [P*C']) with C' candidate masks per prompt.
        """
        mc = self.model_config
        scale = mc.image_size / max(orig_hw)
        coords = (points_xy.astype(np.float32) * scale)[:, None, :]
        labels = np.ones((len(points_xy), 1), np.float32)
        if mc.pad_point:
            coords = np.concatenate([coords, np.zeros((len(points_xy), 1, 2), np.float32)], axis=1)
            labels = np.concatenate([labels, -np.ones((len(points_xy), 1), np.float32)], axis=1)
        feed = {
            "image_embeddings": embeddings,
            "point_coords": coords,
            "point_labels": labels,
            "mask_input": np.zeros((1, 1, mc.mask_input_size, mc.mask_input_size), np.float32),
            "has_mask_input": np.zeros(1, np.float32),
            "orig_im_size": np.asarray(orig_hw, np.float32),
        }
        try:
            masks, iou = self._dec.run(["masks", "iou_predictions"], feed)
        except Exception as e:
            raise ModelError(f"{self._dec_path}: inference failed ({e})") from e
        if masks.ndim != 4 or masks.shape[2:] != tuple(orig_hw) or iou.shape != masks.shape[:2]:
            raise ModelError(f"{self._dec_path}: output 'masks' {masks.shape} / 'iou_predictions' {iou.shape} do not "
                             f"match [B, C, {orig_hw[0]}, {orig_hw[1]}] / [B, C]")
        if masks.shape[1] == 4:
            masks, iou = masks[:, 1:], iou[:, 1:]
        return (masks.reshape(-1, *orig_hw).astype(np.float32, copy=False), iou.reshape(-1).astype(np.float32))

    def segment(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Segment everything.

        Args:
            rgb: uint8 [H, W, 3].
        Returns:
            (masks bool [M, H, W], scores float32 [M] = predicted IoU), after IoU/stability filtering and NMS.
        """
        cfg = self.config
        h, w = rgb.shape[:2]
        with self._lock:
            emb = self.embed(rgb)
            pts = point_grid(cfg.points_per_side, w, h)
            batch = self.decoder_batch or cfg.points_per_batch
            masks_all: list[np.ndarray] = []
            scores_all: list[np.ndarray] = []
            for i in range(0, len(pts), batch):
                chunk = pts[i : i + batch]
                n = len(chunk)
                if self.decoder_batch is not None and n < batch:  # fixed batch: pad by repeating the last point
                    chunk = np.concatenate([chunk, np.repeat(chunk[-1:], batch - n, axis=0)])
                logits, iou = self.decode(emb, chunk, (h, w))
                c = logits.shape[0] // len(chunk)
                logits, iou = logits[: n * c], iou[: n * c]
                m, s = filter_masks(logits, iou, cfg)  # per batch, as SAM does, to bound memory
                masks_all.append(m)
                scores_all.append(s)
        masks = np.concatenate(masks_all) if masks_all else np.zeros((0, h, w), bool)
        scores = np.concatenate(scores_all) if scores_all else np.zeros(0, np.float32)
        keep = nms(masks, scores, cfg.nms_thresh, cfg.nms_by)
        return masks[keep], scores[keep]
