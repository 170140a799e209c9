"""Real spherical harmonics in JAX: basis, projection, least-squares fits, windows, irradiance.

Basis (DESIGN.md): real, orthonormal on the unit sphere, index ``k = l(l+1) + m``,
evaluated on the world unit direction ``(x, y, z)``, no Condon–Shortley phase:

    Y_l0   = P̄_l^0(z)
    Y_lm   = √2 P̄_l^m(z) · Re (x + i y)^m / sin^m θ      (m > 0)
    Y_l,−m = √2 P̄_l^m(z) · Im (x + i y)^m / sin^m θ

with ``P̄_l^m = √((2l+1)/4π · (l−m)!/(l+m)!) P_l^m`` the normalised associated
Legendre functions (polar axis +Z, azimuth ``atan2(y, x)``). Band 1 is
``0.488603 (y, z, x)`` for ``m = −1, 0, 1``; band 2 is ``1.092548 xy``,
``1.092548 yz``, ``0.315392 (3z² − 1)``, ``1.092548 xz``, ``0.546274 (x² − y²)``.

Numerics: the ``sin^m θ`` factor is carried by ``C_m + i S_m = (x + i y)^m``
(``C_m = x C_{m−1} − y S_{m−1}``, ``S_m = x S_{m−1} + y C_{m−1}``), so nothing
divides by ``sin θ``; the Legendre part uses the standard stable recurrences of
the fully normalised functions (e.g. Holmes & Featherstone 2002, eqs. 11–13):

    P̄_m^m     = P̄_{m−1}^{m−1} √((2m+1)/(2m)),           P̄_0^0 = 1/√(4π)
    P̄_{m+1}^m = √(2m+3) z P̄_m^m
    P̄_l^m     = a_lm (z P̄_{l−1}^m − b_lm P̄_{l−2}^m),
    a_lm = √((4l²−1)/(l²−m²)),  b_lm = √(((l−1)²−m²)/(4(l−1)²−1)).

Every quantity stays O(1) (|C_m|, |S_m| ≤ 1), so float32 is right to ~1e-6
at order 20 and beyond (tested to order 20 against SciPy).

Irradiance (Ramamoorthi & Hanrahan 2001, "An efficient representation for
irradiance environment maps", eqs. 7–9): ``E_lm = Â_l L_lm`` with the clamped
cosine's coefficients ``Â_0 = π``, ``Â_1 = 2π/3``, ``Â_l = 0`` for odd ``l > 1`` and
``Â_l = 2π (−1)^{l/2−1} / ((l+2)(l−1)) · l! / (2^l ((l/2)!)²)`` for even ``l ≥ 2``.

Public functions: :func:`sh_basis`, :func:`eval_sh`, :func:`project_sh`,
:func:`fit_sh`, :func:`irradiance_sh`, :func:`clamped_cosine_coefficients`,
:func:`window_sh`, :func:`sh_order`, :func:`fibonacci_directions`.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np

from irradiance import InputError, probe
from irradiance._errors import check_finite

__all__ = [
    "sh_basis",
    "basis_array",
    "eval_sh",
    "eval_sh_latlong",
    "project_sh",
    "fit_sh",
    "irradiance_sh",
    "clamped_cosine_coefficients",
    "window_sh",
    "sh_order",
    "band_of_index",
    "fibonacci_directions",
    "WINDOWS",
]

WINDOWS = ("none", "hann", "lanczos", "dering")
_BLOCK = 16384  # pixels per step of the projection scan (bucketed: no retracing per size)


# --------------------------------------------------------------------------- basis
def to_device(array, dtype=None) -> jax.Array:
    """A NumPy array (or anything ``np.asarray`` takes) as a JAX array, without compiling anything.

    In JAX 0.10, ``jnp.asarray`` of a NumPy array compiles a ``jit(stage)`` program for each new shape
    and dtype: 20 of the 46 compilations of a batch worker's first lighting fit, about 25 ms each of
    tracing and lowering even when the persistent cache holds them. ``jax.device_put`` only copies
    (float64 becomes float32 unless x64 is on, as with ``jnp.asarray``). A JAX array passes through.
    """
    if isinstance(array, jax.Array):
        return array if dtype is None or array.dtype == dtype else array.astype(dtype)
    return jax.device_put(np.asarray(array, dtype))


def _check_order(order) -> int:
    if isinstance(order, bool) or int(order) != order or order < 0:
        raise InputError(f"SH order={order!r} must be a non-negative integer")
    return int(order)


def sh_order(n_coefficients: int) -> int:
    """The order L of ``(L+1)²`` coefficients."""
    order = math.isqrt(int(n_coefficients)) - 1
    if (order + 1) ** 2 != n_coefficients:
        raise InputError(f"{n_coefficients} SH coefficients is not (L+1)² for any order L")
    return order


def band_of_index(order: int) -> np.ndarray:
    """``l`` of each coefficient index ``k = l(l+1)+m``, shape ``((order+1)²,)``."""
    return np.concatenate([np.full(2 * l + 1, l) for l in range(order + 1)])


@functools.lru_cache(maxsize=None)
def _recurrence_tables(order: int):
    """Per band l: (A_l, B_l, E_l) over m = 0..order with P̄_l = A_l z P̄_{l−1} − B_l P̄_{l−2} + E_l."""
    n = order + 1
    p_mm = np.empty(n)
    p_mm[0] = 1.0 / math.sqrt(4.0 * math.pi)
    for m in range(1, n):
        p_mm[m] = p_mm[m - 1] * math.sqrt((2 * m + 1) / (2 * m))
    tables = []
    for l in range(n):
        a, b, e = np.zeros(n), np.zeros(n), np.zeros(n)
        for m in range(l - 1):  # m ≤ l − 2: the three-term recurrence
            alm = math.sqrt((4 * l * l - 1) / (l * l - m * m))
            blm = math.sqrt(((l - 1) ** 2 - m * m) / (4 * (l - 1) ** 2 - 1))
            a[m], b[m] = alm, alm * blm
        if l >= 1:
            a[l - 1] = math.sqrt(2 * l + 1)  # P̄_l^{l−1} = √(2l+1) z P̄_{l−1}^{l−1}
        e[l] = p_mm[l]  # P̄_l^l is a constant once sin^l θ is moved into (x + iy)^l
        tables.append((a, b, e))
    return tables


@functools.lru_cache(maxsize=None)
def _assembly_tables(order: int):
    """For each k = l(l+1)+m: its band l, |m|, whether it takes sin (m < 0), and √2 or 1."""
    ls = band_of_index(order)
    ms = np.concatenate([np.arange(-l, l + 1) for l in range(order + 1)])
    return ls, np.abs(ms), ms < 0, np.where(ms == 0, 1.0, math.sqrt(2.0))


def _basis(d: jax.Array, order: int) -> jax.Array:
    """(N, 3) unit directions → (N, (order+1)²).

    The Legendre recurrence runs as a ``lax.scan`` over l, vectorised over m,
    and the columns are gathered at the end: a small graph whatever the order,
    so compiling order 20 costs about what order 2 does.
    """
    x, y, z = d[:, 0:1], d[:, 1:2], d[:, 2:3]
    dtype = d.dtype
    n = order + 1

    def power_step(carry, _):
        c, s = carry
        nxt = (x * c - y * s, x * s + y * c)
        return nxt, nxt

    ones, zeros = jnp.ones_like(x), jnp.zeros_like(x)
    _, (cos_rest, sin_rest) = jax.lax.scan(power_step, (ones, zeros), None, length=order)
    cos_m = jnp.concatenate([ones[None], cos_rest], 0)[..., 0]  # (L+1, N): Re (x + iy)^m
    sin_m = jnp.concatenate([zeros[None], sin_rest], 0)[..., 0]  # Im (x + iy)^m

    tables = _recurrence_tables(order)
    a_tab = np.stack([t[0] for t in tables]).astype(np.float64)
    b_tab = np.stack([t[1] for t in tables]).astype(np.float64)
    e_tab = np.stack([t[2] for t in tables]).astype(np.float64)

    def legendre_step(carry, row):
        p_prev, p_prev2 = carry
        a, b, e = row
        p = a[None] * z * p_prev - b[None] * p_prev2 + e[None]
        return (p, p_prev), p

    start = (jnp.zeros((d.shape[0], n), dtype), jnp.zeros((d.shape[0], n), dtype))
    rows = (jnp.asarray(a_tab, dtype), jnp.asarray(b_tab, dtype), jnp.asarray(e_tab, dtype))
    _, p_all = jax.lax.scan(legendre_step, start, rows)  # (L+1 bands, N, L+1 orders m)
    ls, ms, use_sin, factor = _assembly_tables(order)
    ls, ms = jnp.asarray(ls, jnp.int32), jnp.asarray(ms, jnp.int32)
    legendre = p_all[ls, :, ms]  # (K, N)
    trig = jnp.where(jnp.asarray(use_sin)[:, None], sin_m[ms], cos_m[ms])
    return (jnp.asarray(factor, dtype)[:, None] * legendre * trig).T


_basis_jit = jax.jit(_basis, static_argnums=1)

#: :func:`basis_array` evaluates an order at the first of these that is at least as high, and slices: two
#: compiled programs per row count serve every order ≤ 16. One bucket at 16 made the basis of a lighting
#: fit's removed pixels (6483 of them for royal_esplanade's lights, padded to 8192) cost 11 ms at order 4,
#: a fifth of a 1k ``lights="auto"`` fit; evaluated at 4 it costs under 1 ms.
BASIS_BUCKET_ORDERS = (4, 16)
#: ... for at most this many directions (above it the extra columns would cost more than a compilation).
BASIS_BUCKET_POINTS = 8192


def basis_array(directions, order: int) -> np.ndarray:
    """:func:`sh_basis` in float64 as a NumPy array, two compilations per row count for every order ≤ 16.

    The real SH are ordered by band, so the basis of order L is the first ``(L+1)²`` columns of
    any higher order's. A lighting fit evaluates a few small sets of directions (the error
    normals, the removed lights' pixels) at several orders; each (shape, order) pair was a
    program of its own, 0.2–0.37 s to compile (a sixth of a ``light`` call with an empty
    compilation cache). Up to :data:`BASIS_BUCKET_POINTS` directions, the basis is evaluated at the
    first of :data:`BASIS_BUCKET_ORDERS` at least ``order`` and sliced, so orders share programs; rows are always
    padded to a power of two (at least 2048), so sizes share them too. The values are those of
    ``sh_basis`` at ``order`` (the recurrence for band l never reads higher bands, nor row i
    another row).
    """
    order = _check_order(order)
    d = np.asarray(directions, np.float64)
    if d.ndim != 2 or d.shape[-1] != 3:
        raise InputError(f"directions have shape {d.shape}; expected (N, 3)")
    n = d.shape[0]
    # rows padded (with +Z) to a power of two, at least 2048: few shapes, few programs
    rows = max(2048, 1 << max(n - 1, 0).bit_length())
    at = next((b for b in BASIS_BUCKET_ORDERS if b >= order), order) if n <= BASIS_BUCKET_POINTS else order
    d = np.concatenate([d, np.tile([[0.0, 0.0, 1.0]], (rows - n, 1))]) if rows > n else d
    with jax.enable_x64(True):
        full = np.asarray(_basis_jit(to_device(d), at), np.float64)
    return full[:n, : (order + 1) ** 2]


def sh_basis(directions, order: int) -> jax.Array:
    """Real orthonormal SH ``Y_k(ω)`` at unit directions ``(N, 3)`` → ``(N, (order+1)²)``.

    A JAX function of the directions (differentiable, jit-compatible with
    ``order`` static); computed in the directions' dtype. Directions must be
    unit vectors (the polynomial form does not normalise them).
    """
    order = _check_order(order)
    d = to_device(directions)  # a JAX array (a tracer too) passes through
    if d.ndim != 2 or d.shape[-1] != 3:
        raise InputError(f"directions have shape {d.shape}; expected (N, 3)")
    if not jnp.issubdtype(d.dtype, jnp.floating):
        d = d.astype(jnp.float32)
    return _basis_jit(d, order)


@jax.jit
def _eval(coeffs, d):
    return _basis(d, sh_order(coeffs.shape[0])) @ coeffs


def eval_sh(coeffs, directions) -> np.ndarray:
    """``f(ω) = Σ_k c_k Y_k(ω)`` at unit directions ``(N, 3)``: ``(N, C)`` NumPy float32.

    ``coeffs``: ``((L+1)², C)`` (or ``((L+1)²,)`` → ``(N,)``). Whether the
    result is radiance or irradiance is whatever the coefficients are: pass
    :func:`irradiance_sh` coefficients to get the irradiance ``E(n)``
    (W m⁻² for radiance in W m⁻² sr⁻¹); ``E/π`` is the exit radiance of a
    white Lambertian surface.
    """
    c = np.asarray(coeffs, np.float32)
    squeeze = c.ndim == 1
    c = c[:, None] if squeeze else c
    sh_order(c.shape[0])
    d = np.asarray(directions, np.float32)
    if d.ndim != 2 or d.shape[-1] != 3:
        raise InputError(f"directions have shape {d.shape}; expected (N, 3)")
    check_finite("directions", d)
    out = np.asarray(_eval(to_device(c), to_device(d)))
    return out[:, 0] if squeeze else out


# --------------------------------------------------------------------------- projection
@functools.partial(jax.jit, static_argnums=2)
def _project_blocks(d_blocks, w_blocks, order):
    def step(acc, block):
        d, w = block
        return acc + _basis(d, order).T @ w, None

    k = (order + 1) ** 2
    init = jnp.zeros((k, w_blocks.shape[-1]), w_blocks.dtype)
    return jax.lax.scan(step, init, (d_blocks, w_blocks))[0]


def _bucket(n: int) -> int:
    """Number of scan blocks, rounded up to a power of two to bound recompilations."""
    blocks = max(1, -(-n // _BLOCK))
    return 1 << (blocks - 1).bit_length()


def project_weighted(directions: np.ndarray, weighted: np.ndarray, order: int) -> np.ndarray:
    """``c_k = Σ_i Y_k(ω_i) w_i`` for directions ``(N, 3)`` and weights ``(N, C)`` (float32, jitted)."""
    order = _check_order(order)
    n, channels = weighted.shape
    blocks = _bucket(n)
    pad = blocks * _BLOCK - n
    d = np.concatenate([np.asarray(directions, np.float32), np.tile([[0, 0, 1]], (pad, 1)).astype(np.float32)])
    w = np.concatenate([np.asarray(weighted, np.float32), np.zeros((pad, channels), np.float32)])
    out = _project_blocks(to_device(d.reshape(blocks, _BLOCK, 3)), to_device(w.reshape(blocks, _BLOCK, channels)),
                          order)
    return np.asarray(out, np.float64)


@functools.lru_cache(maxsize=4)
def _probe_geometry(h: int, w: int, mapping: str, distance) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """``(valid (H, W), directions (N, 3), solid angles (N,), every pixel valid)`` of a probe shape with no
    user mask, read-only: they depend on the shape alone, and computing them was a third of a 1k fit."""
    valid = probe.valid_mask(h, w, mapping, distance=distance)
    dirs = probe.directions(h, w, mapping, distance=distance)[valid]
    omega = probe.solid_angle(h, w, mapping, distance=distance)[valid]
    for a in (valid, dirs, omega):
        a.setflags(write=False)
    return valid, dirs, omega, bool(valid.all())


def _probe_samples(envmap, mapping, distance=None, mask=None):
    """Directions (N, 3), solid angles (N,), radiance (N, C) of a probe's valid pixels."""
    envmap = np.asarray(envmap)
    h, w = probe.check_image(envmap, mapping)
    if mask is None:
        valid, dirs, omega, every = _probe_geometry(int(h), int(w), mapping, None if distance is None else float(distance))
        flat = envmap.reshape(-1, envmap.shape[-1]) if every else envmap[valid]
        return dirs, omega, flat.astype(np.float64)
    valid = probe.valid_mask(h, w, mapping, distance=distance, mask=mask)
    dirs = probe.directions(h, w, mapping, distance=distance)[valid]
    omega = probe.solid_angle(h, w, mapping, distance=distance)[valid]
    return dirs, omega, envmap[valid].astype(np.float64)


