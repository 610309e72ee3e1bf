"""Small helpers shared by the experiment CLIs."""

from __future__ import annotations

import json
import os


def write_text(path: str, text: str) -> None:
    """Write ``text`` to ``path``, creating its folder. Written to a temporary file and renamed,
    so a write that fails (or is cut) leaves the earlier file intact."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def write_json(path: str, obj, indent: int = 2, default=None) -> None:
    """Write ``obj`` as indented JSON (and a final newline) to ``path``, as ``write_text`` does
    (``default`` as in ``json.dump``). The object is encoded before the file is opened, so one
    that cannot be encoded leaves the earlier file intact."""
    write_text(path, json.dumps(obj, indent=indent, default=default) + "\n")
