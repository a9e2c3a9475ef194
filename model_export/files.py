"""Writing an output file whole or not at all."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["replacing"]


@contextmanager
def replacing(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A temporary path beside ``path`` (``NAME.tmp``) to write to: when the block ends normally it replaces
    ``path`` (``os.replace``, atomic within one file system); when it fails or is interrupted it is
    removed and ``path`` stays as it was, so a reader never sees half a checkpoint or model."""
    target = Path(path)
    temporary = target.with_name(target.name + ".tmp")
    try:
        yield temporary
        os.replace(temporary, target)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
