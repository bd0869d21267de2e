"""Frame sources and extractors for the app, built only through the library's public factories."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

from opengs_fusion.datasets.base import FrameSource, SourceOptions
from opengs_fusion.semantics.base import RegionExtractor

SEMANTICS = ("oracle", "onnx", "open_clip", "none")


@dataclasses.dataclass(frozen=True)
class SourceSpec:
    """How to (re)open the frames the app maps.

    Attributes:
        data: dataset folder, or None for the in-memory synthetic room (``SyntheticSource``).
        fmt: dataset format (``opengs_fusion.datasets.registry.FORMATS``); ignored when ``data`` is None.
        options: shared loader options (stride, max_frames, resize).
        synthetic: keyword arguments of ``SyntheticConfig`` for the in-memory room (e.g. width, height, num_frames).
    """

    data: Path | None = None
    fmt: str = "synthetic"
    options: SourceOptions = dataclasses.field(default_factory=SourceOptions)
    synthetic: dict = dataclasses.field(default_factory=dict)


def open_frames(spec: SourceSpec) -> FrameSource:
    """Open the source; raises DatasetError / ValueError with a one-line reason on bad input."""
    if spec.data is None:
        from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource

        return SyntheticSource(SyntheticConfig(**spec.synthetic), spec.options)
    from opengs_fusion.datasets.registry import open_source

    return open_source(spec.data, spec.fmt, spec.options)


def source_factory(spec: SourceSpec) -> Callable[[], FrameSource]:
    return lambda: open_frames(spec)


def class_names_of(source: FrameSource) -> list[str] | None:
    """The source's class names (index = class id, 0 = none) when it carries instance masks, else None."""
    names = getattr(source, "class_names", None)
    return list(names) if names else None


def build_semantics(
    kind: str,
    class_names: Sequence[str] | None,
    clip_dir: str | Path | None = None,
    sam_dir: str | Path | None = None,
) -> RegionExtractor | None:
    """The region extractor for ``--semantics`` (None for "none"), through ``semantics.factory``."""
    if kind not in SEMANTICS:
        raise ValueError(f"unknown --semantics {kind!r}; expected one of {', '.join(SEMANTICS)}")
    if kind == "none":
        return None
    from opengs_fusion.semantics.factory import build_extractor

    if kind == "oracle" and not class_names:
        raise ValueError("--semantics oracle needs a source with instance masks and class names (e.g. synthetic)")
    return build_extractor(kind, class_names=class_names, clip_dir=clip_dir, sam_dir=sam_dir)
