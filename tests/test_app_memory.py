"""Freed memory goes back to the system in a long ``serve`` run (app.memory; issue 15's soak).

With glibc, memory freed in the middle of a heap stays resident until ``malloc_trim``: a fragmented heap (many
64 KiB blocks, every 32nd kept alive so the heap cannot shrink from its top) keeps its resident size after the
frees, and :func:`release_free_memory` gives it back. The mapper thread trims after keyframes, rate-limited.
"""

from __future__ import annotations

import platform
import subprocess
import sys
from pathlib import Path

import psutil
import pytest

from app.mapping_thread import MappingController
from app.memory import AllocatorConfig, MemoryReleaser, configure_allocator, release_free_memory
from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource
from opengs_fusion.mapping.mapper import Mapper, MapperConfig

glibc = pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="glibc's allocator")


@glibc
def test_trimming_gives_freed_memory_in_a_fragmented_heap_back() -> None:
    proc = psutil.Process()
    blocks = [bytearray(64 * 1024) for _ in range(3200)]  # 200 MiB below the mmap threshold: heap memory
    for b in blocks:
        b[::4096] = b"\x01" * len(b[::4096])  # touch every page
    keep = blocks[::32]
    del blocks
    before = proc.memory_info().rss
    assert release_free_memory()
    after = proc.memory_info().rss
    assert before - after > 100 * 2**20, (before / 2**20, after / 2**20)
    assert len(keep) == 100


@glibc
def test_configure_allocator_and_the_rate_limit() -> None:
    assert configure_allocator(AllocatorConfig())
    assert not configure_allocator(AllocatorConfig(mmap_threshold_mb=None))
    r = MemoryReleaser(AllocatorConfig(trim_interval_s=3600.0))
    r.after_keyframe()
    r.after_keyframe()
    assert r.trims == 1


@glibc
def test_the_mapper_thread_trims_after_keyframes() -> None:
    src = SyntheticSource(SyntheticConfig(num_frames=8, width=32, height=24))
    ctl = MappingController(lambda: src, lambda: Mapper(MapperConfig(keyframe_every=2, iters_new=1, iters_window=0)))
    ctl.memory = MemoryReleaser(AllocatorConfig(trim_interval_s=0.0))
    ctl.start()
    try:
        st = ctl.wait_for(lambda s: s.state in ("done", "error"), 300)
    finally:
        ctl.stop()  # a controller left running keeps its map alive at exit (Open3D then reports leaks, exit 1)
    assert st.state == "done" and st.keyframes >= 3
    assert ctl.memory.trims == st.keyframes


_ARENAS = """
import ctypes, sys, threading
from app.memory import AllocatorConfig, configure_allocator
if sys.argv[1] != "default":
    configure_allocator(AllocatorConfig(arena_max=int(sys.argv[1])))
keep, barrier = [], threading.Barrier(8)
def work():
    barrier.wait()  # eight threads alive at once: glibc gives each a new arena, up to the limit
    keep.append([bytearray(100_000) for _ in range(4)])
    barrier.wait()
threads = [threading.Thread(target=work) for _ in range(8)]
for t in threads: t.start()
for t in threads: t.join()
ctypes.CDLL("libc.so.6").malloc_stats()
"""


@glibc
@pytest.mark.parametrize(("arena_max", "most"), [("default", None), ("2", 2), ("1", 1)])
def test_the_arena_limit_bounds_the_arenas_of_concurrent_threads(arena_max: str, most: int | None) -> None:
    out = subprocess.run([sys.executable, "-c", _ARENAS, arena_max], capture_output=True, text=True, timeout=60,
                         check=True, cwd=Path(__file__).resolve().parents[1])
    arenas = sum(line.startswith("Arena ") for line in out.stderr.splitlines())  # malloc_stats writes to stderr
    if most is None:
        assert arenas > 2  # glibc's own limit is 8 per core
    else:
        assert 1 <= arenas <= most
