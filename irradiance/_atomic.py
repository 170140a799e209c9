"""Write-then-rename outputs: a failure leaves nothing half-written.

Every file sonda writes goes through :func:`atomic_output`: the caller writes a
temporary file in the destination's directory (so the final ``os.replace`` is
atomic on POSIX), and only a complete file is renamed into place. An existing
destination is never replaced unless ``overwrite=True``.
"""

from __future__ import annotations

import contextlib
import glob
import os
import tempfile
from pathlib import Path
from typing import Iterator

from ._errors import InputError


#: Temporary files and staging folders being written now: what an interrupted process removes
#: when it cannot unwind normally (irradiance._cli's interrupt watchdog).
_IN_FLIGHT: set = set()


def discard_in_flight() -> None:
    """Remove every temporary output still being written (a last resort before ``os._exit``)."""
    import shutil

    for p in list(_IN_FLIGHT):
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                p.unlink()
        _IN_FLIGHT.discard(p)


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


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


def _default_file_mode() -> int:
    """The mode ``open(path, "w")`` would give a new file: 0o666 less the umask."""
    return 0o666 & ~_umask()


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, *, overwrite: bool = False, lock: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    The temporary name keeps the destination's suffix, so writers that choose a
    format by extension (OpenCV, tifffile, OpenEXR) behave the same. With ``lock``
    (the default) the destination is locked while it is written (:func:`folder_lock`):
    a second process writing the same file at the same time is refused, and the
    temporaries that a killed writer left beside it are removed. Caches whose
    concurrent writers write the same bytes pass ``lock=False``.
    """
    path = check_destination(path, overwrite=overwrite)
    with folder_lock(path) if lock else contextlib.nullcontext():
        if lock:  # we hold the lock: a temporary of ours still here belongs to a dead writer
            # mkstemp's names: ".STEM." + 8 random characters + ".EXT.partial.EXT"
            pattern = glob.escape(f".{path.stem}.") + "????????" + glob.escape(f"{path.suffix}.partial{path.suffix}")
            for stale in path.parent.glob(pattern):
                with contextlib.suppress(OSError):
                    stale.unlink()
        fd, tmp_name = tempfile.mkstemp(
            prefix=f".{path.stem}.", suffix=path.suffix + ".partial" + path.suffix, dir=path.parent
        )
        os.close(fd)
        tmp = Path(tmp_name)
        _IN_FLIGHT.add(tmp)
        try:
            try:
                yield tmp
            except OSError as exc:
                raise _write_failed(path, exc) from None
            if not tmp.exists() or tmp.stat().st_size == 0:
                raise RuntimeError(f"internal error: writer produced no data for {path}")
            if path.exists() and not overwrite:  # appeared while we were writing
                raise InputError(f"{path} appeared while writing; pass overwrite=True to replace it")
            os.chmod(tmp, _default_file_mode())  # mkstemp made it 0600; give it a normal file's mode
            os.replace(tmp, path)
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            _IN_FLIGHT.discard(tmp)


def _write_failed(path: Path, exc: OSError) -> Exception:
    """A full disk, a quota, a file-size limit or a read-only filesystem is the user's to fix: say so."""
    import errno

    # only errors that writing causes: a permission error may come from reading an input in the block
    if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS):
        what = {errno.ENOSPC: "the disk is full", errno.EDQUOT: "the disk quota is exhausted",
                errno.EFBIG: "the file exceeds the size this process may write",
                errno.EROFS: "the filesystem is read-only"}[exc.errno]
        return InputError(f"cannot write {path}: {what} ({exc.strerror}); nothing was written — free space "
                          "or choose another output")
    return exc


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    import ctypes
    import sys

    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    import errno

    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.EXDEV):
        return False  # a filesystem (or kernel) without the flag: the caller falls back
    raise OSError(err, os.strerror(err), str(b))


@contextlib.contextmanager
def folder_lock(path: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive lock on output folder ``path`` (``flock`` on ``.<name>.sonda-lock`` beside it).

    A second process that wants the same folder is refused at once with :class:`InputError`, instead
    of the two interleaving their files. The kernel drops the lock when its holder dies (SIGKILL
    included), so a crashed run never blocks the next.
    """
    import fcntl

    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    lock_path = parent / f".{path.name}.sonda-lock"
    for _ in range(10):
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise InputError(f"cannot write into {path}: {exc.strerror} ({lock_path})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode("ascii", "replace").strip() or "another process"
            os.close(fd)
            raise InputError(f"{path} is being written by {holder}; wait for it to finish or give another "
                             "output folder") from None
        try:
            same = os.stat(lock_path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # its holder removed the file as we opened it: lock the new one
    else:
        raise InputError(f"cannot lock {path}: {lock_path} keeps changing; is another program removing it?")
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"sonda process {os.getpid()}".encode(), 0)
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(lock_path)  # while still holding it: a newcomer then locks a fresh file
        os.close(fd)  # releases the lock


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike, *, overwrite: bool = False, keep_others: bool = True) -> Iterator[Path]:
    """Yield a fresh staging folder; on success the outputs appear in ``path`` all at once.

    Used by the CLIs that write several outputs to one folder. While the block runs, ``path`` is
    locked (:func:`folder_lock`: a second writer is refused). On success the staging folder gets
    hard links to the files of ``path`` it does not replace and is *exchanged* with ``path`` in one
    ``renameat2(RENAME_EXCHANGE)``: a process killed at any moment leaves either the complete old
    folder or the complete new one. Where the exchange is not available (not Linux, a filesystem
    without it, or ``path`` holding subfolders) each file is renamed into place in turn (each file
    whole, the set not). A failure, or an interruption, leaves ``path`` as it was; staging folders
    of killed runs are removed by the next run. A file inside ``path`` is only replaced when
    ``overwrite`` is true. ``keep_others=False`` makes the new folder hold only the files
    written into the staging folder (a batch item redone from scratch).
    """
    import shutil

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"--out {path} is a file; give a folder")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"cannot write into {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK) or (path.is_dir() and not os.access(path, os.W_OK)):
        raise InputError(f"cannot write into {path}: the folder is not writable")
    with folder_lock(path):
        for stale in parent.glob(f".{path.name}.staging.*"):  # left by a killed run (we hold the lock)
            shutil.rmtree(stale, ignore_errors=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.staging.", dir=parent))
        _IN_FLIGHT.add(staging)
        try:
            try:
                yield staging
            except OSError as exc:
                raise _write_failed(path, exc) from None
            names = [p.name for p in staging.iterdir()]
            if not overwrite and path.exists():
                clashes = [n for n in names if (path / n).exists()]
                if clashes:
                    raise InputError(f"{path / clashes[0]} already exists; pass --force to replace it")
            if not path.exists():
                os.chmod(staging, 0o777 & ~_umask())  # mkdtemp made it 0700: a new folder's usual mode
                os.rename(staging, path)
                return
            kept = [p for p in path.iterdir() if p.name not in names] if keep_others else []
            swapped = False
            if all(p.is_file() and not p.is_symlink() for p in kept):
                for p in kept:
                    try:
                        os.link(p, staging / p.name)
                    except OSError:
                        shutil.copy2(p, staging / p.name)
                os.chmod(staging, path.stat().st_mode & 0o7777)
                swapped = _exchange(staging, path)  # staging now holds the old folder
            if not swapped:
                if not keep_others:
                    for p in path.iterdir():
                        if p.name not in names:
                            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
                for name in names:
                    os.replace(staging / name, path / name)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
            _IN_FLIGHT.discard(staging)