# A cyclic permutation d' = (z, x, y): in the primed frame a lat-long row (constant y = cos θ)
# has constant z', so the basis separates into (row part) × (column part).
_CYCLE = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def _rotation_nodes(order: int):
    """Gauss product nodes (M, 3) and weights (M,) exact for polynomials of degree ≤ 2·order."""
    z, wz = np.polynomial.legendre.leggauss(order + 1)
    n_phi = 2 * order + 2
    phi = np.arange(n_phi) * 2 * np.pi / n_phi
    zz, pp = np.meshgrid(z, phi, indexing="ij")
    s = np.sqrt(1 - zz**2)
    d = np.stack([s * np.cos(pp), s * np.sin(pp), zz], -1).reshape(-1, 3)
    return d, np.repeat(wz, n_phi) * 2 * np.pi / n_phi


@functools.lru_cache(maxsize=8)
def _latlong_tables(height: int, order: int):
    """The image-independent factors of :func:`_project_latlong`, float64, cached:

    ``row_factor`` (H, K): the basis at the primed row directions ``(sin θ_i, 0, cos θ_i)``
    at the columns ``k(l, |m|)``, and the rotation ``M`` with ``Y(d) = M Y(A d)`` for the
    permutation A (block-diagonal per band; by orthonormality ``M = ∫ Y(d) Y(A d)ᵀ dω``,
    evaluated exactly by a Gauss product rule of degree ≥ 2·order). One float64 basis
    evaluation (one compilation) serves both.
    """
    theta = np.pi * (np.arange(height) + 0.5) / height
    primed_rows = np.stack([np.sin(theta), np.zeros(height), np.cos(theta)], -1)  # y' = 0: cos = 1, sin = 0
    d, w = _rotation_nodes(order)
    y = basis_array(np.concatenate([primed_rows, d, d @ _CYCLE.T]), order)
    rows, y_nodes, y_rot = y[:height], y[height:height + len(d)], y[height + len(d):]
    ls, ms, _, _ = _assembly_tables(order)
    return rows[:, ls * (ls + 1) + ms], (y_nodes * w[:, None]).T @ y_rot


