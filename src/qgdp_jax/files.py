"""Writing a file so that a write that fails (or is cut) leaves the earlier file intact."""

from __future__ import annotations

import contextlib
import os


@contextlib.contextmanager
def atomic_open(path: str, mode: str = "w"):
    """Open a temporary file beside ``path`` (creating its folder) and rename it to ``path``
    when the block ends without an error, so a write that fails (or is cut) leaves the earlier
    file intact."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, mode) as f:
        yield f
    os.replace(tmp, path)
