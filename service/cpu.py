"""What the CPU gives this process: how many CPUs it may really use, and how its int8 kernels sum.

How many: its affinity mask, capped by a cgroup CPU quota.

A container limited with ``--cpus 2`` on a 64-core host still sees 64 CPUs in its affinity mask; only
the cgroup's CFS quota says it gets two CPUs' worth of time. Sizing onnxruntime's pool from the mask
alone would start 64 threads that the kernel throttles in turn, which is slower than two.

Both cgroup layouts are read: v2 (``cpu.max``: ``"$QUOTA $PERIOD"`` or ``"max $PERIOD"``) and v1
(``cpu/cpu.cfs_quota_us`` with ``cpu.cfs_period_us``; quota -1 means none). A limit on any ancestor of
this process's cgroup applies too, so the smallest one along the path wins. Unreadable or malformed
files count as "no limit": the answer falls back to the affinity mask and never raises.

How int8 sums (:func:`int8_products_saturate`): onnxruntime's x86 int8 convolutions multiply uint8
activations by int8 weights. With VNNI (``vpdpbusd``) the products are summed in int32; without it
(AVX2, or AVX-512 without VNNI) ``vpmaddubsw`` adds each pair of products into an int16 with saturation,
and two products of 255 × 127 reach 64770, twice what an int16 holds. Weights within ±64 (7 bits) cannot
overflow that way (models/README.md, "int8 depends on the CPU").
"""

from __future__ import annotations

import os
from pathlib import Path, PurePosixPath

__all__ = ["available_cpus", "cgroup_cpu_quota", "int8_products_saturate"]

CGROUP_ROOT = Path("/sys/fs/cgroup")
SELF_CGROUP = Path("/proc/self/cgroup")
CPUINFO = Path("/proc/cpuinfo")
#: the most onnxruntime threads a setting may ask for: far beyond any machine's cores, and below what makes
#: onnxruntime fail or exhaust memory creating them
MAX_THREADS = 1024
# x86 instruction sets whose uint8 × int8 dot products sum in int32 (AMX implies AVX512-VNNI; listed anyway).
_INT32_DOT_PRODUCT_FLAGS = frozenset({"avx512_vnni", "avx_vnni", "amx_int8"})
# The names the v1 cpu controller's mount goes by (systemd links ``cpu`` to the combined one).
_V1_CPU_MOUNTS = ("cpu", "cpu,cpuacct", "cpuacct,cpu")


def available_cpus(cgroup_root: Path = CGROUP_ROOT, self_cgroup: Path = SELF_CGROUP) -> int:
    """The CPUs this process may use: ``len(os.sched_getaffinity(0))``, capped by
    ``ceil(quota / period)`` when its cgroup (v2 or v1) sets a CPU quota; at least 1.

    ``cgroup_root`` is where the cgroup file systems are mounted and ``self_cgroup`` lists this
    process's cgroups (``/proc/self/cgroup``); tests point both at fake trees.
    """
    if hasattr(os, "sched_getaffinity"):
        cpus = len(os.sched_getaffinity(0))
    else:
        cpus = os.cpu_count() or 1
    quotas = _quotas(Path(cgroup_root), Path(self_cgroup))
    if quotas:
        cpus = min(cpus, min(-(-quota // period) for quota, period in quotas))
    return max(1, cpus)


def int8_products_saturate(cpuinfo: Path = CPUINFO) -> bool | None:
    """Whether this CPU's int8 convolutions (onnxruntime's x86 kernels) sum pairs of uint8 × int8
    products in int16, where 8-bit weights can saturate: True for an x86 CPU without VNNI, False for one
    with it, None when unknown (no x86 ``flags`` line, as on ARM, or no readable ``cpuinfo``: not Linux).

    ``cpuinfo`` is the kernel's ``/proc/cpuinfo``; tests point it at fakes. Only the first CPU's flags
    are read: a machine's cores share one instruction set.
    """
    try:
        with open(cpuinfo, encoding="utf-8", errors="replace") as lines:
            for line in lines:
                key, _, value = line.partition(":")
                if key.strip() == "flags":
                    return not (_INT32_DOT_PRODUCT_FLAGS & set(value.split()))
    except OSError:
        return None
    return None


def cgroup_cpu_quota(cgroup_root: Path = CGROUP_ROOT, self_cgroup: Path = SELF_CGROUP) -> float | None:
    """The tightest cgroup CPU quota on this process in CPUs (1.5 = one and a half CPUs' time), or
    None when no cgroup sets one (or none can be read)."""
    quotas = _quotas(Path(cgroup_root), Path(self_cgroup))
    return min(quota / period for quota, period in quotas) if quotas else None


def _quotas(root: Path, self_cgroup: Path) -> list[tuple[int, int]]:
    """Every (quota, period) set along this process's cgroup paths, v2 and v1."""
    paths = _self_cgroup_paths(self_cgroup)
    found = []
    for directory in _hierarchy(root, paths.get("v2", "/")):
        found.append(_read_v2(directory / "cpu.max"))
    for name in _V1_CPU_MOUNTS:
        mount = root / name
        if not mount.is_dir():
            continue
        for directory in _hierarchy(mount, paths.get("v1", "/")):
            found.append(_read_v1(directory / "cpu.cfs_quota_us", directory / "cpu.cfs_period_us"))
        break
    return [quota for quota in found if quota is not None]


def _self_cgroup_paths(self_cgroup: Path) -> dict[str, str]:
    """This process's cgroup path in the v2 hierarchy (``0::/path``) and in the v1 hierarchy that
    holds the cpu controller (``N:cpu,cpuacct:/path``)."""
    try:
        text = self_cgroup.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        return {}
    paths = {}
    for line in text.splitlines():
        fields = line.split(":", 2)
        if len(fields) != 3:
            continue
        _, controllers, path = fields
        if controllers == "":
            paths["v2"] = path
        elif "cpu" in controllers.split(","):
            paths["v1"] = path
    return paths


def _hierarchy(mount: Path, cgroup_path: str) -> list[Path]:
    """The directory of ``cgroup_path`` under ``mount`` and its ancestors up to ``mount``.

    Inside a container the mount usually shows only the container's own cgroup, at its root, while
    ``/proc/self/cgroup`` still names the host's path (cgroup v1, or v2 without a cgroup namespace);
    when that path is not under the mount, the mount's root is the process's cgroup.
    """
    parts = PurePosixPath(cgroup_path).parts[1:] if cgroup_path.startswith("/") else ()
    if ".." in parts or not (mount.joinpath(*parts)).is_dir():
        parts = ()
    return [mount.joinpath(*parts[:depth]) for depth in range(len(parts), -1, -1)]


def _read_text(path: Path) -> str | None:
    try:
        return path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError):
        return None


def _read_v2(cpu_max: Path) -> tuple[int, int] | None:
    text = _read_text(cpu_max)
    if text is None:
        return None
    fields = text.split()
    if len(fields) != 2 or fields[0] == "max":
        return None
    return _quota(fields[0], fields[1])


def _read_v1(quota_file: Path, period_file: Path) -> tuple[int, int] | None:
    quota, period = _read_text(quota_file), _read_text(period_file)
    if quota is None or period is None:
        return None
    return _quota(quota.strip(), period.strip())


def _quota(quota: str, period: str) -> tuple[int, int] | None:
    """(quota, period) in microseconds when both are positive integers; -1 (v1's "no limit") and
    anything malformed are None."""
    try:
        values = int(quota), int(period)
    except ValueError:
        return None
    if values[0] <= 0 or values[1] <= 0:
        return None
    return values