def _cycle_rotation(order: int) -> np.ndarray:
    """M with Y(d) = M Y(A d) for the permutation A above (see :func:`_latlong_tables`), float64."""
    return _latlong_tables(1, order)[1]


def _latlong_column_tables(width: int, order: int) -> tuple[np.ndarray, np.ndarray]:
    """``cos`` and ``sin`` of ``m(π − φ_j)`` at a lat-long's column centres ``φ_j``, ``m = 0..order``:
    the column part of the separable basis (:func:`_project_latlong`, :func:`eval_sh_latlong`), (W, L+1) each."""
    phi = 2 * np.pi * (np.arange(width) + 0.5) / width
    angles = np.outer(np.pi - phi, np.arange(order + 1))
    return np.cos(angles), np.sin(angles)


@functools.partial(jax.jit, static_argnums=6)
def _project_latlong_jit(image, omega_rows, cos_table, sin_table, row_factor, rotation, order):
    f_cos = jnp.einsum("hwc,wm->hmc", image, cos_table)  # Σ_j L_ij cos(m(π − φ_j))
    f_sin = jnp.einsum("hwc,wm->hmc", image, sin_table)
    _, ms, use_sin, _ = _assembly_tables(order)
    ms = jnp.asarray(ms, jnp.int32)
    f = jnp.where(jnp.asarray(use_sin)[None, :, None], f_sin[:, ms], f_cos[:, ms])  # (H, K, C)
    primed = jnp.einsum("h,hk,hkc->kc", omega_rows, row_factor, f)
    return rotation @ primed


