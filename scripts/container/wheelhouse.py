"""Download the wheels an offline image build installs from: the serving dependencies (pyproject's
``dependencies`` and ``[serve]`` extra) and the build requirements (setuptools, wheel), for Linux
x86_64 and CPython 3.11 (the base images' Python), whatever this machine runs.

Installs inside a build cannot reach the package index here, so the host downloads them
(``pip download --only-binary=:all: --platform ...``). The project itself is not a wheel in there: the
image builds it from the source in the build context, so the image always carries that source. A
wheelhouse made for the same requirements and platforms is kept (``--refresh`` downloads again).

    python3 scripts/container/wheelhouse.py [--out DIR] [--refresh]
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import _container
from _container import REPO, ContainerError, Stopwatch

PYTHON_VERSION = "3.11"
# manylinux tags bookworm's glibc 2.36 runs; pip matches each one exactly, so the usual ones are listed.
PLATFORMS = (
    "manylinux_2_36_x86_64",
    "manylinux_2_34_x86_64",
    "manylinux_2_28_x86_64",
    "manylinux_2_27_x86_64",
    "manylinux_2_17_x86_64",
    "manylinux2014_x86_64",
)
STAMP = ".requirements"


def requirements(pyproject: Path = REPO / "pyproject.toml", extra: str = "serve") -> list[str]:
    """The project's runtime requirements with ``extra`` (self-references like ``lasernet[serve]``
    expanded) and its build requirements."""
    data = tomllib.loads(pyproject.read_text(encoding="utf-8"))
    project = data["project"]
    name = project["name"]
    extras = project.get("optional-dependencies", {})
    found: list[str] = [*project.get("dependencies", [])]
    pending, seen = [extra], set()
    while pending:
        current = pending.pop()
        if current in seen:
            continue
        if current not in extras:
            raise ContainerError(f"{pyproject} has no extra {current!r}")
        seen.add(current)
        for requirement in extras[current]:
            own = re.fullmatch(rf"{re.escape(name)}\[([^\]]+)\]", requirement.replace(" ", ""))
            if own:
                pending.extend(own.group(1).split(","))
            else:
                found.append(requirement)
    found.extend(data.get("build-system", {}).get("requires", []))
    return sorted(dict.fromkeys(found))


def make_wheelhouse(out: Path, *, refresh: bool = False, python: str = sys.executable) -> float | None:
    """Fill ``out`` with the wheels; returns the seconds it took, or None when ``out`` already held
    them for the same requirements and platforms."""
    wanted = requirements()
    target = [
        "--python-version",
        PYTHON_VERSION,
        "--implementation",
        "cp",
        "--abi",
        f"cp{PYTHON_VERSION.replace('.', '')}",
    ]
    for platform in PLATFORMS:
        target += ["--platform", platform]
    stamp_text = "\n".join([*wanted, *target]) + "\n"
    stamp = out / STAMP
    if not refresh and stamp.is_file() and stamp.read_text(encoding="utf-8") == stamp_text:
        if any(out.glob("*.whl")):
            return None
    clock = Stopwatch()
    out.mkdir(parents=True, exist_ok=True)
    stamp.unlink(missing_ok=True)
    for old in out.glob("*.whl"):
        old.unlink()
    command = [
        python,
        "-m",
        "pip",
        "download",
        "--quiet",
        "--dest",
        str(out),
        "--only-binary=:all:",
        *target,
        *wanted,
    ]
    try:
        _container.run(command, capture=True)
    except ContainerError as exc:
        raise ContainerError(
            f"downloading the wheels failed (is the package index reachable?): {exc}"
        ) from None
    stamp.write_text(stamp_text, encoding="utf-8")
    return clock.seconds()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--out", default=None, help="the folder (default $LASERNET_CACHE_DIR/container/wheelhouse)"
    )
    parser.add_argument("--refresh", action="store_true", help="download again even when up to date")
    args = parser.parse_args(argv)
    out = Path(args.out) if args.out else _container.cache_dir() / "wheelhouse"
    try:
        seconds = make_wheelhouse(out, refresh=args.refresh)
    except (ContainerError, subprocess.SubprocessError) as exc:
        print(f"wheelhouse: error: {exc}", file=sys.stderr)
        return 1
    wheels = sorted(out.glob("*.whl"))
    size = sum(w.stat().st_size for w in wheels) / 1e6
    state = "up to date (kept)" if seconds is None else f"downloaded in {seconds:.1f} s"
    print(f"{out}: {len(wheels)} wheels, {size:.0f} MB, {state}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
