"""The one atomic file write of the project (planner caches, run directories, study outputs).

A reader never sees half a file: the content goes to a uniquely named temporary file in the
target's directory, is flushed and fsync'd, gets the shared file mode, and is renamed over the
target. If anything fails on the way the temporary file is removed and the old target, if
any, is left as it was.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

FILE_MODE = 0o644  # mkstemp creates 0600; results and caches are meant to be shared


def atomic_write(path: str | Path, write: Callable[[IO[Any]], Any], *, binary: bool = False,
                 mode: int = FILE_MODE) -> None:
    """Call ``write(f)`` on a temporary file beside ``path``, then rename it into place.

    Text files are UTF-8 with newlines as written (``newline=""``, so csv rows keep their
    own line ends).
    """
    target = Path(path)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    opened: dict[str, Any] = {"mode": "wb"} if binary else {
        "mode": "w", "encoding": "utf-8", "newline": ""}
    try:
        with os.fdopen(fd, **opened) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str, *, mode: int = FILE_MODE) -> None:
    atomic_write(path, lambda f: f.write(text), mode=mode)


def atomic_write_bytes(path: str | Path, data: bytes, *, mode: int = FILE_MODE) -> None:
    atomic_write(path, lambda f: f.write(data), binary=True, mode=mode)
