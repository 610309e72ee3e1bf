"""Writing a file so that a write that fails (or is cut) leaves the earlier file intact."""

from __future__ import annotations

import contextlib
import os


@contextlib.contextmanager
def atomic_open(path: str, mode: str = "w"):
    """Open a temporary file beside ``path`` (creating its folder) and rename it to ``path``
    when the block ends without an error, so a write that fails (or is cut) leaves the earlier
    file intact (and no temporary file beside it; one cut by kill -9 stays, to be overwritten
    by the next write)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    try:
        with open(tmp, mode) as f:
            yield f
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise
    os.replace(tmp, path)
