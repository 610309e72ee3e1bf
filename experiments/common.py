"""Small helpers shared by the experiment CLIs: atomic writes, and one rule for bad input.

Every CLI's ``main(argv)`` is wrapped in ``cli_main``: a user error (a ``UserError`` from the
validators below, or one of the library's typed input errors, ``USER_ERRORS``) prints one line,
``error: <what is wrong and what would be accepted>``, on stderr and makes ``main`` return 2.
Each CLI validates its flags, files and output paths before it writes anything, so a refused
command leaves every file as it was (docs/cli_errors.md).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys

from qgdp_jax.util.files import atomic_open, writable_dir  # noqa: F401  (re-exported for the CLIs)


class UserError(Exception):
    """Bad input to a command line; the message is one line naming the input at fault and what
    would be accepted."""


def user_errors() -> tuple[type, ...]:
    """The exception types that mean bad input (one-line messages): ``UserError`` and the
    library's typed errors for configs, data files, task names, grids and checkpoints."""
    from qgdp_jax.runs.checkpoint import CheckpointError
    from qgdp_jax.config import ConfigError
    from qgdp_jax.data.d4rl_io import DatasetNotFoundError
    from qgdp_jax.data import DataError
    from qgdp_jax.envs import EnvError
    from qgdp_jax.evaluation import EvaluationError
    from qgdp_jax.envs.gym_mjx import GymMJXError
    return (UserError, ConfigError, DataError, EnvError, EvaluationError, CheckpointError,
            DatasetNotFoundError, GymMJXError)


def one_line(e: BaseException) -> str:
    """An exception's message as one line (its first line; its type's name if it has none)."""
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def cli_main(main):
    """Decorate a CLI's ``main(argv)``: a user error (``user_errors()``) prints ``error: ...``
    as one line on stderr and returns 2; otherwise ``main``'s own result is returned (an exit
    status, or a record for in-process callers: see ``exit_status``)."""
    @functools.wraps(main)
    def wrapped(argv=None):
        try:
            return main(argv)
        except user_errors() as e:
            print(f"error: {one_line(e)}", file=sys.stderr)
            return 2
    return wrapped


def exit_status(result) -> int:
    """``main``'s result as a process exit status: an int is one, anything else (a record
    returned to in-process callers) means success, 0."""
    return result if isinstance(result, int) and not isinstance(result, bool) else 0


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose errors are ``UserError``s (one line, exit 2 through ``cli_main``) instead
    of a usage block and ``SystemExit``; subparsers inherit it."""

    def error(self, message):
        raise UserError(message)


# ----------------------------------------------------------------------------- validators

def at_least(value, minimum, flag: str):
    """``value`` unless it is below ``minimum`` (UserError naming ``flag``)."""
    if value is not None and value < minimum:
        raise UserError(f"{flag} must be >= {minimum}, got {value}")
    return value


def finite_positive(value, flag: str):
    """``value`` unless it is NaN, inf or <= 0 (UserError naming ``flag``)."""
    if value is not None and not (math.isfinite(value) and value > 0):
        raise UserError(f"{flag} must be a finite number > 0, got {value}")
    return value


def int_list(text: str, flag: str, minimum: int | None = None) -> list[int]:
    """``"1,2,4"`` -> [1, 2, 4]: comma-separated integers (each >= ``minimum`` if given)."""
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    try:
        values = [int(p) for p in parts]
    except ValueError:
        values = []
    if not values or (minimum is not None and min(values) < minimum):
        bound = "" if minimum is None else f" >= {minimum}"
        raise UserError(f"{flag} wants comma-separated integers{bound} like 1,2,4, got {text!r}")
    return values


def choice_list(text: str, flag: str, choices) -> list[str]:
    """``"q,geq"`` -> ["q", "geq"], each one of ``choices``."""
    values = [p.strip() for p in str(text).split(",") if p.strip()]
    bad = [v for v in values if v not in choices]
    if not values or bad:
        raise UserError(f"{flag} wants a comma list of {', '.join(map(str, choices))}, "
                        f"got {text!r}")
    return values


def _existing_ancestor(path: str, flag: str) -> str:
    """The nearest folder above (or at) ``path`` that exists; UserError if that is a file."""
    p = os.path.abspath(path)
    while not os.path.exists(p):
        p = os.path.dirname(p)
    if not os.path.isdir(p):
        raise UserError(f"{flag} {path}: {p} is a file, not a folder; give a path in a folder")
    return p


def output_dir(path: str, flag: str) -> str:
    """Check, creating nothing, that ``path`` is (or can be made) a folder that files can be
    written to: not an existing file, no file on the way, and its nearest existing folder
    writable (a file created and removed there). Returns ``path``."""
    if os.path.exists(path) and not os.path.isdir(path):
        raise UserError(f"{flag} {path} is an existing file; give a folder (new or existing)")
    where = _existing_ancestor(path, flag)
    if not writable_dir(where):
        raise UserError(f"{flag} {path}: cannot create files in {where}; give a writable folder")
    return path


def output_file(path: str, flag: str) -> str:
    """Check, creating nothing, that a file can be written at ``path`` (a new or existing file,
    not a folder, in a writable folder). Returns ``path``."""
    if os.path.isdir(path):
        raise UserError(f"{flag} {path} is a folder; give a file path")
    output_dir(os.path.dirname(os.path.abspath(path)), flag)
    return path


def input_file(path: str, flag: str) -> str:
    """Check that ``path`` is an existing, readable file. Returns ``path``."""
    if not os.path.exists(path):
        raise UserError(f"{flag} {path}: no such file")
    if os.path.isdir(path):
        raise UserError(f"{flag} {path} is a folder; give a file")
    try:
        with open(path, "rb"):
            pass
    except OSError as e:
        raise UserError(f"{flag} {path}: cannot be read ({e.strerror})") from None
    return path


def read_json(path: str, flag: str):
    """The JSON content of the file ``path``; UserError naming it if it is missing or not JSON."""
    input_file(path, flag)
    try:
        with open(path) as f:
            return json.load(f)
    except (ValueError, UnicodeDecodeError) as e:
        raise UserError(f"{flag} {path}: not a JSON file ({one_line(e)})") from None


# ----------------------------------------------------------------------------- writing

def write_text(path: str, text: str) -> None:
    """Write ``text`` to ``path`` through ``atomic_open``."""
    with atomic_open(path) as f:
        f.write(text)


def write_json(path: str, obj, indent: int = 2, default=None) -> None:
    """Write ``obj`` as indented JSON (and a final newline) to ``path``, as ``write_text`` does
    (``default`` as in ``json.dump``). The object is encoded before the file is opened, so one
    that cannot be encoded leaves the earlier file intact."""
    write_text(path, json.dumps(obj, indent=indent, default=default) + "\n")


def record_rows(results, json_out: str | None = None) -> list[dict]:
    """A benchmark's rows: each result (an iterable of dicts, computed lazily) gets the JAX
    device's name, is printed as one JSON line, and the rows so far are rewritten to
    ``json_out`` after each, so a run cut by a time limit keeps what it measured."""
    import jax
    d = jax.devices()[0]
    rows = []
    for r in results:
        rows.append(dict(r, device=f"{d} ({d.device_kind})"))
        print(json.dumps(rows[-1]), flush=True)
        if json_out:
            write_json(json_out, rows, indent=1)
    return rows
