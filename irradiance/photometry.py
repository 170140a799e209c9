"""Photometry: luminance, exposure value and an absolute scale in cd/m².

Public functions
----------------
- :func:`luminance` — Y of linear Rec. 709 / sRGB RGB.
- :func:`log_average_luminance` — Reinhard et al. 2002's key of a scene.
- :func:`ev100` — exposure value at ISO 100 from aperture, time and ISO.
- :func:`reflected_meter_luminance` — the reflected-light meter equation (ISO 2720).
- :func:`calibrate_absolute` — scale a relative radiance map to cd/m².

Constants
---------
- :data:`REC709_LUMINANCE_WEIGHTS`, :data:`METER_K`.

References
----------
- ITU-R BT.709-6 (2015), item 3.2: luminance from linear R, G, B with the
  Rec. 709 (= sRGB) primaries and D65 white.
- E. Reinhard, M. Stark, P. Shirley, J. Ferwerda, "Photographic tone reproduction
  for digital images", SIGGRAPH 2002, eq. 1 (log-average luminance).
- ISO 2720:1974, "General purpose photographic exposure meters (photoelectric
  type) — Guide to product specification", the reflected-light calibration
  constant K; ISO 12232 for the ISO speed S.
- The dissertation's chapter 2 (Martins 2006) uses these to state how bright a
  captured scene was.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from ._errors import InputError, check_finite
from .stack import ShotMetadata, Stack

__all__ = ["REC709_LUMINANCE_WEIGHTS", "METER_K", "luminance", "log_average_luminance", "ev100",
           "reflected_meter_luminance", "calibrate_absolute"]

#: Weights of linear R, G, B in the luminance Y for Rec. 709 / sRGB primaries, D65 white
#: (ITU-R BT.709-6 item 3.2; the middle row of the sRGB → XYZ matrix, IEC 61966-2-1).
REC709_LUMINANCE_WEIGHTS = (0.2126, 0.7152, 0.0722)

#: Reflected-light meter calibration constant K in cd·s·m⁻² (ISO 2720 allows 10.6 to 13.4).
#: 12.5 is the value Canon, Nikon and Sekonic meters use; Minolta and Kenko use 14.
#: A meter with constant K reads a uniform surface of luminance L as "correctly exposed" at
#: settings with N²/t = L·S/K, i.e. it places that surface at the camera's middle grey.
METER_K = 12.5


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Luminance Y = 0.2126 R + 0.7152 G + 0.0722 B of linear RGB (ITU-R BT.709, item 3.2).

    Args:
        rgb: ``(..., 3)`` linear values with Rec. 709 / sRGB primaries (a radiance map or a
            pixel list), or ``(..., 1)`` single-channel data, which is returned as its own Y.

    Returns:
        ``(...)`` float32 Y in the units of the input (cd/m² if the input is calibrated
        with :func:`calibrate_absolute`).

    Examples:
        >>> float(luminance(np.array([1.0, 1.0, 1.0])))
        1.0
    """
    rgb = np.asarray(rgb)
    if rgb.ndim == 0 or rgb.shape[-1] not in (1, 3):
        raise InputError(f"rgb must have shape (..., 3) (or (..., 1)); got {rgb.shape}")
    check_finite("rgb", rgb)
    if rgb.shape[-1] == 1:
        return rgb[..., 0].astype(np.float32)
    weights = np.asarray(REC709_LUMINANCE_WEIGHTS, np.float32)
    return (rgb.astype(np.float32, copy=False) @ weights).astype(np.float32)


def log_average_luminance(image: np.ndarray, *, delta: float = 1e-4, mask: np.ndarray | None = None) -> float:
    """The scene's key, L̄_w = exp( (1/N) Σ log(δ + L_w(x, y)) ) (Reinhard et al. 2002, eq. 1).

    Args:
        image: ``(H, W, 3)`` linear RGB (its :func:`luminance` is used) or ``(H, W)``
            luminance L_w, non-negative.
        delta: δ, a small positive value that keeps log finite on black pixels
            (in the units of ``image``: 1e-4 suits relative maps near 1 and cd/m²
            maps alike; it biases the key only where L_w is comparable to δ).
        mask: optional ``(H, W)`` boolean, True for the pixels to average (e.g. the
            inside of a mirror ball).

    Returns:
        L̄_w as a Python float, in the units of ``image``. Computed in float64.
    """
    image = np.asarray(image)
    lum = luminance(image) if image.ndim == 3 else np.asarray(image, np.float32)
    check_finite("image", lum)
    if lum.ndim != 2:
        raise InputError(f"image must be (H, W, 3) RGB or (H, W) luminance; got {image.shape}")
    if not (isinstance(delta, (int, float)) and delta > 0 and math.isfinite(delta)):
        raise InputError(f"delta must be a small positive number (e.g. 1e-4); got {delta!r}")
    if np.any(lum < 0):
        raise InputError("image holds negative luminance; clip it (np.maximum(image, 0)) first")
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != lum.shape:
            raise InputError(f"mask has shape {mask.shape}; it must match the image, {lum.shape}")
        lum = lum[mask]
        if lum.size == 0:
            raise InputError("mask selects no pixels; give a mask with at least one True")
    return float(np.exp(np.mean(np.log(delta + lum.astype(np.float64)))))


