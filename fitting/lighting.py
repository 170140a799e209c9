"""Lighting from light probes and photographs: the model a scene needs, and how good it is.

* :func:`brute_force_irradiance` — the reference ``E(n) = Σ_i L(ω_i) max(0, n·ω_i) Ω_i``
  over every valid probe pixel (exact pixel solid angles from :mod:`irradiance.probe`).
* :func:`irradiance_error` — the error measure every choice reports (below).
* :func:`fit_lighting` — SH of a fixed order, or ``order="auto"``: the smallest
  order whose irradiance meets a tolerance; optionally ``lights=K | "auto"``
  directional lights (a sun, lamps) plus a low-order SH remainder, chosen when it
  needs fewer parameters for the same error. Every candidate's error is kept.
* :func:`extract_lights` — the dominant light(s) of a probe: direction seeded by
  the ``l = 1`` band, located at the radiance peak, colour and power from the
  pixels above the local background, then refined by least squares.
* :func:`inverse_lighting` / :func:`inverse_lighting_jax` — SH lighting from an
  HDR photograph of a diffuse object with known normals (Ramamoorthi & Hanrahan
  2001, "A signal-processing framework for inverse rendering", §4: Lambertian
  reflection is ``B = ρ/π · E`` and only the bands with ``Â_l ≠ 0`` are seen).

Error measure (``irradiance_error``): on a grid of normals (default the 32 × 16
lat-long pixel centres, :func:`normal_grid`), with Rec. 709 luminance
``E_Y = 0.2126 E_R + 0.7152 E_G + 0.0722 E_B``:
``mean = mean_n |E_Y,model − E_Y,ref| / mean_n E_Y,ref`` and
``max = max_n |E_Y,model − E_Y,ref| / mean_n E_Y,ref``.

Parameter counts (what "cheaper" means): SH of order L has ``3 (L+1)²`` numbers;
a directional light has 5 (2 for its direction, 3 for its RGB irradiance).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import scipy.fft

from irradiance import InputError, probe
from irradiance._errors import check_finite

from . import _traced, _varpro
from .sh import (
    _basis,
    _check_order,
    _probe_geometry,
    _probe_samples,
    band_of_index,
    basis_array,
    clamped_cosine_coefficients,
    eval_sh,
    eval_sh_latlong,
    irradiance_sh,
    project_sh,
    project_weighted,
    sh_basis,
    to_device,
    window_sh,
    WINDOWS,
)

__all__ = [
    "LUMINANCE_WEIGHTS",
    "normal_grid",
    "brute_force_irradiance",
    "irradiance_error",
    "DirectionalLight",
    "LightingCandidate",
    "LightingFit",
    "extract_lights",
    "fit_lighting",
    "InverseLighting",
    "inverse_lighting",
    "inverse_lighting_jax",
]

LUMINANCE_WEIGHTS = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709 / sRGB primaries
_PIXEL_BLOCK = 8192
#: The order :func:`fit_lighting` first projects a probe to where it has no separable sum (any mapping but a
#: whole lat-long, or a mask): the order-≤ 4 candidates and the lights' first batch (``_linear_light_models``)
#: need no more (on the 10 probes of ``experiments/results/lighting_models.md``, order auto stops at ≤ 4 on 6 and
#: SH beside lights on 9)
FIRST_PROJECTION_ORDER = 4


def normal_grid(width: int = 32, height: int = 16) -> np.ndarray:
    """Unit normals at the pixel centres of a ``height × width`` lat-long, ``(H·W, 3)`` float64."""
    if width != 2 * height:
        raise InputError(f"normal grid {width}x{height} must be 2:1 (a lat-long grid)")
    return probe.directions(height, width, "equirect").reshape(-1, 3)


# --------------------------------------------------------------------------- brute force
@jax.jit
def _brute_force(normals, d_blocks, w_blocks):
    def step(acc, block):
        d, w = block
        return acc + jnp.maximum(normals @ d.T, 0.0) @ w, None

    init = jnp.zeros((normals.shape[0], w_blocks.shape[-1]), w_blocks.dtype)
    return jax.lax.scan(step, init, (d_blocks, w_blocks))[0]


def _brute_force_samples(dirs, weighted, normals):
    n, channels = weighted.shape
    blocks = max(1, -(-n // _PIXEL_BLOCK))
    blocks = 1 << (blocks - 1).bit_length()  # bucketed: few shapes, few compilations
    pad = blocks * _PIXEL_BLOCK - n
    d = np.concatenate([dirs, np.tile([[0.0, 0.0, 1.0]], (pad, 1))]).astype(np.float32)
    w = np.concatenate([weighted, np.zeros((pad, channels))]).astype(np.float32)
    out = _brute_force(to_device(normals, np.float32), to_device(d.reshape(blocks, _PIXEL_BLOCK, 3)),
                       to_device(w.reshape(blocks, _PIXEL_BLOCK, channels)))
    return np.asarray(out, np.float64)


#: Largest cached kernel table of :func:`_latlong_grid_irradiance` (bytes); larger probes recompute it.
_KERNEL_CACHE_BYTES = 160 * 2**20


def _kernel_rows(height: int, width: int, grid_height: int, rows) -> np.ndarray:
    """Spectra ``K̂[m, a, i]`` (rfft over columns) of the clamped-cosine kernels of normal rows ``a``.

    ``k_ai[s] = max(0, cos α_a cos θ_i + sin α_a sin θ_i cos(2π (s + (r−1)/2) / W))`` with
    ``r = W / W_n``: the cosine between the normal at column ``j`` and the probe pixel at column
    ``j r − s`` (mod W); the half-pixel offset of the two grids' centres is in the sampling.
    """
    r = width // (2 * grid_height)
    theta = np.pi * (np.arange(height) + 0.5) / height
    alpha = np.pi * (np.asarray(rows) + 0.5) / grid_height
    x = np.cos(2 * np.pi * (np.arange(width) + (r - 1) / 2) / width)
    out = np.empty((width // 2 + 1, len(alpha), height), np.complex64)
    for k, a in enumerate(alpha):
        kernel = np.maximum(np.cos(a) * np.cos(theta)[:, None] + np.sin(a) * np.sin(theta)[:, None] * x, 0.0)
        out[:, k, :] = scipy.fft.rfft(kernel, axis=1).T
    return out


@functools.lru_cache(maxsize=4)
def _kernel_table(height: int, width: int, grid_heights: tuple) -> np.ndarray:
    """:func:`_kernel_rows` of the upper half of every grid in ``grid_heights``, stacked along the rows."""
    table = np.concatenate([_kernel_rows(height, width, g, range((g + 1) // 2)) for g in grid_heights], axis=1)
    table.setflags(write=False)
    return table


def _latlong_grid_irradiance(envmap: np.ndarray, grid_height: int | Sequence[int], *, power: bool = False):
    """Exactly :func:`brute_force_irradiance` of a full lat-long at :func:`normal_grid` ``(2h, h)``, by FFT.

    With the normal ``n(α, β)`` and the pixel ``ω(θ_i, φ)``, ``n·ω = cos α cos θ_i +
    sin α sin θ_i cos(β − φ)``: on the pixels of one probe row the brute-force sum
    ``Σ_φ L(θ_i, φ) Ω_i max(0, n·ω)`` is a circular convolution over the columns,
    so ``E(α_a, β_j) = Σ_i Ω_i (k_ai ⊛ L_i)[j r]`` (:func:`_kernel_rows`) and, in
    the Fourier domain, one ``(normal rows × probe rows)`` matrix product per frequency.
    The kernels do not depend on the image (cached per shape, complex64; the rows
    ``α`` and ``π − α`` share them with the probe rows reversed, and every grid asked
    for shares one product). Needs ``W = 2H`` and ``W`` a multiple of ``2h``. Float32
    spectra, float64 sums: ~1e-6 of the mean irradiance from the float32 brute force.
    Returns ``(2h·h, C)`` float64 (a list of them for a sequence of grid heights). ``power``: ``envmap``
    holds each pixel's ``L Ω`` already (:func:`_binned_power`), not its radiance.
    """
    single = isinstance(grid_height, (int, np.integer))
    grids = (int(grid_height),) if single else tuple(int(g) for g in grid_height)
    height, width, channels = envmap.shape
    weighted = np.asarray(envmap, np.float32)
    if not power:
        weighted = weighted * probe.solid_angle(height, width, "equirect")[:, 0].astype(np.float32)[:, None, None]
    weighted = np.ascontiguousarray(weighted.transpose(0, 2, 1))
    spectrum = scipy.fft.rfft(weighted, axis=-1)                          # (H, C, M) complex64
    # The probe rows as they are (upper normal rows) and reversed (their mirror rows): 2C columns.
    both = np.concatenate([spectrum, spectrum[::-1]], axis=1).transpose(2, 0, 1)  # (M, H, 2C)
    halves = [(g + 1) // 2 for g in grids]
    if (width // 2 + 1) * sum(halves) * height * 8 <= _KERNEL_CACHE_BYTES:
        table = _kernel_table(height, width, grids)
        products = np.matmul(table, both)                                 # (M, Σ halves, 2C)
    else:
        products = np.concatenate([np.matmul(_kernel_rows(height, width, g, range(h)), both)
                                   for g, h in zip(grids, halves)], axis=1)
    out, start = [], 0
    for g, half in zip(grids, halves):
        block = products[:, start:start + half]
        start += half
        upper, lower = block[..., :channels], block[:, ::-1, channels:]   # rows a < h/2, rows h−1−a
        rows = np.concatenate([upper, lower[:, g % 2:]], axis=1)          # (M, h, C); odd h: one middle row
        conv = scipy.fft.irfft(rows.astype(np.complex128), n=width, axis=0)  # (W, h, C)
        out.append(conv[:: width // (2 * g)].transpose(1, 0, 2).reshape(-1, channels))
    return out[0] if single else out


def _latlong_grid_ok(shape, grid_height: int) -> bool:
    height, width = shape[:2]
    return width == 2 * height and width % (2 * grid_height) == 0


#: The lat-long that :func:`_binned_power` bins a probe's power into (its height; the width is twice): 0.35°
#: pixels, whose sums by FFT take 30-45 ms whatever the probe. The binning moves no pixel by more than a
#: fifth of a degree, so it is as accurate for a 16² cube (1536 pixels of 5.6°: within 2.2e-4 of the mean
#: irradiance at the worst normal and channel) as for a 640² angular map, and faster than the pixel-by-pixel
#: sum of both
BIN_HEIGHT = 512
#: Probes of up to this many pixels keep their binning matrix cached (four taps of 12 bytes a pixel: 48 MB at
#: the limit); larger ones are binned in chunks of :data:`_BIN_CHUNK` pixels at each call, in bounded memory
MAX_CACHED_BIN_PIXELS = 1 << 20
_BIN_CHUNK = 1 << 18


def _bilinear_taps(dirs: np.ndarray, height: int) -> tuple[np.ndarray, np.ndarray]:
    """The four lat-long pixel centres round each direction and their bilinear weights in (row, column),
    which sum to 1 (columns wrap round, rows stop at the poles): ``(index (4, N) int64, weight (4, N))``."""
    width = 2 * height
    coords = probe.pixels(dirs, height, width, "equirect") - 0.5       # (row, col) of the pixel centres
    r0, c0 = np.floor(coords[:, 0]), np.floor(coords[:, 1])
    fr, fc = coords[:, 0] - r0, coords[:, 1] - c0
    rows = [np.clip(r0, 0, height - 1), np.clip(r0 + 1, 0, height - 1)]
    cols = [np.mod(c0, width), np.mod(c0 + 1, width)]
    index = np.stack([rows[a] * width + cols[b] for a in (0, 1) for b in (0, 1)]).astype(np.int64)
    weight = np.stack([(fr if a else 1.0 - fr) * (fc if b else 1.0 - fc) for a in (0, 1) for b in (0, 1)])
    return index, weight


def _bilinear_bins(dirs: np.ndarray, height: int):
    """:func:`_bilinear_taps` as the sparse ``(H·2H, N)`` matrix that spreads each direction's value."""
    import scipy.sparse

    index, weight = _bilinear_taps(dirs, height)
    source = np.broadcast_to(np.arange(len(dirs)), index.shape)
    return scipy.sparse.csr_matrix((weight.ravel(), (index.ravel(), source.ravel())),
                                   shape=(2 * height * height, len(dirs)))


