"""2D language embeddings (paper Sec. III-A): region extractors and matching text encoders.

Heavy modules (onnxruntime, torch, sentence-transformers) are imported lazily by the submodules that need them;
use :func:`opengs_fusion.semantics.factory.build_extractor` / ``build_text_encoder``.
"""

from opengs_fusion.semantics.base import ModelError, RegionExtractor, RegionSet, TextEncoder, l2_normalize

__all__ = ["ModelError", "RegionExtractor", "RegionSet", "TextEncoder", "l2_normalize"]