def _check_settings(f_number, exposure_time, iso) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    out = []
    for name, value in (("f_number", f_number), ("exposure_time", exposure_time), ("iso", iso)):
        array = np.asarray(value, np.float64)
        if not np.all(np.isfinite(array)) or np.any(array <= 0):
            raise InputError(f"{name} must be positive and finite; got {value!r}")
        out.append(array)
    return out[0], out[1], out[2]


def ev100(f_number, exposure_time, iso=100.0):
    """Exposure value at ISO 100: EV100 = log2(N²/t) − log2(S/100).

    Args:
        f_number: aperture N (dimensionless).
        exposure_time: t in seconds.
        iso: ISO speed S (ISO 12232).

    Returns:
        EV100 (float, or an array for array arguments). f/1, 1 s, ISO 100 is EV 0;
        each stop of less light (doubling N², halving t or S) adds 1.

    Examples:
        >>> round(ev100(16, 1 / 100, 100), 2)  # the sunny-16 rule at ISO 100
        14.64
    """
    n, t, s = _check_settings(f_number, exposure_time, iso)
    value = np.log2(n * n / t) - np.log2(s / 100.0)
    return float(value) if value.ndim == 0 else value


def reflected_meter_luminance(f_number, exposure_time, iso=100.0, *, K: float = METER_K):
    """Scene luminance that a reflected-light meter exposes as middle grey: L = K·N²/(t·S) (ISO 2720).

    Args:
        f_number: aperture N; exposure_time: t in seconds; iso: ISO speed S.
        K: meter calibration constant in cd·s/m² (:data:`METER_K` = 12.5).

    Returns:
        L in cd/m². Equivalently L = (K/100)·2^EV100, so 0.125 cd/m² at EV100 = 0 and
        ≈ 3200 cd/m² for the sunny-16 exposure (f/16, t = 1/S).
    """
    if not (isinstance(K, (int, float)) and K > 0 and math.isfinite(K)):
        raise InputError(f"K must be a positive meter constant in cd·s/m² (ISO 2720: 10.6–13.4); got {K!r}")
    n, t, s = _check_settings(f_number, exposure_time, iso)
    value = K * n * n / (t * s)
    return float(value) if value.ndim == 0 else value


def _settings_from(settings, reference: int | None) -> tuple[float, float, float, str]:
    """(N, t, S, description) of the reference exposure, or an InputError naming what is missing."""
    if isinstance(settings, Stack):
        idx = settings.count // 2 if reference is None else reference
        if not -settings.count <= idx < settings.count:
            raise InputError(f"reference={reference} is outside the stack's {settings.count} exposures")
        shot = settings.metadata[idx]
        values = dict(f_number=shot.f_number, exposure_time=float(settings.times[idx]), iso=shot.iso)
        where = f"exposure {idx} ({settings.paths[idx] or 'in-memory image'})"
        _check_constant_aperture_iso(settings.metadata)
    elif isinstance(settings, ShotMetadata) or (
        isinstance(settings, Sequence) and settings and all(isinstance(m, ShotMetadata) for m in settings)
    ):
        shots = (settings,) if isinstance(settings, ShotMetadata) else tuple(settings)
        idx = len(shots) // 2 if reference is None else reference
        if not -len(shots) <= idx < len(shots):
            raise InputError(f"reference={reference} is outside the {len(shots)} shots given")
        shot = shots[idx]
        values = dict(f_number=shot.f_number, exposure_time=shot.exposure_time, iso=shot.iso)
        where = f"metadata of shot {idx}"
        _check_constant_aperture_iso(shots)
    else:
        try:
            n, t, s = (float(v) for v in settings)
        except (TypeError, ValueError):
            raise InputError(
                "settings must be a Stack, ShotMetadata (or a sequence of them) or a tuple "
                f"(f_number, exposure_time_s, iso); got {settings!r}"
            ) from None
        values = dict(f_number=n, exposure_time=t, iso=s)
        where = "settings"
    labels = dict(f_number="aperture (EXIF FNumber)", exposure_time="exposure time (EXIF ExposureTime)",
                  iso="ISO (EXIF ISOSpeedRatings / PhotographicSensitivity)")
    missing = [labels[k] for k, v in values.items() if v is None or not (v > 0 and math.isfinite(v))]
    if missing:
        raise InputError(
            f"{where} lacks the {', '.join(missing)} needed for an absolute scale (missing or zero "
            "in the file's EXIF); pass the camera settings yourself: "
            "calibrate_absolute(radiance, (f_number, exposure_time_s, iso))"
        )
    return values["f_number"], values["exposure_time"], values["iso"], where


