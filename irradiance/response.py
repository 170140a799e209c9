"""Camera response curves: :class:`Response`, the EMoR basis and the DoRF database.

A response is stored the way Debevec & Malik (1997) solve for it: the log
inverse response ``g(z) = ln(E·Δt)`` sampled at every code value
``z = 0 … 2**bit_depth − 1``, one column per channel (``log_exposure``,
shape ``(levels, C)``, float64). Unless told otherwise curves are pinned by
``g(z_mid) = 0`` with ``z_mid = levels // 2`` (code 128 for 8 bits, the
anchor of Debevec & Malik's ``gsolve``).

Public names:

- :class:`Response`: the curve, its model and parameters, JSON round trip
  (:meth:`Response.save`, :meth:`Response.load`), application
  (:meth:`Response.inverse`, :meth:`Response.forward`, :meth:`Response.exposure`)
  and constructors (:meth:`Response.linear`, :meth:`Response.gamma`,
  :meth:`Response.srgb`, :meth:`Response.emor`, :meth:`Response.polynomial`,
  :meth:`Response.from_curve`).
- :func:`emor_basis`: the Empirical Model of Response of Grossberg & Nayar
  (2004), ``f = f0 + Σ c_k h_k`` on 1024 irradiance samples.
- :func:`dorf_curves`, :func:`load_dorf`: the 201 measured curves of the DoRF
  database (Grossberg & Nayar 2003, "What is the space of camera response
  functions?").

Normalised curves and their end codes
-------------------------------------
Every constructor starts from a normalised curve: irradiance ``x ∈ [0, 1]``
and brightness ``b = z / (levels − 1) ∈ [0, 1]``, ``b = f(x)``. It inverts the
curve at each code, ``x(z) = f⁻¹(z / (levels − 1))``, and stores
``g(z) = ln x(z) − ln x(z_anchor)``. A curve through the origin has
``x(0) = 0`` and ``ln 0 = −∞``; code 0 stands for every exposure below half a
code, so it is given the irradiance at **half a code**,
``x(0) := f⁻¹(0.5 / (levels − 1))`` (the upper edge of its quantisation bin).
Any other code whose irradiance is still not positive (a curve flat at 0) gets
the smallest positive irradiance of the curve. ``g`` is therefore finite
everywhere, which :class:`Response` enforces.

References:
    P. E. Debevec, J. Malik. Recovering high dynamic range radiance maps from
    photographs. SIGGRAPH 1997.
    M. D. Grossberg, S. K. Nayar. Modeling the space of camera response
    functions. IEEE TPAMI 26(10), 2004 (EMoR).
    M. D. Grossberg, S. K. Nayar. What is the space of camera response
    functions? CVPR 2003 (DoRF).
    T. Mitsunaga, S. K. Nayar. Radiometric self calibration. CVPR 1999.
    IEC 61966-2-1:1999, sRGB transfer function.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ._atomic import atomic_output
from ._data import PACKAGE_DATA, sample_data
from ._errors import InputError

__all__ = ["Response", "emor_basis", "dorf_curves", "load_dorf", "SCHEMA", "SCHEMA_VERSION"]

SCHEMA = "sonda.response"
SCHEMA_VERSION = 1


# ----------------------------------------------------------------------------
# JSON helpers
# ----------------------------------------------------------------------------
def _jsonable(value: Any, where: str, *, finite: bool) -> Any:
    """Convert NumPy values, tuples and nested containers to plain JSON types.

    Non-finite floats raise :class:`InputError` when ``finite`` is true, else
    they become ``None`` (JSON has no NaN/Inf; diagnostics may hold an infinite
    condition number and must still be saved).
    """
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise InputError(f"{where}: keys must be strings; got {k!r}")
            out[k] = _jsonable(v, f"{where}.{k}", finite=finite)
        return out
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, f"{where}[{i}]", finite=finite) for i, v in enumerate(value)]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist(), where, finite=finite)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if not math.isfinite(v):
            if finite:
                raise InputError(f"{where} is {v}; parameters must be finite numbers")
            return None
        return v
    if value is None or isinstance(value, str):
        return value
    if hasattr(value, "__array__"):  # jax arrays and the like
        return _jsonable(np.asarray(value), where, finite=finite)
    raise InputError(
        f"{where} holds a {type(value).__name__}, which JSON cannot store; "
        "use numbers, strings, lists and dicts"
    )


def _default_channels(count: int) -> tuple[str, ...]:
    return ("R", "G", "B") if count == 3 else tuple(f"C{i}" for i in range(count))


def _resolve_channels(channels: int | Sequence[str] | None, default_count: int = 3) -> tuple[str, ...]:
    if channels is None:
        return _default_channels(default_count)
    if isinstance(channels, (int, np.integer)):
        if channels < 1:
            raise InputError(f"channels={channels}; give a positive channel count or names")
        return _default_channels(int(channels))
    names = tuple(str(c) for c in channels)
    if not names:
        raise InputError("channels is empty; give a channel count or names such as ('R', 'G', 'B')")
    return names


def _check_bit_depth(bit_depth: Any) -> int:
    if isinstance(bit_depth, bool) or not isinstance(bit_depth, (int, np.integer)):
        raise InputError(f"bit_depth must be an integer 1..16; got {bit_depth!r}")
    if not 1 <= int(bit_depth) <= 16:
        raise InputError(f"bit_depth={bit_depth} is out of range; give 1..16 bits")
    return int(bit_depth)


# ----------------------------------------------------------------------------
# Curve inversion helpers
# ----------------------------------------------------------------------------
def _monotone_envelope(curve: np.ndarray) -> np.ndarray:
    """Running maximum along axis 0: the smallest non-decreasing curve ≥ ``curve``."""
    return np.maximum.accumulate(curve, axis=0)


def _invert_monotone(x_nodes: np.ndarray, y_nodes: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Invert ``y = f(x)`` given by non-decreasing nodes, at the values ``y``.

    Flat runs of ``y_nodes`` (several x with the same y) are collapsed to the
    midpoint of their x range, so the inverse is a function; ``y`` outside the
    node range is clamped to the end nodes.
    """
    uniq, first, counts = np.unique(y_nodes, return_index=True, return_counts=True)
    x_mid = 0.5 * (x_nodes[first] + x_nodes[first + counts - 1])
    if uniq.size == 1:
        return np.full(np.shape(y), x_mid[0], dtype=np.float64)
    return np.interp(y, uniq, x_mid)


