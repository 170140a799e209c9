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
