"""Shared helpers of the JIT-built C++ extensions (render/cpp_backend.py, query/native.py): cache keys and folders."""

from __future__ import annotations

import hashlib
import os
import platform
import sys
from collections.abc import Sequence
from pathlib import Path


def cpu_flags() -> str:
    """The ``flags`` line of /proc/cpuinfo (or the platform's processor string where there is none)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def build_key(csrc: Path, sources: Sequence[str], flags: Sequence[str]) -> str:
    """Hash of the sources + compiler flags + CPU flags + torch/Python versions (16 hex digits)."""
    import torch

    h = hashlib.sha256()
    for name in sources:
        h.update((csrc / name).read_bytes())
    h.update(" ".join(flags).encode())
    h.update(cpu_flags().encode())
    h.update(torch.__version__.encode())
    h.update(sys.version.encode())
    return h.hexdigest()[:16]


def cache_root() -> Path:
    """``$XDG_CACHE_HOME/opengs_fusion/torch_extensions`` (default ``~/.cache/...``)."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "opengs_fusion" / "torch_extensions"
