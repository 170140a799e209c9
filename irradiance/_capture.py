"""What C and C++ libraries print, caught into sonda's error messages instead of the terminal (#15).

OpenEXR reports a damaged file on stderr (and its Python binding a warning on stdout) before the
binding raises or returns partial data; LibRaw prints ``FILE: Unexpected end of file`` and carries on
with a half-decoded mosaic. Those lines belong in sonda's one ``error:`` message.

:func:`library_output` points file descriptors 1 and 2 (and Python's ``sys.stdout``/``sys.stderr``)
at a temporary file for the duration of a block, and gives the block what was printed meanwhile.
Descriptors are process-wide, so the capture is shared and counted: the first block to enter
redirects, the last to leave restores, and each block reads back the bytes written between its own
entry and exit. :func:`irradiance.load_stack` decodes images on several threads at once, and a
per-block ``dup2`` there would leave the terminal pointing at a closed file.
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import tempfile
import threading

__all__ = ["Said", "library_output", "library_says"]

#: how much of what a library printed is kept (its first lines say what went wrong)
KEEP_BYTES = 4096


class Said:
    """What a library printed during a :func:`library_output` block: ``text`` (set when the block ends)."""

    text = ""


_lock = threading.Lock()
_depth = 0
_sink = None            # the temporary file that descriptors 1 and 2 point at while _depth > 0
_saved_fds: list[int] = []
_python_sink: io.StringIO | None = None
_saved_streams: tuple = ()


def _flush_c_streams() -> None:
    """C++ iostreams write through C stdio, whose buffers Python does not flush."""
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # no C library to call: nothing buffered there to lose
        pass


def _enter() -> tuple[int, int]:
    global _depth, _sink, _saved_fds, _python_sink, _saved_streams
    with _lock:
        if _depth == 0:
            for stream in (sys.stdout, sys.stderr):
                stream.flush()
            saved = [os.dup(1), os.dup(2)]
            _sink = tempfile.TemporaryFile()
            _saved_fds = saved
            for fd in (1, 2):
                os.dup2(_sink.fileno(), fd)
            _python_sink = io.StringIO()
            _saved_streams = (sys.stdout, sys.stderr)
            sys.stdout = sys.stderr = _python_sink
        _depth += 1
        _flush_c_streams()
        return os.lseek(_sink.fileno(), 0, os.SEEK_CUR), len(_python_sink.getvalue())


def _leave(start: int, python_start: int) -> str:
    global _depth, _sink, _python_sink
    with _lock:
        _flush_c_streams()
        end = os.lseek(_sink.fileno(), 0, os.SEEK_CUR)
        printed = os.pread(_sink.fileno(), min(end - start, KEEP_BYTES), start) if end > start else b""
        python_text = _python_sink.getvalue()[python_start:python_start + KEEP_BYTES]
        _depth -= 1
        if _depth == 0:
            sys.stdout, sys.stderr = _saved_streams
            for fd, keep in zip((1, 2), _saved_fds):
                os.dup2(keep, fd)
                os.close(keep)
            _sink.close()
            _sink = _python_sink = None
    return (printed.decode("utf-8", "replace") + "\n" + python_text).strip()


@contextlib.contextmanager
def library_output():
    """Catch what the block's libraries print on descriptors 1 and 2 into the yielded :class:`Said`."""
    said = Said()
    try:
        start = _enter()
    except (OSError, ValueError, AttributeError):  # no real descriptors (an embedded interpreter)
        yield said
        return
    try:
        yield said
    finally:
        said.text = _leave(*start)


def library_says(err, said: Said) -> str:
    """The exception's text and the first three lines the library printed, joined for one message."""
    lines = [ln.strip() for ln in said.text.splitlines() if ln.strip()]
    parts = ([str(err)] if err is not None and str(err) else []) + lines[:3]
    return "; ".join(dict.fromkeys(parts)) or "no detail given"
