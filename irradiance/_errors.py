"""The one exception family for bad input, shared by every sonda package.

``InputError`` subclasses ``ValueError`` so callers that already catch
``ValueError`` keep working. Its message names the file or parameter at fault
and says what to do; the command-line tools print it as one ``error: …`` line
and exit with status 2.
"""

from __future__ import annotations

import os


class InputError(ValueError):
    """Bad input from a user: a file, a parameter or an array that cannot be used.

    The message must name the offending file or parameter and prescribe the fix.
    """


def check_finite(name: str, array) -> None:
    """Raise :class:`InputError` if ``array`` holds NaN or ±Inf."""
    import numpy as np

    a = np.asarray(array)
    if a.dtype.kind in "fc" and not np.all(np.isfinite(a)):
        bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
        raise InputError(
            f"{name} holds {bad} non-finite value(s) (NaN or Inf); "
            "replace or mask them before calling"
        )


def describe_path(path: str | os.PathLike) -> str:
    return os.fspath(path)


def read_json_file(path, *, what: str, hint: str, max_bytes: int | None = None):
    """The parsed JSON of ``path``; an unreadable, oversized, non-UTF-8 or malformed file is an
    :class:`InputError` naming it, what it should be (``what``: "response") and ``hint`` (how to get one)."""
    import json
    from pathlib import Path

    path = Path(path)
    try:
        if max_bytes is not None and path.stat().st_size > max_bytes:
            raise InputError(f"{path}: {path.stat().st_size} bytes is not a {what} file (limit {max_bytes} bytes)")
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{path} is not a UTF-8 text file (byte {exc.start}); {hint}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{path} is not valid JSON ({exc.msg} at line {exc.lineno}); {hint}") from None
    except RecursionError:
        raise InputError(f"{path}: JSON nested too deeply; not a {what} file") from None