def _project_latlong(image: np.ndarray, order: int) -> np.ndarray:
    """:func:`project_sh` for a full lat-long, summed separably (the same quadrature).

    With ``d' = A d`` (a cyclic permutation of the axes) a lat-long pixel has
    ``z' = cos θ_i`` and ``x' + i y' = sin θ_i e^{i(π − φ_j)}``, so
    ``Y_lm(A d_ij) = √2 P̄_l^|m|(cos θ_i) sin^|m| θ_i · cos or sin(|m|(π − φ_j))``
    and ``c'_k = Σ_i Ω_i R_k(θ_i) Σ_j L_ij T_m(φ_j)``: a (W × 2L+1) matrix product
    per row instead of the (N × K) basis; ``c = M c'`` rotates back (``Y(d) = M Y(A d)``).
    """
    h, w = image.shape[:2]
    omega_rows = probe.solid_angle(h, w, "equirect")[:, 0]
    cos_table, sin_table = _latlong_column_tables(w, order)
    row_factor, rotation = _latlong_tables(h, order)  # √2 P̄_l^|m| sin^|m| θ (or P̄_l^0), and M
    f32 = lambda a: to_device(a, np.float32)  # noqa: E731 - cast in NumPy: no conversion compiled per shape
    out = _project_latlong_jit(f32(image), f32(omega_rows), f32(cos_table), f32(sin_table), f32(row_factor),
                               f32(rotation), order)
    return np.asarray(out, np.float64)


