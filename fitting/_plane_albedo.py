"""The albedo of the local-scene proxy (a diffuse ground plane) from the background plate.

Differential rendering (Debevec 1998, §5) needs the reflectance of the local
scene, the part of the real world the synthetic object shadows. For a
Lambertian plane of albedo ρ (per channel) under the light probe, the radiance
a camera sees is

    B_c(p) = ρ_c / π · E_c(n_plane) · V(p)

with ``E_c`` the probe's irradiance at the plane normal (W m⁻² for radiance in
W m⁻² sr⁻¹) and ``V(p)`` ∈ [0, 1] the visibility of the sky from the pixel's
point (1 for a plate without the object). :func:`fit_plane_albedo` finds

    ρ_c = argmin_ρ Σ_p ( plate_c(p) − ρ · a_c(p) )²,   a_c(p) = E_c(p) V(p) / π

over the plate pixels that see the plane: one linear least-squares solve per
channel (lineax QR, float64 inside ``jax.enable_x64(True)``, vmapped over the
three channels). Real plates are not a clean Lambertian plane (texture, a
stone, the photographer's shadow), so two robust variants are offered:

* ``robust="huber"``: minimise Σ H_δ(r) with Huber's loss (Huber 1964;
  δ = 1.345 σ̂, σ̂ = 1.4826 · MAD of the ordinary residuals, 95 % efficiency at
  the Gaussian), solved exactly: the optimality condition
  g(ρ) = Σ a · clip(p − ρa, −δ, δ) = 0 is non-increasing and piecewise linear in
  ρ with breakpoints (p ± δ)/a, so a binary search over the sorted breakpoints
  finds the piece holding the root and one linear solve in it gives ρ
  (:func:`_huber_estimate`). No iteration tolerance decides where it ends, so
  the answer is the Huber estimate to float64 rounding on every machine (#15:
  Levenberg–Marquardt's end depended on the input's last bits);
* ``robust="trimmed"``: least trimmed squares by concentration steps
  (Rousseeuw & Van Driessen 2006): refit on the ``1 − trim`` fraction of
  pixels with the smallest residuals, a fixed number of times.

Every solver result is checked; a failed solve raises :class:`PlaneFitError`.
The pixel count is padded to a power of two with zero rows (which add nothing
to the sums) so the jitted solves are not retraced for every mask.

Public: :func:`fit_plane_albedo`, :class:`PlaneAlbedoFit`, :class:`PlaneFitError`.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np

from irradiance import InputError
from irradiance._errors import check_finite

ROBUST = ("none", "huber", "trimmed")
_MAX_PIXELS = 1 << 18  # a deterministic subsample above this keeps the solve small
_TRIM_STEPS = 6


class PlaneFitError(InputError):
    """The plane albedo cannot be determined from the plate (no plane pixel, a failed solve)."""


@dataclasses.dataclass(frozen=True)
class PlaneAlbedoFit:
    """``albedo`` (3,) ρ per channel; ``pixels`` used; ``rms`` (3,) residual RMS in plate units over the
    pixels kept; ``inliers`` pixels per channel the trimmed variant kept (all for ``"none"``/``"huber"``); ``robust``."""

    albedo: np.ndarray
    pixels: int
    rms: np.ndarray
    inliers: int
    robust: str

    @property
    def physical(self) -> bool:
        """True when every channel lies in [0, 1] (a reflectance). Above 1 the plate is brighter than the
        probe's irradiance allows: the plate and the probe were not exposed alike."""
        return bool(np.all(self.albedo >= 0.0) and np.all(self.albedo <= 1.0))


def _bucket(n: int) -> int:
    return 1 << max(10, math.ceil(math.log2(max(n, 1))))


def _ls(a, p, w):
    """Per channel ρ = argmin Σ w (p − ρ a)²: a vmapped lineax QR solve of the (N, 1) systems."""

    def one(ac, pc, wc):
        s = jnp.sqrt(wc)
        op = lx.MatrixLinearOperator((ac * s)[:, None])
        sol = lx.linear_solve(op, pc * s, solver=lx.QR(), throw=False)
        return sol.value[0], sol.result == lx.RESULTS.successful

    rho, ok = jax.vmap(one, in_axes=(1, 1, 1))(a, p, w)
    return rho, jnp.all(ok)


