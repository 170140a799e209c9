"""What every sonda command line shares: one-line errors and subcommand modules.

``python -m fitting`` and ``python -m render`` are dispatchers over subcommand
modules (``_cli_*.py``), each exposing ``add_parser(subparsers)`` that registers
its arguments and sets ``func``. A user mistake — :class:`InputError`, an
argparse usage error, or an operating-system error such as a permission
denied — prints one ``error: …`` line on stderr and exits with status 2, with no
traceback. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import Sequence

from ._errors import InputError

USER_ERROR_STATUS = 2


class OneLineErrorParser(argparse.ArgumentParser):
    """argparse's own usage errors in the same ``error: …`` form, exit status 2."""

    def error(self, message: str):
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(USER_ERROR_STATUS)


def build_parser(prog: str, description: str, modules: Sequence[str]) -> argparse.ArgumentParser:
    parser = OneLineErrorParser(prog=prog, description=description)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineErrorParser)
    for name in modules:
        importlib.import_module(name).add_parser(sub)
    return parser


def enable_compilation_cache() -> None:
    """Keep XLA's compiled programs on disk, so a second run skips most compiles.

    JAX's persistent compilation cache, in ``$JAX_COMPILATION_CACHE_DIR`` if set,
    else ``$SONDA_CACHE/jax`` or ``~/.cache/sonda/jax``. The cache is keyed by the
    program and the JAX version, so it never changes a result. Every program is
    kept, however quick its compilation: a ``light`` call compiles some forty
    small ones (the SH basis per set of normals, array staging per shape), tens
    of milliseconds each, which the 0.2 s threshold of old left to every run.
    Measured on ``python -m fitting light`` (quarry 1k, ``--order auto --lights
    auto``, 2 cores): 7.4 s with an empty cache, 4.3 s with a warm one (5.2 s at
    the 0.2 s threshold); on 2026-12-23, after ``fitting.sh.basis_array`` (nine
    programs), 5.0–5.4 s empty and 2.9–3.3 s warm, where tracing and lowering
    the programs, which the cache cannot skip, take about 1.8 s.
    """
    import os
    from pathlib import Path

    import jax

    folder = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if not folder:
        root = Path(os.environ.get("SONDA_CACHE") or Path.home() / ".cache" / "sonda")
        folder = str(root / "jax")
    try:
        Path(folder).mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # a read-only home: run without the cache rather than fail
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


#: Seconds an interrupted command has to unwind (its ``finally`` blocks remove temporary outputs)
#: before the watchdog removes them itself and exits with status 130.
INTERRUPT_GRACE_S = 3.0


def _interrupt_handler(signum, frame):
    """SIGINT: raise KeyboardInterrupt as Python does, and arm a watchdog.

    Python delivers the exception at whatever bytecode runs next; when that is a garbage-collector
    callback (JAX registers one) the exception is printed as "Exception ignored" and dropped, and
    the command would run on. The watchdog makes Ctrl-C final either way: after
    :data:`INTERRUPT_GRACE_S` it removes the temporary outputs still in flight and exits.
    """
    import signal
    import threading

    if _in_gc_callback(frame):  # an exception here would be dropped: deliver the signal again shortly
        threading.Timer(0.02, signal.pthread_kill, (threading.main_thread().ident, signal.SIGINT)).start()
        return
    if not _INTERRUPT["armed"]:
        _INTERRUPT["armed"] = True
        threading.Thread(target=_interrupt_watchdog, name="sonda-interrupt", daemon=True).start()
    # One KeyboardInterrupt per command: a later SIGINT (a second Ctrl-C, or a re-delivery scheduled
    # above) raising again while the first unwinds, or after it is reported, would escape the report
    # and Python would end by the signal (status -2) instead of 130. The watchdog ends a stuck unwind.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    raise KeyboardInterrupt


