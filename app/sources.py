"""Frame sources and extractors for the app, built only through the library's public factories."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

from opengs_fusion.datasets.base import FrameSource, SourceOptions

# the extractor rules live in semantics.factory (shared with `opengs-fusion map`); re-exported for the app
__all__ = ["SourceSpec", "open_frames", "source_factory"]


@dataclasses.dataclass(frozen=True)
class SourceSpec:
    """How to (re)open the frames the app maps.

    Attributes:
        data: dataset folder, or None for the in-memory synthetic room (``SyntheticSource``).
        fmt: dataset format (``opengs_fusion.datasets.registry.FORMATS``); ignored when ``data`` is None.
        options: shared loader options (stride, max_frames, resize).
        synthetic: keyword arguments of ``SyntheticConfig`` for the in-memory room (e.g. width, height, num_frames).
        format_args: the format's own keywords of ``open_source`` (a bag's topics, an ``.r3d``'s confidence, ...:
            ``opengs_fusion.commands.map.format_kwargs``).
    """

    data: Path | None = None
    fmt: str = "synthetic"
    options: SourceOptions = dataclasses.field(default_factory=SourceOptions)
    synthetic: dict = dataclasses.field(default_factory=dict)
    format_args: dict = dataclasses.field(default_factory=dict)


def open_frames(spec: SourceSpec) -> FrameSource:
    """Open the source; raises DatasetError / ValueError with a one-line reason on bad input."""
    if spec.data is None:
        from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource

        return SyntheticSource(SyntheticConfig(**spec.synthetic), spec.options)
    from opengs_fusion.datasets.registry import open_source

    return open_source(spec.data, spec.fmt, spec.options, **spec.format_args)


def source_factory(spec: SourceSpec) -> Callable[[], FrameSource]:
    return lambda: open_frames(spec)
