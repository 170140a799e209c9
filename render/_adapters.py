"""Private bridge to ``fitting.sh`` (SH basis, projection, irradiance).

Each function calls the real implementation when its module is importable and
falls back to a small local one only while that module has not landed. The
fallbacks follow the conventions of DESIGN.md (real orthonormal SH, index
``k = l(l+1)+m``, no Condon–Shortley phase, band 1 = (y, z, x)·0.488603) and are
to be deleted once ``fitting.sh`` is committed to main (today it may be in the
working tree only).
"""

from __future__ import annotations

import math
import numpy as np


def sh_norms(order: int) -> np.ndarray:
    """K_l^m = sqrt((2l+1)/(4π) (l-|m|)!/(l+|m|)!) at index l(l+1)+m (m ≥ 0 entries used by GLSL)."""
    out = np.zeros((order + 1) ** 2)
    for l in range(order + 1):
        for m in range(-l, l + 1):
            out[l * (l + 1) + m] = math.sqrt((2 * l + 1) / (4 * math.pi)
                                             * math.factorial(l - abs(m)) / math.factorial(l + abs(m)))
    return out


def _sh_basis_local(dirs: np.ndarray, order: int) -> np.ndarray:
    """Y_k(d) for k < (order+1)², (..., K); the recurrence of shaders/_common.glsl."""
    d = np.asarray(dirs, dtype=np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    norms = sh_norms(order)
    out = np.zeros(d.shape[:-1] + ((order + 1) ** 2,))
    re, im = np.ones_like(x), np.zeros_like(x)
    qmm = 1.0
    for m in range(order + 1):
        q2 = q1 = None
        for l in range(m, order + 1):
            if l == m:
                q = np.full_like(z, qmm)
            elif l == m + 1:
                q = z * (2 * m + 1) * qmm
            else:
                q = ((2 * l - 1) * z * q1 - (l + m - 1) * q2) / (l - m)
            q2, q1 = q1, q
            k = l * (l + 1)
            if m == 0:
                out[..., k] = norms[k] * q
            else:
                a = math.sqrt(2.0) * norms[k + m] * q
                out[..., k + m] = a * re
                out[..., k - m] = a * im
        re, im = re * x - im * y, re * y + im * x
        qmm *= 2 * m + 1
    return out


def sh_basis(dirs: np.ndarray, order: int) -> np.ndarray:
    """Real SH basis at unit directions, (..., (order+1)²)."""
    try:
        from fitting.sh import sh_basis as real  # type: ignore[attr-defined]
    except ImportError:
        return _sh_basis_local(dirs, order)
    d = np.asarray(dirs, dtype=np.float64)
    flat = np.asarray(real(d.reshape(-1, 3), order), dtype=np.float64)
    return flat.reshape(d.shape[:-1] + (flat.shape[-1],))


def clamped_cosine_sh(order: int) -> np.ndarray:
    """Â_l of max(cos θ, 0) (Ramamoorthi & Hanrahan 2001, eq. 8-9): π, 2π/3, π/4, 0, -π/24, …"""
    a = np.zeros(order + 1)
    for l in range(order + 1):
        if l == 0:
            a[l] = math.pi
        elif l == 1:
            a[l] = 2 * math.pi / 3
        elif l % 2 == 1:
            a[l] = 0.0
        else:
            a[l] = (2 * math.pi * (-1) ** (l // 2 - 1) / ((l + 2) * (l - 1))
                    * math.factorial(l) / (2 ** l * math.factorial(l // 2) ** 2))
    return a


def project_sh(envmap: np.ndarray, order: int, mapping: str) -> np.ndarray:
    """L_k = Σ_pixels L(ω) Y_k(ω) Ω(pixel), ((order+1)², 3)."""
    try:
        from fitting.sh import project_sh as real  # type: ignore[attr-defined]
    except ImportError:
        from irradiance import probe

        h, w = envmap.shape[:2]
        dirs = probe.directions(h, w, mapping)
        omega = probe.solid_angle(h, w, mapping)
        basis = sh_basis(dirs, order).reshape(-1, (order + 1) ** 2)
        weighted = (np.asarray(envmap, np.float64)[..., :3] * omega[..., None]).reshape(-1, 3)
        return basis.T @ weighted
    return np.asarray(real(envmap, order, mapping), dtype=np.float64)


def irradiance_sh(coeffs: np.ndarray) -> np.ndarray:
    """E_k = Â_l L_k: the irradiance E(n) = Σ E_k Y_k(n) of radiance coefficients L_k."""
    try:
        from fitting.sh import irradiance_sh as real  # type: ignore[attr-defined]
    except ImportError:
        coeffs = np.asarray(coeffs, dtype=np.float64)
        order = int(round(math.sqrt(coeffs.shape[0]))) - 1
        a = clamped_cosine_sh(order)
        per_k = np.concatenate([np.full(2 * l + 1, a[l]) for l in range(order + 1)])
        return coeffs * per_k[:, None]
    return np.asarray(real(coeffs), dtype=np.float64)
