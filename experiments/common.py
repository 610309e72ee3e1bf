"""Small helpers shared by the experiment CLIs."""

from __future__ import annotations

import json
import os


def write_json(path: str, obj, indent: int = 2, default=None) -> None:
    """Write ``obj`` as indented JSON to ``path``, creating its folder (``default`` as in
    ``json.dump``). Written to a temporary file and renamed, so a write that fails (or is cut)
    leaves the earlier file intact."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=indent, default=default)
    os.replace(tmp, path)