@functools.lru_cache(maxsize=4)
def _probe_bins(h: int, w: int, mapping: str, distance):
    """:func:`_bilinear_bins` of a probe shape's valid pixels (no user mask), cached like its geometry (18 MB
    for a 640² angular map)."""
    _, dirs, _, _ = _probe_geometry(h, w, mapping, distance)
    return _bilinear_bins(dirs, BIN_HEIGHT)


def _binned_power(dirs, weighted, bins=None, height: int = BIN_HEIGHT) -> np.ndarray:
    """The power ``L Ω`` of every sample, moved to the lat-long pixel centres round it (bilinear): an
    ``(H, 2H, C)`` map of power whose sums by FFT (:func:`_latlong_grid_irradiance` with ``power``) stand for
    the brute-force sum over the samples. Power is kept exactly, and each sample's power-weighted mean
    position in (row, column); the clamped cosine moves by a fraction of a bin. ``bins``: the samples'
    :func:`_bilinear_bins` at ``height`` where known; else they are binned chunk by chunk."""
    weighted = np.asarray(weighted, np.float64)
    if bins is not None:
        return np.asarray(bins @ weighted, np.float32).reshape(height, 2 * height, -1)
    total = np.zeros((weighted.shape[1], 2 * height * height))
    for start in range(0, len(dirs), _BIN_CHUNK):
        index, weight = _bilinear_taps(dirs[start:start + _BIN_CHUNK], height)
        for c in range(weighted.shape[1]):
            total[c] += np.bincount(index.ravel(), (weight * weighted[start:start + _BIN_CHUNK, c]).ravel(),
                                    minlength=total.shape[1])
    return total.T.astype(np.float32).reshape(height, 2 * height, -1)


def _reference_irradiance(envmap, mapping, mask, samples, normals=None, fit_grid=True, distance=None):
    """The brute-force irradiance at ``normals`` (None: :func:`normal_grid`) and, with ``fit_grid``,
    at the 64 × 32 light-fit grid (else None): ``(reference, fit_reference)``.

    On a full lat-long with the default grids, the same sums by FFT (:func:`_latlong_grid_irradiance`,
    ~20× faster). Any other probe on the default grids (another mapping, a mask): its pixels' power
    binned into a 512 × 1024 lat-long (:func:`_binned_power`) and summed by FFT, faster at every size (a
    640² angular map: 36-42 ms against 1.0-1.4 s) and within ~1e-5 of the mean irradiance of the
    pixel-by-pixel sum on average over the normals, up to 3e-3 at the worst normal, at the terminator
    of a sun (``tests/test_lighting.py``; the brute force itself changes by 1.4e-3 on average, 5.2e-3
    at worst, from quarry's 1k lat-long to its 2 × 2 box mean). Given ``normals``: one brute-force
    pass over ``samples = (dirs, omega, radiance)``.
    """
    grids = [16, 32] if fit_grid else [16]
    if (mapping == "equirect" and mask is None and normals is None
            and all(_latlong_grid_ok(np.shape(envmap), g) for g in grids)):
        sums = _latlong_grid_irradiance(np.asarray(envmap), grids)
        return sums[0], (sums[1] if fit_grid else None)
    dirs, omega, radiance = samples
    if normals is None:
        bins = None
        if mask is None and len(dirs) <= MAX_CACHED_BIN_PIXELS:
            h, w = probe.check_image(envmap, mapping)
            bins = _probe_bins(int(h), int(w), mapping, None if distance is None else float(distance))
            if bins.shape[1] != len(dirs):  # not this probe's own pixels: bin them afresh
                bins = None
        sums = _latlong_grid_irradiance(_binned_power(dirs, radiance * omega[:, None], bins), grids, power=True)
        return sums[0], (sums[1] if fit_grid else None)
    both = _brute_force_samples(dirs, radiance * omega[:, None],
                                np.concatenate([normals, normal_grid(64, 32)]) if fit_grid else normals)
    return both[: len(normals)], (both[len(normals):] if fit_grid else None)


def brute_force_irradiance(envmap, normals=None, mapping: str = "equirect", *, distance=None, mask=None) -> np.ndarray:
    """Reference irradiance ``E(n) = Σ_i L(ω_i) max(0, n·ω_i) Ω_i`` at unit normals ``(M, 3)``.

    The sum runs over every valid pixel of the probe with its exact solid angle,
    the discrete form of ``E(n) = ∫ L(ω) max(0, n·ω) dω`` (W m⁻² for radiance in
    W m⁻² sr⁻¹; not divided by π). ``normals`` default: :func:`normal_grid`.
    JAX, a jitted scan over pixel blocks of one (M × block) matrix product each,
    float32 with float32 accumulation (relative error ~1e-6). Returns ``(M, C)`` float64.
    """
    normals = normal_grid() if normals is None else np.asarray(normals, np.float64)
    if normals.ndim != 2 or normals.shape[1] != 3:
        raise InputError(f"normals have shape {normals.shape}; expected (M, 3)")
    dirs, omega, radiance = _probe_samples(envmap, mapping, distance, mask)
    return _brute_force_samples(dirs, radiance * omega[:, None], normals)


def _reference_scale(reference) -> tuple[np.ndarray, float]:
    """The reference's luminance and its mean, which every error is relative to; a clear error where the
    mean is not positive (a black probe), before any fit divides by it."""
    reference = np.asarray(reference, np.float64)
    weights = LUMINANCE_WEIGHTS if reference.shape[-1] == 3 else np.full(reference.shape[-1], 1 / reference.shape[-1])
    ref_y = reference @ weights
    scale = float(np.mean(ref_y))
    if not scale > 0:
        raise InputError("the reference irradiance is not positive: is the probe black?")
    return ref_y, scale


def irradiance_error(model, reference) -> dict:
    """``{"mean", "max"}``: luminance errors relative to the mean reference luminance (module docstring)."""
    model = np.asarray(model, np.float64)
    ref_y, scale = _reference_scale(reference)
    weights = LUMINANCE_WEIGHTS if model.shape[-1] == 3 else np.full(model.shape[-1], 1 / model.shape[-1])
    diff = np.abs(model @ weights - ref_y)
    return {"mean": float(np.mean(diff) / scale), "max": float(np.max(diff) / scale)}


# --------------------------------------------------------------------------- models
@dataclasses.dataclass(frozen=True)
class DirectionalLight:
    """A distant light: unit ``direction`` (towards the light, world frame) and
    ``irradiance`` (RGB, W m⁻²: what it delivers to a surface facing it), plus the
    ``solid_angle`` (sr) of the probe pixels it was extracted from and its ``angular_radius``
    (rad): that of the uniform disk with the same luminance-weighted spread about ``direction``,
    ``a = sqrt(2 ⟨θ²⟩)`` (a disk of radius a has ⟨θ²⟩ = a²/2), at least half a pixel (0: unknown).
    Its irradiance is a directional light's; its size is what a renderer's soft shadow needs."""

    direction: np.ndarray
    irradiance: np.ndarray
    solid_angle: float = 0.0
    angular_radius: float = 0.0

    def evaluate(self, normals: np.ndarray) -> np.ndarray:
        """``E(n) = irradiance · max(0, n·direction)``, ``(M, C)``."""
        return np.maximum(np.asarray(normals) @ self.direction, 0.0)[:, None] * self.irradiance[None, :]


