"""Build region extractors and text encoders by name: "oracle", "onnx", "open_clip".

:func:`build_semantics` is the one place that turns a ``--semantics`` choice (the kinds above or "none") and a frame
source into an extractor; ``opengs-fusion map``, ``serve`` and ``demo`` all go through it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from opengs_fusion.semantics.automask import AutoMaskConfig
from opengs_fusion.semantics.base import ModelError, RegionExtractor, TextEncoder
from opengs_fusion.semantics.oracle import OracleConfig

KINDS = ("oracle", "onnx", "open_clip")
SEMANTICS = (*KINDS, "none")  # the --semantics choices: an extractor kind, or no semantics


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"unknown extractor kind {kind!r}; choose one of {', '.join(KINDS)} (or 'none')")


def _clip_model(kind: str, clip_dir: str | Path | None, device: str, open_clip_model: str):
    if clip_dir is None:
        what = "CLIP ONNX model folder" if kind == "onnx" else "open_clip checkpoint file"
        raise ValueError(f"extractor {kind!r} needs clip_dir (--clip-dir): the {what}")
    if kind == "onnx":
        from opengs_fusion.semantics.clip_onnx import ClipOnnx

        providers = ["CUDAExecutionProvider", "CPUExecutionProvider"] if device.startswith("cuda") else None
        return ClipOnnx(clip_dir, providers=providers)
    from opengs_fusion.semantics.open_clip_backend import OpenClipModel

    return OpenClipModel(open_clip_model, clip_dir, device=device)


def build_extractor(kind: str, *, class_names: Sequence[str] | None = None, clip_dir: str | Path | None = None,
                    sam_dir: str | Path | None = None, oracle_config: OracleConfig | None = None,
                    device: str = "cpu", automask_config: AutoMaskConfig | None = None,
                    open_clip_model: str = "ViT-B-16") -> RegionExtractor:
    """A region extractor.

    Args:
        kind: "oracle" (GT instance masks + MiniLM, needs ``class_names``), "onnx" (SAM ONNX folder ``sam_dir`` +
            CLIP ONNX folder ``clip_dir``) or "open_clip" (SAM ONNX folder + open_clip checkpoint file ``clip_dir``).
        class_names: class names, index = class id, 0 = none (oracle only).
        clip_dir, sam_dir: model locations (see docs/model_folders.md).
        oracle_config: ambiguity settings of the oracle.
        device: "cpu" or "cuda[:i]" (onnxruntime CUDA provider / torch device when available).
        automask_config: SAM automatic-mask settings.
        open_clip_model: architecture name for "open_clip".
    Raises:
        ValueError for a bad kind or missing argument; ModelError for a bad model folder.
    """
    _check_kind(kind)
    if kind == "oracle":
        if not class_names:
            raise ValueError("extractor 'oracle' needs class_names (a source with instance masks)")
        from opengs_fusion.semantics.oracle import OracleExtractor

        return OracleExtractor(class_names, oracle_config)
    if sam_dir is None:
        raise ValueError(f"extractor {kind!r} needs sam_dir (--sam-dir): the SAM ONNX model folder")
    from opengs_fusion.semantics.sam_onnx import SamOnnx
    from opengs_fusion.semantics.segment_clip import SegmentClipExtractor

    clip = _clip_model(kind, clip_dir, device, open_clip_model)
    providers = ["CUDAExecutionProvider", "CPUExecutionProvider"] if device.startswith("cuda") else None
    if not Path(sam_dir).is_dir():
        raise ModelError(f"{sam_dir}: SAM model folder not found")
    return SegmentClipExtractor(SamOnnx(sam_dir, automask_config, providers=providers), clip)


def build_text_encoder(kind: str, *, clip_dir: str | Path | None = None, oracle_config: OracleConfig | None = None,
                       device: str = "cpu", open_clip_model: str = "ViT-B-16") -> TextEncoder:
    """The query-side encoder matching :func:`build_extractor` (same model family and prompt).

    Args:
        kind: "oracle" (MiniLM with ``oracle_config.prompt``), "onnx" (CLIP ONNX folder ``clip_dir``) or
            "open_clip" (checkpoint file ``clip_dir``).
    """
    _check_kind(kind)
    if kind == "oracle":
        from opengs_fusion.semantics.minilm import MiniLMTextEncoder

        return MiniLMTextEncoder((oracle_config or OracleConfig()).prompt)
    return _clip_model(kind, clip_dir, device, open_clip_model)


def class_names_of(source: object) -> list[str] | None:
    """A frame source's class names (index = class id, 0 = none) when it carries instance masks, else None."""
    names = getattr(source, "class_names", None)
    return list(names) if names else None


def build_semantics(kind: str, class_names: Sequence[str] | None = None, *, clip_dir: str | Path | None = None,
                    sam_dir: str | Path | None = None, device: str = "cpu") -> RegionExtractor | None:
    """The region extractor for a ``--semantics`` choice (None for "none").

    Args:
        kind: one of ``SEMANTICS``.
        class_names: the source's class names (:func:`class_names_of`); "oracle" needs them.
        clip_dir, sam_dir, device: as in :func:`build_extractor`.
    Raises:
        ValueError for an unknown kind or an oracle without class names; ModelError for a bad model folder.
    """
    if kind not in SEMANTICS:
        raise ValueError(f"unknown --semantics {kind!r}; expected one of {', '.join(SEMANTICS)}")
    if kind == "none":
        return None
    if kind == "oracle" and not class_names:
        raise ValueError(
            "--semantics oracle needs a source with instance masks and class names (e.g. --format synthetic)"
        )
    return build_extractor(kind, class_names=class_names, clip_dir=clip_dir, sam_dir=sam_dir, device=device)
