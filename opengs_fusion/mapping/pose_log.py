"""Per-frame records that a long run keeps, in growable arrays: 8 hours at 30 Hz is 864 000 frames.

A list of ``(timestamp, 4x4 array)`` tuples costs about 300 bytes per frame in Python objects and has to be
stacked again each time it is read as an array; :class:`PoseLog` keeps one float64 row of 13 numbers (timestamp
and the top 3x4 of the camera-to-world matrix, 104 bytes) and :class:`RowLog` any fixed-width rows, both growing
by half their size when full.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np


class RowLog:
    """Rows of ``width`` values of one dtype, appended one at a time; :meth:`array` is a copy of the rows so far.

    Args:
        width: values per row (0: a 1D log of scalars).
        dtype: numpy dtype of the values.
        initial: rows allocated at first (assumption: 256; growth is by half the size, at least 256 rows).
    """

    def __init__(self, width: int, dtype: np.dtype | type = np.float64, initial: int = 256) -> None:
        self.width = int(width)
        self._shape: tuple[int, ...] = (self.width,) if self.width else ()
        self._rows = np.zeros((max(1, initial), *self._shape), dtype)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    @property
    def nbytes(self) -> int:
        """Bytes allocated (spare capacity included)."""
        return int(self._rows.nbytes)

    def append(self, row: np.ndarray | float | bool) -> None:
        if self._n == len(self._rows):
            grown = np.zeros((self._n + max(256, self._n // 2), *self._shape), self._rows.dtype)
            grown[: self._n] = self._rows
            self._rows = grown
        self._rows[self._n] = row
        self._n += 1

    def array(self) -> np.ndarray:
        """A copy of the rows: [N, width] (or [N] for width 0)."""
        return self._rows[: self._n].copy()

    def row(self, i: int) -> np.ndarray:
        """A copy of row ``i`` (negative counts from the end)."""
        if not -self._n <= i < self._n:
            raise IndexError(f"row {i} of {self._n}")
        return self._rows[i % self._n].copy()

    def clear(self) -> None:
        self._n = 0


class PoseLog:
    """The (timestamp, camera-to-world) of every mapped frame, in the order mapped.

    Reads like the list of pairs it replaces: ``len``, iteration and indexing give ``(timestamp s, float64 [4, 4]
    camera-to-world)`` (fresh arrays), and :meth:`append` takes such a pair.
    """

    def __init__(self, items: Iterable[tuple[float, np.ndarray]] = ()) -> None:
        self._log = RowLog(13)
        for item in items:
            self.append(item)

    def __len__(self) -> int:
        return len(self._log)

    @property
    def nbytes(self) -> int:
        return self._log.nbytes

    def append(self, item: tuple[float, np.ndarray]) -> None:
        """Add ``(timestamp s, T_wc float [4, 4])`` (another shape raises ValueError)."""
        t, T = item
        T = np.asarray(T, np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"a pose must be 4x4, got shape {T.shape}")
        self._log.append(np.concatenate([[float(t)], T[:3].ravel()]))

    def __getitem__(self, i: int) -> tuple[float, np.ndarray]:
        return _pair(self._log.row(i))

    def __iter__(self) -> Iterator[tuple[float, np.ndarray]]:
        rows = self._log.array()
        return (_pair(r) for r in rows)

    def timestamps(self) -> np.ndarray:
        """float64 [N] seconds."""
        return self._log.array()[:, 0]

    def poses(self) -> np.ndarray:
        """float64 [N, 4, 4] camera-to-world."""
        rows = self._log.array()
        out = np.tile(np.eye(4), (len(rows), 1, 1))
        out[:, :3] = rows[:, 1:].reshape(-1, 3, 4)
        return out


def _pair(row: np.ndarray) -> tuple[float, np.ndarray]:
    T = np.eye(4)
    T[:3] = row[1:].reshape(3, 4)
    return float(row[0]), T


__all__ = ["PoseLog", "RowLog"]