@dataclasses.dataclass(frozen=True)
class LightingCandidate:
    """One model tried: its ``family`` (``"sh"``: SH of ``order`` plus ``lights`` directional lights; or a
    family of :mod:`fitting.lighting_models`, ``order`` None), parameters, errors, and its cost in a
    shader (``shader_alu`` vector instructions, ``texture_reads`` per pixel: :data:`fitting.lighting_models.SHADER_COST`);
    ``converged``: False where an iterative fit (SG) stopped before converging: recorded, never chosen."""

    order: int | None
    lights: int
    parameters: int
    error: dict
    meets_tolerance: bool
    refined: bool = False  # light directions refined (LM by variable projection, else LM on every number)
    family: str = "sh"
    shader_alu: int = 0
    texture_reads: int = 0
    converged: bool = True


@dataclasses.dataclass(frozen=True)
class LightingFit:
    """The chosen lighting model.

    ``coefficients``: radiance SH ``((order+1)², C)`` (the remainder when there are
    lights); ``irradiance``: its irradiance coefficients ``E_lm = Â_l L_lm`` (not
    divided by π); ``lights``: directional lights; ``error``: the chosen model's
    irradiance error against brute force on ``normal_grid()``;
    ``candidates``: every model tried, in the order tried.
    """

    order: int
    coefficients: np.ndarray
    irradiance: np.ndarray
    lights: tuple
    window: str
    error: dict
    candidates: tuple
    tolerance: float | None
    parameters: int
    #: with a prior (:func:`fit_lighting` ``prior=``): the covariance ``(3K, 3K)`` (coefficient-major,
    #: index ``3k + channel``) of the completed probe's radiance SH to ``order``, and the solid angle
    #: observed over the whole sphere's; without one, None and 1
    covariance: np.ndarray | None = None
    observed_fraction: float = 1.0
    #: ``"sh"`` (the SH of ``order`` plus ``lights``) or the family of ``model`` (``fit_lighting(family=...)``):
    #: then ``model`` (a :class:`fitting.lighting_models.FamilyFit`) plus ``lights`` (an SG remainder beside
    #: extracted lights) is the lighting, and ``order``, ``coefficients`` and ``irradiance`` are the probe's
    #: SH of order 2, kept for readers of SH alone
    family: str = "sh"
    model: object = None

    def irradiance_sigma(self, normals) -> np.ndarray:
        """Posterior standard deviation of ``E(n)`` ``(M, C)`` (zeros without a prior): the completed
        probe's uncertainty, carried to the irradiance by ``E_lm = Â_l L_lm``."""
        normals = np.asarray(normals, np.float64)
        channels = self.coefficients.shape[1]
        if self.covariance is None:
            return np.zeros((normals.shape[0], channels))
        a = clamped_cosine_coefficients(self.order)[band_of_index(self.order)]
        basis = np.asarray(sh_basis(normals.astype(np.float32), self.order), np.float64) * a[None, :]
        sigma = np.empty((normals.shape[0], channels))
        for c in range(channels):
            block = self.covariance[c::channels, c::channels]
            sigma[:, c] = np.sqrt(np.maximum(np.einsum("mk,kj,mj->m", basis, block, basis), 0.0))
        return sigma

    def irradiance_at(self, normals) -> np.ndarray:
        """Model irradiance ``E(n)`` ``(M, C)``: SH part plus the lights, or the family model's."""
        normals = np.asarray(normals, np.float64)
        if self.model is not None:
            e = self.model.irradiance_at(normals)
            for light in self.lights:
                e = e + light.evaluate(normals)
            return e
        e = eval_sh(self.irradiance, normals.astype(np.float32)).astype(np.float64)
        for light in self.lights:
            e = e + light.evaluate(normals)
        return e

    def radiance_at(self, directions) -> np.ndarray:
        """SH radiance (the lights are deltas and do not show), ``(M, C)``."""
        return eval_sh(self.coefficients, np.asarray(directions, np.float32)).astype(np.float64)

    def radiance_latlong(self, height: int) -> np.ndarray:
        """:meth:`radiance_at` at the pixel centres of a ``(height, 2·height)`` lat-long, ``(H, 2H, C)``,
        evaluated separably (:func:`fitting.sh.eval_sh_latlong`: a program of about 0.1 s to compile, where
        ``eval_sh`` at every pixel's direction took 0.25–0.4 s for the ``light`` preview in each fresh process)."""
        return eval_sh_latlong(self.coefficients, height).astype(np.float64)

    def irradiance_latlong(self, height: int) -> np.ndarray:
        """:meth:`irradiance_at` at the pixel centres of a ``(height, 2·height)`` lat-long, ``(H, 2H, C)``: an SH
        part separably (:meth:`radiance_latlong`), plus the lights; a family model at the pixels' normals."""
        normals = lambda: probe.directions(height, 2 * height, "equirect").reshape(-1, 3)  # noqa: E731
        if self.model is not None:
            return self.irradiance_at(normals()).reshape(height, 2 * height, -1)
        e = eval_sh_latlong(self.irradiance, height).astype(np.float64)
        if self.lights:
            flat = normals()
            e = e + sum(light.evaluate(flat) for light in self.lights).reshape(e.shape)
        return e

    @classmethod
    def load(cls, path) -> "LightingFit":
        """Read the lighting that ``python -m fitting light`` (or a batch item) wrote: :func:`load_lighting`."""
        return load_lighting(path)


#: what ``python -m fitting light`` writes (``fitting._cli_light.fit_probe``) and :func:`load_lighting` reads
LIGHTING_FORMAT = "sonda SH lighting v1"
#: the largest order a lighting file may declare (the fit's own ``max_order`` is at most 16)
MAX_FILE_ORDER = 32
#: a lighting file holds a few kilobytes; anything past this is not one
MAX_FILE_BYTES = 16 << 20