@jax.jit
def _solve_plain(a, p, w):
    return _ls(a, p, w)


@jax.jit
def _solve_trimmed(a, p, w, keep):
    """Concentration steps: keep the ``keep`` pixels of smallest |r| per channel, refit."""
    rho, ok = _ls(a, p, w)
    for _ in range(_TRIM_STEPS):
        r = jnp.where(w > 0, jnp.abs(p - rho * a), jnp.inf)
        rank = jnp.argsort(jnp.argsort(r, axis=0), axis=0)
        wk = (rank < keep).astype(a.dtype) * w
        rho, ok_k = _ls(a, p, wk)
        ok = ok & ok_k
    r = jnp.where(w > 0, jnp.abs(p - rho * a), jnp.inf)
    rank = jnp.argsort(jnp.argsort(r, axis=0), axis=0)
    return rho, ok, (rank < keep) & (w > 0)


def _huber_estimate(a: np.ndarray, p: np.ndarray, delta: float) -> float:
    """ρ = argmin_ρ Σ_i H_δ(p_i − ρ a_i), exactly (float64, NumPy).

    The derivative of the objective is −g(ρ), g(ρ) = Σ a_i clip(p_i − ρ a_i, −δ, δ): for a_i > 0 it
    is continuous, non-increasing and linear between the breakpoints ρ = (p_i ± δ)/a_i, positive
    (δ Σa) below the smallest and negative above the largest. A binary search over the sorted
    breakpoints finds the two neighbours with g ≥ 0 ≥ g; between them the inliers I (|r| < δ) and the
    outliers' signs s are fixed and g = 0 gives

        ρ = (Σ_I a p + δ Σ_O s a) / Σ_I a².

    O(n log n) for n pixels; pixels with a = 0 (no light, the padding) add nothing to g.
    """
    keep = a > 0
    a, p = a[keep], p[keep]

    def g(rho: float) -> float:
        return float(np.sum(a * np.clip(p - rho * a, -delta, delta)))

    breaks = np.sort(np.concatenate([(p - delta) / a, (p + delta) / a]))
    lo, hi = 0, breaks.size - 1  # g(breaks[0]) = δΣa > 0, g(breaks[-1]) = −δΣa < 0
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if g(breaks[mid]) > 0.0:
            lo = mid
        else:
            hi = mid
    left, right = float(breaks[lo]), float(breaks[hi])
    if g(right) == 0.0:
        return right
    r = p - 0.5 * (left + right) * a
    inlier = np.abs(r) < delta
    rho = (np.sum(a[inlier] * p[inlier]) + delta * np.sum(np.sign(r[~inlier]) * a[~inlier])) / np.sum(a[inlier] ** 2)
    return float(np.clip(rho, left, right))  # rounding must not leave the piece


