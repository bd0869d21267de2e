"""The mapper's background thread: pause / resume / step / restart, progress and live statistics (no viser).

The thread owns the :class:`~opengs_fusion.mapping.mapper.Mapper` and its frame iterator. Readers (the viewer,
queries, exports) only touch the map through ``HybridMap.snapshot()`` / ``stats()`` and :meth:`status`, which
copy small values under a lock: the mapper is never waiting for the viewer.

A *live* source (``source.live`` True, e.g. :class:`~opengs_fusion.ingest.queue.FrameQueue`) has no length and
no end until it is closed: the thread takes its frames with ``source.get(timeout)`` outside the step lock (so
saves, pauses and stops are not held up by a quiet camera), steps the mapper with ``hurry=source.behind()`` and
reports each frame back with ``source.mapped(frame, lost, hurried)``. Between two optimisation iterations of a
keyframe (``Mapper.interleave``) it TSDF-integrates the frames ``source.take_now()`` hands over
(``Mapper.integrate_only``), so a long keyframe does not hold the camera's frames up.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator

import numpy as np
import psutil

from app.memory import MemoryReleaser
from opengs_fusion.commands.common import error_line
from opengs_fusion.datasets.base import Frame, FrameSource
from opengs_fusion.map.hybrid import HybridMap
from opengs_fusion.mapping.mapper import Mapper, StepInfo
from opengs_fusion.mapping.pose_log import RowLog
from opengs_fusion.tracking.tracker import TrackResult

log = logging.getLogger(__name__)

STATES = ("starting", "running", "waiting", "paused", "done", "error", "stopped")


@dataclasses.dataclass(frozen=True)
class MappingStatus:
    """A copy of the controller's progress.

    Attributes:
        state: one of ``STATES``; "waiting": running on a live source that has sent no frame for
            ``idle_after_s`` (the stream paused or ended without closing).
        generation: increases on every (re)start; a new generation has a new, empty map.
        frames_done: frames stepped in this generation. total: frames the source will yield.
        fps: mapping frames per second over the last ``fps_window`` frames (step time only, pauses excluded);
            0 while "waiting" (the last window's rate would say the stream is still coming).
        mean_fps: frames_done / total step time of this generation.
        keyframes, gaussians, semantic_voxels: map counts (``HybridMap.stats()``).
        rss_mb: resident memory of this process, MiB.
        error: one line when state == "error", else "".
        last_info: the last StepInfo, or None.
        lost_frames: frames the tracker lost in this generation (not mapped; 0 with dataset poses).
        tracking: the tracking state of the last frame ("tracked", "init", "relocalised" or the reason it was
            lost); "" with dataset poses.
    """

    state: str
    generation: int
    frames_done: int
    total: int
    fps: float
    mean_fps: float
    keyframes: int
    gaussians: int
    semantic_voxels: int
    rss_mb: float
    error: str
    last_info: StepInfo | None
    lost_frames: int = 0
    tracking: str = ""

    @property
    def progress(self) -> float:
        """Percent of frames done, 0..100."""
        return 100.0 * self.frames_done / self.total if self.total > 0 else 0.0


@dataclasses.dataclass(frozen=True)
class CameraPose:
    """The latest camera: T_wc float64 [4, 4] (camera-to-world, OpenCV axes), K float64 [3, 3], image size."""

    T_wc: np.ndarray
    K: np.ndarray
    width: int
    height: int


class MappingController:
    """Runs ``mapper.step`` over a frame source in a daemon thread.

    Args:
        make_source: builds a fresh frame source (called on start and on every restart).
        make_mapper: builds a fresh mapper with an empty map (idem).
        start_paused: wait for :meth:`resume` or :meth:`step` before the first frame.
        max_frames: stop after this many frames (None = the whole source).
        fps_window: frames in the sliding FPS window (assumption: 20).
        refine_at_end: run ``mapper.refine()`` (the config's global refinement, 0 iterations = off) when the source
            is exhausted.
        first_source: an already opened source to use for the first generation (so bad input fails before a
            server starts).
        skip_frames: frames of each generation's source not stepped (a map resumed after that many frames of
            the same source; 0 = none). Ignored for a live source.
        idle_after_s: a running live source with no frame for this long reports "waiting" (assumption: 2 s,
            about 60 frames of a 30 Hz camera).
    """

    def __init__(
        self,
        make_source: Callable[[], FrameSource],
        make_mapper: Callable[[], Mapper],
        *,
        start_paused: bool = False,
        max_frames: int | None = None,
        fps_window: int = 20,
        refine_at_end: bool = True,
        first_source: FrameSource | None = None,
        skip_frames: int = 0,
        idle_after_s: float = 2.0,
    ) -> None:
        if max_frames is not None and max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {max_frames}")
        self._make_source = make_source
        self._make_mapper = make_mapper
        self._first_source = first_source
        self.skip_frames = max(0, int(skip_frames))
        self.idle_after_s = float(idle_after_s)
        self._last_frame_t = time.monotonic()  # a frame was last recorded (or the generation began)
        self._live: FrameSource | None = None  # the current generation's source when it is live
        self.max_frames = max_frames
        self.refine_at_end = refine_at_end
        self._cond = threading.Condition()
        self._step_lock = threading.Lock()  # held by the thread while it (re)builds or steps; see between_frames
        self._paused = start_paused
        self._steps = 0
        self._stop = False
        self._restart = False
        self._state = "starting"
        self._error = ""
        self._generation = 0
        self._frames_done = 0
        self._total = 0
        self._busy_s = 0.0
        self._times: deque[float] = deque(maxlen=max(1, fps_window))
        self._last_info: StepInfo | None = None
        self._trajectory = RowLog(3)  # camera centres (world, m) of the frames processed
        self._lost = RowLog(0, bool)  # per trajectory entry: the tracker lost that frame
        self._camera: CameraPose | None = None
        self._mapper: Mapper | None = None
        self._iter: Iterator[Frame] | None = None
        self._proc = psutil.Process()
        self.memory = MemoryReleaser()  # freed memory back to the system after keyframes (app.memory)
        self._thread = threading.Thread(target=self._worker, name="mapper", daemon=True)

    # ------------------------------------------------------------------------------------------------------------
    # Controls (any thread)
    def start(self) -> MappingController:
        self._thread.start()
        return self

    def pause(self) -> None:
        with self._cond:
            self._paused = True
            self._steps = 0
            self._cond.notify_all()

    def resume(self) -> None:
        with self._cond:
            self._paused = False
            self._cond.notify_all()

    def step(self, n: int = 1) -> None:
        """While paused, process ``n`` more frames (then stay paused); pauses a running mapper first."""
        with self._cond:
            self._paused = True
            self._steps += max(0, int(n))
            self._cond.notify_all()

    def restart(self) -> None:
        """Drop the map and start again from the first frame (keeps the paused/running choice)."""
        with self._cond:
            self._restart = True
            self._steps = 0
            self._cond.notify_all()

    def stop(self, timeout: float = 30.0) -> None:
        """Stop the thread after the current frame."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)

    @contextlib.contextmanager
    def between_frames(self) -> Iterator[Mapper | None]:
        """Hold the mapper between two frames (the thread waits before its next step); yields the current mapper.
        A checkpoint taken inside sees a map and a mapper state (``frames_seen``) that agree, so ``--resume``
        continues exactly. Lock order: this, then the map lock."""
        with self._step_lock:
            yield self.mapper

    # ------------------------------------------------------------------------------------------------------------
    # Reads (any thread)
    @property
    def paused(self) -> bool:
        with self._cond:
            return self._paused

    @property
    def running(self) -> bool:
        """True while the mapper thread is alive (after :meth:`start`, until it stops)."""
        return self._thread.is_alive()

    def is_current(self, hybrid_map: HybridMap | None) -> bool:
        """True when ``hybrid_map`` is the current generation's map (None: no generation has started); False once a
        restart replaced it. The app's one test for "the map was restarted"."""
        with self._cond:
            current = None if self._mapper is None else self._mapper.map
        return hybrid_map is current

    @property
    def hybrid_map(self) -> HybridMap | None:
        """The current generation's map (None before the first generation starts)."""
        with self._cond:
            return None if self._mapper is None else self._mapper.map

    @property
    def mapper(self) -> Mapper | None:
        with self._cond:
            return self._mapper

    def trajectory(self) -> np.ndarray:
        """float64 [T, 3] camera centres (world) of the frames processed in this generation (a lost frame: its
        dead-reckoned pose, else the last good pose; see :meth:`lost_mask`)."""
        with self._cond:
            return self._trajectory.array()

    def lost_mask(self) -> np.ndarray:
        """bool [T]: which entries of :meth:`trajectory` are frames the tracker lost."""
        with self._cond:
            return self._lost.array()

    @property
    def live_source(self) -> FrameSource | None:
        """The current generation's source when it is live (an ingest queue), else None."""
        with self._cond:
            return self._live

    def camera(self) -> CameraPose | None:
        with self._cond:
            return self._camera

    def status(self) -> MappingStatus:
        """A copy of the progress; a thread that died is "error" (with its message), whatever it last said."""
        with self._cond:
            m = self._mapper
            state, gen, done, total = self._state, self._generation, self._frames_done, self._total
            if self._thread.ident is not None and not self._thread.is_alive() and state not in ("error", "stopped"):
                state = self._state = "error"
                self._error = self._error or "the mapping thread ended unexpectedly"
            times = list(self._times)
            busy, err, info = self._busy_s, self._error, self._last_info
            if self._live is not None:  # frames done + waiting; grows with the stream
                total = done + int(getattr(self._live.counters(), "queued", 0))
                if state == "running" and time.monotonic() - self._last_frame_t > self.idle_after_s:
                    state, times = "waiting", []
        st = m.map.stats() if m is not None else {}
        fps = len(times) / sum(times) if times and sum(times) > 0 else 0.0
        return MappingStatus(
            state=state,
            generation=gen,
            frames_done=done,
            total=total,
            fps=fps,
            mean_fps=done / busy if busy > 0 else 0.0,
            keyframes=int(st.get("keyframes", 0)),
            gaussians=int(st.get("gaussians", 0)),
            semantic_voxels=int(st.get("semantic_voxels", 0)),
            rss_mb=self._proc.memory_info().rss / 2**20,
            error=err,
            last_info=info,
            lost_frames=0 if m is None else int(m.lost_frames),
            tracking="" if info is None or info.tracking is None else info.tracking.reason,
        )

    def wait_for(self, predicate: Callable[[MappingStatus], bool], timeout: float = 60.0) -> MappingStatus:
        """Poll :meth:`status` until ``predicate`` holds; raises TimeoutError with the last status otherwise."""
        end = time.monotonic() + timeout
        while True:
            s = self.status()
            if predicate(s):
                return s
            if time.monotonic() > end:
                raise TimeoutError(f"mapping status did not reach the expected state within {timeout} s: {s.state}, "
                                   f"{s.frames_done}/{s.total} frames, error={s.error!r}")
            time.sleep(0.02)

    # ------------------------------------------------------------------------------------------------------------
    def _begin(self) -> None:
        src = self._first_source if self._first_source is not None else self._make_source()
        self._first_source = None
        mapper = self._make_mapper()
        live = src if getattr(src, "live", False) else None
        n = len(src) if live is None else 0
        it = iter(src) if live is None else None
        for _ in range(self.skip_frames if live is None else 0):
            if next(it, None) is None:  # type: ignore[arg-type]
                break
        n = max(0, n - self.skip_frames) if live is None else 0
        total = n if self.max_frames is None else min(n, self.max_frames)
        if live is not None:
            mapper.interleave = lambda: self._interleave(mapper, live)
        with self._cond:
            self._generation += 1
            self._mapper = mapper
            self._live = live
            self._iter = it
            self._total = total
            self._frames_done = 0
            self._busy_s = 0.0
            self._times.clear()
            self._trajectory.clear()
            self._lost.clear()
            self._camera = None
            self._last_info = None
            self._last_frame_t = time.monotonic()
            self._error = ""
            self._state = "paused" if self._paused else "running"

    def _fail(self, e: BaseException) -> None:
        msg = error_line(e)
        log.error("mapping stopped: %s", msg, exc_info=e)
        with self._cond:
            self._state = "error"
            self._error = msg

    def _worker(self) -> None:
        """The thread's body: whatever ends it (an exception anywhere, even a BaseException in the bookkeeping)
        leaves the state "error" or "stopped", never "running"."""
        try:
            self._work()
        except BaseException as e:  # noqa: BLE001 -- the thread dies here: say so in the status and the log
            self._fail(e)
        finally:
            with self._cond:
                if self._state not in ("error", "stopped"):
                    self._state = "stopped" if self._stop else "error"
                    self._error = self._error or "the mapping thread ended unexpectedly"

    def _work(self) -> None:
        try:
            with self._step_lock:
                self._begin()
        except Exception as e:  # bad data or model: shown in the viewer, the server stays up
            self._fail(e)
        while True:
            with self._cond:
                while not self._stop and not self._restart and (
                    self._state in ("done", "error") or (self._paused and self._steps == 0)
                ):
                    if self._state not in ("done", "error"):
                        self._state = "paused"
                    self._cond.wait(0.5)
                if self._stop:
                    self._state = "stopped"
                    return
                if self._restart:
                    self._restart = False
                    restart = True
                else:
                    restart = False
                    if self._paused:
                        self._steps -= 1
                    self._state = "running" if not self._paused else "paused"
                mapper, it = self._mapper, self._iter
            if restart:
                try:
                    with self._step_lock:
                        self._begin()
                except Exception as e:
                    self._fail(e)
                continue
            assert mapper is not None
            stepped = self._next_step(mapper, it)
            if stepped is not None and self._record(mapper, *stepped) and stepped[1].keyframe:
                self.memory.after_keyframe()

    def _next_step(self, mapper: Mapper, it: Iterator[Frame] | None) -> tuple[Frame, StepInfo, float] | None:
        """Take the next frame and step the mapper: (frame, info, step seconds), or None (no frame yet from a live
        source, the source exhausted and finished, or a failure recorded)."""
        live = self._live
        try:
            if live is not None:
                if self.max_frames is not None and self._frames_done >= self.max_frames:
                    raise StopIteration  # --max-frames of a live source: the rest stays queued, unmapped
                frame = live.get(0.2)  # type: ignore[attr-defined]
                if frame is None:
                    self._no_live_frame(mapper, live)
                    return None
                with self._step_lock:
                    t0 = time.perf_counter()
                    hurry = bool(live.behind())  # type: ignore[attr-defined]
                    info = mapper.step(frame, hurry=hurry)
                    dt = time.perf_counter() - t0
                live.mapped(frame, info.lost, info.hurried)  # type: ignore[attr-defined]
                return frame, info, dt
            assert it is not None
            with self._step_lock:
                if self._frames_done >= self._total:
                    raise StopIteration
                frame = next(it)
                t0 = time.perf_counter()
                info = mapper.step(frame)
                dt = time.perf_counter() - t0
            return frame, info, dt
        except StopIteration:
            with self._step_lock:
                self._finish(mapper)
        except Exception as e:
            if live is not None and live.counters().in_mapper:  # type: ignore[attr-defined]
                live.mapped(frame, True)  # type: ignore[attr-defined]  # counted, so the counters add up
            self._fail(e)
        return None

    def _interleave(self, mapper: Mapper, live: FrameSource) -> None:
        """Inside ``mapper.step`` (the step lock held), between two optimisation iterations: integrate the frames
        that came meanwhile (not while paused, stopping, or after a restart replaced this mapper)."""
        while not (self._paused or self._stop) and self._live is live:
            frame = live.take_now()  # type: ignore[attr-defined]
            if frame is None:
                return
            t0 = time.perf_counter()
            try:
                info = mapper.integrate_only(frame)
            except Exception:
                live.mapped(frame, True)  # type: ignore[attr-defined]  # counted, so the counters add up
                raise
            live.mapped(frame, info.lost, True)  # type: ignore[attr-defined]
            self._record(mapper, frame, info, time.perf_counter() - t0)

    def _no_live_frame(self, mapper: Mapper, live: FrameSource) -> None:
        """No frame came: give back a consumed Step click; a closed live source is finished like a dataset."""
        with self._cond:
            if self._paused:
                self._steps += 1
        if live.closed:  # type: ignore[attr-defined]
            with self._step_lock:
                self._finish(mapper)

    def _record(self, mapper: Mapper, frame: Frame, info: StepInfo, dt: float) -> bool:
        """Count a mapped frame and keep its pose; False when the map was restarted meanwhile (nothing kept)."""
        with self._cond:
            if mapper is not self._mapper:  # restarted meanwhile
                return False
            self._frames_done += 1
            self._last_frame_t = time.monotonic()
            self._busy_s += dt
            self._times.append(dt)
            self._last_info = info
            # the pose the frame was mapped with (tracked or the dataset's); a lost frame: where dead reckoning put
            # it, else the last good pose
            T_wc = info.T_wc if info.T_wc is not None else _lost_pose(info.tracking) if info.tracking else frame.T_wc
            if T_wc is None:  # lost before any pose was known
                return True
            self._trajectory.append(np.asarray(T_wc, np.float64)[:3, 3])
            self._lost.append(bool(info.lost))
            self._camera = CameraPose(np.asarray(T_wc).copy(), frame.K.copy(), frame.width, frame.height)
            return True

    def _finish(self, mapper: Mapper) -> None:
        if self.refine_at_end and mapper.config.refine_iterations > 0:
            try:
                t0 = time.perf_counter()
                mapper.refine()
                with self._cond:
                    self._busy_s += time.perf_counter() - t0
            except Exception as e:
                self._fail(e)
                return
        with self._cond:
            if mapper is self._mapper:
                self._state = "done"


def _lost_pose(tracking: TrackResult) -> np.ndarray:
    """The pose to draw a tracking result at: a lost frame's dead-reckoned pose when it has one (where the camera
    probably was), else the result's pose (for a lost frame the last good one)."""
    return tracking.T_wc_reckoned if tracking.T_wc_reckoned is not None else tracking.T_wc
