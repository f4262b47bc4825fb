"""Where the planner keeps what it computes once per machine (compiled solvers, tables).

``$OVERTAKE_CACHE_DIR``, else ``$XDG_CACHE_HOME/overtake``, else ``~/.cache/overtake``.
Entries are named by a hash of everything that determines their content, and written to a
temporary file that is renamed into place, so parallel processes never read a partial one.
"""

from __future__ import annotations

import os
from pathlib import Path

from overtake.files import atomic_write_bytes


def cache_dir() -> Path:
    if os.environ.get("OVERTAKE_CACHE_DIR"):
        return Path(os.environ["OVERTAKE_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "overtake"


def write_atomically(target: Path, data: bytes) -> None:
    """Write ``data`` to ``target`` (creating its directory) so no reader sees a partial file."""
    target.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(target, data)
