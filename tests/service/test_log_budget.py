"""The log budget for lines clients can cause at will (refused credentials): a window's lines pass, the
rest are counted and reported by the next line that passes."""

from __future__ import annotations

import threading

import pytest

from service.log_budget import LogBudget, held_back_note


def test_a_window_lets_its_lines_through_and_counts_the_rest() -> None:
    now = [0.0]
    budget = LogBudget(lines=3, interval_s=60.0, clock=lambda: now[0])
    assert [budget.take() for _ in range(5)] == [0, 0, 0, None, None]
    now[0] = 59.9
    assert budget.take() is None  # still the first window
    now[0] = 60.0
    assert budget.take() == 3  # a new window: its first line says 3 were held back
    assert [budget.take() for _ in range(3)] == [0, 0, None]
    assert held_back_note(0) == "" and held_back_note(3) == " (3 more not logged since the last such line)"


def test_threads_share_one_budget() -> None:
    budget = LogBudget(lines=50, interval_s=3600.0)
    passed: list[int | None] = []
    lock = threading.Lock()

    def worker() -> None:
        for _ in range(100):
            result = budget.take()
            with lock:
                passed.append(result)

    threads = [threading.Thread(target=worker) for _ in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert sum(result is not None for result in passed) == 50 and len(passed) == 800


def test_bad_budgets_are_refused() -> None:
    for lines, interval in ((0, 60.0), (5, 0.0), (5, float("nan"))):
        with pytest.raises(ValueError, match="need lines >= 1"):
            LogBudget(lines=lines, interval_s=interval)