def _log_exposure_from_irradiance(x: np.ndarray, z_anchor: int | None, where: str) -> np.ndarray:
    """``g = ln x − ln x(z_anchor)`` per channel, with non-positive x floored (see module doc)."""
    x = np.array(x, dtype=np.float64)
    for c in range(x.shape[1]):
        col = x[:, c]
        positive = col[col > 0]
        if positive.size == 0:
            raise InputError(f"{where}: the curve's irradiance is never positive; it cannot be inverted")
        col[col <= 0] = positive.min()
    g = np.log(x)
    if z_anchor is not None:
        g = g - g[z_anchor]
    return g


def _anchor_code(anchor: int | str | None, levels: int) -> int | None:
    if anchor is None:
        return None
    if isinstance(anchor, str):
        if anchor != "mid":
            raise InputError(f"anchor={anchor!r}; use 'mid', a code value, or None")
        return levels // 2
    if isinstance(anchor, bool) or not isinstance(anchor, (int, np.integer)) or not 0 <= anchor < levels:
        raise InputError(f"anchor={anchor!r}; give a code value 0..{levels - 1}, 'mid' or None")
    return int(anchor)


def _brightness_codes(levels: int) -> np.ndarray:
    """Normalised brightness of each code, with code 0 moved to half a code (module doc)."""
    b = np.arange(levels, dtype=np.float64) / (levels - 1)
    b[0] = 0.5 / (levels - 1)
    return b