def raised_by_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` was raised because of Ctrl-C: a KeyboardInterrupt that Python wrapped on its way up
    (a class body's ``__set_name__`` turns it into a RuntimeError, as when the SIGINT lands while
    equinox's modules load), found along the chain of causes and contexts."""
    seen = 0
    while exc is not None and seen < 32:
        if isinstance(exc, KeyboardInterrupt):
            return True
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return False


def _in_gc_callback(frame) -> bool:
    import gc

    codes = {getattr(cb, "__code__", None) for cb in gc.callbacks} - {None}
    depth = 0
    while frame is not None and depth < 64 and codes:
        if frame.f_code in codes:
            return True
        frame, depth = frame.f_back, depth + 1
    return False


def module_main(package: str) -> None:
    """``python -m <package>``: Ctrl-C handled from the first line, then ``<package>.cli.main()``."""
    try:
        install_interrupt_handler()
        code = importlib.import_module(f"{package}.cli").main()
    except KeyboardInterrupt:  # while the modules load, before the command's own handler
        print("error: interrupted", file=sys.stderr)
        code = 130
    except Exception as exc:
        if not raised_by_interrupt(exc):
            raise
        print("error: interrupted", file=sys.stderr)
        code = 130
    if code == 130:
        # Reported and unwinding: a SIGINT from now on is ignored (the handler ignores them once it has
        # raised), so none can meet the default handler that interpreter shutdown restores and end the
        # process by the signal instead of status 130. The watchdog still ends a shutdown that hangs.
        import signal

        signal.signal(signal.SIGINT, signal.SIG_IGN)
        _forget_interrupts_seen_by_exec()
    sys.exit(code)


def _forget_interrupts_seen_by_exec() -> None:
    """Clear CPython's record of a KeyboardInterrupt that went through ``exec`` of a string.

    ``exec(source)`` runs through CPython's ``run_eval_code_obj``, which notes a KeyboardInterrupt
    passing through it as unhandled (``_Py_UnhandledKeyboardInterrupt``), even when a caller catches
    it: after ``python -m`` returns, ``Py_RunMain`` then ends the process by SIGINT (status -2) instead
    of the 130 reported. Dataclasses, named tuples and scipy's array-API shim exec strings while
    modules load, so a Ctrl-C there (about one in six on ``calibrate``) hit it. The same function
    clears the record each time it starts: one string run to the end clears it.
    """
    exec("pass")  # noqa: S102 -- a constant: the point is the entry into run_eval_code_obj


def install_interrupt_handler() -> None:
    """Ctrl-C handling from the first line of ``python -m fitting`` / ``python -m render`` (module
    loading included): see :func:`_interrupt_handler`."""
    import signal

    signal.signal(signal.SIGINT, _interrupt_handler)


def _interrupt_watchdog():
    import os
    import time

    from ._atomic import discard_in_flight

    time.sleep(INTERRUPT_GRACE_S)
    discard_in_flight()
    if not _INTERRUPT["reported"]:
        print("error: interrupted", file=sys.stderr, flush=True)
    os._exit(130)


_INTERRUPT = {"armed": False, "reported": False}


def run(args: argparse.Namespace) -> int:
    """Call the chosen subcommand; turn user mistakes into one line and status 2.

    (Ctrl-C's watchdog is installed by :func:`module_main` only, in a ``python -m`` process: a
    Python session that calls ``main()`` keeps its own SIGINT handling.)
    """
    if getattr(args, "compiles", True):  # a command whose own process runs no JAX says compiles=False
        enable_compilation_cache()
    for name, value in vars(args).items():   # found by the reliability run: os calls raise ValueError on NUL
        values = value if isinstance(value, (list, tuple)) else [value]
        if any(isinstance(v, (str, os.PathLike)) and "\x00" in os.fspath(v) for v in values):
            print(f"error: --{name.replace('_', '-')} holds a NUL byte, which no file name or value can contain",
                  file=sys.stderr)
            return USER_ERROR_STATUS
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return USER_ERROR_STATUS
    except OSError as exc:  # e.g. permission denied, disk full: the user's environment, not a bug
        where = f" ({exc.filename})" if getattr(exc, "filename", None) and str(exc.filename) not in str(exc) else ""
        print(f"error: {exc}{where}", file=sys.stderr)
        return USER_ERROR_STATUS
    except KeyboardInterrupt:
        _INTERRUPT["reported"] = True
        print("error: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if not raised_by_interrupt(exc):
            raise
        _INTERRUPT["reported"] = True
        print("error: interrupted", file=sys.stderr)
        return 130