@functools.partial(jax.jit, static_argnums=5)
def _synthesise_latlong(coeffs_primed, row_factor, cos_table, sin_table, pick, order):
    """``f_ij = Σ_k c'_k R_k(θ_i) T_k(φ_j)`` (:func:`eval_sh_latlong`): the rows' sums per |m| and cos/sin
    first (``pick`` (K, 2(L+1)) one-hot), then one product with the column tables."""
    per_m = jnp.einsum("hk,kc,km->hmc", row_factor, coeffs_primed, pick)      # (H, 2(L+1), C)
    n = order + 1
    return (jnp.einsum("hmc,wm->hwc", per_m[:, :n], cos_table)
            + jnp.einsum("hmc,wm->hwc", per_m[:, n:], sin_table))


def eval_sh_latlong(coeffs, height: int) -> np.ndarray:
    """:func:`eval_sh` at the pixel centres of a ``(height, 2·height)`` lat-long: ``(H, 2H, C)`` float32
    (``(H, 2H)`` for ``((L+1)²,)`` coefficients), at the directions of :func:`irradiance.probe.directions`.

    Separable, like :func:`project_sh`'s lat-long sums run backwards: with ``c' = Mᵀ c`` (``Y(d) = M Y(A d)``,
    :func:`_latlong_tables`), ``f(θ_i, φ_j) = Σ_k c'_k R_k(θ_i) T_k(φ_j)``, where ``R_k`` is the basis at
    the primed row direction and ``T_k`` is ``cos`` or ``sin`` of ``|m|(π − φ_j)``. That is an (H × K) and
    a (W × 2L+2) table instead of the (H·W × K) basis, and the tables come from the SH basis program that
    the lighting fits compile anyway (:func:`basis_array`): a fresh process compiles only this small
    product (about 0.1 s), where the basis at every pixel's direction was 0.25–0.4 s.
    """
    c = np.asarray(coeffs, np.float64)
    squeeze = c.ndim == 1
    c = c[:, None] if squeeze else c
    order = sh_order(c.shape[0])
    check_finite("coefficients", c)
    if isinstance(height, bool) or int(height) != height or height < 1:
        raise InputError(f"height={height!r} must be a positive whole number of pixels")
    height = int(height)
    cos_table, sin_table = _latlong_column_tables(2 * height, order)
    row_factor, rotation = _latlong_tables(height, order)
    _, ms, use_sin, _ = _assembly_tables(order)
    pick = np.zeros((len(ms), 2 * (order + 1)))
    pick[np.arange(len(ms)), ms + (order + 1) * use_sin] = 1.0
    f32 = lambda a: to_device(a, np.float32)  # noqa: E731 - cast in NumPy: no conversion compiled per shape
    out = _synthesise_latlong(f32(rotation.T @ c), f32(row_factor), f32(cos_table), f32(sin_table), f32(pick),
                              order)
    out = np.asarray(out)
    return out[..., 0] if squeeze else out