def _file_array(path, doc, key, shape, *, nonnegative=False) -> np.ndarray:
    try:
        a = np.asarray(doc, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{path}: {key} must be an array of numbers of shape {shape}") from None
    if a.shape != shape:
        raise InputError(f"{path}: {key} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{path}: {key} holds NaN or Inf; the file is damaged: fit the probe again")
    if nonnegative and np.any(a < 0):
        raise InputError(f"{path}: {key} is negative; a light delivers non-negative irradiance")
    return a


def load_lighting(path) -> LightingFit:
    """A :class:`LightingFit` from a ``light.json`` written by ``python -m fitting light``.

    The SH coefficients (radiance and irradiance, ``((order+1)², C)``), the
    lights (unit direction, RGB irradiance, solid angle), the error and the
    candidates tried are read back and checked: a damaged or foreign file is
    an :class:`~irradiance.InputError` naming it and what is wrong.
    """
    from pathlib import Path

    from irradiance._errors import read_json_file

    path = Path(path)
    doc = read_json_file(path, what="lighting", hint="give a light.json written by python -m fitting light",
                         max_bytes=MAX_FILE_BYTES)
    if not isinstance(doc, dict) or doc.get("format") != LIGHTING_FORMAT:
        raise InputError(f"{path}: not a sonda lighting file (its \"format\" must be {LIGHTING_FORMAT!r})")
    try:
        order = doc["order"]
        coeffs = doc["coefficients"]
        radiance, irr = coeffs["radiance"], coeffs["irradiance"]
        lights_doc = doc.get("lights", [])
        error = doc.get("error", {})
    except (KeyError, TypeError) as exc:
        raise InputError(f"{path}: the lighting file lacks {exc}; fit the probe again") from None
    if isinstance(order, bool) or not isinstance(order, int) or not 0 <= order <= MAX_FILE_ORDER:
        raise InputError(f"{path}: order {order!r} must be an integer in 0..{MAX_FILE_ORDER}")
    n = (order + 1) ** 2
    rows_ok = isinstance(radiance, list) and radiance and isinstance(radiance[0], list)
    channels = len(radiance[0]) if rows_ok else 0
    if channels not in (1, 3):
        raise InputError(f"{path}: coefficients.radiance must be a list of {n} rows of 1 or 3 numbers")
    coefficients = _file_array(path, radiance, "coefficients.radiance", (n, channels))
    irradiance = _file_array(path, irr, "coefficients.irradiance", (n, channels))
    if not isinstance(lights_doc, list):
        raise InputError(f"{path}: lights must be a list")
    lights = []
    for i, light in enumerate(lights_doc):
        if not isinstance(light, dict):
            raise InputError(f"{path}: lights[{i}] must be an object with direction and irradiance")
        direction = _file_array(path, light.get("direction"), f"lights[{i}].direction", (3,))
        norm = float(np.linalg.norm(direction))
        if not abs(norm - 1.0) < 1e-3:
            raise InputError(f"{path}: lights[{i}].direction has length {norm:.6g}; it must be a unit vector")
        e = _file_array(path, light.get("irradiance"), f"lights[{i}].irradiance", (channels,), nonnegative=True)
        solid = _file_array(path, light.get("solid_angle", 0.0), f"lights[{i}].solid_angle", (), nonnegative=True)
        radius = _file_array(path, light.get("angular_radius", 0.0), f"lights[{i}].angular_radius", (),
                             nonnegative=True)
        if radius > math.pi / 2:
            raise InputError(f"{path}: lights[{i}].angular_radius {float(radius):.6g} rad is more than a hemisphere")
        lights.append(DirectionalLight(direction / norm, e, float(solid), float(radius)))
    if not isinstance(error, dict):
        raise InputError(f"{path}: error must be an object")
    err = {k: float(_file_array(path, error[k], f"error.{k}", ())) for k in ("mean", "max") if k in error}
    candidates = []
    for i, c in enumerate(doc.get("candidates", []) if isinstance(doc.get("candidates", []), list) else []):
        try:
            candidates.append(LightingCandidate(
                None if c["order"] is None else int(c["order"]), int(c["lights"]), int(c["parameters"]),
                {"mean": float(c["mean"]), "max": float(c["max"])}, bool(c["meets_tolerance"]),
                bool(c.get("refined", False)), family=str(c.get("family", "sh")),
                shader_alu=int(c.get("shader_alu", 0)), texture_reads=int(c.get("texture_reads", 0)),
                converged=bool(c.get("converged", True))))
        except (KeyError, TypeError, ValueError, OverflowError):
            raise InputError(f"{path}: candidates[{i}] is damaged; fit the probe again") from None
    family, model = doc.get("family", "sh"), None
    if family != "sh":
        from .lighting_models import model_from_document

        if "model" not in doc:
            raise InputError(f"{path}: family {family!r} needs its 'model' block; fit the probe again")
        model = model_from_document(doc["model"], f"{path}: model")
        if model.family != family:
            raise InputError(f"{path}: family {family!r} but model.family {model.family!r}")
        if model.coefficients.shape[1] != channels:
            raise InputError(f"{path}: the model has {model.coefficients.shape[1]} channel(s), the SH {channels}")
    tolerance = error.get("tolerance")
    if tolerance is not None:
        tolerance = float(_file_array(path, tolerance, "error.tolerance", ()))
    window = doc.get("window", "none")
    observed = doc.get("observed", {}).get("fraction", 1.0) if isinstance(doc.get("observed"), dict) else 1.0
    observed = float(_file_array(path, observed, "observed.fraction", (), nonnegative=True))
    if observed > 1.0:
        raise InputError(f"{path}: observed.fraction {observed} must be in [0, 1]")
    parameters = (_sh_parameters(order, channels) if model is None else model.parameters) + len(lights) * (2 + channels)
    return LightingFit(order, coefficients, irradiance, tuple(lights), str(window), err, tuple(candidates),
                       tolerance, parameters, observed_fraction=observed, family=str(family), model=model)


def _sh_parameters(order: int, channels: int) -> int:
    return channels * (order + 1) ** 2


# --------------------------------------------------------------------------- light extraction
def _luminance(x: np.ndarray) -> np.ndarray:
    return x @ LUMINANCE_WEIGHTS if x.shape[-1] == 3 else x.mean(-1)


@dataclasses.dataclass(frozen=True)
class _Removal:
    """What extracting one light changed: the probe samples ``index`` went from ``before`` to ``after``."""

    index: np.ndarray
    before: np.ndarray
    after: np.ndarray


def _extract_one(dirs, omega, radiance, lum, radius_deg):
    """Find the brightest compact source in ``radiance`` (and its luminance ``lum``), remove it in place.

    Returns (light, :class:`_Removal`).
    """
    # The l = 1 band, (L_11, L_1-1, L_10) = 0.4886 Σ (x, y, z) L Ω: the power-weighted mean direction.
    seed = dirs.T @ (lum * omega)
    norm = np.linalg.norm(seed)
    seed = seed / max(norm, 1e-30)
    candidates = dirs @ seed > 0.0 if norm > 0 else np.ones(len(dirs), bool)
    peak = int(np.argmax(np.where(candidates, lum, -np.inf)))
    cos_peak = dirs @ dirs[peak]
    core_index = np.flatnonzero(cos_peak > math.cos(math.radians(radius_deg)))
    ring = (cos_peak <= math.cos(math.radians(radius_deg))) & (cos_peak > math.cos(math.radians(2 * radius_deg)))
    background = np.median(radiance[ring], axis=0) if np.any(ring) else np.zeros(radiance.shape[1])
    before = radiance[core_index]
    excess = np.maximum(before - background, 0.0)
    power = (excess * omega[core_index, None]).sum(0)  # W m⁻² at normal incidence
    weight = _luminance(excess) * omega[core_index]
    direction = (dirs[core_index] * weight[:, None]).sum(0)
    direction = direction / max(np.linalg.norm(direction), 1e-30)
    after = np.minimum(before, background)
    radiance[core_index] = after
    lum[core_index] = _luminance(after)
    theta2 = np.arccos(np.clip(dirs[core_index] @ direction, -1.0, 1.0)) ** 2
    spread = float((theta2 * weight).sum() / weight.sum()) if weight.sum() > 0 else 0.0
    half_pixel = 0.5 * math.sqrt(float(omega[core_index].mean())) if len(core_index) else 0.0
    light = DirectionalLight(direction=direction, irradiance=power, solid_angle=float(omega[core_index].sum()),
                             angular_radius=max(math.sqrt(2.0 * spread), half_pixel))
    return light, _Removal(core_index, before, after)


def _even_bands_mask(order: int) -> np.ndarray:
    return clamped_cosine_coefficients(order)[band_of_index(order)] != 0


def _light_directions(angles):
    """``d = (sin θ sin φ, cos θ, −sin θ cos φ)`` for ``angles (K, 2)`` of (θ, φ), and ``∂d/∂θ``, ``∂d/∂φ``:
    three ``(K, 3)`` arrays."""
    theta, phi = angles[:, 0], angles[:, 1]
    st, ct, sp, cp = jnp.sin(theta), jnp.cos(theta), jnp.sin(phi), jnp.cos(phi)
    return (jnp.stack([st * sp, ct, -st * cp], -1), jnp.stack([ct * sp, -st, -ct * cp], -1),
            jnp.stack([st * cp, jnp.zeros_like(st), st * sp], -1))


def _light_design(angles, normals, even_basis):
    """Columns of the irradiance model: K clamped cosines, then the SH bands with Â_l ≠ 0 (``even_basis``,
    :func:`_even_basis`: they do not depend on the lights, so they are data, not recomputed each step)."""
    dirs = _light_directions(angles)[0]
    cosines = jnp.maximum(normals @ dirs.T, 0.0)  # (M, K)
    return jnp.concatenate([cosines, even_basis], axis=1)


@functools.lru_cache(maxsize=8)
def _even_basis_cached(normals_bytes: bytes, top: int) -> np.ndarray:
    normals = np.frombuffer(normals_bytes, np.float64).reshape(-1, 3)
    basis = basis_array(normals, top)[:, np.nonzero(_even_bands_mask(top))[0]]
    basis.setflags(write=False)
    return basis


@functools.lru_cache(maxsize=4)
def _error_grid_basis(top: int) -> np.ndarray:
    """:func:`basis_array` of :func:`normal_grid` (the default error normals) to order ``top``, read-only and
    cached: every fit on the default grid evaluated the same 512 × (top+1)² table (its rows padded to
    2048), 6 ms of a 40 ms order-auto fit of quarry 1k. Normals of the caller's are not cached (their
    table may be large)."""
    basis = basis_array(normal_grid(), top)
    basis.setflags(write=False)
    return basis


def _even_basis(normals: np.ndarray, top: int) -> np.ndarray:
    """The SH columns with ``Â_l ≠ 0`` up to ``top`` at ``normals`` (float64), cached: a model
    search solves many light models on the same normals."""
    return _even_basis_cached(np.ascontiguousarray(normals, np.float64).tobytes(), int(top))


@jax.jit
def _light_model_solve(angles, normals, even_basis, target, n_lights, n_even):
    """Linear part for fixed light directions: lineax Cholesky solves, for many models at once.

    Columns: the K lights of ``angles (K, 2)``, then the SH bands with ``Â_l ≠ 0`` of
    ``even_basis`` (:func:`_even_basis`, order ``top``). Model ``p`` uses the first
    ``n_lights[p]`` lights and the first ``n_even[p]`` SH columns (traced, shape (P,)):
    its Gram matrix is the full one with the unused rows and columns zeroed and a
    unit diagonal, so they decouple exactly (solution 0). The Gram matrix of the full
    design is formed once for every model of a search; one compilation serves every
    light count ≤ K and remainder order ≤ ``top``. Returns (light irradiances
    (P, K, C), SH irradiance coefficients (P, E, C), solve ok (P,)).
    """
    dirs = _light_directions(angles)[0]
    design = jnp.concatenate([jnp.maximum(normals @ dirs.T, 0.0), even_basis], axis=1)
    k = angles.shape[0]
    full_gram = design.T @ design
    full_rhs = design.T @ target
    col = jnp.arange(design.shape[1])

    def solve_one(lights_used, even_used):
        used = (col < lights_used) | ((col >= k) & (col < k + even_used))
        both = used[:, None] & used[None, :]
        gram = jnp.where(both, full_gram, 0.0)
        gram = gram + 1e-12 * jnp.trace(gram) * jnp.eye(gram.shape[0])  # keeps a light ≈ SH column PD
        gram = gram + jnp.diag(jnp.where(used, 0.0, 1.0).astype(gram.dtype))
        operator = lx.MatrixLinearOperator(gram, lx.positive_semidefinite_tag)
        rhs = jnp.where(used[:, None], full_rhs, 0.0)
        sol = jax.vmap(lambda b: lx.linear_solve(operator, b, lx.Cholesky(), throw=False), in_axes=1)(rhs)
        value = sol.value.T
        return value[:k], value[k:], jnp.all(sol.result == lx.RESULTS.successful)

    return jax.vmap(solve_one)(n_lights, n_even)


def _light_model_residual(params, data):
    """Residual of the full model (angles, light colours, SH irradiance) for Levenberg–Marquardt."""
    normals, even_basis, target = data
    angles, linear = params
    return _light_design(angles, normals, even_basis) @ linear - target


def _projected_design(angles, active, normals, even_basis):
    """:func:`_light_design` with the lights that ``active`` (K,) marks 0 (padding) zeroed."""
    keep = jnp.concatenate([active, jnp.ones(even_basis.shape[1], active.dtype)])
    return _light_design(angles, normals, even_basis) * keep, keep


def _projected_solve(design, keep, target):
    """The light colours and SH irradiance bands (rows, ``(K + E, C)``) that fit ``target`` best with the
    columns of ``design`` (:func:`_projected_design`): the normal equations by Cholesky (a padded
    light's row: 0).

    ``jax.scipy.linalg.cho_solve``, not lineax, because the refinement differentiates this: lineax's
    tangent solves always carry an error check (a host callback), and XLA programs with host
    callbacks are never kept in the persistent compilation cache, so every process recompiled the
    refinement (0.8 s a light count, in each batch worker and each CLI run)."""
    gram = design.T @ design
    gram = gram + LIGHT_RIDGE * jnp.trace(gram) * jnp.eye(gram.shape[0])  # keeps a light ≈ SH column PD
    gram = gram + jnp.diag(1.0 - keep)  # a padded light's unknown decouples (solution 0)
    return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(gram), design.T @ target)


