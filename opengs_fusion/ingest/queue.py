"""The bounded queue between the ingest endpoint and the mapper: a live frame source with back-pressure.

The endpoint's connection threads :meth:`FrameQueue.put` decoded frames; the mapping thread takes them with
:meth:`FrameQueue.get` (a live source: it never blocks the mapper's lock for long) and reports each one back with
:meth:`FrameQueue.mapped`. When the mapper is slower than the camera:

- every frame the mapper takes is TSDF-integrated; frames that arrive while a keyframe is being optimised are
  integrated between its iterations (:meth:`take_now`, ``Mapper.interleave`` / ``integrate_only``: they are never
  keyframes themselves); while the backlog is at least ``hurry_backlog`` the mapper is told to hurry
  (:meth:`behind`: keyframes skip their window optimisation, see ``Mapper.step``);
- when the queue is full, the oldest frame that is not a keyframe candidate is dropped (a candidate: every
  ``keyframe_every``-th frame received, or a camera that moved or turned past the keyframe thresholds since the
  last candidate, the mapper's own keyframe rule applied on arrival); only a queue full of candidates drops its
  oldest candidate. Memory is bounded by ``capacity`` frames.

Counters (:class:`IngestCounters`): ``received`` = ``integrated`` + ``lost`` + ``dropped`` + ``queued`` +
``in_mapper`` at any time; ``rejected`` counts messages refused by the protocol (never queued).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import deque
from collections.abc import Iterator

import numpy as np

from opengs_fusion.datasets.base import Frame


@dataclasses.dataclass(frozen=True)
class QueueConfig:
    """Back-pressure settings.

    Attributes:
        capacity: frames held between endpoint and mapper (assumption: 16, about half a second of a 30 Hz camera:
            bounded latency, about 40 MB of 640x480 frames with labels).
        hurry_backlog: the mapper hurries (skips keyframe window iterations) while at least this many frames wait
            (assumption: 4; None = never hurry, for runs that must equal an offline run).
        interleave: integrate frames that arrive during a keyframe's optimisation between its iterations
            (assumption: on; off for runs that must equal an offline run).
        keyframe_every, keyframe_translation, keyframe_rotation_deg: the keyframe-candidate rule of the drop policy
            (the mapper's defaults: every 10 frames, 0.5 m, 30 degrees).
        mapped_log: arrival / mapped times kept for the latency figures (assumption: 4096, bounded).
    """

    capacity: int = 16
    hurry_backlog: int | None = 4
    interleave: bool = True
    keyframe_every: int = 10
    keyframe_translation: float = 0.5
    keyframe_rotation_deg: float = 30.0
    mapped_log: int = 4096

    def __post_init__(self) -> None:
        if self.capacity < 1:
            raise ValueError(f"queue capacity must be >= 1, got {self.capacity}")
        if self.hurry_backlog is not None and self.hurry_backlog < 1:
            raise ValueError(f"hurry_backlog must be >= 1 or None, got {self.hurry_backlog}")
        if self.keyframe_every < 1:
            raise ValueError(f"keyframe_every must be >= 1, got {self.keyframe_every}")


@dataclasses.dataclass(frozen=True)
class IngestCounters:
    """A copy of the queue's counters (frames since the server started).

    Attributes:
        received: frames decoded and queued. integrated: TSDF-integrated by the mapper. lost: taken by the mapper
            but lost by the tracker (not integrated). dropped: removed from a full queue unmapped.
        queued: waiting now. in_mapper: taken, not reported back yet (0 or 1). rejected: messages refused by the
            protocol (never counted in received). clients: connections open now. hurried: frames the mapper took
            while behind. peak_queued: largest backlog seen.
        sequences: sequence names seen, in order of arrival (bounded to 64).
    """

    received: int = 0
    integrated: int = 0
    lost: int = 0
    dropped: int = 0
    queued: int = 0
    in_mapper: int = 0
    rejected: int = 0
    clients: int = 0
    hurried: int = 0
    peak_queued: int = 0
    sequences: tuple[str, ...] = ()

    @property
    def balanced(self) -> bool:
        """received == integrated + lost + dropped + queued + in_mapper."""
        return self.received == self.integrated + self.lost + self.dropped + self.queued + self.in_mapper


@dataclasses.dataclass
class _Entry:
    frame: Frame
    arrival: float  # time.monotonic() when decoded
    candidate: bool


class FrameQueue:
    """A bounded, thread-safe live frame source (``live = True``; see the module docstring).

    Iterating it (``for frame in queue``) blocks for each frame and ends after :meth:`close`; the mapping thread
    uses :meth:`get` with a timeout instead so it can pause, save and stop between frames.

    Args:
        config: back-pressure settings.
        name: the source name (``FrameSource.name``).
        class_names: class names of label-oracle semantics (index = class id, 0 = none), or None.
    """

    live = True

    def __init__(self, config: QueueConfig | None = None, name: str = "ingest",
                 class_names: list[str] | None = None) -> None:
        self.config = config or QueueConfig()
        self.name = name
        self.skipped = 0
        self.class_names = class_names
        self._cond = threading.Condition()
        self._q: deque[_Entry] = deque()
        self._closed = False
        self._next_index = 0
        self._since_candidate = 0
        self._last_candidate_pose: np.ndarray | None = None
        self._taken: dict[int, _Entry] = {}  # id(frame) -> entry of the frames the mapper holds
        self._mapped: deque[tuple[int, float, float]] = deque(maxlen=self.config.mapped_log)
        self._mapped_n = 0
        self._c = dict(received=0, integrated=0, lost=0, dropped=0, rejected=0, clients=0, hurried=0, peak_queued=0)
        self._sequences: list[str] = []

    # ------------------------------------------------------------------------------------------------------------
    # Endpoint side
    def next_index(self) -> int:
        """Reserve the server-side index of the next frame (``Frame.index``: unique over the session)."""
        with self._cond:
            i = self._next_index
            self._next_index += 1
            return i

    def put(self, frame: Frame, arrival: float | None = None, sequence: str | None = None) -> tuple[int, int]:
        """Queue a decoded frame (dropping per the policy when full); returns (frames queued, dropped so far).
        Raises RuntimeError after :meth:`close`."""
        t = time.monotonic() if arrival is None else arrival
        with self._cond:
            if self._closed:
                raise RuntimeError("the ingest queue is closed (the server is stopping)")
            entry = _Entry(frame, t, self._candidate(frame))
            if len(self._q) >= self.config.capacity:
                self._drop_one()
            self._q.append(entry)
            self._c["received"] += 1
            self._c["peak_queued"] = max(self._c["peak_queued"], len(self._q))
            if sequence and (not self._sequences or self._sequences[-1] != sequence) and len(self._sequences) < 64:
                self._sequences.append(sequence)
            self._cond.notify_all()
            return len(self._q), self._c["dropped"]

    def _candidate(self, frame: Frame) -> bool:
        """The mapper's keyframe rule on arrival order (call under the lock)."""
        c = self.config
        T = frame.T_wc
        cand = self._since_candidate + 1 >= c.keyframe_every or self._next_candidate_by_motion(T)
        if self._last_candidate_pose is None and T is not None:
            cand = True
        if self._c["received"] == 0:
            cand = True
        if cand:
            self._since_candidate = 0
            self._last_candidate_pose = None if T is None else np.asarray(T, np.float64).copy()
        else:
            self._since_candidate += 1
        return cand

    def _next_candidate_by_motion(self, T: np.ndarray | None) -> bool:
        if T is None or self._last_candidate_pose is None:
            return False
        c, P = self.config, self._last_candidate_pose
        R = P[:3, :3].T @ T[:3, :3]
        ang = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))
        return bool(np.linalg.norm(T[:3, 3] - P[:3, 3]) > c.keyframe_translation or ang > c.keyframe_rotation_deg)

    def _drop_one(self) -> None:
        for k, e in enumerate(self._q):
            if not e.candidate:
                del self._q[k]
                break
        else:
            self._q.popleft()
        self._c["dropped"] += 1

    def reject(self) -> None:
        """Count a message the protocol refused."""
        with self._cond:
            self._c["rejected"] += 1

    def client_joined(self, delta: int) -> None:
        with self._cond:
            self._c["clients"] += delta

    def close(self) -> None:
        """No more frames: :meth:`get` returns what is queued, then the source is exhausted."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    # ------------------------------------------------------------------------------------------------------------
    # Mapper side
    @property
    def closed(self) -> bool:
        """True once closed and empty (the source is exhausted)."""
        with self._cond:
            return self._closed and not self._q

    def get(self, timeout: float = 0.2) -> Frame | None:
        """The oldest queued frame, waiting up to ``timeout`` s; None when none came (or the queue is exhausted)."""
        with self._cond:
            if not self._q and not self._closed:
                self._cond.wait(timeout)
            if not self._q:
                return None
            e = self._q.popleft()
            self._taken[id(e.frame)] = e
            return e.frame

    def take_now(self) -> Frame | None:
        """The oldest queued frame without waiting, for ``Mapper.interleave``; None when none waits or
        ``interleave`` is off."""
        if not self.config.interleave:
            return None
        return self.get(0.0) if self._q else None

    def behind(self) -> bool:
        """Whether the mapper should hurry: at least ``hurry_backlog`` frames wait."""
        hb = self.config.hurry_backlog
        with self._cond:
            return hb is not None and len(self._q) >= hb

    def mapped(self, frame: Frame, lost: bool = False, hurried: bool = False) -> None:
        """The mapper is done with ``frame`` (one :meth:`get` returned): integrated, or lost by tracking."""
        now = time.monotonic()
        with self._cond:
            e = self._taken.pop(id(frame), None)
            self._c["lost" if lost else "integrated"] += 1
            self._c["hurried"] += int(hurried)
            if e is not None and not lost:
                self._mapped_n += 1
                self._mapped.append((self._mapped_n, e.arrival, now))

    def mapped_since(self, cursor: int) -> tuple[int, list[tuple[float, float]]]:
        """(new cursor, [(arrival, mapped) monotonic seconds] of the frames integrated after ``cursor``): the
        viewer's latency feed (frames older than the bounded log are skipped)."""
        with self._cond:
            out = [(a, m) for n, a, m in self._mapped if n > cursor]
            return self._mapped_n, out

    def counters(self) -> IngestCounters:
        with self._cond:
            return IngestCounters(queued=len(self._q), in_mapper=len(self._taken),
                                  sequences=tuple(self._sequences), **self._c)

    # ------------------------------------------------------------------------------------------------------------
    # FrameSource
    def __len__(self) -> int:
        """Frames received so far (a live source has no known length)."""
        with self._cond:
            return self._c["received"]

    def __iter__(self) -> Iterator[Frame]:
        while True:
            f = self.get(0.5)
            if f is not None:
                yield f
                self.mapped(f)
            elif self.closed:
                return


__all__ = ["QueueConfig", "IngestCounters", "FrameQueue"]