def fit_plane_albedo(plate, irradiance, mask, *, visibility=None, robust: str = "huber",
                     trim: float = 0.2, seed: int = 0) -> PlaneAlbedoFit:
    """Least-squares albedo ρ (per channel) of the ground plane seen in ``plate``.

    Minimises ``Σ_p (plate_c(p) − ρ_c/π · E_c(p) · V(p))²`` over the pixels where ``mask`` is true
    (module docstring for the formula and the robust variants).

    Args:
        plate: linear radiance (H, W, 3), the background photograph (same units as the probe).
        irradiance: E at the plane normal, W m⁻² (not divided by π): (3,) for a flat plane under a
            distant probe, or (H, W, 3) per pixel.
        mask: (H, W) bool, the pixels that see the plane (and nothing in front of it).
        visibility: optional (H, W) V(p) in [0, 1] (sky visibility, e.g. baked AO); default 1.
        robust: ``"none"`` (ordinary least squares), ``"huber"`` (default) or ``"trimmed"``.
        trim: fraction of pixels the trimmed variant discards (0 ≤ trim < 0.9).
        seed: seed of the subsample taken when more than 2¹⁸ pixels see the plane.

    Returns:
        :class:`PlaneAlbedoFit`; float64 albedo (good to the float64 solve: the plate's own
        quantisation is what limits it).

    Raises:
        PlaneFitError: no plane pixel, no light on the plane, or a failed solve.
        InputError: shapes, NaN/Inf, or options.
    """
    if robust not in ROBUST:
        raise InputError(f"robust={robust!r}; choose one of {', '.join(ROBUST)}")
    if not 0.0 <= trim < 0.9:
        raise InputError(f"trim={trim!r} must be in [0, 0.9)")
    plate = np.asarray(plate, np.float64)
    if plate.ndim != 3 or plate.shape[-1] < 3:
        raise InputError(f"plate has shape {plate.shape}; expected (H, W, 3)")
    plate = plate[..., :3]
    check_finite("plate", plate)
    h, w = plate.shape[:2]
    mask = np.asarray(mask, bool)
    if mask.shape != (h, w):
        raise InputError(f"plane mask has shape {mask.shape}; expected {(h, w)} like the plate")
    e = np.asarray(irradiance, np.float64)
    if e.shape == (3,):
        e = np.broadcast_to(e, (h, w, 3))
    if e.shape != (h, w, 3):
        raise InputError(f"irradiance has shape {np.shape(irradiance)}; expected (3,) or {(h, w, 3)}")
    check_finite("irradiance", e)
    v = np.ones((h, w)) if visibility is None else np.asarray(visibility, np.float64)
    if v.shape != (h, w):
        raise InputError(f"visibility has shape {v.shape}; expected {(h, w)}")
    check_finite("visibility", v)
    idx = np.flatnonzero(mask.ravel())
    if idx.size == 0:
        raise PlaneFitError(
            "no plane pixel is visible in the plate: point the camera at the ground (a negative view "
            "elevation, or a camera above the plane looking down) or give --plane-albedo"
        )
    if idx.size > _MAX_PIXELS:
        idx = np.sort(np.random.default_rng(seed).choice(idx, _MAX_PIXELS, replace=False))
    a = (e.reshape(-1, 3)[idx] * v.ravel()[idx, None]) / math.pi
    p = plate.reshape(-1, 3)[idx]
    if not np.all(np.any(a > 0, axis=0)):
        raise PlaneFitError(
            "the probe puts no light on the plane in some channel (E(n_plane) · V = 0): the albedo "
            "is undetermined; give --plane-albedo"
        )
    n = idx.size
    size = _bucket(n)
    pad = size - n
    a_pad = np.concatenate([a, np.zeros((pad, 3))])
    p_pad = np.concatenate([p, np.zeros((pad, 3))])
    w_pad = np.concatenate([np.ones((n, 3)), np.zeros((pad, 3))])
    inliers = n
    with jax.enable_x64(True):
        A, P, W = jnp.asarray(a_pad), jnp.asarray(p_pad), jnp.asarray(w_pad)
        rho, ok = _solve_plain(A, P, W)
        if not bool(ok):
            raise PlaneFitError("the plane-albedo least-squares solve failed (lineax QR); give --plane-albedo")
        if robust == "huber":
            r = np.asarray(P - rho * A)[:n]
            mad = np.median(np.abs(r - np.median(r, axis=0)), axis=0)
            scale = np.maximum(1.4826 * mad, 1e-9 * np.maximum(np.abs(p).mean(0), 1e-30))
            delta = 1.345 * scale
            # one δ per channel: the channels are independent problems
            rho = jnp.asarray([_huber_estimate(a[:, c], p[:, c], float(delta[c])) for c in range(3)])
        elif robust == "trimmed":
            keep = max(1, int(round((1.0 - trim) * n)))
            rho, ok, kept = _solve_trimmed(A, P, W, keep)
            if not bool(ok):
                raise PlaneFitError("the trimmed plane-albedo solve failed (lineax QR); give --plane-albedo")
            inliers = int(np.asarray(kept)[:n].sum(axis=0).min())  # = keep per channel
        rho = np.asarray(rho, np.float64)
    if not np.all(np.isfinite(rho)):
        raise PlaneFitError("the plane-albedo fit gave NaN/Inf; give --plane-albedo")
    rms = np.sqrt(np.mean((p - rho * a) ** 2, axis=0))
    return PlaneAlbedoFit(rho, int(n), rms, inliers, robust)