def _projected_kernel(angles, data):
    """The light model's residual with its linear part eliminated, ``r(θ) = D(θ) D(θ)⁺ t − t`` (variable
    projection, Golub & Pereyra 1973; the solve of :func:`_projected_solve`), and its exact Jacobian in the
    directions (:func:`fitting._varpro.residual_and_jacobian`). Light k's column is ``max(n·d_k, 0)``, so
    ``∂D_mk/∂θ_k = [n_m·d_k > 0] n_m·∂d_k/∂θ_k`` with ``d = (sin θ sin φ, cos θ, −sin θ cos φ)``."""
    active, normals, even_basis, target = data
    dirs, d_theta, d_phi = _light_directions(angles)
    cosine = normals @ dirs.T                                            # (M, K)
    lit = jnp.where(cosine > 0.0, active, 0.0)
    partials = jnp.stack([(normals @ d_theta.T) * lit, (normals @ d_phi.T) * lit], axis=-1)   # (M, K, 2)
    design = jnp.concatenate([jnp.maximum(cosine, 0.0) * active, even_basis], axis=1)
    keep = jnp.concatenate([active, jnp.ones(even_basis.shape[1], active.dtype)])
    return _varpro.residual_and_jacobian(design, partials, target, keep, LIGHT_RIDGE)


#: :func:`_projected_solve`'s ridge, relative to the Gram matrix's trace: keeps a light ≈ SH column PD
LIGHT_RIDGE = 1e-12

#: Variable projection's residual of the light directions, ``(M·C,)``, differentiated by its written-out
#: Jacobian (:func:`_projected_kernel`): a smaller program than forward mode through the solve
_projected_residual = _varpro.with_jacobian(_projected_kernel, lambda tangent: tangent.reshape(-1))


