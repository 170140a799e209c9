"""Learned models as files: ``.npz`` arrays plus a JSON header, no pickle (DESIGN.md, "Learned models").

Both priors (:mod:`fitting._prior`, :mod:`fitting._lighting_prior`) are stored this way: the
arrays by name and a ``header`` array holding UTF-8 JSON with the ``format`` tag, the version
and what the model was learned from. Writing is atomic and never replaces a file unless
asked; reading refuses pickles, truncation, a damaged header and another model's file, each
with a message that names the file.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from irradiance import InputError


def json_default(value):
    """``json.dumps`` ``default=`` for NumPy scalars and arrays."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON")


def save_model(path, arrays: dict, header: dict, *, what: str, overwrite: bool = False) -> Path:
    """Write ``arrays`` and ``header`` to ``path`` (``.npz``), atomically; ``what``: e.g. "response prior"."""
    from irradiance._atomic import atomic_output

    path = Path(path)
    if path.suffix != ".npz":
        raise InputError(f"{path}: a {what} is saved as .npz; give a path ending in .npz")
    with atomic_output(path, overwrite=overwrite) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays, header=np.frombuffer(json.dumps(header, sort_keys=True).encode(), np.uint8))
    return path


def load_model(path: str, keys, *, fmt: str, what: str, max_bytes: int | None = None) -> tuple[dict, dict]:
    """``(arrays, header)`` of a file written by :func:`save_model` whose header's ``format`` is ``fmt``."""
    p = Path(path)
    if max_bytes is not None and p.is_file() and p.stat().st_size > max_bytes:
        raise InputError(f"{path}: {p.stat().st_size} bytes is too large for a {what}")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in (*keys, "header")}
    except FileNotFoundError:
        raise InputError(f"{path}: no such {what} file") from None
    except KeyError as exc:
        raise InputError(f"{path}: not a sonda {what} (no {exc.args[0]!r} array)") from None
    except Exception as exc:   # zipfile/pickle refusals, truncation
        raise InputError(f"{path}: cannot read the {what} ({type(exc).__name__}: {exc})") from None
    try:
        header = json.loads(arrays.pop("header").tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise InputError(f"{path}: the {what}'s header is damaged") from None
    if not isinstance(header, dict) or header.get("format") != fmt:
        raise InputError(f"{path}: not a sonda {what} (format "
                         f"{header.get('format') if isinstance(header, dict) else None!r})")
    return arrays, header
