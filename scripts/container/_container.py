"""What the container scripts share: the repository, the cache folder and how buildah is called.

The scripts run as ``python3 scripts/container/NAME.py`` from any folder: Python puts this folder first
on ``sys.path``, so ``import _container`` finds this module. They need only the standard library, so
the system's python3 runs them as well as a virtualenv's.

buildah runs with the vfs storage driver (no overlay mounts on these machines) and chroot isolation
(no user namespaces for runc/crun); see ../shared/notes/containers.md.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
BASE_IMAGE = "localhost/debian-python:bookworm"
IMAGE = "localhost/lasernet"
STORAGE = ("--storage-driver", "vfs")
INSTALL_HINT = "apt-get install -y buildah podman debootstrap (as root)"


class ContainerError(RuntimeError):
    """A step failed in a way the user can act on; the message says what and how."""


def cache_dir(given: str | os.PathLike[str] | None = None) -> Path:
    """``given``, else ``$LASERNET_CACHE_DIR/container``, else ``~/.cache/lasernet/container``."""
    if given is not None:
        return Path(given)
    base = os.environ.get("LASERNET_CACHE_DIR")
    return (Path(base) if base else Path.home() / ".cache" / "lasernet") / "container"


def require(*tools: str) -> None:
    missing = [tool for tool in tools if shutil.which(tool) is None]
    if missing:
        raise ContainerError(f"{', '.join(missing)} not found: {INSTALL_HINT}")
    if os.geteuid() != 0:
        raise ContainerError("buildah with the vfs driver and chroot isolation needs root here")


def buildah(*args: str, capture: bool = False, check: bool = True) -> subprocess.CompletedProcess[str]:
    # named by its subcommand in a failure ("buildah from failed"), not by the storage option before it
    return run(["buildah", *STORAGE, *args], capture=capture, check=check, what=f"buildah {args[0]}")


def run(
    command: Sequence[str],
    *,
    capture: bool = False,
    check: bool = True,
    what: str | None = None,
    **kwargs: object,
) -> subprocess.CompletedProcess[str]:
    """``command``, echoed first; its output streams through unless ``capture``. A failure with ``check``
    is a ContainerError naming ``what`` (default: the command's first two words) and, when captured, what
    the command wrote to stderr."""
    print("+", " ".join(command), file=sys.stderr, flush=True)
    result = subprocess.run(list(command), capture_output=capture, text=True, check=False, **kwargs)
    if check and result.returncode != 0:
        detail = f":\n{result.stderr.strip()}" if capture and result.stderr else ""
        name = what or " ".join(command[:2])
        raise ContainerError(f"{name} failed (exit {result.returncode}){detail}")
    return result


def image_exists(image: str) -> bool:
    return buildah("inspect", "--type", "image", image, capture=True, check=False).returncode == 0


def image_id(image: str) -> str | None:
    result = buildah(
        "inspect", "--type", "image", "--format", "{{.FromImageID}}", image, capture=True, check=False
    )
    return (result.stdout.strip() or None) if result.returncode == 0 else None


def drop_replaced(previous: str | None, image: str) -> None:
    """Remove the image ``image`` named before it was rebuilt: vfs keeps a full copy of every image,
    and an untagged one is only disk used. Kept when a container or another tag still uses it."""
    if previous is not None and previous != image_id(image):
        buildah("rmi", previous, capture=True, check=False)


def image_size_bytes(image: str) -> int:
    """The image's unpacked size (the sum of its layers), as ``podman images`` reports it."""
    result = run(["podman", *STORAGE, "image", "inspect", "--format", "{{.Size}}", image], capture=True)
    return int(result.stdout.strip())


def leaf_descendants(pid: int) -> list[int]:
    """The descendants of ``pid`` that have no children: under ``buildah run --isolation chroot`` (no
    pid namespace) that is the command itself, behind buildah's chroot-runtime and chroot-exec."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rpartition(")")[2].split()
        except OSError:  # the process ended while we looked
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    leaves, pending = [], list(children.get(pid, []))
    while pending:
        current = pending.pop()
        below = children.get(current, [])
        pending.extend(below)
        if not below:
            leaves.append(current)
    return leaves


class Stopwatch:
    def __init__(self) -> None:
        self.start = time.perf_counter()

    def seconds(self) -> float:
        return time.perf_counter() - self.start