def project_sh(envmap, order: int, mapping: str = "equirect", *, distance=None, mask=None) -> np.ndarray:
    """SH coefficients of a probe's radiance by solid-angle quadrature, ``((order+1)², C)``.

    ``L_k = Σ_pixels L(ω_i) Y_k(ω_i) Ω_i`` over the valid pixels of
    ``mapping`` (:mod:`irradiance.probe`, exact pixel solid angles ``Ω_i``),
    the discrete form of ``L_k = ∫ L Y_k dω``. Units: those of the radiance.
    ``mask`` (bool, True = usable) drops pixels; for a probe with large holes
    prefer :func:`fit_sh`. Computed in float32, jitted: for a full lat-long the
    same sum is taken separably (:func:`_project_latlong`, rows × columns, ~50×
    faster), otherwise as a scan over pixel blocks of ``basis.T @ (L Ω)``;
    relative error ~1e-6 of the largest coefficient either way.
    """
    order = _check_order(order)
    if mapping == "equirect" and mask is None:
        envmap = np.asarray(envmap)
        probe.check_image(envmap, mapping)
        return _project_latlong(envmap, order)
    dirs, omega, radiance = _probe_samples(envmap, mapping, distance, mask)
    return project_weighted(dirs, radiance * omega[:, None], order)


