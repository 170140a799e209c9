"""Curve bases over code values: per-code unknowns, linear hats and cubic B-splines.

A response ``g(z)`` over ``levels = 2**bit_depth`` codes is written as
``g(z) = Σ_k φ_k(z) c_k`` with ``K`` coefficients ``c``:

- ``"code"``: one unknown per code (``K = levels``, ``φ_k(z) = [z = k]``), the
  original Debevec & Malik (1997) parametrisation, used for 8-bit data;
- ``"linear"``: ``K`` knots evenly spaced over ``[0, levels − 1]``, piecewise
  linear interpolation (2 non-zero ``φ`` per code), ``c`` the knot values;
- ``"cubic"``: uniform cubic B-spline with ``K`` control points (4 non-zero
  ``φ`` per code), knots spaced ``h = (levels − 1)/(K − 3)`` and the first
  control point one spacing before code 0 (de Boor, *A Practical Guide to
  Splines*, 1978, ch. IX).

Spline knots are evenly spaced in a *warped code* ``x(z)`` (``Basis.warp``):
``"uniform"``: ``x = z``; ``"log"`` (the default above 8 bits):
``x(z) = (levels − 1) · ln(1 + z/z₀) / ln(1 + (levels − 1)/z₀)`` with
``z₀ = levels/4096``, so knots are spaced by a constant *ratio* of exposure
over the top twelve stops and evenly below ``z₀``. A linear sensor's
``g = ln z + c`` and a gamma curve's ``γ ln z`` are then nearly linear in
``x``: with 64 linear hats the best fit of ``ln z`` over the top eight stops
(``z ≥ levels/256``) is within 10⁻⁴ ln at 10–16 bits, against 0.2 ln for
uniform knots, which put one knot per 260 codes (at 14 bits) over the dark
codes where most pixels of a RAW frame lie. Measured
(``python -m experiments response``): DoRF curves at 10–16 bits 0.010–0.011
ln RMS, against 0.023–0.028 with uniform knots.

All three are partitions of unity (``Σ_k φ_k(z) = 1``), so adding a constant to
``c`` adds it to ``g``: the gauge of the Debevec–Malik problem stays one
constant, fixed by the anchor.

The smoothness penalty is a second difference of ``c`` divided by the squared
knot spacing measured in *8-bit code units* (``s = 255 · spacing/(levels − 1)``,
the spacing in warped codes ``x`` for warped knots), so for 8-bit per-code
unknowns it is exactly Debevec & Malik's
``g(z−1) − 2g(z) + g(z+1)`` and λ keeps its meaning across bit depths and knot
counts. For the cubic B-spline ``(c_{k−1} − 2c_k + c_{k+1})/h²`` is the curve's
second derivative at knot ``k`` exactly; for linear hats it is the second
difference of the knot values.
"""

from __future__ import annotations

import dataclasses

import numpy as np

KINDS = ("code", "linear", "cubic")
WARPS = ("uniform", "log")

#: Least weight ``w`` of a spline knot's smoothness term (the hat weight of mid-grey is 1).
SPLINE_SMOOTHNESS_WEIGHT_FLOOR = 0.05


def _log_warp_scale(levels: int) -> tuple[float, float]:
    """``(z₀, (levels − 1)/ln(1 + (levels − 1)/z₀))`` of the ``"log"`` warp (module doc)."""
    z0 = max(levels / 4096.0, 1.0)
    return z0, (levels - 1) / float(np.log1p((levels - 1) / z0))


