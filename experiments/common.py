"""Small helpers shared by the experiment CLIs."""

from __future__ import annotations

import json

from qgdp_jax.util.files import atomic_open  # noqa: F401  (re-exported for the CLIs)


def write_text(path: str, text: str) -> None:
    """Write ``text`` to ``path`` through ``atomic_open``."""
    with atomic_open(path) as f:
        f.write(text)


def write_json(path: str, obj, indent: int = 2, default=None) -> None:
    """Write ``obj`` as indented JSON (and a final newline) to ``path``, as ``write_text`` does
    (``default`` as in ``json.dump``). The object is encoded before the file is opened, so one
    that cannot be encoded leaves the earlier file intact."""
    write_text(path, json.dumps(obj, indent=indent, default=default) + "\n")
