"""A budget of log lines per minute, for lines a client can cause at will (refused credentials).

One WARNING per refused request lets anyone who can reach the port fill the log: a scanner sends
thousands a second. :class:`LogBudget` lets ``lines`` of them through per ``interval_s`` window and
counts the rest, so the next line that passes says how many were held back: the log still shows that
refusals happened, how many, and from whom at least some came.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

__all__ = ["LogBudget", "held_back_note"]


class LogBudget:
    """At most ``lines`` log lines per window of ``interval_s`` seconds (thread-safe).

    :meth:`take` answers None when the window's lines are spent (the line is counted, not logged), else
    the number of lines held back since the last one that passed.
    """

    def __init__(
        self, lines: int = 20, interval_s: float = 60.0, *, clock: Callable[[], float] = time.monotonic
    ) -> None:
        if lines < 1 or not interval_s > 0:
            raise ValueError(f"need lines >= 1 and interval_s > 0, got {lines}, {interval_s}")
        self._lines, self._interval_s, self._clock = lines, interval_s, clock
        self._lock = threading.Lock()
        self._window_start = clock()
        self._used = 0
        self._held = 0

    def take(self) -> int | None:
        with self._lock:
            now = self._clock()
            if now - self._window_start >= self._interval_s:
                self._window_start, self._used = now, 0
            if self._used >= self._lines:
                self._held += 1
                return None
            self._used += 1
            held, self._held = self._held, 0
            return held

    def warning(self, logger: logging.Logger, message: str, *args: object) -> None:
        """``logger.warning(message, *args)`` within the budget, the held-back count appended."""
        held = self.take()
        if held is not None:
            logger.warning(message + "%s", *args, held_back_note(held))


def held_back_note(held: int) -> str:
    """`` (N more not logged since the last such line)`` for a line that follows held-back ones; "" for 0."""
    return f" ({held} more not logged since the last such line)" if held else ""
