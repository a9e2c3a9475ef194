"""ProgressLine: one rewritten line on a terminal, about ten plain lines in a log, however the count moves."""

from __future__ import annotations

import io
import math

import pytest

from service.progress import ProgressLine


class FakeStream(io.StringIO):
    """A text stream that says whether it is a terminal (progress output differs by that)."""

    def __init__(self, terminal: bool) -> None:
        super().__init__()
        self.terminal = terminal

    def isatty(self) -> bool:
        return self.terminal


def _counts(text: str) -> list[str]:
    return [line.split(": ", 1)[1].split()[0] for line in text.splitlines()]


def test_a_log_gets_a_line_every_tenth_and_a_terminal_one_line_rewritten() -> None:
    log, terminal = FakeStream(False), FakeStream(True)
    lines = [ProgressLine("simulate", 47, stream) for stream in (log, terminal)]
    for done in range(1, 48):
        for line in lines:
            line.update(done)
    assert "\r" not in log.getvalue()
    assert _counts(log.getvalue()) == [f"{d}/47" for d in (5, 10, 15, 20, 25, 30, 35, 40, 45, 47)]
    assert log.getvalue().splitlines()[-1].startswith("simulate: 47/47 frames, ")
    assert log.getvalue().splitlines()[-1].endswith(" frames/s")
    shown = terminal.getvalue()
    assert shown.count("\r") == 47 and shown.count("\n") == 1  # one line, rewritten, ended once
    # each rewrite clears the rest of the line: a shorter one (10.3 → 9.8 frames/s) left a character behind
    assert shown.count("\x1b[K") == 47 and all(part.endswith("\x1b[K") for part in shown[:-1].split("\r")[1:])
    assert shown.rsplit("\r", 1)[1].startswith("simulate: 47/47 frames") and shown.endswith("\n")
    # closing after the end writes nothing more
    for line in lines:
        line.close()
    assert terminal.getvalue() == shown


@pytest.mark.parametrize(("total", "expected"), [(1, 1), (3, 3), (15, 8), (19, 10), (1000, 10)])
def test_a_log_holds_about_ten_lines_however_few_or_many_the_units(total: int, expected: int) -> None:
    log = FakeStream(False)
    line = ProgressLine("read", total, log)
    for done in range(1, total + 1):
        line.update(done)
    assert len(log.getvalue().splitlines()) == expected


def test_a_slow_job_logs_at_least_once_a_minute_between_its_tenths() -> None:
    """A tenth of a long job may take hours: a log still gets a line a minute, and no more often."""
    now = [0.0]
    log = FakeStream(False)
    line = ProgressLine("simulate", 10_000, log, clock=lambda: now[0])
    for done in range(1, 400):  # one unit every 0.5 s: 200 s, far below the first tenth (1000)
        now[0] = 0.5 * done
        line.update(done)
    assert _counts(log.getvalue()) == ["120/10000", "240/10000", "360/10000"]  # at 60, 120, 180 s
    assert "frames/s" in log.getvalue()
    quiet = FakeStream(False)
    never = ProgressLine("read", 10_000, quiet, log_every_s=math.inf, clock=lambda: now[0])
    now[0] = 1e6
    never.update(5)
    assert quiet.getvalue() == ""


def test_counts_that_jump_by_batches_log_once_per_tenth_passed() -> None:
    # 33 frames in batches of 4 overshoot the total (36), as the BatchNorm pass's whole batches do
    log = FakeStream(False)
    line = ProgressLine("BatchNorm statistics", 33, log, rate=False)
    for done in range(4, 37, 4):
        line.update(done)
    assert log.getvalue().splitlines() == [
        f"BatchNorm statistics: {d}/33 frames" for d in (4, 8, 12, 16, 20, 24, 28, 32, 36)
    ]
    line.update(40)  # after the end: nothing
    assert len(log.getvalue().splitlines()) == 9
    # batches of 8 of 100 frames: one line per tenth passed, none skipped, none repeated
    log = FakeStream(False)
    line = ProgressLine("BatchNorm statistics", 100, log, rate=False)
    for done in range(8, 105, 8):
        line.update(done)
    assert _counts(log.getvalue()) == [f"{d}/100" for d in (16, 24, 32, 40, 56, 64, 72, 80, 96, 104)]


def test_a_terminal_line_left_open_is_ended_by_close_and_no_stream_writes_nothing() -> None:
    terminal = FakeStream(True)
    line = ProgressLine("read", 10, terminal, unit="images")
    line.update(3)
    line.close()
    assert terminal.getvalue().startswith("\rread: 3/10 images") and terminal.getvalue().endswith("\n")
    # a line showing 0 is a line too
    terminal = FakeStream(True)
    line = ProgressLine("read", 10, terminal)
    line.update(0)
    line.close()
    assert terminal.getvalue().startswith("\rread: 0/10 frames") and terminal.getvalue().endswith("\n")
    # nothing written, nothing to end
    terminal = FakeStream(True)
    ProgressLine("read", 10, terminal).close()
    assert terminal.getvalue() == ""
    quiet = ProgressLine("read", 10, None)
    quiet.update(10)
    quiet.close()
    with pytest.raises(ValueError, match="at least 1"):
        ProgressLine("read", 0, None)


def test_a_log_of_a_job_stopped_early_ends_on_its_last_count() -> None:
    log = FakeStream(False)
    line = ProgressLine("BatchNorm statistics", 100, log, rate=False)
    for done in (8, 16, 24, 28):
        line.update(done)
    line.close()
    assert _counts(log.getvalue()) == ["16/100", "24/100", "28/100"]
    line.close()  # twice: nothing more
    assert len(log.getvalue().splitlines()) == 3
    # a jump across several tenths is one line
    log = FakeStream(False)
    line = ProgressLine("read", 100, log, rate=False)
    line.update(5)
    line.update(35)
    line.close()
    assert _counts(log.getvalue()) == ["35/100"]
