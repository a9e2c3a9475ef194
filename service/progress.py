"""Progress of a counted job (frames simulated, images read) on a text stream.

On a terminal one line is rewritten in place. Anywhere else (a log file, CI, ``kubectl logs``) carriage
returns would join every update into one unreadable line, so a line is written each time the count
passes a multiple of ``ceil(total / 10)`` and at the end: about ten lines, however long the job; and
at least one a minute, so that a job whose tenth takes an hour still shows it is alive.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TextIO


class ProgressLine:
    """``label: done/total unit[, rate unit/s]`` on ``stream``; nothing when ``stream`` is None.

    total: the count at which the job is done (at least 1). rate: append the units per second since
    the line was made. Counts may jump (whole batches): a log gets a line whenever the count has passed
    a multiple of ``ceil(total / 10)`` since its last line, so about ten, and also whenever
    ``log_every_s`` seconds have passed since its last line (or the start) without one.
    """

    def __init__(
        self,
        label: str,
        total: int,
        stream: TextIO | None,
        *,
        unit: str = "frames",
        rate: bool = True,
        log_every_s: float = 60.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if total < 1:
            raise ValueError(f"a progress total must be at least 1, got {total}")
        self._label, self._total, self._stream, self._unit, self._rate = label, total, stream, unit, rate
        self._terminal = stream is not None and stream.isatty()
        self._step = math.ceil(total / 10)
        self._shown: int | None = None  # the count last written
        self._done = 0  # the count last reported
        self._ended = False
        self._clock = clock
        self._log_every_s = log_every_s
        self._start = self._last_line = clock()

    def update(self, done: int) -> None:
        """Report ``done`` units finished; ``done >= total`` ends the line."""
        if self._stream is None or self._ended:
            return
        self._done = done
        finished = done >= self._total
        shown = 0 if self._shown is None else self._shown
        if (
            not self._terminal
            and not finished
            and done // self._step <= shown // self._step
            and self._clock() - self._last_line < self._log_every_s
        ):
            return
        self._write(done, finished)

    def close(self) -> None:
        """End the line of a job stopped before its total: a terminal's line is ended, and a log gets the
        last count if its last line shows an earlier one."""
        if self._stream is None or self._ended:
            self._ended = True
            return
        if self._terminal:
            if self._shown is not None:
                self._stream.write("\n")
                self._stream.flush()
        elif self._done and self._shown != self._done:
            self._write(self._done, False)
        self._ended = True

    def _write(self, done: int, finished: bool) -> None:
        assert self._stream is not None
        line = f"{self._label}: {done}/{self._total} {self._unit}"
        now = self._clock()
        if self._rate:
            elapsed = now - self._start
            line += f", {done / elapsed if elapsed > 0 else 0.0:.1f} {self._unit}/s"
        # \x1b[K clears the rest of a terminal's line: a shorter line (10.3 → 9.8 frames/s) left the old
        # line's last characters on screen
        ending = "\x1b[K" + ("\n" if finished else "")
        self._stream.write(f"\r{line}{ending}" if self._terminal else f"{line}\n")
        self._stream.flush()
        self._shown = done
        self._last_line = now
        self._ended = finished