# --------------------------------------------------------------------------- irradiance
def clamped_cosine_coefficients(order: int) -> np.ndarray:
    """``Â_l`` for ``l = 0..order`` (Ramamoorthi & Hanrahan 2001, eq. 8–9), float64.

    ``max(0, cos γ) = Σ_l Â_l (2l+1)/(4π) P_l(cos γ)`` in the sense that the
    convolution of ``L`` with the clamped cosine has ``E_lm = Â_l L_lm``.
    """
    order = _check_order(order)
    a = np.zeros(order + 1)
    for l in range(order + 1):
        if l == 0:
            a[l] = math.pi
        elif l == 1:
            a[l] = 2 * math.pi / 3
        elif l % 2 == 0:
            central = math.comb(l, l // 2) / 2.0**l  # l! / (2^l ((l/2)!)²), exact
            a[l] = 2 * math.pi * (-1) ** (l // 2 - 1) / ((l + 2) * (l - 1)) * central
    return a


def irradiance_sh(coeffs) -> np.ndarray:
    """Irradiance coefficients ``E_lm = Â_l L_lm`` from radiance coefficients ``L_lm``.

    ``E(n) = ∫ L(ω) max(0, n·ω) dω`` (W m⁻² for ``L`` in W m⁻² sr⁻¹), i.e. the
    irradiance, **not** divided by π: a white Lambertian surface has exit radiance
    ``E/π``. Ramamoorthi & Hanrahan 2001, eq. 7. Shape and dtype follow ``coeffs``.
    """
    c = np.asarray(coeffs, np.float64)
    order = sh_order(c.shape[0])
    a = clamped_cosine_coefficients(order)[band_of_index(order)]
    return c * (a[:, None] if c.ndim == 2 else a)


# --------------------------------------------------------------------------- windows
def fibonacci_directions(n: int) -> np.ndarray:
    """``n`` nearly uniform unit directions (a spherical Fibonacci lattice), float64 ``(n, 3)``."""
    i = np.arange(n) + 0.5
    y = 1 - 2 * i / n
    r = np.sqrt(np.maximum(0.0, 1 - y * y))
    phi = i * math.pi * (3 - math.sqrt(5))
    return np.stack([r * np.sin(phi), y, -r * np.cos(phi)], -1)


_DERING_BASIS_ORDER = 16  # dering checks at orders ≤ 16 share one basis table (one compilation)


@functools.lru_cache(maxsize=4)
def _fibonacci_basis(n: int, order: int) -> np.ndarray:
    """The SH basis to ``order`` at :func:`fibonacci_directions` ``(n)``, float64 from float32, cached."""
    return np.asarray(sh_basis(fibonacci_directions(n).astype(np.float32), order), np.float64)


def _window_factors(kind: str, order: int, strength: float = 0.0) -> np.ndarray:
    l = np.arange(order + 1, dtype=np.float64)
    if kind == "none":
        return np.ones(order + 1)
    if kind == "hann":
        return 0.5 * (1 + np.cos(np.pi * l / (order + 1)))
    if kind == "lanczos":
        return np.sinc(l / (order + 1))
    if kind == "dering":
        return 1.0 / (1.0 + strength * (l * (l + 1)) ** 2)
    raise InputError(f"unknown SH window {kind!r}; use one of {', '.join(WINDOWS)}")


def window_sh(coeffs, kind: str = "hann", *, target: str = "radiance", check_directions: int = 8192,
              return_factors: bool = False):
    """Multiply each band ``l`` of ``coeffs ((L+1)², C)`` by a window ``w_l`` to tame ringing.

    ``"hann"``: ``w_l = (1 + cos(π l/(L+1)))/2``; ``"lanczos"``: ``w_l =
    sinc(l/(L+1))``; ``"none"``: 1. ``"dering"`` (after Sloan 2008, "Stupid
    Spherical Harmonics (SH) Tricks", GDC, the windowing section): the
    minimiser of ``‖f − f_L‖² + λ ‖Δ f‖²`` gives ``w_l = 1/(1 + λ l²(l+1)²)``; λ is
    the smallest value (bisection in log λ) for which the windowed ``target``
    (``"radiance"``: the function itself; ``"irradiance"``: its clamped-cosine
    convolution) is non-negative, in every channel, on ``check_directions``
    Fibonacci directions; λ = 0 if it already is.

    Returns the windowed coefficients (float64), and the factors ``w_l`` (and λ)
    when ``return_factors``.
    """
    c = np.asarray(coeffs, np.float64)
    squeeze = c.ndim == 1
    c = c[:, None] if squeeze else c
    order = sh_order(c.shape[0])
    bands = band_of_index(order)
    if target not in ("radiance", "irradiance"):
        raise InputError(f"target={target!r} must be 'radiance' or 'irradiance'")
    strength = 0.0
    if kind == "dering":
        base = irradiance_sh(c) if target == "irradiance" else c
        basis = _fibonacci_basis(int(check_directions), max(order, _DERING_BASIS_ORDER))[:, : c.shape[0]]

        def worst(lam):  # most negative value relative to the mean (Y_00 term)
            f = basis @ (base * _window_factors("dering", order, lam)[bands][:, None])
            scale = np.maximum(np.abs(base[0]) / math.sqrt(4 * math.pi), 1e-30)
            return float(np.min(f / scale))

        if worst(0.0) < 0:
            lo, hi = 0.0, 1e-6
            while worst(hi) < 0 and hi < 1e6:
                lo, hi = hi, hi * 10
            if worst(hi) < 0:
                raise InputError("dering: no window makes this function non-negative (is its mean negative?)")
            for _ in range(50):  # geometric bisection on λ
                mid = math.sqrt(lo * hi) if lo > 0 else hi / 10
                if worst(mid) < 0:
                    lo = mid
                else:
                    hi = mid
            strength = hi
    factors = _window_factors(kind, order, strength)
    out = c * factors[bands][:, None]
    out = out[:, 0] if squeeze else out
    if return_factors:
        return out, factors, strength
    return out


# --------------------------------------------------------------------------- least squares
def fit_sh(directions, values, order: int, *, weights=None, regularization: float = 0.0,
           laplacian_power: float = 0.0, prior=None, return_covariance: bool = False):
    """Least-squares SH fit to scattered samples: ``((order+1)², C)`` float64.

    Minimises ``Σ_i w_i ‖Σ_k c_k Y_k(ω_i) − v_i‖² + λ Σ_k (l_k(l_k+1))^p c_k²``
    with ``λ = regularization`` and ``p = laplacian_power`` (``p = 0``: Tikhonov,
    ``p = 1``: the Dirichlet energy ``‖∇f‖²``, ``p = 2``: ``‖Δf‖²``, the
    Laplacian power that damps ringing). For partial or sparse data: one
    hemisphere, a masked probe. Weights ``w_i`` are e.g. the samples' solid
    angles (then λ = 0 on the full sphere reproduces :func:`project_sh`).

    Solved as the normal equations ``(Yᵀ W Y + λ D) c = Yᵀ W v`` by one
    Cholesky solve (lineax) in float64 inside ``jax.enable_x64(True)``; the
    normal equations square the condition number, so the function refuses a
    system whose condition number exceeds 1e12 (too few samples, a hemisphere
    at high order without regularisation) with what to change.

    With ``prior`` (``"default"``, a :class:`fitting.LightingPrior` or a ``.npz`` path) the
    samples are RGB radiance and ``weights`` their solid angles (sr, required): the fit is
    the SH of the samples completed by the prior's posterior where they do not reach
    (:func:`fitting._lighting_prior.fit_sh_with_prior`), a MAP fit from partial data.
    ``return_covariance=True`` (with a prior) also returns its posterior covariance
    ``(3K, 3K)`` (coefficient-major): ``(coefficients, covariance)``.
    """
    order = _check_order(order)
    d = np.asarray(directions, np.float64)
    v = np.asarray(values, np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise InputError(f"directions have shape {d.shape}; expected (N, 3)")
    squeeze = v.ndim == 1
    v = v[:, None] if squeeze else v
    if v.shape[0] != d.shape[0]:
        raise InputError(f"values have {v.shape[0]} rows but directions {d.shape[0]}; give one value per direction")
    check_finite("directions", d)
    check_finite("values", v)
    norms = np.linalg.norm(d, axis=1)
    if np.any(np.abs(norms - 1) > 1e-3):
        raise InputError("directions must be unit vectors (normalise them first)")
    d = d / norms[:, None]
    w = np.ones(d.shape[0]) if weights is None else np.asarray(weights, np.float64)
    if w.shape != (d.shape[0],) or np.any(w < 0) or not np.all(np.isfinite(w)):
        raise InputError(f"weights must be {d.shape[0]} finite non-negative numbers")
    if regularization < 0 or laplacian_power < 0:
        raise InputError("regularization and laplacian_power must be >= 0")
    if prior is not None:
        from ._lighting_prior import fit_sh_with_prior

        if weights is None:
            raise InputError("fit_sh with a prior needs weights: the samples' solid angles in steradians")
        if regularization or laplacian_power:
            raise InputError("fit_sh: give a prior or a regularization, not both (the prior is the regulariser)")
        if squeeze:
            raise InputError("fit_sh with the lighting prior needs RGB values (N, 3)")
        return fit_sh_with_prior(d, v, w, order, prior, return_covariance=return_covariance)
    if return_covariance:
        raise InputError("fit_sh: return_covariance needs a prior (a least-squares fit without one has no posterior)")
    bands = band_of_index(order).astype(np.float64)
    penalty = float(regularization) * (bands * (bands + 1)) ** float(laplacian_power)
    if laplacian_power == 0:
        penalty = np.full_like(bands, float(regularization))
    with jax.enable_x64(True):
        coeffs, cond, result_ok = _solve_normal(to_device(d), to_device(v), to_device(w), to_device(penalty), order)
        coeffs, cond, result_ok = np.asarray(coeffs), float(cond), bool(result_ok)
    if not np.isfinite(cond) or cond > 1e12:
        raise InputError(
            f"fit_sh: the samples do not determine order-{order} SH (normal-equation condition number "
            f"{cond:.3g}); add regularization > 0, lower the order, or give samples over more of the sphere"
        )
    if not result_ok or not np.all(np.isfinite(coeffs)):
        raise RuntimeError("fit_sh: the lineax Cholesky solve failed on a well-conditioned system")
    return coeffs[:, 0] if squeeze else coeffs


@functools.partial(jax.jit, static_argnums=4)
def _solve_normal(d, v, w, penalty, order):
    basis = _basis(d, order)
    gram = basis.T @ (basis * w[:, None]) + jnp.diag(penalty)
    rhs = basis.T @ (v * w[:, None])
    eig = jnp.linalg.eigvalsh(gram)
    cond = eig[-1] / jnp.maximum(eig[0], 1e-300)
    operator = lx.MatrixLinearOperator(gram, lx.positive_semidefinite_tag)
    solve = jax.vmap(lambda b: lx.linear_solve(operator, b, lx.Cholesky(), throw=False), in_axes=1, out_axes=0)
    sol = solve(rhs)
    ok = jnp.all(sol.result == lx.RESULTS.successful)
    return sol.value.T, cond, ok
