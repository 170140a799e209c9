"""Traced programs kept on disk (``jax.export``), so that a fresh process skips Python tracing.

JAX's persistent compilation cache keeps the *compiled* programs, but a new process still traces
each jitted function and lowers it to StableHLO to find its cache key: for a ``light`` call, about
1.8 s of its 2.9 s with a warm cache, 0.6 s of it in the light refinement alone (Optimistix's
Levenberg–Marquardt traced through the variable-projection residual). :func:`call` serialises
the traced program of a jitted function for the argument shapes it sees (``jax.export``) and, in
a later process, deserialises it instead of tracing.

The files are a cache of this machine's own work, never data: keyed by the function, the
argument shapes and dtypes, the x64 flag, and a fingerprint of this package's sources and of the
JAX stack's versions (:func:`fingerprint`), so an edit or an upgrade starts afresh. Because the
key holds the jaxlib version, the LAPACK custom calls that ``jax.export`` refuses by default (they
carry no cross-version guarantee) are safe here. Anything that goes wrong (an unreadable file, a
function that cannot be exported) falls back to the plain jitted call, and ``SONDA_TRACE_CACHE=0``
turns the cache off. Written atomically; a result is the same bytes either way (the exported
program is the jitted one's StableHLO).
"""

from __future__ import annotations

import functools
import hashlib
import os
import tempfile
from pathlib import Path

import numpy as np

#: LAPACK targets of the solves in the cached programs (QR in Optimistix's Levenberg–Marquardt,
#: Cholesky in the variable projection and lineax): same-machine use only (module doc).
_CUSTOM_CALLS = ("lapack_dgeqrf_ffi", "lapack_dorgqr_ffi", "lapack_dormqr_ffi", "lapack_dpotrf_ffi",
                 "lapack_dtrsm_ffi", "lapack_sgeqrf_ffi", "lapack_sorgqr_ffi", "lapack_sormqr_ffi",
                 "lapack_spotrf_ffi", "lapack_strsm_ffi")
_MEMORY: dict = {}
#: XLA options of the programs :func:`quick_jit` made, by function name (``call`` compiles their
#: exported programs with them too)
_OPTIONS: dict = {}
#: what :func:`quick_jit` asks XLA for: no LLVM optimisation passes
QUICK_COMPILE = {"xla_backend_optimization_level": 0}
#: What this process did, for tests and benchmarks: programs exported, loaded from disk, fallbacks.
STATS = {"exported": 0, "loaded": 0, "fallback": 0}


@functools.lru_cache(maxsize=1)
def fingerprint() -> str:
    """Hash of ``fitting``'s and ``irradiance``'s sources and of the JAX stack's versions."""
    from importlib import metadata

    h = hashlib.sha256()
    root = Path(__file__).resolve().parent.parent
    for package in ("fitting", "irradiance"):
        for path in sorted((root / package).rglob("*.py")):
            h.update(path.relative_to(root).as_posix().encode())
            h.update(path.read_bytes())
    for dist in ("jax", "jaxlib", "equinox", "lineax", "optimistix", "ml_dtypes"):
        try:
            h.update(f"{dist}={metadata.version(dist)}".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{dist}=none".encode())
    return h.hexdigest()[:32]


def _name(jitted) -> str:
    return f"{getattr(jitted, '__module__', '')}.{getattr(jitted, '__qualname__', repr(jitted))}"


def quick_jit(fn):
    """``jax.jit(fn)`` compiled without LLVM's optimisation passes (:data:`QUICK_COMPILE`), here and
    through :func:`call`.

    For programs that are costly to compile and cheap to run: a Levenberg–Marquardt loop of a few
    parameters whose steps are small solves. On the light-direction refinement the passes took 0.3 s
    of each new process's compile (1.5 → 1.2 s with the tracing) and saved no measurable run time
    (5–10 ms a fit either way); on the SH basis of 2048 normals they would cost 4.8 → 13 ms a call, so
    programs of bulk arithmetic keep them. Every caller gets the same program, so results never
    depend on who compiled it (the compilation cache keys hold the options).
    """
    import jax

    jitted = jax.jit(fn, compiler_options=QUICK_COMPILE)
    _OPTIONS[_name(jitted)] = QUICK_COMPILE
    return jitted


def _folder() -> Path:
    root = Path(os.environ.get("SONDA_CACHE") or Path.home() / ".cache" / "sonda")
    return root / "traced"


def _enabled() -> bool:
    return os.environ.get("SONDA_TRACE_CACHE", "1") not in ("0", "false", "no", "off")


def call(jitted, *args):
    """``jitted(*args)`` through the trace cache (module doc); ``jitted`` has no static arguments.

    ``args`` must already be JAX arrays of the dtypes the function is to see (``fitting.sh.to_device``).
    """
    if not _enabled():
        return jitted(*args)
    import jax

    name = _name(jitted)
    key = (name, bool(jax.config.jax_enable_x64),
           tuple((tuple(a.shape), str(a.dtype)) for a in args))
    exported = _MEMORY.get(key)
    if exported is None:
        exported = _load_or_export(jitted, key, args)
        if exported is None:
            STATS["fallback"] += 1
            return jitted(*args)
        options = _OPTIONS.get(name)
        # the exported program compiled as its function would be (quick_jit's options, if any)
        exported = exported.call if options is None else jax.jit(exported.call, compiler_options=options)
        _MEMORY[key] = exported
    return exported(*args)


def _load_or_export(jitted, key, args):
    from jax import export

    name = hashlib.sha256(repr((fingerprint(), key)).encode()).hexdigest()[:40]
    path = _folder() / f"{key[0].rsplit('.', 1)[-1]}-{name}.bin"
    try:
        blob = path.read_bytes()
    except OSError:
        blob = None
    if blob:
        try:
            exported = export.deserialize(bytearray(blob))
            STATS["loaded"] += 1
            return exported
        except Exception:  # noqa: BLE001 - a damaged cache file is replaced, never trusted
            pass
    try:
        checks = [export.DisabledSafetyCheck.custom_call(t) for t in _CUSTOM_CALLS]
        exported = export.export(jitted, disabled_checks=checks)(*args)
        blob = exported.serialize()
    except Exception:  # noqa: BLE001 - not exportable (or no flatbuffers): the plain call serves
        return None
    STATS["exported"] += 1
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)
    except OSError:  # a read-only or full cache folder: this process keeps its export in memory
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
    return exported
