"""Set-up of a batch worker process, importable before JAX starts (this package imports no JAX).

XLA reads its thread settings when its CPU client starts, at the first computation: a worker
process must set them before anything of ``fitting`` runs. One thread per worker makes N workers
use N cores without oversubscribing them, and keeps the results those of a one-thread run.
"""

from __future__ import annotations

import contextlib
import os
import signal
from typing import Sequence

#: The environment of a one-core worker (also what ``tests/test_determinism.py`` runs under).
ONE_THREAD_ENV = {
    "SONDA_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
}


@contextlib.contextmanager
def one_thread_environment():
    """While the block runs, :data:`ONE_THREAD_ENV` is this process's environment, so that the
    processes it starts inherit it from their first instruction: OpenBLAS sizes its thread pool
    when NumPy is imported, before any initializer could change it."""
    saved = {key: os.environ.get(key) for key in ONE_THREAD_ENV}
    os.environ.update(ONE_THREAD_ENV)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def init_worker(ignore_interrupt: bool = True, imports: Sequence[str] = ()) -> None:
    """``ProcessPoolExecutor`` initializer: one thread, Ctrl-C left to the parent, ``imports`` loaded.

    The terminal sends SIGINT to the whole process group; the parent stops handing out items
    and lets the workers finish the ones in flight, so a worker ignores it. ``imports``: the
    modules its tasks need (JAX and the fits: about 2 s), imported as the worker starts, so that
    the first item's timings are the fit's, not the imports'.
    """
    import atexit
    import importlib

    for key, value in ONE_THREAD_ENV.items():
        os.environ[key] = value
    if ignore_interrupt:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    # Registered before the imports, so it runs after their own exit handlers (atexit is last in, first out)
    atexit.register(_exit_without_teardown)
    for name in imports:
        try:
            importlib.import_module(name)
        except Exception:  # noqa: BLE001 - the first task imports it again and reports the error as its own
            pass


def _exit_without_teardown() -> None:
    """A worker's last exit handler: flush its output and end the process, skipping the interpreter's teardown.

    A worker exits once the pool has no more items for it: every result has been sent (the pool's result
    queue writes synchronously) and every item's files committed. What remains of a normal exit is
    tearing down JAX's and XLA's objects module by module: about 0.4 s, which the batch command waited
    for at its end (the pool joins its workers at exit), with one worker as with many.
    """
    import sys

    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError, AttributeError):  # closed or missing: nothing left to write
            pass
    os._exit(0)


#: glibc's ``mallopt`` parameters (``<malloc.h>``).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


def tune_allocator(mmap_threshold: int = 32 << 20, trim_threshold: int = 64 << 20) -> bool:
    """Keep freed memory for reuse in a worker that allocates the same large arrays item after item.

    Dask's nanny starts its workers with ``MALLOC_TRIM_THRESHOLD_=65536``
    (``distributed.nanny.pre-spawn-environ``). A fixed threshold turns off glibc's dynamic one,
    so every temporary of 128 KiB or more (a 1k probe's are megabytes) became a fresh ``mmap``,
    page-faulted in and unmapped again: a lighting fit took 0.20 s in a Dask worker against 0.12 s
    in a plain process (measured, one thread). Setting the thresholds to what the dynamic rule
    settles at for such arrays (mmap above 32 MiB, trim above 64 MiB) gives back 0.11 s, in the
    workers the batch starts and in ``dask worker`` processes on a cluster alike. True where the
    C library has ``mallopt`` (glibc) and took both settings.
    """
    import ctypes

    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # not glibc (musl, macOS, Windows): nothing to tune
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, mmap_threshold)) and bool(mallopt(_M_TRIM_THRESHOLD, trim_threshold))
