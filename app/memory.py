"""Freed memory goes back to the system in a long ``serve`` run (glibc's allocator; a no-op elsewhere).

``benchmarks/bench_soak.py`` (1000 frames, two clients, 50 queries, 50 edits) found resident memory growing about
eight times faster than the map's own arrays, with the Python heap and the live allocations explaining little of
it: most of the growth was *free* memory kept inside glibc's arenas (``mallinfo2().fordblks``: +270 MiB over the
run). Two glibc behaviours cause it:

- the mmap threshold is dynamic: once a big block (a render buffer, a serialised websocket message) has been
  freed, blocks up to that size (at most 32 MiB) are carved from the arenas instead of being mapped, and after the
  next free they stay there, fragmented among small live allocations;
- every thread (mapper, viewer, query worker, websocket loop, callbacks) allocates from its own arena, and free
  pages inside an arena are given back only by ``malloc_trim``; pages that a few live blocks keep half-used stay
  resident in every arena.

:func:`configure_allocator` fixes the mmap threshold (big blocks are always mapped, and unmapped when freed),
raises the trim threshold (a fixed mmap threshold also pins it at 128 KiB: the main heap then shrinks and regrows
around every big free, +12 % mapper CPU in page faults) and limits the arenas to two; :class:`MemoryReleaser`
calls ``malloc_trim(0)`` after keyframes (rate-limited), which returns the free pages of every arena. Measured
figures: docs/decisions.md (Viewer and commands).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import logging
import threading
import time

log = logging.getLogger(__name__)

M_TRIM_THRESHOLD = -1  # glibc's mallopt parameter numbers (malloc.h)
M_MMAP_THRESHOLD = -3
M_ARENA_MAX = -8
_LIBC: ctypes.CDLL | None | bool = False  # False: not looked up yet; None: not glibc


@dataclasses.dataclass(frozen=True)
class AllocatorConfig:
    """How ``serve`` gives freed memory back.

    Attributes:
        mmap_threshold_mb: blocks at least this big are mapped on their own and unmapped when freed (glibc
            ``M_MMAP_THRESHOLD``; a fixed value also turns off the dynamic threshold). Assumption: 1 MiB, what the
            soak measured (4 MiB left more free memory in the arenas); None keeps glibc's default.
        trim_threshold_mb: free memory at the top of the main heap kept before glibc shrinks it by itself (glibc
            ``M_TRIM_THRESHOLD``). Assumption: 64 MiB, with :class:`MemoryReleaser` trimming after keyframes; the
            default 128 KiB costs page faults (see the module docstring). None keeps glibc's value.
        trim_interval_s: at most one ``malloc_trim`` per this many seconds (assumption: 2 s; a trim takes a few
            milliseconds, a keyframe every 10 frames of a fast synthetic run could come every 0.1 s).
        arena_max: at most this many malloc arenas (glibc ``M_ARENA_MAX``; its default is 8 per core). Assumption:
            2, what the soak measured: with one arena per thread the pages a query or a websocket send leaves
            half-used in its own arena stay resident; the mapper's speed did not change. None keeps glibc's value.
    """

    mmap_threshold_mb: float | None = 1.0
    trim_threshold_mb: float | None = 64.0
    trim_interval_s: float = 2.0
    arena_max: int | None = 2


def _libc() -> ctypes.CDLL | None:
    global _LIBC
    if _LIBC is False:
        try:
            lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _LIBC = lib if hasattr(lib, "malloc_trim") and hasattr(lib, "mallopt") else None
        except OSError:
            _LIBC = None
    return _LIBC  # type: ignore[return-value]


def configure_allocator(config: AllocatorConfig | None = None) -> bool:
    """Set glibc's mmap and trim thresholds and the arena limit for this process (call once, before the mapping,
    viewer and query threads start: an arena limit does not merge the arenas that exist); False off glibc or when
    ``mmap_threshold_mb`` is None."""
    config = config or AllocatorConfig()
    lib = _libc()
    if lib is None or config.mmap_threshold_mb is None:
        return False
    ok = bool(lib.mallopt(M_MMAP_THRESHOLD, int(config.mmap_threshold_mb * 2**20)))
    if config.trim_threshold_mb is not None:
        ok = bool(lib.mallopt(M_TRIM_THRESHOLD, int(config.trim_threshold_mb * 2**20))) and ok
    if config.arena_max is not None:
        ok = bool(lib.mallopt(M_ARENA_MAX, int(config.arena_max))) and ok
    log.debug("mallopt: mmap threshold %.1f MiB, trim threshold %s MiB: %s", config.mmap_threshold_mb,
              config.trim_threshold_mb, ok)
    return ok


def release_free_memory() -> bool:
    """``malloc_trim(0)``: give the free pages of every arena back to the system; False off glibc."""
    lib = _libc()
    if lib is None:
        return False
    lib.malloc_trim(0)
    return True


class MemoryReleaser:
    """Calls :func:`release_free_memory` when asked (after a keyframe), at most every ``trim_interval_s``.

    Args:
        config: the interval (``AllocatorConfig.trim_interval_s``).
    """

    def __init__(self, config: AllocatorConfig | None = None) -> None:
        self.config = config or AllocatorConfig()
        self._last = float("-inf")
        self._lock = threading.Lock()
        self.trims = 0

    def after_keyframe(self) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last < self.config.trim_interval_s:
                return
            self._last = now
        if release_free_memory():
            self.trims += 1


__all__ = ["AllocatorConfig", "MemoryReleaser", "configure_allocator", "release_free_memory"]
