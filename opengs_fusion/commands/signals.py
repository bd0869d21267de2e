"""Ctrl-C and SIGTERM as a request to stop cleanly: the long-running commands (``map``, ``serve``) save what they
have before they exit, the way ``map`` does after an unreadable frame.

The first SIGINT / SIGTERM only sets :attr:`StopSignals.received` (the command finishes the current frame, saves
and exits); a second one raises ``KeyboardInterrupt`` at once, for a user who does not want to wait for the save.
"""

from __future__ import annotations

import logging
import signal
import threading
from types import FrameType, TracebackType

log = logging.getLogger(__name__)

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopSignals:
    """Context manager installing the handlers (main thread only; elsewhere it installs nothing and a plain
    ``KeyboardInterrupt`` still reaches the command). ``event`` is set on the first signal, so a loop can wait on it.
    """

    def __init__(self) -> None:
        self.received: int | None = None
        self.event = threading.Event()
        self._previous: dict[int, object] = {}

    @property
    def name(self) -> str:
        """The first signal's name ("SIGINT", "SIGTERM"), or "" before one arrived."""
        return "" if self.received is None else signal.Signals(self.received).name

    def _handle(self, signum: int, _frame: FrameType | None) -> None:
        if self.received is not None:
            raise KeyboardInterrupt
        self.received = signum
        self.event.set()
        log.warning("%s received: saving what was done, then exiting (again to exit at once)",
                    signal.Signals(signum).name)

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for s in SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)  # type: ignore[arg-type]
        self._previous.clear()
