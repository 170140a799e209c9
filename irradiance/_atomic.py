"""Write-then-rename outputs: a failure leaves nothing half-written.

Every file sonda writes goes through :func:`atomic_output`: the caller writes a
temporary file in the destination's directory (so the final ``os.replace`` is
atomic on POSIX), and only a complete file is renamed into place. An existing
destination is never replaced unless ``overwrite=True``.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

from ._errors import InputError


def check_destination(path: str | os.PathLike, *, overwrite: bool) -> Path:
    """Validate an output path before any work is done; return it as a Path."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise InputError(f"{path} already exists; pass overwrite=True (or --force) to replace it")
    if path.exists() and path.is_dir():
        raise InputError(f"{path} is a directory; give a file name to write")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"cannot write {path}: folder {parent} does not exist; create it first")
    if not os.access(parent, os.W_OK):
        raise InputError(f"cannot write {path}: folder {parent} is not writable")
    return path


def _default_file_mode() -> int:
    """The mode ``open(path, "w")`` would give a new file: 0o666 less the umask."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    The temporary name keeps the destination's suffix, so writers that choose a
    format by extension (OpenCV, tifffile, OpenEXR) behave the same.
    """
    path = check_destination(path, overwrite=overwrite)
    fd, tmp_name = tempfile.mkstemp(
        prefix=f".{path.stem}.", suffix=path.suffix + ".partial" + path.suffix, dir=path.parent
    )
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        if not tmp.exists() or tmp.stat().st_size == 0:
            raise RuntimeError(f"internal error: writer produced no data for {path}")
        if path.exists() and not overwrite:  # appeared while we were writing
            raise InputError(f"{path} appeared while writing; pass overwrite=True to replace it")
        os.chmod(tmp, _default_file_mode())  # mkstemp made it 0600; give it a normal file's mode
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike, *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a fresh staging folder; on success move each file it holds into ``path``.

    Used by the CLIs that write several outputs to one folder: if any step
    fails, nothing is left in ``path``. ``path`` may exist (empty or not); a file
    inside it is only replaced when ``overwrite`` is true.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"--out {path} is a file; give a folder")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"cannot write into {path}: folder {parent} does not exist")
    created = not path.exists()
    staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.staging.", dir=parent))
    try:
        yield staging
        names = [p.name for p in staging.iterdir()]
        if not overwrite and path.exists():
            clashes = [n for n in names if (path / n).exists()]
            if clashes:
                raise InputError(
                    f"{path / clashes[0]} already exists; pass --force to replace it"
                )
        path.mkdir(exist_ok=True)
        for name in names:
            os.replace(staging / name, path / name)
    except BaseException:
        if created and path.exists() and not any(path.iterdir()):
            path.rmdir()
        raise
    finally:
        import shutil

        shutil.rmtree(staging, ignore_errors=True)