def _check_constant_aperture_iso(shots: Sequence[ShotMetadata]) -> None:
    for attr, label in (("f_number", "aperture"), ("iso", "ISO")):
        known = {getattr(m, attr) for m in shots if getattr(m, attr) is not None}
        if len(known) > 1:
            raise InputError(
                f"the bracket's {label} varies ({', '.join(f'{v:g}' for v in sorted(known))}); merged "
                "radiance assumes only the exposure time changes between shots: bracket with the "
                "shutter, or pass the reference shot's (f_number, exposure_time_s, iso)"
            )


def calibrate_absolute(radiance: np.ndarray, settings, *, middle_grey: float | None = None,
                       reference: int | None = None, K: float = METER_K) -> tuple[np.ndarray, float]:
    """Scale a relative radiance map to absolute units, cd/m², with the reflected-light meter equation.

    What the scale means: we assume the reference exposure, taken at aperture N,
    time t and ISO S, was exposed the way a reflected-light meter would expose a
    uniform surface of luminance L_m = K·N²/(t·S) (ISO 2720, :func:`reflected_meter_luminance`):
    that surface lands on the camera's middle grey. The relative radiance value
    that middle grey has in the map is ``middle_grey``, so

        factor = L_m / middle_grey,        output = factor · radiance.

    By default ``middle_grey = 1/t``: sonda's responses are pinned by g(z_mid) = 0,
    i.e. E·Δt = 1 at the middle code value z_mid, so :func:`irradiance.merge`
    gives E = 1/t for a pixel that sat at z_mid in the reference exposure. Then the
    time cancels, factor = K·N²/S, and any exposure of a bracket that varied only
    the shutter gives the same answer. (For a camera whose middle code is not its
    metered middle grey — e.g. an sRGB JPEG renders 18 % grey near code 118 of 255,
    not 127.5 — the absolute scale is good to that difference, a few tenths of a stop.)

    Args:
        radiance: ``(H, W, 3)`` (or any shape) relative linear radiance.
        settings: where N, t and S come from: a :class:`~irradiance.Stack` (its
            ``times`` and the EXIF aperture and ISO in its metadata), a
            :class:`~irradiance.ShotMetadata` or a sequence of them, or a tuple
            ``(f_number, exposure_time_s, iso)``.
        middle_grey: the map's value for the meter's middle grey at the reference
            exposure (default 1/t, see above).
        reference: which exposure of a stack or metadata sequence is the reference
            (default: the middle one, index N//2 in the stack's sorted order).
        K: meter calibration constant, cd·s/m² (:data:`METER_K`).

    Returns:
        ``(calibrated, factor)``: the map times ``factor`` as float32, in cd/m²
        (the :func:`luminance` of a calibrated RGB map is Y in cd/m²), and the factor.

    Raises:
        InputError: if the aperture, time or ISO is missing (naming which) or if the
            bracket's aperture or ISO varies between shots.
    """
    radiance = np.asarray(radiance)
    check_finite("radiance", radiance)
    f_number, exposure_time, iso, _ = _settings_from(settings, reference)
    meter = reflected_meter_luminance(f_number, exposure_time, iso, K=K)
    if middle_grey is None:
        middle_grey = 1.0 / exposure_time
    elif not (isinstance(middle_grey, (int, float)) and middle_grey > 0 and math.isfinite(middle_grey)):
        raise InputError(f"middle_grey must be a positive radiance value; got {middle_grey!r}")
    factor = float(meter / middle_grey)
    return (radiance.astype(np.float32, copy=False) * np.float32(factor)).astype(np.float32), factor
