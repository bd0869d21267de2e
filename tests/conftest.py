"""Fixtures shared by the test modules (pytest finds them here; test modules never import each other).

The helpers they are built from live in plain modules next to this one, imported by name (pytest puts tests/ on
``sys.path``): ``hand_room`` (the hand-built query room), ``mllm_server`` (the OpenAI-compatible MLLM stand-in),
``tiny_models`` (tiny ONNX CLIP / SAM with the real folder layouts), ``render_reference`` (the float64 rasteriser
reference), ``browser_utils`` (headless Chromium helpers). Markers (pyproject.toml): ``slow`` for tests that take
more than a few seconds on the 2-core target, ``browser`` for real-Chromium tests; ``make test-fast`` deselects both.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import numpy as np
import pytest
from hand_room import make_room
from tiny_models import build_tiny_clip, build_tiny_sam

from opengs_fusion.map.snapshot import MapSnapshot


@pytest.fixture(scope="session")
def query_room() -> tuple[MapSnapshot, dict[str, np.ndarray]]:
    """``make_room()``: the hand-built room snapshot (floor, two bins, a chair, 8 keyframes) and its ground truth
    ``{"instance": int64 [N]}`` per Gaussian (0 floor, 1/2 bins, 3 chair). Shared: tests must not modify it."""
    return make_room()


class TinyModelFolders(dict[str, Path]):
    """The tiny ONNX model folders, each built on first use (exporting the graphs takes seconds): ``clip`` (CLIP
    folder layout), ``sam`` (SAM with a dynamic-batch decoder) and ``sam_static`` (batch-1 decoder)."""

    def __init__(self, root: Path) -> None:
        super().__init__()
        self.root = root

    def __missing__(self, name: str) -> Path:
        builders = {
            "clip": build_tiny_clip,
            "sam": partial(build_tiny_sam, dynamic_batch=True),
            "sam_static": partial(build_tiny_sam, dynamic_batch=False),
        }
        if name not in builders:
            raise KeyError(name)
        self[name] = builders[name](self.root / name)
        return self[name]


@pytest.fixture(scope="session")
def tiny_model_folders(tmp_path_factory: pytest.TempPathFactory) -> TinyModelFolders:
    """The tiny CLIP / SAM folders of tests/tiny_models.py, shared by the session, built lazily per model."""
    return TinyModelFolders(tmp_path_factory.mktemp("models"))