# ----------------------------------------------------------------------------
# EMoR and DoRF data
# ----------------------------------------------------------------------------
@functools.lru_cache(maxsize=4)
def _parse_emor(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parse an EMoR text file: 27 blocks ``E =``, ``f0 =``, ``h(1)=`` … ``h(25)=`` of 1024 numbers."""
    blocks: dict[str, list[float]] = {}
    current = None
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise InputError(f"cannot read EMoR basis {path}: {exc}") from None
    for line in text.splitlines():
        line = line.strip()
        if not line:
            continue
        if "=" in line:
            current = line.split("=")[0].strip()
            blocks[current] = []
            rest = line.split("=", 1)[1].split()
            line = " ".join(rest)
            if not line:
                continue
        if current is None:
            raise InputError(f"{path}: numbers before the first block header")
        try:
            blocks[current].extend(float(v) for v in line.split())
        except ValueError:
            raise InputError(f"{path}: block {current!r} holds a non-number: {line[:40]!r}") from None
    names = ["E", "f0"] + [f"h({k})" for k in range(1, 26)]
    for name in names:
        if name not in blocks or len(blocks[name]) != 1024:
            got = len(blocks.get(name, []))
            raise InputError(f"{path}: block {name!r} must hold 1024 numbers; found {got}")
    e = np.array(blocks["E"])
    f0 = np.array(blocks["f0"])
    h = np.array([blocks[f"h({k})"] for k in range(1, 26)])
    for a in (e, f0, h):
        a.setflags(write=False)
    return e, f0, h


def emor_basis(k: int = 25, path: str | os.PathLike | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The EMoR basis of Grossberg & Nayar (2004): ``f(E) = f0(E) + Σ_{k} c_k h_k(E)``.

    Args:
        k: number of basis functions (0..25).
        path: an EMoR text file; defaults to the bundled ``irradiance/data/emor.txt``.

    Returns:
        ``(E, f0, H)``: irradiance grid ``E`` (1024,) uniform on [0, 1], mean
        curve ``f0`` (1024,) of normalised brightness, and ``H`` (k, 1024) the
        first ``k`` principal components. Read-only NumPy constants, parsed once
        and cached.
    """
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k <= 25:
        raise InputError(f"k={k!r}; the EMoR basis has 0..25 components")
    e, f0, h = _parse_emor(str(path) if path is not None else str(PACKAGE_DATA / "emor.txt"))
    return e, f0, h[: int(k)]


def dorf_curves(path: str | os.PathLike | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The 201 measured curves of DoRF (Grossberg & Nayar 2003) as arrays.

    Args:
        path: ``201_CRF_data.mat``; defaults to the sample data
            ``data/crf/dorf/201_CRF_data.mat``.

    Returns:
        ``(I, B)``, each (201, 1024) float64: normalised irradiance and the
        brightness ``B = f(I)`` the camera/film records, both in [0, 1].
        Read once per file and cached (read-only arrays).
    """
    path = Path(path) if path is not None else sample_data("crf", "dorf", "201_CRF_data.mat")
    return _read_dorf(str(path.resolve()))


@functools.lru_cache(maxsize=4)
def _read_dorf(path: str) -> tuple[np.ndarray, np.ndarray]:
    import scipy.io

    try:
        mat = scipy.io.loadmat(path)
    except (OSError, ValueError, TypeError) as exc:
        raise InputError(f"cannot read DoRF file {path}: {exc}; give 201_CRF_data.mat") from None
    for key in ("I", "B"):
        if key not in mat:
            raise InputError(f"{path}: no variable {key!r}; expected DoRF's 201_CRF_data.mat with I and B")
    irradiance = np.asarray(mat["I"], dtype=np.float64)
    brightness = np.asarray(mat["B"], dtype=np.float64)
    if irradiance.shape != brightness.shape or irradiance.ndim != 2:
        raise InputError(f"{path}: I {irradiance.shape} and B {brightness.shape} must be equal 2-D arrays")
    for a in (irradiance, brightness):
        a.setflags(write=False)
    return irradiance, brightness


def load_dorf(path: str | os.PathLike | None = None, *, bit_depth: int = 8,
              channels: int | Sequence[str] = 3, anchor: int | str | None = "mid") -> list["Response"]:
    """The DoRF database as :class:`Response` objects (model ``"dorf"``).

    Each measured curve is monochrome; it is used for every channel.
    ``parameters`` holds ``{"index": i}`` (row of the .mat file).
    """
    irradiance, brightness = dorf_curves(path)
    return [
        Response.from_curve(irradiance[i], brightness[i], bit_depth=bit_depth, channels=channels,
                            anchor=anchor, model="dorf", parameters={"index": i})
        for i in range(irradiance.shape[0])
    ]


# ----------------------------------------------------------------------------
# Response
# ----------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class Response:
    """A camera response as its log inverse ``g(z) = ln(E·Δt)`` at every code value.

    Attributes:
        log_exposure: ``(levels, C)`` float64, ``g(z)`` for ``z = 0 … 2**bit_depth − 1``
            in natural-log units of exposure (relative, ``g(z_mid) = 0`` unless
            calibrated otherwise). Must be finite; it need not be monotone
            (measured and recovered curves may wiggle). A 1-D array is one channel.
            Stored as a read-only copy.
        bit_depth: bits per code value; ``levels = 2**bit_depth`` rows.
        channels: channel names (``("R", "G", "B")`` for three columns).
        model: how the curve was made: ``"debevec"``, ``"gamma"``, ``"srgb"``,
            ``"linear"``, ``"emor"``, ``"polynomial"``, ``"dorf"``, ``"measured"``,
            ``"tabulated"`` …
        parameters: the model's parameters (JSON types; NumPy values are
            converted; must be finite).
        smoothness: the λ a recovered curve was solved with, else None.
        diagnostics: free-form results (residuals, timings …); NumPy values are
            converted, non-finite floats become None.

    Equality (``==``) compares every field exactly.
    """

    log_exposure: np.ndarray
    bit_depth: int
    channels: tuple[str, ...] | None = None
    model: str = "tabulated"
    parameters: dict = dataclasses.field(default_factory=dict)
    smoothness: float | None = None
    diagnostics: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        bit_depth = _check_bit_depth(self.bit_depth)
        levels = 1 << bit_depth
        g = np.array(self.log_exposure, dtype=np.float64)  # always a private copy
        if g.ndim == 1:
            g = g[:, None]
        if g.ndim != 2 or g.shape[0] != levels:
            raise InputError(
                f"log_exposure has shape {np.shape(self.log_exposure)}; a {bit_depth}-bit response "
                f"needs ({levels}, C): one value g(z) per code value and channel"
            )
        if not np.all(np.isfinite(g)):
            bad = np.argwhere(~np.isfinite(g))[0]
            raise InputError(
                f"log_exposure is not finite at code {bad[0]}, channel {bad[1]}; every code needs a "
                "finite ln(E·Δt) (floor the end codes, e.g. at half a code)"
            )
        g.setflags(write=False)
        channels = _resolve_channels(self.channels, g.shape[1])
        if len(channels) != g.shape[1]:
            raise InputError(f"channels names {len(channels)} channels but log_exposure has {g.shape[1]} columns")
        if not isinstance(self.model, str) or not self.model:
            raise InputError(f"model must be a non-empty string; got {self.model!r}")
        if not isinstance(self.parameters, dict):
            raise InputError(f"parameters must be a dict; got {type(self.parameters).__name__}")
        if not isinstance(self.diagnostics, dict):
            raise InputError(f"diagnostics must be a dict; got {type(self.diagnostics).__name__}")
        parameters = _jsonable(self.parameters, "parameters", finite=True)
        diagnostics = _jsonable(self.diagnostics, "diagnostics", finite=False)
        smoothness = self.smoothness
        if smoothness is not None:
            smoothness = float(smoothness)
            if not math.isfinite(smoothness) or smoothness < 0:
                raise InputError(f"smoothness={self.smoothness}; give a finite λ ≥ 0 or None")
        for name, value in dict(log_exposure=g, bit_depth=bit_depth, channels=channels,
                                parameters=parameters, diagnostics=diagnostics,
                                smoothness=smoothness).items():
            object.__setattr__(self, name, value)

    # Views --------------------------------------------------------------------
    @property
    def levels(self) -> int:
        """Number of code values, ``2**bit_depth``."""
        return 1 << self.bit_depth

    @property
    def channel_count(self) -> int:
        return int(self.log_exposure.shape[1])

    @property
    def z_mid(self) -> int:
        """The middle code ``levels // 2`` where curves are pinned (``g(z_mid) = 0``)."""
        return self.levels // 2

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Response):
            return NotImplemented
        return (self.bit_depth == other.bit_depth and self.channels == other.channels
                and self.model == other.model and self.parameters == other.parameters
                and self.smoothness == other.smoothness and self.diagnostics == other.diagnostics
                and np.array_equal(self.log_exposure, other.log_exposure))

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        g = self.log_exposure
        return (f"Response({self.model}, {self.bit_depth}-bit, channels={self.channels}, "
                f"g ∈ [{g.min():.3g}, {g.max():.3g}])")

    # Application --------------------------------------------------------------
    def _columns_for(self, shape: tuple[int, ...], what: str) -> int | None:
        """Last-axis length of ``shape`` matched to the channels: C, or None for one shared curve."""
        c = self.channel_count
        if len(shape) >= 1 and shape[-1] == c:
            return c
        if c == 1:
            return None
        raise InputError(
            f"{what} has shape {shape}; its last axis must hold the response's {c} channels {self.channels}"
        )

    def inverse(self, codes: np.ndarray) -> np.ndarray:
        """``g(Z) = ln(E·Δt)`` of code values ``Z``.

        Args:
            codes: ``(..., C)`` code values (the last axis the channels; any shape
                for a one-channel response). Integer codes are looked up exactly
                (they must lie in ``0 … levels − 1``); float codes are linearly
                interpolated between neighbouring codes and clamped to the range.

        Returns:
            float64 array of the same shape: log exposure in natural-log units.
        """
        z = np.asarray(codes)
        cols = self._columns_for(z.shape, "codes")
        g = self.log_exposure
        if z.dtype.kind in "ui":
            if z.size and (z.min() < 0 or z.max() >= self.levels):
                raise InputError(
                    f"codes span {int(z.min())}..{int(z.max())}; a {self.bit_depth}-bit response "
                    f"takes 0..{self.levels - 1}"
                )
            if cols is None:
                return g[:, 0][z]
            return g[z, np.arange(cols)]
        if z.dtype.kind != "f":
            raise InputError(f"codes must be integers or floats; got {z.dtype}")
        if not np.all(np.isfinite(z)):
            raise InputError("codes hold NaN or Inf; give finite code values")
        grid = np.arange(self.levels, dtype=np.float64)
        if cols is None:
            return np.interp(z, grid, g[:, 0])
        out = np.empty(z.shape, dtype=np.float64)
        for c in range(cols):
            out[..., c] = np.interp(z[..., c], grid, g[:, c])
        return out

    def forward(self, log_exposure: np.ndarray) -> np.ndarray:
        """Float code values ``z = f(ln(E·Δt))``: the response applied forwards.

        The inverse of :meth:`inverse` by linear interpolation of the curve's
        nodes ``(g(z), z)``, so ``forward(inverse(z)) == z`` at every code of a
        strictly increasing curve. A curve that is not monotone is replaced by
        its monotone envelope, the running maximum ``max_{z' ≤ z} g(z')``;
        where that is flat (several codes of one exposure) the middle of the
        flat run is returned. Log exposures below ``g(0)`` give code 0, above
        ``g(levels − 1)`` code ``levels − 1`` (clipping, as a sensor does);
        ``−inf`` (zero exposure) gives 0. NaN raises :class:`InputError`.

        Args:
            log_exposure: ``(..., C)`` ln(E·Δt) (last axis the channels; any
                shape for a one-channel response).

        Returns:
            float64 codes in ``[0, levels − 1]``, same shape. Round them to
            quantise.
        """
        x = np.asarray(log_exposure, dtype=np.float64)
        if np.any(np.isnan(x)) or np.any(x == np.inf):
            raise InputError("log_exposure holds NaN or +Inf; give finite ln(E·Δt) (−inf for zero exposure)")
        cols = self._columns_for(x.shape, "log_exposure")
        env = _monotone_envelope(self.log_exposure)
        grid = np.arange(self.levels, dtype=np.float64)
        if cols is None:
            return _invert_monotone(grid, env[:, 0], x)
        out = np.empty(x.shape, dtype=np.float64)
        for c in range(cols):
            out[..., c] = _invert_monotone(grid, env[:, c], x[..., c])
        return out

    def exposure(self, codes: np.ndarray, time: float | np.ndarray = 1.0) -> np.ndarray:
        """Irradiance ``E = exp(g(Z)) / Δt`` (relative units) of codes taken with exposure ``time`` seconds."""
        t = np.asarray(time, dtype=np.float64)
        if not np.all(np.isfinite(t)) or np.any(t <= 0):
            raise InputError(f"time must be positive seconds; got {time!r}")
        return np.exp(self.inverse(codes)) / t

    # JSON ---------------------------------------------------------------------
    def to_dict(self) -> dict:
        """The JSON document (plain Python types). Schema, version 1::

            {"schema": "sonda.response", "version": 1,
             "model": str, "parameters": {...}, "bit_depth": int,
             "channels": [str, ...], "smoothness": float | null,
             "g": [[g(0), …, g(levels−1)] per channel, in channel order],
             "diagnostics": {...}}

        ``g`` holds float64 values written with Python's shortest round-trip
        repr, so a save/load round trip is exact.
        """
        return {
            "schema": SCHEMA,
            "version": SCHEMA_VERSION,
            "model": self.model,
            "parameters": self.parameters,
            "bit_depth": self.bit_depth,
            "channels": list(self.channels),
            "smoothness": self.smoothness,
            "g": self.log_exposure.T.tolist(),
            "diagnostics": self.diagnostics,
        }

    @classmethod
    def from_dict(cls, doc: Any, *, source: str = "response") -> "Response":
        """Rebuild a response from :meth:`to_dict`'s document; errors name ``source`` and the key."""
        if not isinstance(doc, dict):
            raise InputError(f"{source}: expected a JSON object with a response; got {type(doc).__name__}")
        if doc.get("schema") != SCHEMA:
            raise InputError(f"{source}: key 'schema' is {doc.get('schema')!r}; expected {SCHEMA!r} "
                             "(is this a sonda response.json?)")
        if doc.get("version") != SCHEMA_VERSION:
            raise InputError(f"{source}: key 'version' is {doc.get('version')!r}; this sonda reads "
                             f"version {SCHEMA_VERSION}")
        for key in ("model", "bit_depth", "channels", "g"):
            if key not in doc:
                raise InputError(f"{source}: missing key {key!r}")
        bit_depth = doc["bit_depth"]
        if isinstance(bit_depth, bool) or not isinstance(bit_depth, int) or not 1 <= bit_depth <= 16:
            raise InputError(f"{source}: key 'bit_depth' is {bit_depth!r}; expected an integer 1..16")
        channels = doc["channels"]
        if not isinstance(channels, list) or not channels or not all(isinstance(c, str) for c in channels):
            raise InputError(f"{source}: key 'channels' must be a non-empty list of names")
        g = doc["g"]
        levels = 1 << bit_depth
        if (not isinstance(g, list) or len(g) != len(channels)
                or not all(isinstance(col, list) and len(col) == levels for col in g)):
            raise InputError(f"{source}: key 'g' must hold {len(channels)} lists (one per channel) of "
                             f"{levels} numbers for bit_depth {bit_depth}")
        try:
            arr = np.array(g, dtype=np.float64).T
        except (TypeError, ValueError):
            raise InputError(f"{source}: key 'g' holds values that are not numbers") from None
        if not np.all(np.isfinite(arr)):
            raise InputError(f"{source}: key 'g' holds non-finite values")
        for key, kind in (("parameters", dict), ("diagnostics", dict)):
            if not isinstance(doc.get(key, {}), kind):
                raise InputError(f"{source}: key {key!r} must be a JSON object")
        smoothness = doc.get("smoothness")
        if smoothness is not None and (isinstance(smoothness, bool) or not isinstance(smoothness, (int, float))):
            raise InputError(f"{source}: key 'smoothness' must be a number or null; got {smoothness!r}")
        try:
            return cls(arr, bit_depth, tuple(channels), doc["model"], doc.get("parameters", {}),
                       smoothness, doc.get("diagnostics", {}))
        except InputError as exc:
            raise InputError(f"{source}: {exc}") from None

    def to_json(self, **kwargs: Any) -> str:
        return json.dumps(self.to_dict(), allow_nan=False, **kwargs)

    def save(self, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
        """Write the JSON document (:meth:`to_dict`) to ``path`` atomically; return the path."""
        text = self.to_json(indent=1)
        with atomic_output(path, overwrite=overwrite) as tmp:
            tmp.write_text(text + "\n")
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Response":
        """Read a response saved by :meth:`save`. Bad JSON or keys → :class:`InputError` naming the file."""
        from ._errors import read_json_file

        path = Path(path)
        doc = read_json_file(path, what="response", hint="give a response.json written by sonda")
        return cls.from_dict(doc, source=str(path))

    # Constructors ---------------------------------------------------------------
    @classmethod
    def _from_inverse(cls, irradiance_of_brightness, bit_depth: int, channels, anchor, model: str,
                      parameters: dict, where: str) -> "Response":
        """Build from a function ``b ↦ x`` (normalised brightness → irradiance), per channel."""
        bit_depth = _check_bit_depth(bit_depth)
        levels = 1 << bit_depth
        names = _resolve_channels(channels)
        b = _brightness_codes(levels)
        x = np.asarray(irradiance_of_brightness(b), dtype=np.float64)
        if x.ndim == 1:
            x = np.repeat(x[:, None], len(names), axis=1)
        if x.shape != (levels, len(names)):
            raise InputError(f"{where}: the curve has {x.shape[1]} channels, channels names {len(names)}")
        if not np.all(np.isfinite(x)):
            raise InputError(f"{where}: the curve is not finite; check its parameters")
        g = _log_exposure_from_irradiance(x, _anchor_code(anchor, levels), where)
        return cls(g, bit_depth, names, model, parameters)

    @classmethod
    def linear(cls, bit_depth: int = 8, channels: int | Sequence[str] = 3, *,
               anchor: int | str | None = "mid") -> "Response":
        """A linear sensor: ``b = x``, ``g(z) = ln(z / (levels − 1))`` (code 0 at half a code)."""
        return cls._from_inverse(lambda b: b, bit_depth, channels, anchor, "linear", {}, "Response.linear")

    @classmethod
    def gamma(cls, gamma: float = 2.2, bit_depth: int = 8, channels: int | Sequence[str] = 3, *,
              anchor: int | str | None = "mid") -> "Response":
        """A power law ``b = x^(1/γ)``, i.e. ``g(z) = γ · ln(z / (levels − 1))`` before anchoring.

        ``gamma`` is the display/decoding exponent (2.2 for a typical camera JPEG);
        code 0 sits at half a code.
        """
        gamma = float(gamma)
        if not math.isfinite(gamma) or gamma <= 0:
            raise InputError(f"gamma={gamma}; give a positive finite exponent such as 2.2")
        return cls._from_inverse(lambda b: b ** gamma, bit_depth, channels, anchor, "gamma",
                                 {"gamma": gamma}, "Response.gamma")

    @classmethod
    def srgb(cls, bit_depth: int = 8, channels: int | Sequence[str] = 3, *,
             anchor: int | str | None = "mid") -> "Response":
        """The sRGB transfer of IEC 61966-2-1: decoding ``x = b / 12.92`` for ``b ≤ 0.04045``,
        else ``x = ((b + 0.055) / 1.055)^2.4`` (code 0 at half a code)."""
        def decode(b):
            return np.where(b <= 0.04045, b / 12.92, ((b + 0.055) / 1.055) ** 2.4)

        return cls._from_inverse(decode, bit_depth, channels, anchor, "srgb", {}, "Response.srgb")

    @classmethod
    def polynomial(cls, coefficients: Sequence[float] | np.ndarray, bit_depth: int = 8,
                   channels: int | Sequence[str] = 3, *, anchor: int | str | None = "mid") -> "Response":
        """Mitsunaga & Nayar (1999, Eq. 4) polynomial: ``x = Σ_n c_n b^n`` (normalised irradiance of
        normalised brightness).

        Args:
            coefficients: ``(N+1,)`` shared by all channels, or ``(C, N+1)``;
                ``c_0`` first. Mitsunaga & Nayar fix ``x(1) = 1``; this
                constructor does not require it (the anchor fixes the scale).
        """
        c = np.asarray(coefficients, dtype=np.float64)
        if c.ndim not in (1, 2) or c.shape[-1] < 1 or not np.all(np.isfinite(c)):
            raise InputError(f"coefficients has shape {c.shape}; give finite (N+1,) or (C, N+1) values")

        def inv(b):
            powers = b[:, None] ** np.arange(c.shape[-1])
            return powers @ c.T if c.ndim == 2 else powers @ c

        return cls._from_inverse(inv, bit_depth, channels, anchor, "polynomial",
                                 {"coefficients": c.tolist()}, "Response.polynomial")

    @classmethod
    def emor(cls, coefficients: Sequence[float] | np.ndarray = (), bit_depth: int = 8,
             channels: int | Sequence[str] = 3, *, anchor: int | str | None = "mid") -> "Response":
        """Grossberg & Nayar (2004, Eq. 8) EMoR: ``f = f0 + Σ_{k=1..K} c_k h_k`` on the 1024-point
        irradiance grid ``E ∈ [0, 1]``, inverted at every code by :meth:`from_curve`.

        Args:
            coefficients: ``(K,)`` shared by all channels or ``(C, K)``, K ≤ 25.
                Zero coefficients give the mean curve ``f0``. A curve that the
                coefficients make non-monotone is replaced by its monotone
                envelope, and brightness is clipped to [0, 1].
        """
        c = np.asarray(coefficients, dtype=np.float64)
        if c.ndim == 0 or c.ndim > 2 or c.shape[-1] > 25 or not np.all(np.isfinite(c)):
            raise InputError(f"coefficients has shape {c.shape}; give finite (K,) or (C, K) values, K ≤ 25")
        e, f0, h = emor_basis(c.shape[-1])
        brightness = f0 + c @ h  # (1024,) or (C, 1024)
        response = cls.from_curve(e, np.clip(brightness, 0.0, 1.0), bit_depth=bit_depth, channels=channels,
                                  anchor=anchor, model="emor", parameters={"coefficients": c.tolist()})
        return response

    @classmethod
    def from_curve(cls, irradiance: np.ndarray, brightness: np.ndarray, bit_depth: int = 8,
                   channels: int | Sequence[str] | None = None, *, anchor: int | str | None = "mid",
                   model: str = "measured", parameters: dict | None = None) -> "Response":
        """A measured curve ``B = f(I)``, both normalised to [0, 1], inverted at every code.

        ``g(z) = ln I(z / (levels − 1)) − ln I(z_anchor)``, where ``I(b)`` inverts
        the monotone envelope of ``B`` (running maximum) by linear interpolation;
        flat runs of ``B`` map to the middle of their irradiance range, code 0
        to half a code (module doc).

        Args:
            irradiance: ``(M,)`` or ``(C, M)`` normalised irradiance samples.
            brightness: same shape (or ``(C, M)`` over a shared ``(M,)``
                irradiance): normalised brightness at those samples.
            channels: count or names; defaults to 3 for a 1-D curve, else C.
        """
        i_arr = np.asarray(irradiance, dtype=np.float64)
        b_arr = np.asarray(brightness, dtype=np.float64)
        if b_arr.ndim == 1:
            b_arr = b_arr[None]
        if i_arr.ndim == 1:
            i_arr = np.broadcast_to(i_arr, b_arr.shape)
        if i_arr.shape != b_arr.shape or b_arr.ndim != 2 or b_arr.shape[1] < 2:
            raise InputError(f"irradiance {np.shape(irradiance)} and brightness {np.shape(brightness)} must "
                             "be matching (M,) or (C, M) curves with M ≥ 2 samples")
        for name, arr in (("irradiance", i_arr), ("brightness", b_arr)):
            if not np.all(np.isfinite(arr)):
                raise InputError(f"{name} holds NaN or Inf; give a finite measured curve")
            tol = 1e-6  # float32 files store 1.0 as exactly 1 but sums may overshoot by an ulp
            if arr.min() < -tol or arr.max() > 1 + tol:
                raise InputError(f"{name} spans [{arr.min():.4g}, {arr.max():.4g}]; normalise it to [0, 1]")
        if channels is None:
            channels = 3 if np.ndim(brightness) == 1 else b_arr.shape[0]
        names = _resolve_channels(channels)
        if b_arr.shape[0] not in (1, len(names)):
            raise InputError(f"brightness holds {b_arr.shape[0]} curves for {len(names)} channels")

        def inv(b):
            cols = []
            for k in range(b_arr.shape[0]):
                order = np.argsort(i_arr[k], kind="stable")
                env = _monotone_envelope(np.clip(b_arr[k][order], 0.0, 1.0))
                cols.append(_invert_monotone(np.clip(i_arr[k][order], 0.0, 1.0), env, b))
            x = np.stack(cols, axis=1)
            return np.repeat(x, len(names), axis=1) if x.shape[1] == 1 else x

        return cls._from_inverse(inv, bit_depth, names, anchor, model, dict(parameters or {}),
                                 "Response.from_curve")
