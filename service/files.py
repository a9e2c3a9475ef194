"""Output files: written whole or not at all (:func:`replacing`; a folder of them, :func:`staged_folder`),
and refused before any work when they could not be written or would overwrite one of the command's inputs
(:func:`check_output_file`, :func:`check_output_folder`). A device, a pipe or a process's stream
(``/dev/stdout``) has no "whole or not at all": it is written straight, as it comes."""

from __future__ import annotations

import errno
import json
import os
import shutil
import stat
import uuid
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = [
    "SIMULATION_FORMAT",
    "check_output_file",
    "check_output_folder",
    "input_file_problem",
    "replacing",
    "simulation_meta",
    "staged_folder",
]


@contextmanager
def replacing(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A temporary path beside ``path`` (``NAME.tmp``) to write to: when the block ends normally it replaces
    ``path`` (``os.replace``, atomic within one file system); when it fails or is interrupted it is
    removed and ``path`` stays as it was, so a reader never sees half a checkpoint or model.

    A link is followed: the file it names is replaced, the link stays. A device or a pipe (``/dev/null``),
    and a process's stream (``/dev/stdout``, ``/dev/fd/N``, ``/proc/…/fd/N``: a pipe or the file a shell's
    ``>`` opened), is written straight, no temporary: renaming a file over it replaced the node itself,
    or failed (a pipe's ``/proc/PID/fd/pipe:[N]``)."""
    if _written_straight(Path(path)):
        yield Path(path)
        return
    target = Path(os.path.realpath(path)) if Path(path).is_symlink() else Path(path)
    temporary = target.with_name(target.name + ".tmp")
    try:
        yield temporary
        os.replace(temporary, target)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def check_output_file(
    path: str | os.PathLike[str], flag: str, inputs: Iterable[str | os.PathLike[str]] = ()
) -> None:
    """Refuse, before any work, an output file a command could not or should not write (LaserNetError
    naming ``flag``): a directory, a file in a folder that does not exist or cannot be written, or one of
    the command's own ``inputs`` (the sweep, the model), which writing would destroy. Long commands would
    otherwise fail only at the end, with the writer's temporary name in the message."""
    from service.errors import LaserNetError

    if not os.fspath(path):  # Path("") is "." (the working folder): "--json . is a directory" said
        raise LaserNetError(f"{flag} is an empty path; name the file to write")
    target = Path(path)
    if target.is_dir():
        raise LaserNetError(f"{flag} {target} is a directory; name the file to write")
    if _written_straight(target):  # a device, a pipe, a stream: written straight, its folder's rights aside
        if target.exists() and not os.access(target, os.W_OK):
            raise LaserNetError(f"{flag} {target} is not writable")
        return
    parent = Path(os.path.realpath(target)).parent if target.is_symlink() else target.parent
    if not parent.is_dir():
        what = "is a file" if parent.exists() else "does not exist"
        raise LaserNetError(f"{flag} {target}: the folder {parent} {what}")
    if not _writable(parent):
        raise LaserNetError(f"{flag} {target}: the folder {parent} is not writable")
    if target.exists():
        for source in inputs:
            if Path(source).exists() and os.path.samefile(target, source):
                raise LaserNetError(f"{flag} {target} is one of this command's inputs; name another file")


def check_output_folder(path: str | os.PathLike[str], flag: str) -> None:
    """Refuse, before any work, a folder of outputs that :func:`staged_folder` could not publish
    (LaserNetError naming ``flag``): a file, a folder that already holds something (its files would be
    mixed with this run's, and a reader could not tell them apart), or one whose parent cannot be made or
    written."""
    from service.errors import LaserNetError

    target, shown = Path(os.path.abspath(path)), Path(path)  # staged_folder writes beside the absolute path
    if target.exists() and not target.is_dir():
        raise LaserNetError(f"{flag} {shown} is a file; it names a folder to write into")
    if target.is_dir() and any(target.iterdir()):
        raise LaserNetError(
            f"{flag} {shown} is not empty; name a new or empty folder (an earlier run's files would be "
            "mixed with this one's)"
        )
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        reason = exc.strerror or exc
        raise LaserNetError(f"{flag} {shown}: cannot make the folder {target.parent} ({reason})") from None
    if not _writable(target.parent):
        raise LaserNetError(f"{flag} {shown}: the folder {target.parent} is not writable")


def _written_straight(path: Path) -> bool:
    """Whether an output at ``path`` is written in place, not replaced: it is there (links followed) and
    neither a regular file nor a directory, or it names a process's stream (``/dev/stdout``,
    ``/dev/fd/N``, ``/proc/…/fd/N``; not ``/dev/shm``'s regular files, which are replaced as any)."""
    parts = Path(os.path.abspath(path)).parts
    stream = parts[1:3] in (("dev", "stdout"), ("dev", "stderr"), ("dev", "fd")) or (
        parts[1:2] == ("proc",) and "fd" in parts[2:]
    )
    if stream:
        return not path.is_dir()
    try:
        mode = path.stat().st_mode
    except OSError:
        return False
    return not (stat.S_ISREG(mode) or stat.S_ISDIR(mode))


def _writable(folder: Path) -> bool:
    """Whether a file can be made in ``folder``, by the ids a write would use (setuid, capabilities)."""
    effective = os.access in os.supports_effective_ids
    return os.access(folder, os.W_OK | os.X_OK, effective_ids=effective)


@contextmanager
def staged_folder(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A new empty folder beside ``path`` (``.NAME.XXXXXXXX.partial``) to write into: when the block ends
    normally its files move into ``path`` (the folder itself when ``path`` does not exist, atomically);
    when it fails or is interrupted it is removed, so ``path`` never holds part of a run's files.
    ``path`` may hold other outputs of the same command (its metrics), made during the block."""
    target = Path(os.path.abspath(path))  # "." and "a/.." have no name to put beside
    staging = target.with_name(f".{target.name}.{uuid.uuid4().hex[:8]}.partial")
    staging.mkdir(parents=False)  # the umask's permissions, as the folder made directly would have
    try:
        yield staging
        if target.is_dir():
            for entry in sorted(staging.iterdir()):
                os.replace(entry, target / entry.name)
            staging.rmdir()
        else:
            os.rename(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


#: The ``format`` of the ``meta.json`` that ``lasernet simulate`` writes into its folder.
SIMULATION_FORMAT = "lasernet-sim"


def simulation_meta(folder: str | os.PathLike[str]) -> dict[str, object] | None:
    """The ``meta.json`` of a folder ``lasernet simulate`` wrote, finished or not (its ``format`` is
    :data:`SIMULATION_FORMAT`); None for any other folder: no such file, one that does not read, or a
    ``meta.json`` of something else (a real KITTI copy's own notes were taken for the simulator's)."""
    try:
        meta = json.loads((Path(folder) / "meta.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) and meta.get("format") == SIMULATION_FORMAT else None


def input_file_problem(path: str | os.PathLike[str], *, allow_pipe: bool = False) -> str | None:
    """What keeps ``path`` from being read as an input file, as the words that follow its name ("does not
    exist", "is a directory, not a file", ...); None when it can be read.

    allow_pipe: a named pipe counts as a file (read once, as ``--model <(...)``). A device never does:
    /dev/zero read whole would fill the memory, and a pipe without a writer blocks its reader for good.
    """
    target = Path(path)
    try:
        info = target.stat()
    except FileNotFoundError:
        return "is a broken link" if target.is_symlink() else "does not exist"
    except OSError as exc:  # a loop of links, a permission on a parent folder
        if exc.errno == errno.ELOOP:
            return "is a broken link (a loop of links)"
        return f"cannot be read: {exc.strerror or exc}"
    if stat.S_ISDIR(info.st_mode):
        return "is a directory, not a file"
    if not (stat.S_ISREG(info.st_mode) or (allow_pipe and stat.S_ISFIFO(info.st_mode))):
        return "is not a regular file (a pipe or a device)" if not allow_pipe else "is not a file (a device)"
    return None
