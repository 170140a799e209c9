"""The probe's dominant compact light (the sun) as a directional light with an angular radius.

SH of order 2 cannot hold a sun: its irradiance is smooth, but the shadow it casts is sharp. So the
renderer splits the probe ``L(ω)`` into a disk light and a remainder,

    L(ω) = L_rem(ω) + S(ω),        S(ω) = max(L(ω) − L_bg, 0)  for ω within ``radius_deg`` of the peak,

``L_bg`` the per-channel median of the ring between ``radius_deg`` and ``2 · radius_deg`` (the sky
around the sun), and ``L_rem = min(L, L_bg)`` inside the disk, ``L`` elsewhere: the hole is refilled
with the surrounding sky and no energy is lost or counted twice (``L_rem + S = L`` pixel by pixel).
The light (the same local-background extraction as ``fitting.extract_lights``, without its
least-squares refit of the colours, which would give up that identity):

* irradiance at normal incidence ``E_sun = Σ_disk S(ω_i) Ω_i`` (RGB, the probe's units × sr),
* direction ``l = normalize(Σ_disk Y(S_i) Ω_i ω_i)`` (luminance-weighted mean, Y Rec. 709),
* angular radius ``a = sqrt(2 ⟨θ²⟩)``, ``⟨θ²⟩`` the luminance-weighted mean squared angle from
  ``l`` (a uniform disk of radius a has ⟨θ²⟩ = a²/2), at least half a pixel's angular size.

A surface of normal n then receives ``E_sun max(n·l, 0)`` from the sun (exact up to the cosine's
variation over the disk, a relative 1 − cos a ≈ a²/2 < 10⁻³ for a < 2.5°) plus the remainder's
irradiance. The sun counts as dominant (:func:`extract_sun` returns it) when it stands above the
horizon (the ground plane y = 0 would hide it otherwise) and its luminance ``E_sun`` is at least
``min_share`` of the probe's whole irradiance of the normal facing it: overcast skies and sunsets
behind clouds have no such light and keep the SH alone. The four Poly Haven probes of data/equirect:
quarry 10° high and royal_esplanade 83° high carry ~0.4 of E(+Y) in a disk under 2°; pedestrian
overpass and venice sunset have none.

The same disk removal, around directions given rather than found, takes a fitted lighting model's
lights out of the probe (:func:`remove_lights`): the reflections beside those lights drawn as shadowed
GGX lights (:meth:`render.environment.Environment.specular_without`).

Public: :class:`Sun`, :func:`extract_sun`, :func:`remove_lights`.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from irradiance import InputError, probe
from irradiance._errors import check_finite

_LUMINANCE = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709 / sRGB primaries


@dataclasses.dataclass(frozen=True, eq=False)
class Sun:
    """A distant disk light: unit ``direction`` towards it (world frame), RGB ``irradiance`` at normal
    incidence (the probe's radiance units × sr), ``angular_radius`` (radians), ``solid_angle`` (sr) of
    the probe pixels it was taken from, ``share`` its luminance over the probe's irradiance facing it."""

    direction: np.ndarray
    irradiance: np.ndarray
    angular_radius: float
    solid_angle: float
    share: float

    def irradiance_at(self, normals) -> np.ndarray:
        """``E_sun max(n·l, 0)``, (M, 3) for normals (M, 3) (unshadowed)."""
        n = np.asarray(normals, np.float64).reshape(-1, 3)
        return np.maximum(n @ self.direction, 0.0)[:, None] * self.irradiance[None, :]

    def key(self) -> tuple:
        """Hashable identity of the light (for caches)."""
        return (tuple(np.round(self.direction, 12)), tuple(np.round(self.irradiance, 9)),
                round(self.angular_radius, 12))


def extract_sun(image, mapping: str = "equirect", *, radius_deg: float = 2.0, min_share: float = 0.1,
                distance=None) -> tuple[Sun | None, np.ndarray]:
    """``(sun or None, remainder)``: the dominant compact light of a probe and the probe without it
    (module docstring). ``image`` (H, W, 3) linear radiance in ``mapping``; ``remainder`` has the same
    shape and mapping, float32 (the image itself, copied, when there is no dominant light)."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[-1] < 3:
        raise InputError(f"probe image must be (H, W, 3), got shape {image.shape}")
    if not (0.0 < radius_deg <= 30.0):
        raise InputError(f"sun radius_deg {radius_deg!r} must be in (0, 30] degrees")
    if not (0.0 <= min_share <= 1.0):
        raise InputError(f"sun min_share {min_share!r} must be in [0, 1]")
    rgb = np.asarray(image[..., :3], np.float64)
    check_finite("probe", rgb)
    h, w = probe.check_image(rgb, mapping)
    remainder = rgb.astype(np.float32).copy()
    valid = probe.valid_mask(h, w, mapping, distance=distance)
    dirs = probe.directions(h, w, mapping, distance=distance)
    omega = probe.solid_angle(h, w, mapping, distance=distance)
    lum = np.where(valid, rgb @ _LUMINANCE, -np.inf)
    peak = np.unravel_index(int(np.argmax(lum)), lum.shape)
    if not np.isfinite(lum[peak]) or lum[peak] <= 0.0:
        return None, remainder
    core, background = _disk(rgb, dirs, valid, dirs[peak], math.radians(radius_deg))
    excess = np.maximum(rgb[core] - background, 0.0)                # S(ω) on the disk
    w_core = omega[core]
    power = (excess * w_core[:, None]).sum(0)                       # E_sun, RGB
    weight = (excess @ _LUMINANCE) * w_core
    if weight.sum() <= 0.0:
        return None, remainder
    d_core = dirs[core]
    direction = (d_core * weight[:, None]).sum(0)
    direction /= max(np.linalg.norm(direction), 1e-30)
    theta = np.arccos(np.clip(d_core @ direction, -1.0, 1.0))
    half_pixel = 0.5 * math.sqrt(float(np.median(w_core)))          # half a pixel's angular size
    radius = max(math.sqrt(2.0 * float((weight * theta ** 2).sum() / weight.sum())), half_pixel)
    # the probe's irradiance of the normal facing the sun: how much of it the sun is
    facing = np.where(valid, np.maximum(dirs @ direction, 0.0) * omega, 0.0)
    total = float(((rgb @ _LUMINANCE) * facing).sum())
    share = float(power @ _LUMINANCE) / max(total, 1e-30)
    if share < min_share or direction[1] <= math.sin(radius):
        return None, remainder
    rem_core = np.minimum(rgb[core], background)
    remainder[core] = rem_core.astype(np.float32)
    sun = Sun(direction=direction, irradiance=power, angular_radius=radius, solid_angle=float(w_core.sum()),
              share=share)
    return sun, remainder


def _disk(rgb, dirs, valid, centre, radius: float):
    """``(core, L_bg)``: the valid pixels within ``radius`` (rad) of ``centre`` and the per-channel median of
    the ring between ``radius`` and ``2 radius`` round it, the sky there (zeros where the ring is empty)."""
    cos_centre = dirs @ centre
    cos_r, cos_2r = math.cos(radius), math.cos(min(2.0 * radius, math.pi))
    core = valid & (cos_centre > cos_r)
    ring = valid & (cos_centre <= cos_r) & (cos_centre > cos_2r)
    background = np.median(rgb[ring], axis=0) if np.any(ring) else np.zeros(rgb.shape[-1])
    return core, background


#: the smallest disk :func:`remove_lights` takes round a light (degrees), as :func:`extract_sun`'s
MIN_REMOVAL_RADIUS_DEG = 2.0
#: the largest (degrees): the bound of :func:`extract_sun`'s ``radius_deg``
MAX_REMOVAL_RADIUS_DEG = 30.0


def remove_lights(image, mapping: str, lights, *, distance=None) -> tuple[list[np.ndarray], np.ndarray]:
    """``(removed, remainder)``: each light's compact excess taken out of a probe, as :func:`extract_sun` takes
    the sun, round directions given rather than found.

    ``image``: linear radiance in ``mapping`` (``(H, W, 3)``, or ``(6, S, S, 3)`` for ``"cube"``);
    ``lights``: ``(direction, angular_radius)`` pairs (a unit vector towards the light, radians). Round
    each light the disk of radius ``r = min(max(2 a, 2°, 3 p), 30°)`` (``p`` the angular width of the
    largest pixel: a light resampled to a cube map spreads over the texels round it) loses its excess
    over the ring between ``r`` and ``2 r``:
    ``S(ω) = max(L(ω) − L_bg, 0)``, ``L_rem = min(L, L_bg)`` in the disk, so that
    ``L_rem + Σ S_i = L`` pixel by pixel. Lights are taken in order, each from what the ones before left
    (two overlapping disks never count a pixel twice). ``removed[i] = Σ_disk S_i(ω) Ω`` is RGB irradiance
    at normal incidence (the probe's units × sr), float64; ``remainder`` is float32, of the image's shape.
    """
    image = np.asarray(image)
    if image.shape[-1:] != (3,):
        raise InputError(f"probe image must have 3 channels (RGB), got shape {image.shape}")
    rgb = np.array(image, np.float64)  # a copy: the disks are taken out of it in place
    check_finite("probe", rgb)
    h, w = probe.check_image(rgb, mapping)
    valid = probe.valid_mask(h, w, mapping, distance=distance)
    dirs = probe.directions(h, w, mapping, distance=distance)
    omega = probe.solid_angle(h, w, mapping, distance=distance)
    # a resampled light spreads over the pixels round it: three of the largest pixels' width at least
    pixel = math.sqrt(float(omega[valid].max())) if np.any(valid) else 0.0
    removed = []
    for direction, angular_radius in lights:
        l = np.asarray(direction, np.float64).reshape(3)
        norm = float(np.linalg.norm(l))
        if not (np.all(np.isfinite(l)) and norm > 0.0):
            raise InputError(f"light direction {tuple(np.round(l, 6))} must be a finite, non-zero vector")
        a = float(angular_radius)
        if not (math.isfinite(a) and a >= 0.0):
            raise InputError(f"light angular radius {a!r} must be a finite angle >= 0 (radians)")
        radius = min(max(2.0 * a, math.radians(MIN_REMOVAL_RADIUS_DEG), 3.0 * pixel),
                     math.radians(MAX_REMOVAL_RADIUS_DEG))
        core, background = _disk(rgb, dirs, valid, l / norm, radius)
        excess = np.maximum(rgb[core] - background, 0.0)
        removed.append((excess * omega[core][:, None]).sum(0))
        rgb[core] -= excess                                         # = min(L, L_bg)
    return removed, rgb.astype(np.float32)
