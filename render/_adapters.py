"""Thin bridge from the renderer to ``fitting.sh``: NumPy float64 in and out, any leading shape.

The SH conventions are those of DESIGN.md (real orthonormal SH, index
``k = l(l+1)+m``, no Condon–Shortley phase, band 1 = (y, z, x)·0.488603);
``fitting.sh`` implements them, and ``shaders/_common.glsl`` evaluates the same
basis per pixel with the normalisation constants :func:`sh_norms` injects.
"""

from __future__ import annotations

import math

import numpy as np


def sh_norms(order: int) -> np.ndarray:
    """K_l^m = sqrt((2l+1)/(4π) (l-|m|)!/(l+|m|)!) at index l(l+1)+m: the GLSL constants ``SH_NORMS``."""
    out = np.zeros((order + 1) ** 2)
    for l in range(order + 1):
        for m in range(-l, l + 1):
            out[l * (l + 1) + m] = math.sqrt((2 * l + 1) / (4 * math.pi)
                                             * math.factorial(l - abs(m)) / math.factorial(l + abs(m)))
    return out


def sh_basis(dirs: np.ndarray, order: int) -> np.ndarray:
    """Real SH basis ``Y_k`` at unit directions (..., 3) → (..., (order+1)²), float64 NumPy."""
    from fitting.sh import sh_basis as basis

    d = np.asarray(dirs, dtype=np.float64)
    flat = np.asarray(basis(d.reshape(-1, 3), order), dtype=np.float64)
    return flat.reshape(d.shape[:-1] + (flat.shape[-1],))


def clamped_cosine_sh(order: int) -> np.ndarray:
    """Â_l of max(cos θ, 0), l = 0..order (Ramamoorthi & Hanrahan 2001, eq. 8-9)."""
    from fitting.sh import clamped_cosine_coefficients

    return np.asarray(clamped_cosine_coefficients(order), dtype=np.float64)


def project_sh(envmap: np.ndarray, order: int, mapping: str, *, distance=None) -> np.ndarray:
    """Radiance coefficients ``L_k = Σ_pixels L(ω) Y_k(ω) Ω``, ((order+1)², 3) float64."""
    from fitting.sh import project_sh as project

    return np.asarray(project(envmap, order, mapping, distance=distance), dtype=np.float64)


def irradiance_sh(coeffs: np.ndarray) -> np.ndarray:
    """Irradiance coefficients ``E_k = Â_l L_k``: E(n) = Σ E_k Y_k(n) (not divided by π)."""
    from fitting.sh import irradiance_sh as irradiance

    return np.asarray(irradiance(coeffs), dtype=np.float64)
