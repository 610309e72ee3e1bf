"""Writing a file so that a write that fails (or is cut) leaves the earlier file intact."""

from __future__ import annotations

import contextlib
import os


@contextlib.contextmanager
def atomic_path(path: str):
    """Yield a temporary path beside ``path`` (its folder created) for a writer that takes a
    path (h5py: handed a file object instead, it writes other bytes); rename it to ``path``
    when the block ends without an error, else remove it, so the earlier file stays intact (a
    temporary file cut by kill -9 stays, to be overwritten by the next write)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    try:
        yield tmp
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise
    os.replace(tmp, path)


@contextlib.contextmanager
def atomic_open(path: str, mode: str = "w"):
    """``open`` a temporary file beside ``path`` and rename it to ``path`` when the block ends
    without an error (see ``atomic_path``), so a write that fails (or is cut) leaves the earlier
    file intact and no temporary file beside it."""
    with atomic_path(path) as tmp:
        with open(tmp, mode) as f:
            yield f


def writable_dir(path: str) -> bool:
    """Whether a file can be created in the folder ``path``, found out by creating and removing
    one: ``os.access(path, os.W_OK)`` answers yes to root for folders where creating a file
    fails (/sys, read-only or squashed mounts)."""
    import tempfile
    try:
        fd, tmp = tempfile.mkstemp(dir=path, prefix=".write-check-")
    except OSError:
        return False
    os.close(fd)
    os.remove(tmp)
    return True
