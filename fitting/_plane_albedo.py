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
  the Gaussian) as a nonlinear least squares of the pseudo-residuals
  ψ(r) = r for |r| ≤ δ, sign(r) √(2δ|r| − δ²) beyond (ψ² = 2 H_δ, C¹ at δ),
  solved by Levenberg–Marquardt (optimistix) from the ordinary solution;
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
import optimistix as optx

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


#: Levenberg–Marquardt's tolerances for the Huber fit, on the problem scaled so the plate's mean is 1.
#: Its trust-region test compares the actual and the predicted decrease of Σψ², which for a step
#: |Δρ|/ρ ≲ 1e-8 are both at float64 rounding: tighter tolerances (the old 1e-10 / 1e-12) left the
#: end of every solve to rounding, from 13 to 36 steps under 1e-15 relative changes of the input, and
#: now and then a run of rejected steps into the 200-step budget ("did not converge", #15). At 1e-7 it
#: stops before that regime: the same step count and the same bytes under such changes, 4e-9 from
#: the tight answer (tests/test_plane_albedo.py).
HUBER_RTOL = 1e-7
HUBER_ATOL = 1e-7
HUBER_MAX_STEPS = 200


@jax.jit
def _solve_huber(a, p, w, rho0, delta):
    def residual(rho, args):
        r = (p - rho[0] * a) * jnp.sqrt(w)
        mag = jnp.abs(r)
        outer = jnp.sign(r) * jnp.sqrt(jnp.maximum(2.0 * delta * mag - delta * delta, 0.0))
        return jnp.where(mag <= delta, r, outer)

    solver = optx.LevenbergMarquardt(rtol=HUBER_RTOL, atol=HUBER_ATOL)
    sol = optx.least_squares(residual, solver, rho0[None], max_steps=HUBER_MAX_STEPS, throw=False)
    return sol.value[0], sol.result == optx.RESULTS.successful, sol.stats["num_steps"]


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
            # scaled so the plate's mean is 1 (ρ is unchanged): the tolerances are relative (HUBER_RTOL)
            unit = np.maximum(np.abs(p).mean(axis=0), 1e-300)
            rho_h = []
            for c in range(3):  # one δ per channel: the channels are independent problems
                sol, ok_c, steps_c = _solve_huber(A[:, c] / unit[c], P[:, c] / unit[c], W[:, c], rho[c],
                                                  jnp.asarray(delta[c] / unit[c]))
                if not bool(ok_c):
                    raise PlaneFitError(f"the Huber plane-albedo fit did not converge in {int(steps_c)} steps "
                                        "(optimistix Levenberg-Marquardt); try robust='trimmed' or give "
                                        "--plane-albedo")
                rho_h.append(sol)
            rho = jnp.stack(rho_h)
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
