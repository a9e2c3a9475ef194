"""glibc malloc tuning: what it changes in a real process, and what it refuses."""

from __future__ import annotations

import json
import platform
import subprocess
import sys
import textwrap

import pytest

from service.allocator import DEFAULT_MMAP_THRESHOLD, DEFAULT_TRIM_THRESHOLD, MallocTuning, tune_malloc

glibc_only = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's"
)

# Runs in a fresh interpreter (mallopt is process-wide): allocates a 4 MiB buffer, touches it, frees it,
# and reports glibc's own accounting (mallinfo2) before, while held and after the free.
_PROBE = textwrap.dedent(
    """
    import ctypes, json, sys
    from service.allocator import tune_malloc

    class MallInfo2(ctypes.Structure):
        _fields_ = [(name, ctypes.c_size_t) for name in (
            "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
            "fordblks", "keepcost")]

    libc = ctypes.CDLL(None)
    libc.mallinfo2.restype = MallInfo2
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = [ctypes.c_void_p]
    tuning = tune_malloc() if sys.argv[1] == "tuned" else None
    size = 4 << 20
    before = libc.mallinfo2()
    first = libc.malloc(size)
    ctypes.memset(first, 1, size)
    held = libc.mallinfo2()
    libc.free(first)
    freed = libc.mallinfo2()
    json.dump({
        "applied": None if tuning is None else tuning.applied,
        "mmapped_while_held": held.hblkhd - before.hblkhd,
        "heap_grew_by": held.arena - before.arena,
        "heap_kept_after_free": freed.arena - before.arena,
    }, sys.stdout)
    """
)


def _probe(mode: str) -> dict[str, object]:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, timeout=60, check=True
    )
    return json.loads(out.stdout)


@glibc_only
def test_tuned_a_4_mib_buffer_comes_from_the_heap_and_stays_for_the_next_request():
    default, tuned = _probe("default"), _probe("tuned")
    # glibc's default: a fresh mapping per buffer of this size (the cost the tuning removes).
    assert default["mmapped_while_held"] >= 4 << 20
    assert tuned["applied"] is True
    assert tuned["mmapped_while_held"] == 0
    assert tuned["heap_grew_by"] >= 4 << 20
    # Freed, it stays mapped (below the trim threshold) for the next sweep's buffers.
    assert tuned["heap_kept_after_free"] >= 4 << 20


class _FakeLibc:
    """A C library whose mallopt records its calls and refuses one parameter."""

    def __init__(self, refuse: int | None = None) -> None:
        self.calls: list[tuple[int, int]] = []
        self.refuse = refuse

    def mallopt(self, param: int, value: object) -> int:
        self.calls.append((param, value.value))  # type: ignore[attr-defined]
        return 0 if param == self.refuse else 1


def test_tune_malloc_sets_both_thresholds_and_says_so():
    libc = _FakeLibc()
    tuning = tune_malloc(libc=libc)  # type: ignore[arg-type]
    assert tuning == MallocTuning(True, DEFAULT_MMAP_THRESHOLD, DEFAULT_TRIM_THRESHOLD)
    assert sorted(libc.calls) == [(-3, 32 << 20), (-1, 128 << 20)]  # M_MMAP_THRESHOLD, M_TRIM_THRESHOLD
    assert tuning.describe() == "malloc tuned (glibc): mmap threshold 32 MiB, trim threshold 128 MiB"


@pytest.mark.parametrize(("refused", "named"), [(-1, "M_TRIM_THRESHOLD"), (-3, "M_MMAP_THRESHOLD")])
def test_a_value_glibc_refuses_is_reported_not_raised(refused, named):
    tuning = tune_malloc(libc=_FakeLibc(refuse=refused))  # type: ignore[arg-type]
    assert not tuning.applied
    assert named in tuning.reason
    assert tuning.describe().startswith("malloc tuning off: glibc refused")


@pytest.mark.parametrize(
    ("mmap", "trim", "message"),
    [
        (0, 128 << 20, "mmap_threshold must be"),
        ((32 << 20) + 1, 128 << 20, "glibc's limit"),
        (32 << 20, 16 << 20, "below mmap_threshold"),
        (32 << 20, 1 << 31, "below 2 GiB"),
    ],
)
def test_thresholds_outside_glibcs_ranges_are_refused_before_any_call(mmap, trim, message):
    libc = _FakeLibc()
    with pytest.raises(ValueError, match=message):
        tune_malloc(mmap, trim, libc=libc)  # type: ignore[arg-type]
    assert libc.calls == []
