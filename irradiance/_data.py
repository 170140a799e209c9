"""Where the bundled sample data lives.

Package data that the library itself needs (the EMoR basis) is installed with
the package under ``irradiance/data``. The larger sample data used by the demo,
the tests and the experiments (Memorial bracket, light probes, meshes) sits in
the repository's ``data/`` folder; its provenance is in ``data/MANIFEST.md``.
"""

from __future__ import annotations

import os
from pathlib import Path

from ._errors import InputError

PACKAGE_DATA = Path(__file__).resolve().parent / "data"


def sample_data(*parts: str) -> Path:
    """Path of a bundled sample file or folder, e.g. ``sample_data("memorial")``.

    Looks in ``$SONDA_DATA`` if set, else in the repository's ``data/`` folder
    (an editable install, the README's set-up).
    """
    roots = []
    if os.environ.get("SONDA_DATA"):
        roots.append(Path(os.environ["SONDA_DATA"]))
    roots.append(Path(__file__).resolve().parent.parent / "data")
    for root in roots:
        candidate = root.joinpath(*parts)
        if candidate.exists():
            return candidate
    raise InputError(
        f"sample data {'/'.join(parts)!r} not found under {', '.join(map(str, roots))}; "
        "install sonda from its repository (pip install -e .) or set SONDA_DATA"
    )