@dataclasses.dataclass(frozen=True)
class Basis:
    """A curve basis over ``levels`` codes with ``size`` coefficients (see module doc)."""

    kind: str
    levels: int
    size: int
    warp: str = "uniform"

    def warped(self, xp, codes):
        """The warped code ``x(z)`` in ``[0, levels − 1]`` (module doc); ``xp`` is numpy or jax.numpy."""
        if self.warp == "uniform" or self.kind == "code":
            return codes
        z0, scale = _log_warp_scale(self.levels)
        return scale * xp.log1p(xp.maximum(codes, 0.0) / z0)

    def unwarped(self, x: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`warped` (NumPy): the code at warped position ``x``."""
        if self.warp == "uniform" or self.kind == "code":
            return x
        z0, scale = _log_warp_scale(self.levels)
        return z0 * np.expm1(np.asarray(x, dtype=np.float64) / scale)

    @property
    def nonzeros(self) -> int:
        """Non-zero basis functions at one code (1, 2 or 4)."""
        return {"code": 1, "linear": 2, "cubic": 4}[self.kind]

    @property
    def spacing(self) -> float:
        """Knot spacing in (warped) codes."""
        if self.kind == "code":
            return 1.0
        if self.kind == "linear":
            return (self.levels - 1) / (self.size - 1)
        return (self.levels - 1) / (self.size - 3)

    def knot_codes(self) -> np.ndarray:
        """Code position of each coefficient (the knot of a hat, the centre of a B-spline)."""
        k = np.arange(self.size, dtype=np.float64)
        x = (k - 1.0) * self.spacing if self.kind == "cubic" else k * self.spacing
        if self.warp == "uniform":
            return x
        # a B-spline's first centre lies one spacing below x = 0: mirror it (a code below 0)
        return np.where(x < 0, -self.unwarped(-x), self.unwarped(np.maximum(x, 0.0)))

    def entries(self, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Non-zero ``(index, value)`` of ``φ(z)`` for integer or float codes, shapes ``codes.shape + (m,)``."""
        return basis_entries(np, self, codes)

    def matrix(self) -> np.ndarray:
        """Dense ``(levels, K)`` matrix ``Φ`` with ``g = Φ c`` at every code."""
        idx, val = self.entries(np.arange(self.levels))
        out = np.zeros((self.levels, self.size))
        np.add.at(out, (np.arange(self.levels)[:, None].repeat(idx.shape[1], 1), idx), val)
        return out

    def smoothness_operator(self, weight_of_code) -> np.ndarray:
        """``R`` (K, K) with ``cᵀ R c = Σ_k s · w(u_k)² (Δ²c_k / s²)²`` over interior knots.

        For warped knots ``Δ²c_k / s²`` is the second derivative in the warped
        code, ``g_xx``, and each term is multiplied by ``x'(u_k)³``: the sum is
        then ``∫ w² (g_xx x'²)² dz``, as strong as the even-knot penalty
        ``∫ w² g''(z)² dz`` where the warp is locally linear, but zero for
        ``g`` linear in ``x`` (``g ≈ ln z``, a linear sensor), which a
        penalty on ``g''(z)`` would bend at the dark end.
        ``s`` is the knot spacing in 8-bit code units and ``w`` the data weight
        at the knot (Debevec & Malik 1997, Eq. 3 weights the smoothness term by
        ``w(z)`` too; for warped knots at least
        :data:`SPLINE_SMOOTHNESS_WEIGHT_FLOOR`); the factor ``s`` makes the sum a
        Riemann sum of ``∫ w² g''(z)² dz`` that does not change with the knot
        count or spacing.
        """
        s = 255.0 * self.spacing / (self.levels - 1)
        k = np.arange(1, self.size - 1)
        u = np.clip(self.knot_codes()[k], 0, self.levels - 1)
        w = np.asarray(weight_of_code(u), dtype=np.float64)
        if self.warp != "uniform":
            # warped knots crowd the dark end, where the hat weight → 0 and no data fall:
            # a floor keeps those knots tied to their neighbours (g extrapolates smoothly)
            w = np.maximum(w, SPLINE_SMOOTHNESS_WEIGHT_FLOOR)
        d = np.zeros((k.size, self.size))
        d[np.arange(k.size), k - 1] = 1.0
        d[np.arange(k.size), k] = -2.0
        d[np.arange(k.size), k + 1] = 1.0
        d /= s * s
        density = s * w * w
        if self.warp != "uniform":
            # Δ²c/s² is g'' in the warped code x; weighting it by (dx/dz)³ gives the
            # penalty ∫ w² (g_xx · x_z²)² dz: z-space strength, but blind to g ∝ ln z
            z0, scale = _log_warp_scale(self.levels)
            density = density * (scale / (z0 + u)) ** 3
        return (d * density[:, None]).T @ d


def make_basis(levels: int, knots: int | None, kind: str | None = None, warp: str | None = None) -> Basis:
    """Choose the basis: per-code for ``knots`` None (or ``levels``) up to 256 levels, else splines.

    Spline knots default to the ``"log"`` warp above 256 levels and to
    ``"uniform"`` up to 256 (module doc).
    """
    if warp is not None and warp not in WARPS:
        from irradiance import InputError

        raise InputError(f"knot_spacing={warp!r}; choose one of {', '.join(WARPS)}")
    if kind is not None and kind not in KINDS:
        from irradiance import InputError

        raise InputError(f"interpolation={kind!r}; choose one of {', '.join(KINDS[1:])}")
    if knots is None:
        if levels <= 256 and kind in (None, "code"):
            return Basis("code", levels, levels)
        knots = 64
    knots = int(knots)
    if kind in (None, "code"):
        kind = "code" if knots == levels and levels <= 4096 else "linear"
    minimum = 4 if kind == "cubic" else 2
    if not minimum <= knots <= levels:
        from irradiance import InputError

        raise InputError(f"knots={knots}; give {minimum}..{levels} knots for {levels} code values")
    if kind == "code":
        return Basis("code", levels, levels)
    if warp is None:
        warp = "log" if levels > 256 else "uniform"
    return Basis(kind, levels, knots, warp)


def basis_entries(xp, basis: Basis, codes):
    """``(idx, val)`` of the non-zero ``φ_k(z)``; ``xp`` is numpy or jax.numpy (float codes differentiable)."""
    if basis.kind == "code":
        if xp is np and np.asarray(codes).dtype.kind == "u":  # integer codes: already in range
            z = np.asarray(codes).astype(np.int32)
            return z[..., None], np.ones(z.shape + (1,))
        z = xp.clip(xp.round(codes), 0, basis.levels - 1).astype(np.int32)
        return z[..., None], xp.ones(z.shape + (1,), dtype=np.float64 if xp is np else None)
    h = basis.spacing
    x = basis.warped(xp, codes)
    if basis.kind == "linear":
        u = xp.clip(x / h, 0.0, basis.size - 1.0)
        left = xp.clip(xp.floor(u), 0, basis.size - 2)
        t = u - left
        left = left.astype(np.int32)
        idx = xp.stack([left, left + 1], axis=-1)
        val = xp.stack([1.0 - t, t], axis=-1)
        return idx, val
    # uniform cubic B-spline: segment s covers codes [s·h, (s+1)·h], control points s..s+3
    u = xp.clip(x / h, 0.0, basis.size - 3.0)
    seg = xp.clip(xp.floor(u), 0, basis.size - 4)
    t = u - seg
    seg = seg.astype(np.int32)
    t2 = t * t
    t3 = t2 * t
    val = xp.stack([(1 - t) ** 3 / 6.0,
                    (3 * t3 - 6 * t2 + 4) / 6.0,
                    (-3 * t3 + 3 * t2 + 3 * t + 1) / 6.0,
                    t3 / 6.0], axis=-1)
    idx = xp.stack([seg, seg + 1, seg + 2, seg + 3], axis=-1)
    return idx, val
