"""Atomic file writing for every writer of this room: a file holds its new bytes or, after any error, what it held
before; never a partial file."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def replace_file(path: str | os.PathLike, write: Callable[[BinaryIO], object]) -> None:
    """Call ``write(stream)`` on a temporary file in ``path``'s folder, then rename it over ``path``.

    The data is on disk (fsync) before the rename makes it the file; a replaced file keeps its permissions and a
    new one gets the ordinary ``0666 & ~umask`` (not ``mkstemp``'s 0600). On any error the temporary file goes.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(handle, "wb") as stream:
            write(stream)
            stream.flush()
            os.fsync(stream.fileno())
        try:
            mode = path.stat().st_mode & 0o7777
        except FileNotFoundError:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask
        os.chmod(temporary, mode)
        os.replace(temporary, path)
    except BaseException:
        try:
            os.unlink(temporary)
        except OSError:
            pass
        raise
