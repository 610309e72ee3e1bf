"""Small helpers shared by the experiment CLIs."""

from __future__ import annotations

import contextlib
import json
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


def write_text(path: str, text: str) -> None:
    """Write ``text`` to ``path`` through ``atomic_open``."""
    with atomic_open(path) as f:
        f.write(text)


def write_json(path: str, obj, indent: int = 2, default=None) -> None:
    """Write ``obj`` as indented JSON (and a final newline) to ``path``, as ``write_text`` does
    (``default`` as in ``json.dump``). The object is encoded before the file is opened, so one
    that cannot be encoded leaves the earlier file intact."""
    write_text(path, json.dumps(obj, indent=indent, default=default) + "\n")