@_traced.quick_jit
def _refine_projected(angles0, active, normals, even_basis, target):
    """Levenberg–Marquardt on the light directions alone (:func:`_projected_residual`), then their
    linear part; the lights padded to a fixed count (``active`` marks the real ones), so that one
    compilation serves every light count.

    2K parameters instead of 2K + C(K + E): on royal_esplanade (2 lights, order 2) 9 steps in 11 ms
    where Levenberg–Marquardt on every parameter took 10 steps in 56 ms, to the same directions
    within 1e-9 rad and the same residual. (Undamped Gauss–Newton took 6 steps in 5 ms, but a padded
    light's zero Jacobian columns make its normal equations singular: the damping handles them.) The
    caller checks that it converged and lowered the residual, else falls back to
    :func:`_refine_directions`. Returns ``((angles, linear), converged, cost before, cost after)``
    (the checks made here, traced: comparing result codes outside compiles an eager operation each).
    """
    data = (active, normals, even_basis, target)
    sol = optx.least_squares(_projected_residual, optx.LevenbergMarquardt(rtol=1e-6, atol=1e-8), angles0,
                             args=data, max_steps=100, throw=False)
    design, keep = _projected_design(sol.value, active, normals, even_basis)
    linear = _projected_solve(design, keep, target)
    before = jnp.sum(_projected_residual(angles0, data) ** 2)
    after = jnp.sum((design @ linear - target) ** 2)
    converged = ((sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
                 & jnp.all(jnp.isfinite(linear)))
    return (sol.value, linear), converged, before, after


@jax.jit
def _refine_directions(params0, normals, even_basis, target):
    """Levenberg–Marquardt on every parameter of the light model, jitted once per shapes: the
    fallback of :func:`_refine_projected`.

    Calling ``optx.least_squares`` with a fresh ``functools.partial`` each time recompiled the
    solve on every call (3.3 s of a 5.3 s ``fit_lighting`` on a 1k probe). The stopping rule, a
    relative change of 1e-6 in the parameters (angles in radians, colours and bands over the mean
    irradiance), moves the irradiance error by less than 1e-6 of the mean (on quarry: 6 steps where
    1e-8 took 10, the same directions to 1e-8 rad).
    """
    sol = optx.least_squares(_light_model_residual, optx.LevenbergMarquardt(rtol=1e-6, atol=1e-8), params0,
                             args=(normals, even_basis, target), max_steps=100, throw=False)
    usable = (sol.result == optx.RESULTS.successful) | (sol.result == optx.RESULTS.nonlinear_max_steps_reached)
    return sol.value, usable


def _refine_lights(params0, normals, even_basis, target, slots: int | None = None):
    """The light model refined, ``((angles (K, 2), linear (K + E, C)) as NumPy, usable)``: variable
    projection, its lights padded to ``slots`` (≥ K; one compilation for every count up to it), where
    it converges and lowers the residual; else the joint LM (usable: converged or out of steps)."""
    angles0 = np.asarray(params0[0], np.float64)
    k = len(angles0)
    slots = k if slots is None else max(int(slots), k)
    padded = np.concatenate([angles0, np.tile([[0.5, 0.5]], (slots - k, 1))])  # inert: zeroed columns
    active = (np.arange(slots) < k).astype(np.float64)
    (angles, linear), converged, before, after = _traced.call(
        _refine_projected, to_device(padded), to_device(active), to_device(normals), to_device(even_basis),
        to_device(target))
    if bool(converged) and float(after) <= float(before):
        linear = np.asarray(linear)
        return (np.asarray(angles)[:k], np.concatenate([linear[:k], linear[slots:]])), True
    (angles, linear), usable = _refine_directions(params0, normals, even_basis, target)
    return (np.asarray(angles), np.asarray(linear)), bool(usable)


def _angles_of(direction):
    theta = math.acos(max(-1.0, min(1.0, float(direction[1]))))
    phi = math.atan2(float(direction[0]), -float(direction[2]))
    return theta, phi


def _linear_light_models(lights, angles_target, models, top):
    """The linear solve of :func:`_remainder_model` for every ``(light count, order)`` in
    ``models`` at once (the lights are prefixes of ``lights``): ``{(k, o): (colours (k, C),
    irradiance bands (n_even(o), C))}`` in the target's units."""
    normals, target = angles_target
    scale = float(np.mean(target))
    angles = np.array([_angles_of(l.direction) for l in lights])
    n_lights = np.array([k for k, _ in models])
    n_even = np.array([int(np.count_nonzero(_even_bands_mask(o))) for _, o in models])
    with jax.enable_x64(True):
        colours, even, ok = _traced.call(_light_model_solve, to_device(angles), to_device(normals),
                                         to_device(_even_basis(normals, top)), to_device(target / scale),
                                         to_device(n_lights), to_device(n_even))
        colours, even, ok = np.asarray(colours), np.asarray(even), np.asarray(ok)
    if not np.all(ok):
        raise RuntimeError("extract_lights: the linear light/remainder solve failed")
    return {(k, o): (colours[p, :k] * scale, even[p, : n_even[p]] * scale) for p, (k, o) in enumerate(models)}


def _remainder_model(lights, rest_coeffs_full, angles_target, order, refine, top=None, max_lights=None,
                     linear=None):
    """Lights (extracted) + remainder SH of ``order``: colours and irradiance bands by
    one linear solve on the brute-force irradiance, optionally the directions refined too
    (:func:`_refine_lights`).
    ``top`` (≥ order) and ``max_lights`` (≥ the light count), default the model's own:
    the SH order and light count the linear solve is compiled for (padding).
    ``linear``: that solve's result, when :func:`_linear_light_models` has it already."""
    normals, target = angles_target
    scale = float(np.mean(target))
    angles0 = np.array([_angles_of(l.direction) for l in lights])
    top = order if top is None else max(int(top), order)
    slots = len(lights) if max_lights is None else max(int(max_lights), len(lights))
    padded = [DirectionalLight(np.array([0.0, 1.0, 0.0]), np.zeros(1))] * (slots - len(lights))  # unused slots
    if linear is None:
        linear = _linear_light_models(list(lights) + padded, angles_target, [(len(lights), order)], top)[
            (len(lights), order)]
    colours, even = linear[0] / scale, linear[1] / scale
    with jax.enable_x64(True):
        t = to_device(target / scale)
        n = to_device(normals)
        angles = to_device(angles0)
        if refine:
            params0 = (angles, to_device(np.concatenate([colours, even], 0)))
            even_basis = to_device(_even_basis(normals, order))
            (angles, linear), usable = _refine_lights(params0, n, even_basis, t, slots)
            if not usable:
                raise RuntimeError("extract_lights: direction refinement failed (Levenberg–Marquardt converged "
                                   "neither on the directions alone nor on every parameter)")
            colours, even = linear[: len(lights)], linear[len(lights):]
        angles = np.asarray(angles)
        colours, even = np.asarray(colours) * scale, np.asarray(even) * scale
    refined = []
    for light, (theta, phi), colour in zip(lights, angles, colours):
        d = np.array([math.sin(theta) * math.sin(phi), math.cos(theta), -math.sin(theta) * math.cos(phi)])
        refined.append(DirectionalLight(direction=d, irradiance=colour, solid_angle=light.solid_angle,
                                        angular_radius=light.angular_radius))
    # Radiance coefficients of the remainder: irradiance bands divided by Â_l; the
    # odd bands l > 1 (invisible to irradiance) keep their projected values.
    a = clamped_cosine_coefficients(order)[band_of_index(order)]
    coeffs = rest_coeffs_full[: (order + 1) ** 2].copy()
    mask_even = _even_bands_mask(order)
    coeffs[mask_even] = even / a[mask_even, None]
    return tuple(refined), coeffs


def _extract_sequence(dirs, omega, radiance, count, radius_deg):
    """Lights 1..count and what removing each changed (a prefix is the smaller fit).

    Returns ``(lights, removals)``; the radiance left after the first k lights is ``radiance``
    with ``removals[:k]`` applied (:func:`_rest_coefficients` projects it without forming it).
    """
    rest = np.array(radiance, np.float64)  # one working copy, changed in place light by light
    lum = _luminance(rest)
    lights, removals = [], []
    for _ in range(int(count)):
        light, removal = _extract_one(dirs, omega, rest, lum, radius_deg)
        lights.append(light)
        removals.append(removal)
    return lights, removals


def _removal_changes(dirs, omega, removals, order):
    """SH coefficients (to ``order``) of what each removal changed, ``(len(removals), (order+1)², C)``:
    one basis evaluation over all their pixels (a few thousand), shared by every light count."""
    index = np.concatenate([r.index for r in removals])
    change = np.concatenate([(r.after - r.before) for r in removals]) * omega[index, None]
    basis = basis_array(dirs[index], order)  # bucketed shapes: few compilations
    bounds = np.cumsum([0] + [len(r.index) for r in removals])
    return np.stack([basis[a:b].T @ change[a:b] for a, b in zip(bounds[:-1], bounds[1:])])


def _rest_coefficients(full, dirs, omega, removals, order, changes=None):
    """SH coefficients (to ``order``) of the radiance left after ``removals``: the projection is
    linear, so those of the whole probe (``full``, to ``order`` or more) plus each removal's change
    (a few hundred pixels) instead of a new pass over the probe. ``changes``: those of
    :func:`_removal_changes` for these removals or more (to ``order`` or more), when known."""
    n = (order + 1) ** 2
    coeffs = np.array(full[:n], np.float64)
    if removals:
        if changes is None:
            changes = _removal_changes(dirs, omega, removals, order)
        coeffs = coeffs + changes[: len(removals), :n].sum(axis=0)
    return coeffs


def extract_lights(envmap, count: int, mapping: str = "equirect", *, remainder_order: int = 2, distance=None,
                   mask=None, radius_deg: float = 4.0, refine: bool = True, fit_normals=None):
    """The ``count`` dominant lights of a probe and the SH remainder of what is left.

    For each light in turn: the seed is the mean direction of the remaining
    radiance, read from its ``l = 1`` band (``(L_11, L_1−1, L_10)`` ∝ ``(x, y, z)``);
    the light sits at the brightest pixel in that hemisphere; the pixels within
    ``radius_deg`` of it give, above the median of the surrounding ring (the
    local background), its power ``Σ (L − L_bg) Ω`` (RGB irradiance at normal
    incidence) and its power-weighted direction; those pixels are set to the
    background, and the next light is sought in what is left.

    Then the light colours and the remainder's irradiance bands (``Â_l ≠ 0``, up
    to ``remainder_order``) are solved by linear least squares (one lineax
    solve, float64) on the brute-force irradiance at ``fit_normals`` (default a
    64 × 32 grid, offset from the 32 × 16 error grid); with ``refine`` the
    directions are refined with them: Levenberg–Marquardt on the directions alone, the
    linear part eliminated (variable projection, Golub & Pereyra 1973), falling back
    to Levenberg–Marquardt on every parameter (optimistix). The odd bands
    ``l > 1`` of the remainder (invisible to irradiance) are its projection.

    Returns ``(lights, remainder_radiance_coefficients)``.
    """
    remainder_order = _check_order(remainder_order)
    if isinstance(count, bool) or int(count) != count or count < 1:
        raise InputError(f"light count={count!r} must be a positive integer")
    dirs, omega, radiance = _probe_samples(envmap, mapping, distance, mask)
    lights, removals = _extract_sequence(dirs, omega, radiance, count, radius_deg)
    rest_coeffs = _rest_coefficients(project_weighted(dirs, radiance * omega[:, None], remainder_order), dirs,
                                     omega, removals, remainder_order)
    normals = normal_grid(64, 32) if fit_normals is None else np.asarray(fit_normals, np.float64)
    target = _brute_force_samples(dirs, radiance * omega[:, None], normals)
    return _remainder_model(lights, rest_coeffs, (normals, target), remainder_order, refine)


# --------------------------------------------------------------------------- model selection
def fit_lighting(envmap, mapping: str = "equirect", *, order="auto", tolerance: float = 0.01, window: str = "none",
                 lights=0, max_order: int = 16, max_lights: int = 3, distance=None, mask=None,
                 normals=None, timings: dict | None = None, prior=None, family: str = "sh",
                 prefer: str = "parameters") -> LightingFit:
    """Choose and fit the lighting model of a probe; every choice reports its error.

    ``family``: ``"sh"`` (default): SH, with the ``order`` and ``lights`` search below; one family of
    :mod:`fitting.lighting_models` (``"zh3"``, ``"ambient_cube"``, ``"sg"``, ``"sg_nonnegative"``,
    ``"sh1"``, ``"sh2"``: least squares on the irradiance), fitted alone, or with ``lights=K`` as the
    remainder of K extracted lights (their measured power first, the family fitted to what they leave);
    or ``"auto"``: the SH search, :data:`AUTO_FAMILIES` and, with ``lights`` not 0, the brightest light
    beside an SG remainder are all candidates, and the choice is the cheapest model within ``tolerance``:
    with ``prefer="parameters"`` the fewest numbers stored, then the lowest shader cost
    (:func:`fitting.lighting_models.shader_cost`: ALU + 4 per texture read), then the smaller error;
    with ``prefer="shader"`` the shader cost first, then the parameters. A candidate that did not
    converge (an SG refinement that ran out of steps) is recorded and never chosen; SG is given at
    most the lobes that could still beat the best SH candidate under ``prefer="parameters"``. The
    chosen family's model is ``LightingFit.model``; every candidate's row, with its shader cost, is in
    ``LightingFit.candidates``.

    ``order``: an int, or ``"auto"``: the smallest order (0, 1, 2, 4, 6, …,
    ``max_order``; odd orders above 1 add nothing to irradiance) whose irradiance
    ``mean`` error (:func:`irradiance_error`) is ≤ ``tolerance``. ``lights``: 0,
    a count K, or ``"auto"``: also try K = 1..``max_lights`` directional lights
    (:func:`extract_lights`) with an SH remainder of the smallest order meeting
    the tolerance (or the given ``order``), and keep the model with the fewest
    parameters among those that meet it (ties: the smaller error). If none
    meets it, the model with the smallest error is kept and
    ``error["meets_tolerance"]`` is false. ``window``: one of
    ``none|hann|lanczos|dering`` applied to the SH part (dering: so that the
    SH irradiance has no negative lobe).

    Errors are measured against :func:`brute_force_irradiance` on ``normals``
    (default :func:`normal_grid`, 32 × 16). ``timings``: a dict that receives the
    seconds spent on the reference irradiance (``reference_s``: the error
    evaluation's brute-force sums) and on the model search (``models_s``).

    ``mask``: ``(H, W)`` bool, the pixels to use (True). Without a prior the others are
    left out (as if black). With ``prior`` (``"default"``, a :class:`fitting.LightingPrior`, the
    path of one, or a :class:`fitting.ProbeCompletion` of this probe already made) ``mask`` is what was *observed* — a sky-only capture, a photograph's
    field of view, a probe with the photographer masked — and the rest of the sphere is
    filled from the prior's posterior (:func:`fitting.complete_probe`); the model search then
    runs on the completed probe (its errors are against it), and the fit carries the
    posterior ``covariance`` of its SH and :meth:`LightingFit.irradiance_sigma`.
    """
    import time

    started = time.perf_counter()
    from . import lighting_models as lm

    if family not in ("sh", "auto") + lm.FAMILIES:
        raise InputError(f"unknown lighting family {family!r}; use sh, auto or one of {', '.join(lm.FAMILIES)}")
    if prefer not in ("parameters", "shader"):
        raise InputError(f"prefer={prefer!r} must be 'parameters' or 'shader'")
    if family not in ("sh", "auto") and lights == "auto":
        raise InputError(f"lights='auto' is a choice among models; with family={family!r} give a count of lights "
                         f"(their remainder is then {family}), or use family='auto'")
    completion = None
    if prior is not None:
        from ._lighting_prior import ProbeCompletion, complete_probe

        if isinstance(prior, ProbeCompletion):  # made already (the light CLI shows it): use it as it is
            if prior.image.shape[:2] != np.shape(envmap)[:2] or prior.mapping != mapping:
                raise InputError(f"the completion given as prior is of a {prior.image.shape[:2]} {prior.mapping} "
                                 f"probe, not of this {np.shape(envmap)[:2]} {mapping} one")
            completion = prior
        else:
            completion = complete_probe(envmap, mask, prior, mapping, distance=distance)
        envmap, mask = completion.image, None
    if window not in WINDOWS:
        raise InputError(f"unknown window {window!r}; use one of {', '.join(WINDOWS)}")
    if not (isinstance(tolerance, (int, float)) and tolerance > 0):
        raise InputError(f"tolerance={tolerance!r} must be a positive number (e.g. 0.01 for 1 %)")
    auto_order = order == "auto"
    if not auto_order:
        order = _check_order(order)
    auto_lights = lights == "auto"
    if not auto_lights:
        if isinstance(lights, bool) or int(lights) != lights or lights < 0:
            raise InputError(f"lights={lights!r} must be a count >= 0 or 'auto'")
        lights = int(lights)
    max_order = _check_order(max_order)
    default_normals = normals is None
    normals = normal_grid() if normals is None else np.asarray(normals, np.float64)
    dirs, omega, radiance = _probe_samples(envmap, mapping, distance, mask)
    channels = radiance.shape[1]
    counts = list(range(0, max_lights + 1)) if auto_lights else [lights]
    fit_normals = normal_grid(64, 32)
    separable = mapping == "equirect" and mask is None
    reference, fit_reference = _reference_irradiance(envmap, mapping, mask, (dirs, omega, radiance),
                                                     None if default_normals else normals,
                                                     max(counts) > 0 or family != "sh", distance)
    _reference_scale(reference)  # a black probe: said now, not as a failed light solve's RuntimeError
    reference_done = time.perf_counter()
    top = max_order if auto_order else order
    image_shape = np.shape(envmap)[:2] + (channels,)

    def project(values, o):
        """Radiance coefficients of per-pixel radiance ``values`` (N, C) to order ``o``."""
        if separable:  # every pixel is valid, in image order: the separable lat-long sum, ~50× faster
            return project_sh(values.reshape(image_shape).astype(np.float32), o)
        return project_weighted(dirs, values * omega[:, None], o)

    projected = {}

    def coefficients(o):
        """The probe's radiance SH to order ``o`` or more. They are nested (an order's coefficients do not
        depend on the highest order projected), so one projection serves every lower order: the separable
        lat-long sum projects to the top order at once (a few ms), the per-pixel sum of any other mapping or
        a mask to :data:`FIRST_PROJECTION_ORDER` first and to the top only if the search goes past it (its
        cost grows as (o+1)²: order 16 was 0.58 of the 0.80 s of an order-auto fit of a 640² angular map)."""
        at = top if separable or o > min(top, FIRST_PROJECTION_ORDER) else min(top, FIRST_PROJECTION_ORDER)
        if at not in projected:
            projected[at] = project(radiance, at)
        return projected[at]

    orders = [o for o in range(top + 1) if o <= 1 or o % 2 == 0] if auto_order else [order]
    # The SH basis at the error normals, once for the largest order (one compilation for every
    # candidate): a candidate's model is the first (o+1)² columns times its coefficients.
    normals_basis = _error_grid_basis(top) if default_normals else basis_array(normals, top)

    candidates: list[LightingCandidate] = []
    models = []  # [candidate, radiance coeffs, irradiance coeffs, lights]

    def record(o, k, c, ls, refined=False):
        e = irradiance_sh(c)
        model = normals_basis[:, : e.shape[0]] @ np.asarray(e, np.float64)
        for light in ls:
            model = model + light.evaluate(normals)
        err = irradiance_error(model, reference)
        ok = err["mean"] <= tolerance
        cand = LightingCandidate(order=o, lights=k, parameters=_sh_parameters(o, channels) + 5 * k,
                                 error=err, meets_tolerance=ok, refined=refined,
                                 shader_alu=lm.sh_shader_alu(o) + lm.LIGHT_SHADER_ALU * k)
        candidates.append(cand)
        models.append([cand, c, e, tuple(ls)])
        return ok

    sh_search = family in ("sh", "auto")
    if not sh_search:
        counts = []
        if lights > 0:  # one family as the remainder of extracted lights
            extracted, _ = _extract_sequence(dirs, omega, radiance, lights, 4.0)
    if counts and max(counts) > 0:
        extracted, removals = _extract_sequence(dirs, omega, radiance, max(counts), 4.0)
        fit_target = (fit_normals, fit_reference)
        # Every (light count, remainder order ≤ 4) of the search in one batched solve (one Gram matrix) on
        # the SH columns to order 4: a remainder of higher order is rare beside lights, and solving every
        # model at the full top order (16: 159 columns, 81 Cholesky factorisations) was half a 1k fit.
        # Higher orders, if the search reaches them, in a second batch at the top order.
        first = [o for o in orders if o <= 4] or orders
        linear = _linear_light_models(extracted, fit_target, [(k, o) for k in counts if k > 0 for o in first],
                                      max(first))
    changes = {}  # the removals' SH changes, to the first batch's order and, if reached, to the top one

    def rest_coefficients(k, o):
        at = max(first) if o <= max(first) else top
        if at not in changes:
            changes[at] = _removal_changes(dirs, omega, removals, at)
        return _rest_coefficients(coefficients(at), dirs, omega, removals[:k], at, changes[at])

    for k in counts:
        for o in orders:
            if k == 0:
                c = coefficients(o)[: (o + 1) ** 2]
                ls = ()
            else:
                if (k, o) not in linear:
                    later = [(kk, oo) for kk in counts if kk > 0 for oo in orders if oo not in first]
                    linear.update(_linear_light_models(extracted, fit_target, later, top))
                rest_full = rest_coefficients(k, o)
                ls, c = _remainder_model(extracted[:k], rest_full, fit_target, o, refine=False, top=top,
                                         max_lights=max(counts), linear=linear[(k, o)])
            if window != "none":
                c = window_sh(c, window, target="irradiance")
            if record(o, k, c, ls) and auto_order:
                break
    if family != "sh":
        refs = (fit_normals, fit_reference, normals, reference)

        def fewest_met():
            """The fewest numbers of any candidate so far that meets the tolerance and converged (None if none
            does): under ``prefer="parameters"`` a later SG candidate must store fewer to be chosen, so it is
            given no more lobes than that allows (the sun + SG candidate of quarry 1k was refined to 4 lobes,
            29 numbers, after non-negative SG had met 1 % with 24)."""
            met = [m[0].parameters for m in models if m[0].meets_tolerance and m[0].converged]
            return min(met) if met else None

        def family_candidate(name, lights_k, max_lobes=lm.MAX_SG_LOBES):
            """``name`` as the remainder of ``lights_k`` (their measured power, fitted first), recorded."""
            fixed = None
            if lights_k:
                fixed = (sum(light.evaluate(fit_normals) for light in lights_k),
                         sum(light.evaluate(normals) for light in lights_k))
            fam = lm.fit_family(name, refs, max_lobes=max_lobes, fixed=fixed, tolerance=tolerance)
            k = len(lights_k)
            cand = LightingCandidate(order=None, lights=k, parameters=fam.parameters + (2 + channels) * k,
                                     error=fam.error, meets_tolerance=fam.error["mean"] <= tolerance, family=name,
                                     shader_alu=fam.shader["alu"] + lm.LIGHT_SHADER_ALU * k,
                                     texture_reads=fam.shader["texture_reads"], converged=fam.converged)
            candidates.append(cand)
            models.append([cand, None, None, (fam, tuple(lights_k))])
            return cand

        lobes_met = None  # the fewest lobes a free SG model met the tolerance with
        for name in (lm.AUTO_FAMILIES if family == "auto" else (family,)):
            max_lobes = lm.MAX_SG_LOBES
            fewest = fewest_met()
            if name.startswith("sg") and family == "auto" and prefer == "parameters" and fewest is not None:
                max_lobes = min(max_lobes, (fewest - 1) // (3 + channels))
            if name == "sg_nonnegative" and family == "auto" and lobes_met is not None:
                # non-negative lobes are worth trying only with fewer of them (each lobe costs as many numbers
                # and shader work as a free one): its greedy path differs, and on quarry 4 meet 1 % where free
                # SG needed 5
                max_lobes = min(max_lobes, lobes_met - 1)
            if name.startswith("sg") and family == "auto" and max_lobes < 1:
                continue  # no SG model could be cheaper than one already found
            cand = family_candidate(name, () if family == "auto" else tuple(extracted[:lights]) if lights else (),
                                    max_lobes)
            if name == "sg" and cand.meets_tolerance and cand.converged:
                lobes_met = cand.parameters // (3 + channels)
        if family == "auto" and counts and max(counts) > 0:
            # the brightest extracted light (its measured power) with an SG remainder: a sun casts its
            # shadow and a few lobes hold the sky (the light fitted first, the lobes to what it leaves).
            # One light only: each SG fit refines for tens to hundreds of milliseconds, and one per light
            # count tripled the search; more lights beside SG: fit_lighting(family="sg", lights=K)
            k = 1
            max_lobes = lm.MAX_SG_LOBES
            fewest = fewest_met()
            if prefer == "parameters" and fewest is not None:
                max_lobes = min(max_lobes, (fewest - 1 - (2 + channels) * k) // (3 + channels))
            if max_lobes >= 1:
                family_candidate("sg", tuple(extracted[:k]), max_lobes)

    def rank(m):
        cost = lm.shader_cost(m[0].shader_alu, m[0].texture_reads)
        first = (m[0].parameters, cost) if prefer == "parameters" else (cost, m[0].parameters)
        return first + (m[0].error["mean"],)

    usable = [m for m in models if m[0].converged] or models
    meeting = [m for m in usable if m[0].meets_tolerance]
    if meeting:
        best = min(meeting, key=rank) if family != "sh" else min(meeting, key=lambda m: (m[0].parameters, m[0].error["mean"]))
    else:
        best = min(usable, key=lambda m: m[0].error["mean"])
    cand, c, e, ls = best
    if cand.family != "sh":
        model, model_lights = ls
        return _family_result(cand, model, model_lights, coefficients(2) if top >= 2 else project(radiance, 2), tolerance,
                              normals, completion, timings, started, reference_done, candidates)
    if cand.lights > 0:  # refine the chosen model's directions (_refine_lights) and re-measure it
        rest_full = rest_coefficients(cand.lights, cand.order)
        # the search's linear solve starts the refinement: solving it again at the top order was a program of
        # its own (0.4 s of a light call from empty caches) for numbers the search already has
        ls, c = _remainder_model(extracted[: cand.lights], rest_full, fit_target, cand.order, refine=True, top=top,
                                 max_lights=max(counts), linear=linear[(cand.lights, cand.order)])
        if window != "none":
            c = window_sh(c, window, target="irradiance")
        before = len(candidates)
        record(cand.order, cand.lights, c, ls, refined=True)
        refined = models[before]
        if refined[0].error["mean"] <= cand.error["mean"]:
            cand, c, e, ls = refined
        else:
            candidates.pop()
    return _result(cand, cand.order, c, e, ls, window, None, tolerance, normals, completion, timings, started,
                   reference_done, candidates)


def _family_result(cand, model, lights, full, tolerance, normals, completion, timings, started, reference_done,
                   candidates):
    """The :class:`LightingFit` of a chosen non-SH family: ``model`` plus ``lights`` is the lighting; the SH
    fields hold the probe's radiance SH of order 2 (and its irradiance) for readers of SH alone."""
    c = np.asarray(full[:9])
    return _result(cand, 2, c, irradiance_sh(c), tuple(lights), "none", model, tolerance, normals, completion, timings, started,
                   reference_done, candidates)


def _result(cand, order, coefficients, irradiance, lights, window, model, tolerance, normals, completion, timings,
            started, reference_done, candidates) -> LightingFit:
    """The :class:`LightingFit` of the chosen candidate, with its error's context, the timings and, after a
    prior's completion, the posterior covariance of the SH to ``order``."""
    import time

    error = dict(cand.error, meets_tolerance=cand.meets_tolerance, tolerance=tolerance,
                 normals=f"{len(normals)} lat-long grid normals")
    if timings is not None:
        timings["reference_s"] = reference_done - started
        timings["models_s"] = time.perf_counter() - reference_done
    covariance, observed = None, 1.0
    if completion is not None:
        error["reference"] = "the probe completed by the prior"
        covariance, observed = completion.coefficient_covariance(order), completion.observed_fraction
    return LightingFit(order=order, coefficients=np.asarray(coefficients), irradiance=np.asarray(irradiance),
                       lights=lights, window=window, error=error, candidates=tuple(candidates), tolerance=tolerance,
                       parameters=cand.parameters, covariance=covariance, observed_fraction=observed,
                       family=cand.family, model=model)


# --------------------------------------------------------------------------- inverse lighting
@dataclasses.dataclass(frozen=True)
class InverseLighting:
    """Radiance SH ``coefficients ((L+1)², C)`` (bands with ``Â_l = 0`` are 0: a
    diffuse object does not see them, unless a prior fills them), the ``albedo`` used or
    found (C,), and ``residual_rms``: the RMS residual, in pixel units, of the photo rendered from
    ``coefficients`` (with a prior the fit itself used the field's whole irradiance, so at a lower
    order this includes the truncation)."""

    coefficients: np.ndarray
    albedo: np.ndarray
    residual_rms: float
    #: with a prior: the posterior covariance ``(3K, 3K)`` of ``coefficients`` (coefficient-major)
    covariance: np.ndarray | None = None


def inverse_lighting_jax(normals, pixel_values, visibility=None, *, order: int, albedo=1.0,
                         unknown_albedo: bool = False, regularization: float = 0.0, laplacian_power: float = 0.0):
    """Differentiable core of :func:`inverse_lighting` (JAX in, JAX out; no validation).

    Model: ``B_i = ρ/π · V_i · Σ_k Â_l L_k Y_k(n_i)`` (Lambertian, ρ the albedo,
    ``V_i`` the visibility). Normal equations ``(MᵀM + λD) L = MᵀB`` over the
    bands with ``Â_l ≠ 0``, one lineax Cholesky solve per channel (vmapped); the
    gradient with respect to any input is lineax's implicit derivative of the
    linear solve. With ``unknown_albedo`` the solve uses ρ = 1 and the gauge
    ``L_00 = √(4π)`` per channel (mean radiance 1) fixes the scale; the albedo is
    then ``ρ_c = L'_00,c / √(4π)``. Returns ``(coefficients, albedo, solution_ok)``.
    """
    normals = jnp.asarray(normals)
    values = jnp.asarray(pixel_values)
    dtype = values.dtype
    keep = np.nonzero(_even_bands_mask(order))[0]
    a_l = clamped_cosine_coefficients(order)[band_of_index(order)][keep]
    basis = _basis(normals, order)[:, keep] * jnp.asarray(a_l / math.pi, dtype)
    if visibility is not None:
        basis = basis * jnp.asarray(visibility)[:, None]
    albedo = jnp.broadcast_to(jnp.asarray(1.0 if unknown_albedo else albedo, dtype), (values.shape[1],))
    bands = band_of_index(order)[keep].astype(np.float64)
    penalty = regularization * (bands * (bands + 1)) ** laplacian_power if laplacian_power else np.full(len(keep), regularization)
    gram = basis.T @ basis + jnp.diag(jnp.asarray(penalty, dtype))
    operator = lx.MatrixLinearOperator(gram, lx.positive_semidefinite_tag)
    sol = jax.vmap(lambda b: lx.linear_solve(operator, b, lx.Cholesky(), throw=False), in_axes=1)(
        basis.T @ values)
    coeffs_kept = sol.value.T / albedo[None, :]
    if unknown_albedo:
        found = coeffs_kept[0] / math.sqrt(4 * math.pi)
        coeffs_kept = coeffs_kept / found[None, :]
        albedo = found
    coeffs = jnp.zeros(((order + 1) ** 2, values.shape[1]), dtype).at[keep].set(coeffs_kept)
    return coeffs, albedo, jnp.all(sol.result == lx.RESULTS.successful)


@functools.partial(jax.jit, static_argnums=(4, 5, 6, 7))
def _inverse_lighting_jit(normals, values, visibility, albedo, order, unknown, regularization, laplacian_power):
    """The solve and the model's pixel values ``ρ/π · V · Σ_k Â_l L_k Y_k(n)`` (for the residual),
    in one compilation (evaluating the basis outside the jit ran its scans op by op)."""
    coeffs, alb, ok = inverse_lighting_jax(normals, values, visibility, order=order, albedo=albedo,
                                           unknown_albedo=unknown, regularization=regularization,
                                           laplacian_power=laplacian_power)
    keep = np.nonzero(_even_bands_mask(order))[0]
    a_l = clamped_cosine_coefficients(order)[band_of_index(order)]
    basis = _basis(normals, order)[:, keep] * jnp.asarray(a_l[keep] / math.pi, values.dtype)
    model = (basis @ coeffs[keep]) * alb[None, :]
    if visibility is not None:
        model = model * visibility[:, None]
    return coeffs, alb, ok, model


def inverse_lighting(normals, pixel_values, order: int, *, visibility=None, albedo_scale: str = "known",
                     albedo=1.0, regularization: float = 0.0, laplacian_power: float = 0.0,
                     prior=None) -> InverseLighting:
    """SH lighting from a photograph of a diffuse object with known normals.

    ``normals (N, 3)`` unit world normals of the pixels, ``pixel_values (N, C)``
    linear HDR values, ``visibility (N,)`` optional fraction of the cosine-weighted
    hemisphere each pixel sees (ambient occlusion; 1 = unshadowed).
    ``albedo_scale="known"``: ``albedo`` (scalar or per channel, default 1) is
    given; ``"unknown"``: albedo and light intensity trade off, and the gauge
    "mean radiance of the lighting is 1 per channel" (``L_00 = √(4π)``) fixes it,
    the albedo found being returned. Solved in float64 inside
    ``jax.enable_x64(True)``; see :func:`inverse_lighting_jax` for the model and
    gradients. Bands with ``Â_l = 0`` (odd ``l > 1``) are unobservable and 0.

    ``prior`` (``"default"``, a :class:`fitting.LightingPrior` or a path): the MAP lighting under
    the learned prior instead (:func:`fitting._lighting_prior.inverse_lighting_with_prior`: a
    nonlinear least squares, BFGS), for a photo that sees only part of the
    normals; every band is filled, and ``covariance`` holds the posterior. The photo is
    modelled with the prior field's whole irradiance (to its order, 6 for the bundled prior), so
    ``order`` only sets how many coefficients come back; the data weight is per pixel.
    """
    order = _check_order(order)
    n = np.asarray(normals, np.float64)
    v = np.asarray(pixel_values, np.float64)
    if n.ndim != 2 or n.shape[1] != 3:
        raise InputError(f"normals have shape {n.shape}; expected (N, 3)")
    if v.ndim != 2 or v.shape[0] != n.shape[0]:
        raise InputError(f"pixel_values have shape {v.shape}; expected ({n.shape[0]}, C)")
    check_finite("normals", n)
    check_finite("pixel_values", v)
    if np.any(np.abs(np.linalg.norm(n, axis=1) - 1) > 1e-3):
        raise InputError("normals must be unit vectors (normalise them first)")
    if albedo_scale not in ("known", "unknown"):
        raise InputError(f"albedo_scale={albedo_scale!r} must be 'known' or 'unknown'")
    vis = None
    if visibility is not None:
        vis = np.asarray(visibility, np.float64)
        if vis.shape != (n.shape[0],):
            raise InputError(f"visibility has shape {vis.shape}; expected ({n.shape[0]},)")
        check_finite("visibility", vis)
    albedo_arr = np.broadcast_to(np.asarray(albedo, np.float64), (v.shape[1],))
    if albedo_scale == "known" and np.any(albedo_arr <= 0):
        raise InputError("albedo must be > 0")
    if prior is not None:
        from ._lighting_prior import inverse_lighting_with_prior

        if regularization or laplacian_power:
            raise InputError("inverse_lighting: give a prior or a regularization, not both")
        rho = np.ones(v.shape[1]) if albedo_scale == "unknown" else albedo_arr
        coeffs, cov, _, _ = inverse_lighting_with_prior(n, v, order, prior, visibility=vis, albedo=rho)
        if albedo_scale == "unknown":  # the same gauge as without a prior: mean radiance 1 per channel
            rho = coeffs[0] / math.sqrt(4 * math.pi)
            coeffs = coeffs / rho[None, :]
            inv = np.tile(1.0 / rho, coeffs.shape[0])
            cov = cov * np.outer(inv, inv)
        a_l = clamped_cosine_coefficients(order)[band_of_index(order)]
        basis = np.asarray(sh_basis(n.astype(np.float32), order), np.float64) * a_l[None, :] / math.pi
        model = (basis @ coeffs) * rho[None, :] * (1.0 if vis is None else vis[:, None])
        return InverseLighting(coefficients=coeffs, albedo=np.asarray(rho, np.float64),
                               residual_rms=float(np.sqrt(np.mean((model - v) ** 2))), covariance=cov)
    with jax.enable_x64(True):
        coeffs, alb, ok, model = _inverse_lighting_jit(
            jnp.asarray(n), jnp.asarray(v), None if vis is None else jnp.asarray(vis), jnp.asarray(albedo_arr),
            order, albedo_scale == "unknown", float(regularization), float(laplacian_power))
        coeffs, alb, ok, model = np.asarray(coeffs), np.asarray(alb), bool(ok), np.asarray(model)
    if not ok or not np.all(np.isfinite(coeffs)):
        raise InputError(
            f"inverse_lighting: the normals do not determine order-{order} lighting (too few or too clustered); "
            "add regularization > 0 or lower the order")
    return InverseLighting(coefficients=coeffs, albedo=alb, residual_rms=float(np.sqrt(np.mean((model - v) ** 2))))
