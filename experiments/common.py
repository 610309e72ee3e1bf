"""Small helpers shared by the experiment CLIs."""

from __future__ import annotations

import json
import os


def write_json(path: str, obj) -> None:
    """Write ``obj`` as indented JSON to ``path``, creating its folder."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(obj, f, indent=2)
