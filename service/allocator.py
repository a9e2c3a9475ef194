"""glibc malloc tuning for a process that allocates and frees multi-megabyte buffers on every sweep.

Why: glibc serves an allocation above its mmap threshold with a fresh ``mmap`` and gives it back with
``munmap`` when freed. The threshold starts at 128 KiB and adapts upwards only to the size of the largest
mmapped chunk freed so far, so a server that handles a 1.8 MB sweep keeps crossing it: gRPC core
assembles the request message in such buffers, uvicorn the body, numpy the decoded points and the
post-processing arrays. Every fresh mapping then costs one page fault per 4 KiB page on first touch,
which in a VM is several microseconds each. ``benchmarks/bench_service.py --malloc-ab`` measures it
(BENCHMARKS.md, 2026-12-17, 2-vCPU AMD EPYC VM): a bare grpcio server answering a 1.85 MB request took
9.0 ms per round trip with glibc's defaults and 3.5 ms with the tuning below. The Detector's own numpy
work gains little (``bench_detector_ab.py``: within the VM's noise, a few percent at most).

What :func:`tune_malloc` sets (``mallopt(3)``):

- ``M_MMAP_THRESHOLD`` = 32 MiB (the largest glibc accepts on 64-bit): buffers below it come from the
  heap and are reused, not re-mapped. Setting it also turns off the dynamic adjustment.
- ``M_TRIM_THRESHOLD`` = 128 MiB: the heap top is given back to the kernel only when this much of it is
  free, so the memory of one request stays mapped for the next. The cost is resident memory: a process
  keeps about its peak heap instead of shrinking between requests (each arena can keep at most what it
  once held). ``bench_service.py --malloc-ab`` reports the server's RSS both ways.

Only glibc has ``mallopt``; elsewhere (musl, macOS, Windows) :func:`tune_malloc` changes nothing and says
so. The settings are process-wide and cannot be undone cleanly, so only entry points call this (``lasernet
serve``, controlled by ``LASERNET_MALLOC_TUNING``), never a library constructor.
"""

from __future__ import annotations

import ctypes
import platform
from dataclasses import dataclass

__all__ = ["DEFAULT_MMAP_THRESHOLD", "DEFAULT_TRIM_THRESHOLD", "MallocTuning", "tune_malloc"]

_MiB = 1 << 20
#: glibc's upper bound for M_MMAP_THRESHOLD on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX = 4 MiB · sizeof(long)).
DEFAULT_MMAP_THRESHOLD = 32 * _MiB
DEFAULT_TRIM_THRESHOLD = 128 * _MiB
# mallopt parameter numbers from glibc's <malloc.h>.
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


@dataclass(frozen=True)
class MallocTuning:
    """What :func:`tune_malloc` did: ``applied`` with the thresholds (bytes), or why not (``reason``)."""

    applied: bool
    mmap_threshold: int
    trim_threshold: int
    reason: str = ""

    def describe(self) -> str:
        """One line for the start-up log."""
        if not self.applied:
            return f"malloc tuning off: {self.reason}"
        return (
            f"malloc tuned (glibc): mmap threshold {self.mmap_threshold // _MiB} MiB, "
            f"trim threshold {self.trim_threshold // _MiB} MiB"
        )


def _glibc() -> ctypes.CDLL | None:
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    libc = ctypes.CDLL(None)  # the symbols already loaded into this process: its C library
    return libc if hasattr(libc, "mallopt") else None


def tune_malloc(
    mmap_threshold: int = DEFAULT_MMAP_THRESHOLD,
    trim_threshold: int = DEFAULT_TRIM_THRESHOLD,
    *,
    libc: ctypes.CDLL | None = None,
) -> MallocTuning:
    """Set glibc's mmap and trim thresholds for this whole process (module docstring: why and the cost).

    mmap_threshold: bytes, 1 ≤ value ≤ 32 MiB; allocations at least this large are mmapped.
    trim_threshold: bytes, mmap_threshold ≤ value < 2 GiB; free memory at the heap top kept before
        giving it back.
    libc: the C library to call (tests); default: this process's, when it is glibc.

    Returns what was done; not applied (nothing changed) on a C library without ``mallopt`` or when glibc
    refuses a value. Raises ValueError for thresholds outside the ranges above.
    """
    if not 1 <= mmap_threshold <= DEFAULT_MMAP_THRESHOLD:
        raise ValueError(
            f"mmap_threshold must be 1..{DEFAULT_MMAP_THRESHOLD} bytes (glibc's limit), got {mmap_threshold}"
        )
    if trim_threshold < mmap_threshold:
        raise ValueError(
            f"trim_threshold ({trim_threshold}) below mmap_threshold ({mmap_threshold}) would give back "
            "every freed buffer the mmap threshold keeps on the heap"
        )
    if trim_threshold >= 1 << 31:
        raise ValueError(f"trim_threshold must be below 2 GiB (mallopt takes an int), got {trim_threshold}")
    lib = _glibc() if libc is None else libc
    if lib is None:
        found = platform.libc_ver()[0] or "unknown"
        return MallocTuning(False, 0, 0, f"the C library is not glibc ({found})")
    # Trim first: a refused mmap threshold then leaves only a larger trim threshold behind (harmless).
    if lib.mallopt(_M_TRIM_THRESHOLD, ctypes.c_int(trim_threshold)) != 1:
        return MallocTuning(False, 0, 0, f"glibc refused M_TRIM_THRESHOLD={trim_threshold}")
    if lib.mallopt(_M_MMAP_THRESHOLD, ctypes.c_int(mmap_threshold)) != 1:
        reason = f"glibc refused M_MMAP_THRESHOLD={mmap_threshold} (trim threshold set to {trim_threshold})"
        return MallocTuning(False, 0, 0, reason)
    return MallocTuning(True, mmap_threshold, trim_threshold)
