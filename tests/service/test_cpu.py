"""available_cpus: the affinity mask capped by a cgroup CPU quota, read from fake cgroup trees."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from service.cpu import available_cpus, cgroup_cpu_quota, int8_products_saturate

AFFINITY = len(os.sched_getaffinity(0))


def _write(path: Path, content: str | bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)


def _v2_tree(tmp_path: Path, cpu_max: dict[str, str | bytes], self_path: str = "/") -> tuple[Path, Path]:
    """A cgroup v2 mount with ``cpu.max`` in the given (relative) cgroups, and a /proc/self/cgroup
    placing this process at ``self_path``."""
    root = tmp_path / "cgroup"
    root.mkdir()
    (root / self_path.lstrip("/")).mkdir(parents=True, exist_ok=True)
    for where, content in cpu_max.items():
        _write(root / where / "cpu.max", content)
    self_cgroup = tmp_path / "self-cgroup"
    self_cgroup.write_text(f"0::{self_path}\n")
    return root, self_cgroup


def _v1_tree(
    tmp_path: Path, quota: str, period: str = "100000", mount: str = "cpu,cpuacct", self_path: str = "/"
) -> tuple[Path, Path]:
    root = tmp_path / "cgroup"
    directory = root / mount / self_path.lstrip("/")
    _write(directory / "cpu.cfs_quota_us", quota + "\n")
    _write(directory / "cpu.cfs_period_us", period + "\n")
    (root / "memory").mkdir()
    self_cgroup = tmp_path / "self-cgroup"
    self_cgroup.write_text(f"12:memory:{self_path}\n4:{mount}:{self_path}\n0::/\n")
    return root, self_cgroup


def test_no_quota_is_the_affinity_mask(tmp_path: Path) -> None:
    root, self_cgroup = _v2_tree(tmp_path, {"": "max 100000\n"})
    assert available_cpus(root, self_cgroup) == AFFINITY
    assert cgroup_cpu_quota(root, self_cgroup) is None


@pytest.mark.parametrize(
    ("cpu_max", "cpus", "quota"),
    [
        ("50000 100000\n", 1, 0.5),  # half a CPU still gets one thread
        ("100000 100000\n", 1, 1.0),
        ("150000 100000\n", 2, 1.5),  # rounded up: 1.5 CPUs' time keeps two threads busy
        ("200000 100000\n", 2, 2.0),
        ("250000 50000\n", 5, 5.0),  # the period is read, not assumed
    ],
)
def test_v2_quota_caps_the_affinity_mask(tmp_path: Path, cpu_max: str, cpus: int, quota: float) -> None:
    root, self_cgroup = _v2_tree(tmp_path, {"": cpu_max})
    assert available_cpus(root, self_cgroup) == min(AFFINITY, cpus)
    assert cgroup_cpu_quota(root, self_cgroup) == pytest.approx(quota)


def test_a_quota_above_the_affinity_mask_does_not_raise_the_count(tmp_path: Path) -> None:
    root, self_cgroup = _v2_tree(tmp_path, {"": f"{100000 * (AFFINITY + 3)} 100000"})
    assert available_cpus(root, self_cgroup) == AFFINITY


def test_v2_the_tightest_quota_along_the_path_wins(tmp_path: Path) -> None:
    # The parent slice allows one CPU; this process's own cgroup sets none and a sibling allows one.
    root, self_cgroup = _v2_tree(
        tmp_path,
        {"system.slice": "100000 100000", "system.slice/app.service": "max 100000", "other": "50000 100000"},
        self_path="/system.slice/app.service",
    )
    assert available_cpus(root, self_cgroup) == 1
    assert cgroup_cpu_quota(root, self_cgroup) == pytest.approx(1.0)


def test_v2_a_sibling_cgroups_quota_does_not_apply(tmp_path: Path) -> None:
    root, self_cgroup = _v2_tree(tmp_path, {"other": "50000 100000"}, self_path="/mine")
    assert available_cpus(root, self_cgroup) == AFFINITY


def test_v2_path_outside_the_mount_reads_the_mount_root(tmp_path: Path) -> None:
    # In a container without a cgroup namespace /proc/self/cgroup names the host's path, while the
    # mount shows the container's own cgroup at its root.
    root, self_cgroup = _v2_tree(tmp_path, {"": "100000 100000"})
    self_cgroup.write_text("0::/kubepods/burstable/pod1234/abcdef\n")
    assert available_cpus(root, self_cgroup) == 1


@pytest.mark.parametrize("mount", ["cpu", "cpu,cpuacct"])
def test_v1_cfs_quota_caps_the_affinity_mask(tmp_path: Path, mount: str) -> None:
    root, self_cgroup = _v1_tree(tmp_path, quota="100000", mount=mount)
    assert available_cpus(root, self_cgroup) == 1
    assert cgroup_cpu_quota(root, self_cgroup) == pytest.approx(1.0)


def test_v1_nested_cgroup_quota(tmp_path: Path) -> None:
    root, self_cgroup = _v1_tree(tmp_path, quota="150000", self_path="/docker/abc")
    assert available_cpus(root, self_cgroup) == min(AFFINITY, 2)


def test_v1_quota_minus_one_is_no_limit(tmp_path: Path) -> None:
    root, self_cgroup = _v1_tree(tmp_path, quota="-1")
    assert available_cpus(root, self_cgroup) == AFFINITY
    assert cgroup_cpu_quota(root, self_cgroup) is None


@pytest.mark.parametrize(
    "cpu_max",
    [
        "",
        "banana",
        "100000",  # the period is missing
        "100000 0",
        "0 100000",
        "-5 100000",
        "1.5 100000",
        "100000 100000 7",
        b"\xff\xfe 100000",
    ],
)
def test_malformed_cpu_max_falls_back_to_the_affinity_mask(tmp_path: Path, cpu_max: str | bytes) -> None:
    root, self_cgroup = _v2_tree(tmp_path, {"": cpu_max})
    assert available_cpus(root, self_cgroup) == AFFINITY
    assert cgroup_cpu_quota(root, self_cgroup) is None


def test_malformed_v1_files_fall_back_to_the_affinity_mask(tmp_path: Path) -> None:
    root, self_cgroup = _v1_tree(tmp_path, quota="lots", period="often")
    assert available_cpus(root, self_cgroup) == AFFINITY


def test_a_folder_where_cpu_max_should_be_falls_back(tmp_path: Path) -> None:
    root, self_cgroup = _v2_tree(tmp_path, {})
    (root / "cpu.max").mkdir()
    assert available_cpus(root, self_cgroup) == AFFINITY


@pytest.mark.parametrize("self_cgroup_text", ["", "garbage\n", "0::/../../escape\n", None])
def test_unreadable_or_odd_self_cgroup_reads_the_mount_root(
    tmp_path: Path, self_cgroup_text: str | None
) -> None:
    root, self_cgroup = _v2_tree(tmp_path, {"": "100000 100000"})
    if self_cgroup_text is None:
        self_cgroup.unlink()
    else:
        self_cgroup.write_text(self_cgroup_text)
    assert available_cpus(root, self_cgroup) == 1


def test_missing_cgroup_tree_is_the_affinity_mask(tmp_path: Path) -> None:
    assert available_cpus(tmp_path / "nowhere", tmp_path / "nothing") == AFFINITY


def test_this_machine_answers_within_the_affinity_mask() -> None:
    assert 1 <= available_cpus() <= AFFINITY


_X86 = (
    "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC\n"
    "flags\t\t: fpu sse4_1 avx2 fma {extra}\n\n"
)


@pytest.mark.parametrize(
    ("extra", "saturates"),
    [
        ("", True),  # AVX2 only: vpmaddubsw sums pairs in int16
        ("avx512f avx512bw", True),  # AVX-512 without VNNI: the same instruction, wider
        ("avx512f avx512bw avx512_vnni", False),
        ("avx_vnni", False),  # VNNI on 256-bit registers (Alder Lake and later)
        ("avx512_vnni amx_int8 amx_tile", False),
    ],
)
def test_int8_saturation_follows_the_x86_vnni_flags(tmp_path: Path, extra: str, saturates: bool) -> None:
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(_X86.format(extra=extra) + _X86.format(extra="avx512_vnni"))  # the first CPU's flags
    assert int8_products_saturate(cpuinfo) is saturates


def test_int8_saturation_is_unknown_off_x86_and_without_cpuinfo(tmp_path: Path) -> None:
    arm = tmp_path / "cpuinfo"
    arm.write_text("processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd asimddp sve\n\n")
    assert int8_products_saturate(arm) is None
    assert int8_products_saturate(tmp_path / "missing") is None
    assert int8_products_saturate(tmp_path) is None  # a folder: unreadable as a file
    assert int8_products_saturate() in (True, False, None)  # this machine: answers, never raises
