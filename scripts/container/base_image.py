"""Make the local base image ``localhost/debian-python:bookworm`` once (no registry is reachable here).

debootstrap a minimal Debian bookworm with python3 (3.11, like python:3.11-slim), venv, pip and the CA
certificates, trim what an image never needs (apt lists and caches, man pages, translations) and import
it with podman into the vfs store buildah builds from. An existing image is kept: the second build
does not redo it (``--rebuild`` forces it).

    python3 scripts/container/base_image.py [--image NAME] [--rebuild]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import _container
from _container import BASE_IMAGE, STORAGE, ContainerError, Stopwatch

SUITE = "bookworm"
MIRROR = "http://deb.debian.org/debian"
PACKAGES = ("python3", "python3-venv", "python3-pip", "ca-certificates")
# Removed from the root file system before import (the slim images drop the same).
TRIM = ("var/lib/apt/lists", "var/cache/apt", "usr/share/man", "usr/share/info", "usr/share/locale")


def ensure_base_image(
    image: str = BASE_IMAGE,
    *,
    suite: str = SUITE,
    mirror: str = MIRROR,
    rebuild: bool = False,
    cache: Path | None = None,
) -> float | None:
    """Make ``image`` unless it exists; returns the seconds it took, or None when it was there."""
    _container.require("buildah", "podman", "debootstrap")
    if not rebuild and _container.image_exists(image):
        return None
    clock = Stopwatch()
    previous = _container.image_id(image)
    work_root = _container.cache_dir(cache)
    work_root.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="rootfs-", dir=work_root) as work:
        rootfs = Path(work) / "rootfs"
        _container.run(
            [
                "debootstrap",
                "--variant=minbase",
                f"--include={','.join(PACKAGES)}",
                suite,
                str(rootfs),
                mirror,
            ],
            capture=True,
        )
        for relative in TRIM:
            folder = rootfs / relative
            if folder.is_dir():
                for entry in folder.iterdir():
                    if entry.is_dir() and not entry.is_symlink():
                        shutil.rmtree(entry)
                    else:
                        entry.unlink()
        _import(rootfs, image)
    _container.drop_replaced(previous, image)
    return clock.seconds()


def _import(rootfs: Path, image: str) -> None:
    command = [
        "podman", *STORAGE, "import",
        "--change", "ENV=LANG=C.UTF-8",
        "--change", 'CMD=["python3"]',
        "--message", f"debootstrap {SUITE} minbase + {' '.join(PACKAGES)}",
        "-", image,
    ]  # fmt: skip
    print("+ tar -C", rootfs, "-c . |", " ".join(command), file=sys.stderr, flush=True)
    tar = subprocess.Popen(["tar", "-C", str(rootfs), "--numeric-owner", "-c", "."], stdout=subprocess.PIPE)
    assert tar.stdout is not None
    imported = subprocess.run(command, stdin=tar.stdout, capture_output=True, text=True, check=False)
    tar.stdout.close()
    if tar.wait() != 0 or imported.returncode != 0:
        raise ContainerError(f"importing the base image {image} failed: {imported.stderr.strip()}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--image", default=BASE_IMAGE, help=f"the image to make (default {BASE_IMAGE})")
    parser.add_argument("--suite", default=SUITE, help=f"the Debian release (default {SUITE})")
    parser.add_argument("--mirror", default=MIRROR, help=f"the Debian mirror (default {MIRROR})")
    parser.add_argument("--rebuild", action="store_true", help="make it again even when it exists")
    parser.add_argument(
        "--cache-dir", default=None, help="work folder (default $LASERNET_CACHE_DIR/container)"
    )
    args = parser.parse_args(argv)
    try:
        seconds = ensure_base_image(
            args.image, suite=args.suite, mirror=args.mirror, rebuild=args.rebuild, cache=args.cache_dir
        )
    except ContainerError as exc:
        print(f"base_image: error: {exc}", file=sys.stderr)
        return 1
    size = _container.image_size_bytes(args.image) / 1e6
    state = "exists (kept)" if seconds is None else f"made in {seconds:.1f} s"
    print(f"{args.image}: {state}, {size:.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
