"""A list that keeps only its newest ``maxlen`` items: the app's latency and error records stay bounded however
long a server runs."""

from __future__ import annotations

from typing import TypeVar

T = TypeVar("T")


class BoundedList(list[T]):
    """``list`` whose :meth:`append` drops the oldest items beyond ``maxlen`` (compares equal to a plain list, so
    ``app.errors == []`` still reads naturally).

    Args:
        maxlen: items kept (>= 1).
    """

    def __init__(self, maxlen: int) -> None:
        if maxlen < 1:
            raise ValueError(f"maxlen must be >= 1, got {maxlen}")
        super().__init__()
        self.maxlen = maxlen
        self.dropped = 0  # items dropped so far

    def append(self, item: T) -> None:
        super().append(item)
        extra = len(self) - self.maxlen
        if extra > 0:
            del self[:extra]
            self.dropped += extra
