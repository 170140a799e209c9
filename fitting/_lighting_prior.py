"""A lighting prior learned from light probes, and lighting fitted from part of the sphere.

A user rarely has the whole sphere: a sky-only capture sees the upper hemisphere, a
photograph a 90° cone, a probe has the photographer masked out. Real lighting is not
arbitrary, so a Gaussian prior learned from a collection of panoramas fills in what was
not seen, and says how sure it is.

**Model: a Gaussian field of log radiance.** Per channel ``c``,
``f_c(ω) = ln(L_c(ω) + ε m) = Σ_k a_kc Y_k(ω)`` to SH order ``L`` (``K = (L+1)²``),
with ``m`` the mean luminance (Rec. 709) of what was seen and ``ε`` = :data:`FLOOR` (so a
black pixel has a finite log). The coefficients ``a`` (flattened coefficient-major,
index ``3k + c``) have the prior ``a ~ N(μ, Σ)`` except along the exposure direction
``e`` (the three ``a₀₀`` together: a change of exposure adds ``√(4π) ln κ`` to each),
where it is flat: the prior is over the lighting's shape and colour, not its
brightness, so it is normalised for exposure exactly. Logs, not radiance: the ratio
of a ground to its sky, or of a window to its room, spans a decade across scenes and
is closer to log-normal than to normal, and the sun is a few large logs instead of a
lobe that rings through every coefficient (a Gaussian prior on radiance SH, tried
first, left a median error of 0.14 from the upper hemisphere, against 0.06 here:
``experiments/results/lighting_prior.md``).

``Σ = Tᵀ D^½ (U_k (Λ_k − σ²) U_kᵀ + σ² I) D^½ T`` is probabilistic PCA (Tipping & Bishop
1999, closed form) of the training coefficients in opponent colour coordinates ``T``
(each coefficient's mean log over R, G, B and two contrasts) standardised by their variances ``D``:
``k`` principal directions keep their variance, the rest share the mean ``σ²`` of the
discarded eigenvalues. The training coefficients are every probe under ``R`` headings
(its columns rolled: a rotation about +Y, the world's up) and their mirror images: a
panorama's heading is arbitrary, and the augmentation makes the prior nearly
invariant to it.

**Likelihood and posterior.** Observed pixels ``i`` with solid angles ``ω_i`` (sr)
and log radiance ``y_i``: ``−2 ln p(y | a) = β Σ_i ω_i ‖Y(ω_i)ᵀ a − y_i‖² + const``.
The data weight ``β`` (per steradian) says how far the order-``L`` field is trusted
(its residual, the detail above order ``L``, is correlated from pixel to pixel, not
white noise), so it is learned, not derived from a pixel count. With
``G = Σ ω Y Yᵀ``, ``B = Σ ω Y yᵀ`` and ``P`` the prior precision (``Σ⁻¹`` on the
complement of ``e``, 0 along it) the MAP is one linear solve (lineax Cholesky, float64)

    (β G ⊗ I₃ + P) a = β vec(B) + P μ,     Cov(a | y) = (β G ⊗ I₃ + P)⁻¹.

**Completion.** The fitted lighting keeps every observed pixel as it is and fills the
others with the posterior median ``exp f − ε m`` (:func:`complete_probe`); its SH
coefficients and irradiance are those of the completed sphere, and their covariance is
the posterior's, carried through the linearisation
``∂L/∂a_kc = exp f_c(ω) Y_k(ω)`` over the unobserved pixels (the observed ones are data).

**Hyperparameters** ``k`` and ``β`` are chosen by leave-one-probe-out cross-validation
on the training probes alone: the mean full-sphere irradiance error
(:func:`fitting.irradiance_error`) of completions from the upper hemisphere and from 90°
views at four headings (:data:`CV_TASKS`), as a weighted geometric mean (the hemisphere and
the views weigh half each, :data:`CV_WEIGHTS`; geometric, so that the views' errors, five
times the hemisphere's, do not decide alone), over a grid (:data:`COMPONENT_GRID`,
:data:`BETA_GRID`). A probe is a group: its headings never straddle a fold. The same
folds then calibrate the posterior: ``β`` treats the field's residual as independent noise,
which makes ``Cov(a | y)`` too narrow, so every standard deviation is multiplied by ``κ``,
the 95th percentile of ``|ΔE| / σ_E`` (luminance, held-out probes and tasks) over 1.96.

Saved as ``.npz`` (``allow_pickle=False``) with a JSON header (what it was learned
from, the cross-validation table). Public: :class:`LightingPrior`,
:func:`learn_lighting_prior`, :func:`complete_probe`, :class:`ProbeCompletion`,
:func:`observation_masks`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from irradiance import InputError, probe
from irradiance._errors import check_finite

from ._model_file import json_default, load_model, save_model
from .sh import _check_order, band_of_index, clamped_cosine_coefficients, project_weighted, sh_basis, sh_order

FORMAT = "sonda.lighting_prior"
#: 2: ``inverse_beta`` is a weight per pixel (it was per photo)
FORMAT_VERSION = 2
BUNDLED = Path(__file__).resolve().parent / "data" / "lighting_prior.npz"
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])
CHANNELS = 3
#: ε: the log field is of ``L + ε m`` (``m``: the mean luminance seen), so black pixels have a finite log
FLOOR = 1e-3
#: probes are resampled to this lat-long size before learning (plenty for a field of order ≤ 8)
LEARN_SHAPE = (64, 128)
ROTATIONS = 16
COMPONENT_GRID = (2, 4, 8, 16, 32)
BETA_GRID = tuple(float(b) for b in 10.0 ** np.arange(0.0, 3.51, 0.5))
#: the partial views the cross-validation completes: (mask name, heading in turns)
CV_TASKS = (("upper", 0.0), ("view90", 0.0), ("view90", 0.25), ("view90", 0.5), ("view90", 0.75))
#: each task's weight in the cross-validation score: the upper hemisphere and the 90° views count alike
CV_WEIGHTS = np.array([0.5, 0.125, 0.125, 0.125, 0.125])
MAX_FILE_BYTES = 16 << 20
_PIXEL_BLOCK = 1 << 16


# --------------------------------------------------------------------------- observation masks
def observation_masks(directions: np.ndarray) -> dict[str, np.ndarray]:
    """Boolean masks of the partial observations the prior is tuned for and measured on.

    ``upper``: the upper hemisphere (``y > 0``: a sky-only capture). ``view90``: a
    photograph with a 90° field of view across and up, facing −Z (``z < 0``,
    ``|x| ≤ −z``, ``|y| ≤ −z``). ``photographer``: everything but a 30° cone around
    the nadir (a tripod and the person behind it masked out of a full probe).
    """
    d = np.asarray(directions, np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return {
        "upper": y > 0,
        "view90": (z < 0) & (np.abs(x) <= -z) & (np.abs(y) <= -z),
        "photographer": y > -math.cos(math.radians(30.0)),
    }


def _exposure_direction(k: int) -> np.ndarray:
    e = np.zeros(CHANNELS * k)
    e[:CHANNELS] = 1.0 / math.sqrt(CHANNELS)
    return e


def _complement_basis(k: int) -> np.ndarray:
    """An orthonormal basis ``(3K, 3K − 1)`` of the coefficients orthogonal to the exposure direction."""
    e = _exposure_direction(k)
    q, _ = np.linalg.qr(np.column_stack([e, np.eye(CHANNELS * k)]))
    return q[:, 1: CHANNELS * k]


# --------------------------------------------------------------------------- the prior
@dataclasses.dataclass(frozen=True, eq=False)
class LightingPrior:
    """A Gaussian prior over the log-radiance SH of lighting, flat along exposure (module doc).

    Attributes:
        order: SH order ``L`` of the log field (``K = (L+1)²`` coefficients per channel).
        mean: ``(K, 3)`` μ, orthogonal to the exposure direction (the channels' ``a₀₀`` sum to 0).
        covariance: ``(3K, 3K)`` Σ, coefficient-major (index ``3k + channel``); only its part
            orthogonal to the exposure direction is used.
        beta: the data weight β of the likelihood (per steradian, log units⁻²).
        posterior_scale: κ, the posterior's standard deviations are κ times the linear-Gaussian
            model's: β treats the order-L residual as independent noise, which it is not, so κ is
            learned (module doc) to make the 95 % band cover 95 % of held-out irradiance.
        info: what it was learned from (probes, headings, components, the cross-validation table).
    """

    order: int
    mean: np.ndarray
    covariance: np.ndarray
    beta: float
    posterior_scale: float = 1.0
    info: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        order = _check_order(self.order)
        k = (order + 1) ** 2
        mean = np.array(self.mean, np.float64)
        cov = np.array(self.covariance, np.float64)
        scale = float(self.posterior_scale)
        if not (math.isfinite(scale) and scale > 0):
            raise InputError(f"a lighting prior's posterior_scale={self.posterior_scale!r} must be a positive number")
        object.__setattr__(self, "posterior_scale", scale)
        if mean.shape != (k, CHANNELS) or cov.shape != (CHANNELS * k, CHANNELS * k):
            raise InputError(f"a lighting prior of order {order} needs mean ({k}, 3) and covariance "
                             f"({3 * k}, {3 * k}); got {mean.shape} and {cov.shape}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
            raise InputError("a lighting prior holds NaN or Inf; relearn it from finite probes")
        cov = 0.5 * (cov + cov.T)
        q = _complement_basis(k)
        if np.linalg.eigvalsh(q.T @ cov @ q)[0] <= 0:
            raise InputError("a lighting prior's covariance must be positive definite (off the exposure "
                             "direction); relearn it")
        beta = float(self.beta)
        if not (math.isfinite(beta) and beta > 0):
            raise InputError(f"a lighting prior's data weight beta={self.beta!r} must be a positive number")
        e = _exposure_direction(k)
        if abs(e @ mean.reshape(-1)) > 1e-12 * max(1.0, float(np.abs(mean).max())):  # (idempotent: a saved prior
            mean = (mean.reshape(-1) - e * (e @ mean.reshape(-1))).reshape(k, CHANNELS)  # loads bit for bit)
        for arr in (mean, cov):
            arr.setflags(write=False)
        object.__setattr__(self, "order", order)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "covariance", cov)
        object.__setattr__(self, "beta", beta)
        object.__setattr__(self, "info", json.loads(json.dumps(self.info, default=json_default)))

    @functools.cached_property
    def precision(self) -> np.ndarray:
        """``(3K, 3K)`` P: Σ⁻¹ on the complement of the exposure direction, 0 along it (a flat prior)."""
        q = _complement_basis((self.order + 1) ** 2)
        p = q @ np.linalg.inv(q.T @ self.covariance @ q) @ q.T
        return 0.5 * (p + p.T)

    @property
    def components(self) -> int | None:
        return self.info.get("components")

    def sample(self, count: int, *, seed: int = 0) -> np.ndarray:
        """``(count, K, 3)`` log-field coefficients drawn from the prior (exposure 0; seeded)."""
        k = (self.order + 1) ** 2
        q = _complement_basis(k)
        chol = np.linalg.cholesky(q.T @ self.covariance @ q)
        z = np.random.default_rng(seed).standard_normal((int(count), q.shape[1]))
        return self.mean[None] + (z @ chol.T @ q.T).reshape(int(count), k, CHANNELS)

    # -- files ---------------------------------------------------------------------
    def save(self, path, *, overwrite: bool = False) -> Path:
        """Write the prior as ``.npz`` (``allow_pickle=False``), atomically; never overwrites unless asked."""
        header = {"format": FORMAT, "version": FORMAT_VERSION, "order": self.order, "beta": self.beta,
                  "posterior_scale": self.posterior_scale, "floor": FLOOR, "info": self.info}
        return save_model(path, {"mean": self.mean, "covariance": self.covariance}, header, what="lighting prior",
                          overwrite=overwrite)

    @classmethod
    def load(cls, path) -> "LightingPrior":
        """Read a prior written by :meth:`save` (no pickle)."""
        return _load(str(Path(path).resolve()))

    @classmethod
    def default(cls) -> "LightingPrior":
        """The bundled prior, learned from the probes of ``data/lighting_probes`` (``data/README.md``)."""
        if not BUNDLED.exists():
            raise InputError(f"the bundled lighting prior {BUNDLED} is missing; rebuild it with `python -m fitting "
                             "learn-lighting-prior data/lighting_probes --out fitting/data/lighting_prior.npz`")
        return _load(str(BUNDLED))


@functools.lru_cache(maxsize=8)
def _load(path: str) -> LightingPrior:
    arrays, header = load_model(path, ("mean", "covariance"), fmt=FORMAT, what="lighting prior",
                                max_bytes=MAX_FILE_BYTES)
    if header.get("version") != FORMAT_VERSION or header.get("floor") != FLOOR:
        raise InputError(f"{path}: lighting prior version {header.get('version')} (floor {header.get('floor')}) is "
                         f"not this sonda's ({FORMAT_VERSION}, {FLOOR}); relearn it")
    try:
        return LightingPrior(header.get("order"), arrays["mean"], arrays["covariance"], header.get("beta"),
                             header.get("posterior_scale", 1.0), header.get("info", {}))
    except (InputError, TypeError, ValueError) as exc:
        raise InputError(f"{path}: {exc}") from None


def resolve_lighting_prior(prior) -> LightingPrior | None:
    """``None``, ``"default"``, a :class:`LightingPrior` or a path → the prior (or None)."""
    if prior is None or isinstance(prior, LightingPrior):
        return prior
    if isinstance(prior, str) and prior == "default":
        return LightingPrior.default()
    if isinstance(prior, (str, Path)):
        return LightingPrior.load(prior)
    raise InputError(f"prior={prior!r}: give None, 'default', a LightingPrior or the path of a .npz prior")


# --------------------------------------------------------------------------- MAP solve
@jax.jit
def _map_batch(gram, rhs, beta, mean, precision):
    """Batched MAP of the log field: ``gram (n, K, K)``, ``rhs (n, K, 3)`` = B, ``beta (n,)``; the
    prior's ``mean (3K,)`` and ``precision (3K, 3K)``. Returns ``a (n, 3K)`` and ``ok (n,)``."""
    eye = jnp.eye(CHANNELS, dtype=gram.dtype)
    prior_rhs = precision @ mean

    def one(g, b, bt):
        m = bt * jnp.kron(g, eye) + precision
        op = lx.MatrixLinearOperator(m, lx.positive_semidefinite_tag)
        sol = lx.linear_solve(op, bt * b.reshape(-1) + prior_rhs, lx.Cholesky(), throw=False)
        return sol.value, (sol.result == lx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))

    return jax.vmap(one)(gram, rhs, beta)


def _log_values(values: np.ndarray, floor_value: float) -> np.ndarray:
    return np.log(np.maximum(values, 0.0) + floor_value)


def _observed_floor(values: np.ndarray, weights: np.ndarray) -> float:
    """``ε m``: ε times the solid-angle-weighted mean luminance of the observed samples."""
    total = float(np.sum(weights))
    mean = float(np.sum((np.maximum(values, 0.0) @ LUMINANCE) * weights)) / total if total > 0 else 0.0
    if not mean > 0:
        raise InputError("the observed pixels hold no light (all black, or none observed): the lighting "
                         "cannot be inferred from them")
    return FLOOR * mean


def _basis_blocks(directions: np.ndarray, order: int):
    """``(slice, basis float64)`` over blocks of directions (bounded memory for 1k probes)."""
    for start in range(0, directions.shape[0], _PIXEL_BLOCK):
        sl = slice(start, start + _PIXEL_BLOCK)
        yield sl, np.asarray(sh_basis(directions[sl].astype(np.float32), order), np.float64)


def posterior_field(directions, values, weights, prior: LightingPrior, *, beta: float | None = None):
    """The posterior of the log field given samples: ``(a (K, 3), Cov(a) (3K, 3K), ε m)``.

    ``directions (N, 3)`` unit, ``values (N, 3)`` radiance ≥ 0, ``weights (N,)`` solid angles (sr).
    """
    d = np.asarray(directions, np.float64)
    v = np.asarray(values, np.float64)
    w = np.asarray(weights, np.float64)
    floor_value = _observed_floor(v, w)
    k = (prior.order + 1) ** 2
    gram = np.zeros((k, k))
    rhs = np.zeros((k, CHANNELS))
    for sl, basis in _basis_blocks(d, prior.order):
        gram += basis.T @ (basis * w[sl, None])
        rhs += basis.T @ (_log_values(v[sl], floor_value) * w[sl, None])
    beta = prior.beta if beta is None else float(beta)
    with jax.enable_x64(True):
        a, ok = _map_batch(jnp.asarray(gram[None]), jnp.asarray(rhs[None]), jnp.asarray([beta]),
                           jnp.asarray(prior.mean.reshape(-1)), jnp.asarray(prior.precision))
        a, ok = np.asarray(a[0]), bool(ok[0])
    if not ok:
        raise RuntimeError("the lighting prior's MAP solve failed (lineax Cholesky) on a positive definite system")
    cov = np.linalg.inv(beta * np.kron(gram, np.eye(CHANNELS)) + prior.precision) * prior.posterior_scale ** 2
    return a.reshape(k, CHANNELS), 0.5 * (cov + cov.T), floor_value


def _propagate(jac: list[np.ndarray], log_covariance: np.ndarray) -> np.ndarray:
    """Covariance ``(3T, 3T)`` (target-major) of targets with per-channel Jacobians ``J_c (T, K)``."""
    t, k = jac[0].shape
    full = np.zeros((t * CHANNELS, k * CHANNELS))
    for c in range(CHANNELS):
        full[c::CHANNELS, c::CHANNELS] = jac[c]
    cov = full @ log_covariance @ full.T
    return 0.5 * (cov + cov.T)


# --------------------------------------------------------------------------- completion
@dataclasses.dataclass(frozen=True, eq=False)
class ProbeCompletion:
    """A probe with its unobserved pixels filled from the prior's posterior (module doc).

    ``image``: the completed probe, float32 (observed pixels unchanged); ``observed``: ``(H, W)``
    bool; ``log_coefficients (K, 3)`` and ``log_covariance (3K, 3K)``: the posterior of the log
    field; ``floor``: ε m; ``mapping`` (and ``distance``) of the probe.
    """

    image: np.ndarray
    observed: np.ndarray
    log_coefficients: np.ndarray
    log_covariance: np.ndarray
    floor: float
    mapping: str
    distance: float | None = None

    @property
    def observed_fraction(self) -> float:
        """The solid angle observed over that of the whole valid probe (1: nothing was completed)."""
        h, w = self.observed.shape
        omega = probe.solid_angle(h, w, self.mapping, distance=self.distance)
        valid = probe.valid_mask(h, w, self.mapping, distance=self.distance)
        return float(omega[self.observed].sum() / omega[valid].sum())

    def _hidden(self):
        h, w = self.observed.shape
        hidden = probe.valid_mask(h, w, self.mapping, distance=self.distance) & ~self.observed
        return (probe.directions(h, w, self.mapping, distance=self.distance)[hidden],
                probe.solid_angle(h, w, self.mapping, distance=self.distance)[hidden])

    def _jacobians(self, targets) -> list[np.ndarray]:
        """Per channel ``J_c = Σ_hidden Ω exp f_c(ω) t(ω) Y(ω)ᵀ`` for target rows ``t(d) (N, T)``."""
        dirs, omega = self._hidden()
        order = sh_order(self.log_coefficients.shape[0])
        out = [0.0] * CHANNELS
        for sl, basis in _basis_blocks(dirs, order):
            radiance = np.exp(basis @ self.log_coefficients)
            t = targets(dirs[sl])
            for c in range(CHANNELS):
                out[c] = out[c] + (t * (omega[sl] * radiance[:, c])[:, None]).T @ basis
        return out

    def coefficient_covariance(self, order: int) -> np.ndarray:
        """``(3K', 3K')`` covariance of the completed probe's radiance SH to ``order`` (coefficient-major)."""
        order = _check_order(order)
        k = (order + 1) ** 2
        if self.observed_fraction >= 1.0:
            return np.zeros((CHANNELS * k, CHANNELS * k))
        return _propagate(self._jacobians(lambda d: np.asarray(sh_basis(d.astype(np.float32), order), np.float64)),
                          self.log_covariance)

    def irradiance_sigma(self, normals) -> np.ndarray:
        """``(M, 3)`` posterior standard deviation of the irradiance ``E(n)`` (W m⁻², not divided by π)."""
        normals = np.asarray(normals, np.float64)
        if self.observed_fraction >= 1.0:
            return np.zeros((normals.shape[0], CHANNELS))
        cov = _propagate(self._jacobians(lambda d: np.maximum(d @ normals.T, 0.0)), self.log_covariance)
        return np.sqrt(np.maximum(np.diag(cov), 0.0)).reshape(-1, CHANNELS)

    def log_sigma(self) -> np.ndarray:
        """Per-pixel posterior standard deviation of ``ln(L + ε m)`` (0 where observed), ``(H, W, 3)``."""
        h, w = self.observed.shape
        dirs = probe.directions(h, w, self.mapping, distance=self.distance).reshape(-1, 3)
        out = np.zeros((dirs.shape[0], CHANNELS))
        for sl, basis in _basis_blocks(dirs, sh_order(self.log_coefficients.shape[0])):
            for c in range(CHANNELS):
                block = self.log_covariance[c::CHANNELS, c::CHANNELS]
                out[sl, c] = np.sqrt(np.maximum(np.einsum("nk,kj,nj->n", basis, block, basis), 0.0))
        out = out.reshape(h, w, CHANNELS)
        out[self.observed] = 0.0
        return out


def complete_probe(envmap, mask, prior, mapping: str = "equirect", *, distance=None,
                   beta: float | None = None) -> ProbeCompletion:
    """Fill a probe's unobserved pixels with the lighting prior's posterior median (module doc).

    ``mask``: ``(H, W)`` bool, True where the probe was observed (``None``: all of it). Pixels
    outside the mapping's own valid region stay as they are (the mapping drops them anyway).
    ``prior``: ``"default"``, a :class:`LightingPrior` or the path of one. Exposure-invariant:
    scaling the probe by κ scales the completion by κ.
    """
    prior = resolve_lighting_prior(prior)
    if prior is None:
        raise InputError("complete_probe needs a prior ('default', a LightingPrior or a .npz path)")
    envmap = np.asarray(envmap)
    if mapping == "cube":
        raise InputError("complete_probe works on a single-image probe (lat-long, angular, mirror ball or a "
                         "cross); resample the cube map first")
    h, w = probe.check_image(envmap, mapping)
    if envmap.ndim != 3 or envmap.shape[-1] < 3:
        raise InputError(f"the lighting prior is of RGB lighting; the probe has shape {envmap.shape}")
    radiance = np.asarray(envmap[..., :3], np.float64)
    check_finite("probe", radiance)
    valid = probe.valid_mask(h, w, mapping, distance=distance)
    observed = valid.copy() if mask is None else probe.valid_mask(h, w, mapping, distance=distance, mask=mask)
    if not np.any(observed):
        raise InputError("the mask leaves no observed pixel: the lighting cannot be inferred")
    dirs = probe.directions(h, w, mapping, distance=distance)
    omega = probe.solid_angle(h, w, mapping, distance=distance)
    a, cov, floor_value = posterior_field(dirs[observed], radiance[observed], omega[observed], prior, beta=beta)
    image = np.array(radiance, np.float32)
    hidden = valid & ~observed
    if np.any(hidden):
        hd = dirs[hidden]
        filled = np.empty((hd.shape[0], CHANNELS))
        for sl, basis in _basis_blocks(hd, prior.order):
            filled[sl] = np.maximum(np.exp(basis @ a) - floor_value, 0.0)
        image[hidden] = filled.astype(np.float32)
    return ProbeCompletion(image, observed, a, cov, floor_value, mapping, distance)


def fit_sh_with_prior(directions, values, weights, order: int, prior, *, return_covariance: bool = False):
    """:func:`fitting.fit_sh` with a prior: the radiance SH of the samples completed by the prior.

    The samples cover the cells of a 128 × 64 lat-long grid that they fall in; the cells no
    sample falls in get the posterior median, their solid angles scaled so that the two
    measures add to 4π (``Σ w + s Σ_empty Ω = 4π``): with solid-angle weights over the whole
    sphere nothing is left to the prior, and the coefficients are the samples' own quadrature.
    """
    prior = resolve_lighting_prior(prior)
    d = np.asarray(directions, np.float64)
    v = np.asarray(values, np.float64)
    w = np.asarray(weights, np.float64)
    if v.ndim != 2 or v.shape[1] != CHANNELS:
        raise InputError(f"a fit with the lighting prior needs RGB values (N, 3); got shape {v.shape}")
    a, cov, floor_value = posterior_field(d, v, w, prior)
    h, wd = LEARN_SHAPE
    rc = probe.pixels(d, h, wd, "equirect")
    occupied = np.zeros((h, wd), bool)
    occupied[np.clip(rc[:, 0].astype(int), 0, h - 1), np.clip(rc[:, 1].astype(int), 0, wd - 1)] = True
    grid_dirs = probe.directions(h, wd, "equirect")[~occupied]
    grid_omega = probe.solid_angle(h, wd, "equirect")[~occupied]
    rest = max(4.0 * math.pi - float(w.sum()), 0.0)
    scale = rest / float(grid_omega.sum()) if grid_omega.size else 0.0
    coeffs = project_weighted(d, v * w[:, None], order)
    k_out = (order + 1) ** 2
    covariance = np.zeros((CHANNELS * k_out, CHANNELS * k_out))
    if scale > 0:
        basis_log = np.asarray(sh_basis(grid_dirs.astype(np.float32), prior.order), np.float64)
        basis_out = np.asarray(sh_basis(grid_dirs.astype(np.float32), order), np.float64)
        radiance = np.exp(basis_log @ a)
        weight = grid_omega * scale
        coeffs = coeffs + basis_out.T @ (np.maximum(radiance - floor_value, 0.0) * weight[:, None])
        if return_covariance:
            covariance = _propagate([(basis_out * (weight * radiance[:, c])[:, None]).T @ basis_log
                                     for c in range(CHANNELS)], cov)
    return (coeffs, covariance) if return_covariance else coeffs


# --------------------------------------------------------------------------- learning
def _read_probe(item) -> tuple[str | None, np.ndarray]:
    import irradiance

    if isinstance(item, (str, Path)):
        path = Path(item)
        image = irradiance.read_hdr(path)
        name = path.stem
    else:
        image, name = np.asarray(item, np.float64), None
    if image.ndim != 3 or image.shape[-1] < 3 or image.shape[1] != 2 * image.shape[0]:
        raise InputError(f"{name or 'a probe'}: shape {image.shape}; a lighting prior learns from lat-long RGB "
                         "maps (H, 2H, 3)")
    image = np.asarray(image[..., :3], np.float64)
    check_finite(name or "probe", image)
    if np.any(image < 0):
        raise InputError(f"{name or 'a probe'}: negative radiance; a light probe is >= 0")
    return name, image


def expand_sources(sources) -> list:
    """Files, folders (their ``.hdr``/``.exr`` files, sorted) or arrays, in order."""
    if isinstance(sources, (str, Path)) or (isinstance(sources, np.ndarray) and sources.ndim == 3):
        sources = [sources]
    out = []
    for item in sources:
        if isinstance(item, (str, Path)) and Path(item).is_dir():
            files = sorted(p for p in Path(item).iterdir() if p.suffix.lower() in (".hdr", ".exr"))
            if not files:
                raise InputError(f"{item}: no .hdr or .exr probe in this folder")
            out.extend(files)
        elif isinstance(item, (str, Path)) and not Path(item).is_file():
            raise InputError(f"{item}: no such probe file or folder")
        else:
            out.append(item)
    return out


def _learning_map(image: np.ndarray) -> np.ndarray:
    if image.shape[:2] == LEARN_SHAPE:
        return image
    return np.asarray(probe.resample(image.astype(np.float32), "equirect", "equirect", LEARN_SHAPE), np.float64)


@functools.lru_cache(maxsize=4)
def _grid_tables(order: int):
    """The learning grid: directions, solid angles, the log field's basis, the error normals' cosine weights."""
    from .lighting import normal_grid

    h, w = LEARN_SHAPE
    dirs = probe.directions(h, w, "equirect").reshape(-1, 3)
    omega = probe.solid_angle(h, w, "equirect").reshape(-1)
    basis = np.asarray(sh_basis(dirs.astype(np.float32), order), np.float64)
    cosine = np.maximum(normal_grid() @ dirs.T, 0.0) * omega[None, :]   # (M, N): E = cosine @ L
    return dirs, omega, basis, cosine


@dataclasses.dataclass
class _ProbeData:
    """What the cross-validation needs of one probe: augmented coefficients and its tasks."""

    name: str
    augmented: np.ndarray       # (R·2, 3K) log-field coefficients, exposure removed
    tasks: list                 # [(observed (N,), radiance (N, 3), truth irradiance (M, 3))]
    grams: np.ndarray           # (T, K, K) G of each task
    rhs: np.ndarray             # (T, K, 3) B of each task
    floors: np.ndarray          # (T,) ε m of each task
    image: np.ndarray           # (64, 128, 3) the learning map


def _log_coefficients(radiance: np.ndarray, order: int) -> np.ndarray:
    """The exposure-free log-field coefficients ``(3K,)`` of a full learning-grid map (quadrature)."""
    _, omega, basis, _ = _grid_tables(order)
    a = basis.T @ (_log_values(radiance, _observed_floor(radiance, omega)) * omega[:, None])
    a[0] -= a[0].mean()
    return a.reshape(-1)


def _prepare(name: str, image: np.ndarray, order: int, rotations: int, mirror: bool) -> _ProbeData:
    small = _learning_map(image)
    h, w = small.shape[:2]
    if not float(np.sum(small @ LUMINANCE)) > 0:
        raise InputError(f"{name}: the probe is black (no light); it cannot teach a lighting prior")
    views = [np.roll(small, int(round(j * w / rotations)), axis=1) for j in range(rotations)]
    if mirror:
        views += [v[:, ::-1] for v in views]
    augmented = np.stack([_log_coefficients(v.reshape(-1, 3), order) for v in views])
    dirs, _, _, cosine = _grid_tables(order)
    masks = observation_masks(dirs)
    _, omega, basis, _ = _grid_tables(order)
    tasks, grams, rhss, floors = [], [], [], []
    for task, heading in CV_TASKS:
        view = np.roll(small, int(round(heading * w)), axis=1).reshape(-1, 3)
        observed = masks[task]
        tasks.append((observed, view, cosine @ view))
        weight = omega * observed
        floors.append(_observed_floor(view[observed], omega[observed]))
        grams.append(basis.T @ (basis * weight[:, None]))
        rhss.append(basis.T @ (_log_values(view, floors[-1]) * weight[:, None]))
    return _ProbeData(name, augmented, tasks, np.stack(grams), np.stack(rhss), np.asarray(floors), small)


#: an orthonormal opponent transform of (R, G, B) logs: their mean (brightness) and two colour contrasts
_OPPONENT = np.array([[1.0, 1.0, 1.0], [1.0, -1.0, 0.0], [1.0, 1.0, -2.0]]) / np.sqrt([[3.0], [2.0], [6.0]])


def _opponent(k: int) -> np.ndarray:
    """``(3K, 3K)`` orthogonal: the opponent transform applied to each coefficient's channel triplet."""
    return np.kron(np.eye(k), _OPPONENT)


def _ppca_covariance(samples: np.ndarray, components: int) -> tuple[np.ndarray, np.ndarray]:
    """``(μ (3K,), Σ (3K, 3K))``: probabilistic PCA of standardised rows (module doc), in opponent
    coordinates: a coefficient's colour contrasts vary far less than its brightness, and standardising
    each keeps the PCA's shared residual from painting colour noise over every draw."""
    t = _opponent(samples.shape[1] // CHANNELS)
    mu, cov = _ppca_standardised(samples @ t.T, components)
    return t.T @ mu, t.T @ cov @ t


def _ppca_standardised(samples: np.ndarray, components: int) -> tuple[np.ndarray, np.ndarray]:
    mu = samples.mean(axis=0)
    d = samples - mu
    var = np.mean(d * d, axis=0)
    var = np.maximum(var, 1e-9 * max(float(var.max()), 1e-12))   # the exposure entries are centred out
    sd = np.sqrt(var)
    z = d / sd
    lam, vec = np.linalg.eigh(z.T @ z / z.shape[0])
    lam, vec = lam[::-1], vec[:, ::-1]
    k = int(min(components, len(lam) - 1))
    sigma2 = max(float(np.mean(lam[k:])), 1e-6)
    core = (vec[:, :k] * np.maximum(lam[:k] - sigma2, 0.0)) @ vec[:, :k].T + sigma2 * np.eye(len(lam))
    return mu, core * np.outer(sd, sd)


def _complete_errors(data: _ProbeData, prior: LightingPrior, betas: Sequence[float]) -> np.ndarray:
    """``(len(betas), T)`` mean irradiance errors of the completions of one probe's CV tasks."""
    from .lighting import irradiance_error

    _, omega, basis, cosine = _grid_tables(prior.order)
    k = basis.shape[1]
    floors = data.floors
    t = len(data.tasks)
    beta = np.repeat(np.asarray(betas, np.float64), t)
    with jax.enable_x64(True):
        a, ok = _map_batch(jnp.asarray(np.tile(data.grams, (len(betas), 1, 1))),
                           jnp.asarray(np.tile(data.rhs, (len(betas), 1, 1))), jnp.asarray(beta),
                           jnp.asarray(prior.mean.reshape(-1)), jnp.asarray(prior.precision))
        a, ok = np.asarray(a), np.asarray(ok)
    observed = np.stack([task[0] for task in data.tasks])[np.arange(len(beta)) % t]      # (n, N)
    radiance = np.stack([task[1] for task in data.tasks])[np.arange(len(beta)) % t]      # (n, N, 3)
    coeffs = a.reshape(-1, k, CHANNELS).transpose(1, 0, 2).reshape(k, -1)                  # (K, n·3)
    fill = np.maximum(np.exp(basis @ coeffs).reshape(-1, len(beta), CHANNELS).transpose(1, 0, 2)
                      - floors[np.arange(len(beta)) % t, None, None], 0.0)
    filled = np.where(observed[..., None], radiance, fill)
    # one product for every completion: the (M, N) cosine table is read once, not once per task
    irradiance = (cosine @ filled.transpose(1, 0, 2).reshape(filled.shape[1], -1)).reshape(cosine.shape[0], -1, CHANNELS)
    errors = np.full(len(beta), np.inf)
    for i in range(len(beta)):
        if ok[i]:
            errors[i] = irradiance_error(irradiance[:, i], data.tasks[i % t][2])["mean"]
    return errors.reshape(len(betas), t)


def _cross_validate(data: list[_ProbeData], order: int, components, betas) -> tuple[int, float, list[dict]]:
    """Leave-one-probe-out: the (components, β) of the smallest weighted geometric mean error over every
    probe's tasks (``mean_error`` in the table is that mean)."""
    table = np.zeros((len(components), len(betas)))
    for i, held in enumerate(data):
        rest = np.concatenate([d.augmented for j, d in enumerate(data) if j != i])
        for a, k in enumerate(components):
            mu, cov = _ppca_covariance(rest, k)
            errors = _complete_errors(held, LightingPrior(order, mu.reshape(-1, CHANNELS), cov, 1.0), betas)
            table[a] += np.log(np.maximum(errors, 1e-12)) @ CV_WEIGHTS
    table = np.exp(table / len(data))   # the weighted geometric mean: a 10 % gain counts alike in every task
    a, b = np.unravel_index(np.argmin(table), table.shape)
    rows = [{"components": int(k), "beta": float(bt), "mean_error": float(table[i, j])}
            for i, k in enumerate(components) for j, bt in enumerate(betas)]
    return int(components[a]), float(betas[b]), rows


def _posterior_scale(data: list[_ProbeData], order: int, components: int, beta: float) -> float:
    """κ: the 95th percentile over held-out probes, tasks and normals of ``|ΔE| / σ_E`` (luminance),
    over 1.96 — the factor that makes the linear-Gaussian 95 % band cover 95 % (leave-one-probe-out)."""
    _, omega, basis, cosine = _grid_tables(order)
    k = basis.shape[1]
    rows = slice(None, None, 4)           # every 4th error normal: 128 of 512 are plenty for a quantile
    ratios = []
    for i, held in enumerate(data):
        rest = np.concatenate([d.augmented for j, d in enumerate(data) if j != i])
        mu, cov = _ppca_covariance(rest, components)
        prior = LightingPrior(order, mu.reshape(-1, CHANNELS), cov, beta)
        for t, (observed, radiance, truth) in enumerate(held.tasks):
            posterior = np.linalg.inv(beta * np.kron(held.grams[t], np.eye(CHANNELS)) + prior.precision)
            a = posterior @ (beta * held.rhs[t].reshape(-1) + prior.precision @ prior.mean.reshape(-1))
            hidden = ~observed
            grow = np.exp(basis[hidden] @ a.reshape(k, CHANNELS))                  # (N_h, 3)
            fill = np.maximum(grow - held.floors[t], 0.0)
            c_hidden = cosine[rows][:, hidden]
            miss = np.abs((c_hidden @ fill - c_hidden @ radiance[hidden]) @ LUMINANCE)
            # luminance Jacobian: Σ_c ℓ_c J_c, J_c = Σ_hidden cosine exp f_c Y
            jac = np.zeros((c_hidden.shape[0], CHANNELS * k))
            for c in range(CHANNELS):
                jac[:, c::CHANNELS] = LUMINANCE[c] * ((c_hidden * grow[:, c]) @ basis[hidden])
            sigma = np.sqrt(np.maximum(np.einsum("mi,ij,mj->m", jac, posterior, jac), 1e-300))
            ratios.append(miss / sigma)
    return float(np.quantile(np.concatenate(ratios), 0.95) / 1.959964)


def learn_lighting_prior(probes, *, order: int = 6, components="auto", beta="auto", rotations: int = ROTATIONS,
                         mirror: bool = True, names: Sequence[str] | None = None, exclude: Sequence = (),
                         inverse_beta="auto") -> LightingPrior:
    """Learn a :class:`LightingPrior` from HDR panoramas (module doc for the model).

    Args:
        probes: lat-long arrays ``(H, 2H, 3)``, paths (``.hdr``/``.exr``) or folders of them, any
            resolution (resampled to 128 × 64 with the sun's power kept).
        order: SH order of the log field, 2..8 (default 6: it cross-validated better than 4 and 2).
        components: principal directions kept, or ``"auto"`` (cross-validated).
        beta: the likelihood's data weight, or ``"auto"`` (cross-validated with ``components``).
        rotations: headings per probe (columns rolled); ``mirror`` adds the mirror images.
        names: names of array probes (default ``probe0``, …); ``exclude``: names (or indices) left out.
        inverse_beta: the data weight per pixel of inverse lighting from a photo of a diffuse object
            (``1/σ²`` of a relative pixel error σ), or ``"auto"``: chosen on simulated photos of held-out probes
            (:func:`inverse_lighting_with_prior`).

    Cross-validation needs at least 3 probes; with fixed ``components`` and ``beta`` 2 suffice.
    """
    order = _check_order(order)
    if not 2 <= order <= 8:
        raise InputError(f"order={order}: a lighting prior's log field has order 2..8")
    if isinstance(rotations, bool) or int(rotations) != rotations or not 1 <= rotations <= 64:
        raise InputError(f"rotations={rotations!r} must be a whole number in 1..64")
    loaded = []
    for index, item in enumerate(expand_sources(probes)):
        name, image = _read_probe(item)
        if name is None:
            name = names[index] if names is not None and index < len(names) else f"probe{index}"
        if name in exclude or index in exclude:
            continue
        loaded.append((name, image))
    if len({n for n, _ in loaded}) != len(loaded):
        raise InputError("two probes have the same name; a probe is a group of the cross-validation: "
                         "name them apart")
    auto = components == "auto" or beta == "auto"
    if len(loaded) < (3 if auto else 2):
        raise InputError(f"{len(loaded)} probe(s): learning a lighting prior needs at least "
                         f"{3 if auto else 2}{' (cross-validation)' if auto else ''}")
    data = [_prepare(name, image, order, int(rotations), mirror) for name, image in loaded]
    samples = np.concatenate([d.augmented for d in data])
    dim = samples.shape[1]
    if components == "auto":
        grid = tuple(c for c in COMPONENT_GRID if c < dim)
    else:
        if isinstance(components, bool) or int(components) != components or not 1 <= components < dim:
            raise InputError(f"components={components!r} must be a whole number in 1..{dim - 1} or 'auto'")
        grid = (int(components),)
    if beta == "auto":
        betas = BETA_GRID
    else:
        if isinstance(beta, bool) or not (isinstance(beta, (int, float)) and math.isfinite(beta) and beta > 0):
            raise InputError(f"beta={beta!r} must be a positive number or 'auto'")
        betas = (float(beta),)
    table: list[dict] = []
    if len(grid) > 1 or len(betas) > 1:
        k, chosen_beta, table = _cross_validate(data, order, grid, betas)
    else:
        k, chosen_beta = grid[0], betas[0]
    mu, cov = _ppca_covariance(samples, k)
    kappa = _posterior_scale(data, order, k, chosen_beta) if len(data) >= 3 else 1.0
    inverse_table: list[dict] = []
    if inverse_beta == "auto":
        inverse_beta, inverse_table = _inverse_beta(data, order, k) if len(data) >= 3 else (1e3, [])
    elif isinstance(inverse_beta, bool) or not (isinstance(inverse_beta, (int, float)) and inverse_beta > 0
                                                and math.isfinite(inverse_beta)):
        raise InputError(f"inverse_beta={inverse_beta!r} must be a positive number or 'auto'")
    info = {"probes": [d.name for d in data], "rotations": int(rotations), "mirror": bool(mirror),
            "learn_shape": list(LEARN_SHAPE), "components": k,
            "variance_explained": _variance_explained(samples, k),
            "cv_tasks": [f"{t}@{h:g}" for t, h in CV_TASKS], "cross_validation": table,
            "inverse_beta": float(inverse_beta), "inverse_cross_validation": inverse_table}
    return LightingPrior(order, mu.reshape(-1, CHANNELS), cov, chosen_beta, kappa, info)


def _variance_explained(samples: np.ndarray, k: int) -> float:
    z = (samples - samples.mean(0)) / np.maximum(samples.std(0), 1e-12)
    lam = np.sort(np.linalg.eigvalsh(z.T @ z / z.shape[0]))[::-1]
    return float(lam[:k].sum() / lam.sum())


# --------------------------------------------------------------------------- inverse lighting with the prior
#: the field's quadrature grid for inverse lighting (irradiance is smooth: 32 × 16 directions are plenty)
INVERSE_GRID = (16, 32)
INVERSE_BETA_GRID = tuple(float(b) for b in 10.0 ** np.arange(2.0, 5.01, 1.0))
#: the relative noise of the simulated photographs the inverse data weight is tuned on
INVERSE_NOISE = 0.01
#: BFGS's tolerances on the log field (log units: 1e-6 is far below what the photo determines)
INVERSE_RTOL = 1e-6
INVERSE_ATOL = 1e-8
#: BFGS takes 1000–4500 cheap steps along the prior's flat valley; the budget leaves room
INVERSE_MAX_STEPS = 8192


def _photo_root(design: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R (K, K), t (K, 3))`` with ``‖ρ_c R x − t_c‖² = ‖ρ_c D x − v_c‖² − const`` for every ``x``.

    ``D (N, K)`` maps radiance SH to pixels, ``v (N, 3)``. With ``DᵀD = U S Uᵀ``, ``R = S^½ Uᵀ`` and
    ``t = S^-½ Uᵀ Dᵀ v`` (zero along eigenvalues under 10⁻¹² of the largest): the photo's sum of squares in ``K`` numbers per
    channel, so the solve costs the same for 12 pixels or 100 000, with the same optimum and the same
    Gauss–Newton Hessian as the per-pixel residual."""
    root = _root(design.T @ design)
    return root, np.linalg.pinv(root.T, rcond=1e-6) @ (design.T @ values)


def _inverse_residual(a, data):
    """Residuals of the MAP photo fit: the photo's, reduced by :func:`_photo_root`,
    ``√β (ρ_c R L_c(a) − t_c) / B̄``, and the prior's ``R_P (a − μ)``."""
    photo_root, target, rho, sqrt_beta, quadrature, field_basis, mean, root, scale = data
    radiance_coeffs = quadrature @ jnp.exp(field_basis @ a.reshape(-1, CHANNELS))     # (K_render, 3)
    data_part = (sqrt_beta * (rho[None, :] * (photo_root @ radiance_coeffs) - target) / scale).reshape(-1)
    return jnp.concatenate([data_part, root @ (a - mean)])


def _inverse_objective(a, data):
    r = _inverse_residual(a, data)
    return 0.5 * jnp.sum(r * r)


@jax.jit
def _inverse_solve(a0, data):
    # BFGS on ½‖r‖²: a photo of a few normals leaves a long, nearly flat valley to the prior, where
    # Levenberg–Marquardt took 300–1000 steps (up to 80 s) and BFGS takes 0.1–0.3 s to the same optimum
    sol = optx.minimise(_inverse_objective, optx.BFGS(rtol=INVERSE_RTOL, atol=INVERSE_ATOL), a0, data,
                        max_steps=INVERSE_MAX_STEPS, throw=False)
    return sol.value, sol.result == optx.RESULTS.successful


@jax.jit
def _inverse_refine(a, data):
    # a photo of tens of thousands of pixels outweighs the prior by 10⁸ and leaves BFGS short of the optimum
    # (47 622 normals: ½‖r‖² 1658.9 after 8192 steps against 1603.5); the dogleg's Gauss–Newton steps finish
    # from where BFGS stopped
    sol = optx.least_squares(_inverse_residual, optx.Dogleg(rtol=INVERSE_RTOL, atol=INVERSE_ATOL), a, data,
                             max_steps=INVERSE_MAX_STEPS, throw=False)
    return sol.value, sol.result == optx.RESULTS.successful


_inverse_jacobian = jax.jit(jax.jacfwd(_inverse_residual))


@functools.lru_cache(maxsize=8)
def _inverse_tables(field_order: int, order: int):
    h, w = INVERSE_GRID
    dirs = probe.directions(h, w, "equirect").reshape(-1, 3)
    omega = probe.solid_angle(h, w, "equirect").reshape(-1)
    field = np.asarray(sh_basis(dirs.astype(np.float32), field_order), np.float64)
    out = np.asarray(sh_basis(dirs.astype(np.float32), order), np.float64)
    return field, (out * omega[:, None]).T, dirs, omega


def _root(precision: np.ndarray) -> np.ndarray:
    """``R`` with ``RᵀR = P`` for a positive semi-definite ``P`` (the prior's precision is flat along exposure)."""
    lam, vec = np.linalg.eigh(precision)
    return (vec * np.sqrt(np.maximum(lam, 0.0))).T


def inverse_lighting_with_prior(normals, pixel_values, order: int, prior, *, visibility=None, albedo=1.0,
                                beta: float | None = None):
    """MAP lighting from a photo of a diffuse object (:func:`fitting.inverse_lighting` with ``prior=``).

    Model: ``B_i = ρ/π · V_i · Σ_k Â_l Y_k(n_i) L_k(a)`` with the radiance SH
    ``L_k(a) = Σ_j Ω_j Y_k(ω_j) exp(Y(ω_j)ᵀ a)`` of the log field over a 32 × 16 grid, summed to the
    field's own order (or ``order``, if higher): the photo is the irradiance of the whole field, and the
    coefficients returned are its radiance projected to ``order``. (Truncating the model at order 2, as
    the prior-free fit must, made the photo of a bunny unfittable at a weight that trusts its pixels:
    BFGS did not converge.) And
    ``−2 ln p = β Σ_i ((model_i − B_i)/B̄)² + (a − μ)ᵀ P (a − μ)`` (``B̄`` the mean pixel value: relative
    errors). ``β`` is a weight *per pixel*, ``1/σ²`` for a relative pixel error ``σ`` (10⁴: 1 %), so a
    photo of many normals says more than one of three. With a weight per photo (``Σ_i`` over ``N``
    divided by ``N``), a photo of a bunny's 1254 normals kept the weight tuned on a box's three: its
    residual stayed 1.3–1.6 times the one a weight per pixel leaves, and its order-6 irradiance erred a
    median 0.029 of the mean (leave-one-probe-out) against 0.011 now
    (``experiments/results/lighting_prior.md``). Nonlinear in ``a``: BFGS on the
    objective (optimistix) from the prior mean at the photo's exposure. ``β`` defaults to the prior's
    ``inverse_beta`` (tuned on simulated photos of the training probes). The posterior is the Laplace
    approximation ``(JᵀJ)⁻¹`` at the optimum, carried to ``L`` by its Jacobian.

    Returns ``(coefficients ((order+1)², 3), covariance (3K, 3K), a, ok)``.
    """
    prior = resolve_lighting_prior(prior)
    n = np.asarray(normals, np.float64)
    v = np.asarray(pixel_values, np.float64)
    if v.ndim != 2 or v.shape[1] != CHANNELS:
        raise InputError(f"inverse lighting with the lighting prior needs RGB pixel values (N, 3); got {v.shape}")
    scale = float(np.mean(v))
    if not scale > 0:
        raise InputError("the pixel values hold no light (all zero): the lighting cannot be inferred")
    beta = float(prior.info.get("inverse_beta", 1e3)) if beta is None else float(beta)
    # the photo is rendered from the field's own irradiance, not from its order-`order` truncation: the order
    # asked for is a projection of the fitted lighting, not a limit on the model the photo must fit
    render_order = max(order, prior.order)
    field, quadrature, _, _ = _inverse_tables(prior.order, render_order)
    output = _inverse_tables(prior.order, order)[1]
    a_l = clamped_cosine_coefficients(render_order)[band_of_index(render_order)]
    vis = np.ones(n.shape[0]) if visibility is None else np.asarray(visibility, np.float64)
    rho = np.broadcast_to(np.asarray(albedo, np.float64), (CHANNELS,))
    design = np.asarray(sh_basis(n.astype(np.float32), render_order), np.float64) * (a_l / math.pi)[None, :] \
        * vis[:, None]                                                          # (N, K_render): radiance SH → pixel / ρ
    photo_root, target = _photo_root(design, v)
    mean = prior.mean.reshape(-1)
    # start: the prior mean at the photo's exposure (one shift of the three a₀₀)
    start_model = (design @ (quadrature @ np.exp(field @ prior.mean))) * rho[None, :]
    shift = math.log(scale / max(float(np.mean(start_model)), 1e-300))
    a0 = mean + math.sqrt(CHANNELS) * math.sqrt(4 * math.pi) * shift * _exposure_direction(mean.size // CHANNELS)
    root = _root(prior.precision)
    with jax.enable_x64(True):
        data = tuple(jnp.asarray(x) for x in (photo_root, target, np.asarray(rho, np.float64), math.sqrt(beta),
                                              quadrature, field, mean, root, scale))
        a, ok = _inverse_solve(jnp.asarray(a0), data)
        if not bool(ok):
            a, ok = _inverse_refine(a, data)
        a, ok, jac = np.asarray(a), bool(ok), np.asarray(_inverse_jacobian(a, data))
    if not ok or not np.all(np.isfinite(a)):
        raise InputError("inverse lighting with the prior did not converge (optimistix BFGS, then dogleg): "
                         "check the normals and pixel values, or fit without the prior")
    cov_a = np.linalg.pinv(jac.T @ jac, hermitian=True)
    radiance = np.exp(field @ a.reshape(-1, CHANNELS))                          # (G, 3)
    coeffs = output @ radiance
    jl = [(output * radiance[:, c][None, :]) @ field for c in range(CHANNELS)]  # (K_out, K) per channel
    cov = _propagate(jl, cov_a)
    return coeffs, cov, a.reshape(-1, CHANNELS), ok


#: the photographs the inverse data weight is tuned on. A white box's corner, its three faces +X, +Y, +Z in view:
#: a few normals, where the prior matters most; tuned at order 2.
BOX_CORNER_NORMALS = np.eye(3)


def _ball_normals(count: int = 512) -> np.ndarray:
    """The front half (``z > 0.05``) of ``count`` Fibonacci-sphere normals: a white ball photographed from +Z.
    Many normals, where the weight per pixel must leave the photo fitted; tuned at the prior's own order."""
    k = np.arange(count) + 0.5
    z = 1.0 - 2.0 * k / count
    r = np.sqrt(1.0 - z * z)
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    n = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    return n[z > 0.05]


#: at most this many held-out probes tune the inverse data weight (each costs a nonlinear solve per β and photo)
INVERSE_TUNING_PROBES = 4


def _inverse_beta(data: list[_ProbeData], order: int, components: int) -> tuple[float, list]:
    """The inverse photo fit's β per pixel: the grid value with the smallest geometric-mean full-sphere irradiance
    error over simulated photos (1 % noise) of held-out training probes (:data:`INVERSE_TUNING_PROBES` of them,
    evenly spread), each photographed twice: a white box's corner (:data:`BOX_CORNER_NORMALS`, order-2 lighting)
    and a white ball's front half (:func:`_ball_normals`, lighting at the prior's order)."""
    from .lighting import irradiance_error, normal_grid
    from .sh import eval_sh, irradiance_sh

    photos = ((BOX_CORNER_NORMALS, 2), (_ball_normals(), order))
    grid_normals = normal_grid()
    _, omega, _, _ = _grid_tables(order)
    dirs = probe.directions(*LEARN_SHAPE, "equirect").reshape(-1, 3)
    rng = np.random.default_rng(0)
    chosen = np.unique(np.linspace(0, len(data) - 1, min(len(data), INVERSE_TUNING_PROBES)).round().astype(int))
    log_errors = np.zeros(len(INVERSE_BETA_GRID))
    for i in chosen:
        held = data[i]
        rest = np.concatenate([d.augmented for j, d in enumerate(data) if j != i])
        mu, cov = _ppca_covariance(rest, components)
        prior = LightingPrior(order, mu.reshape(-1, CHANNELS), cov, 1.0)
        radiance = held.image.reshape(-1, 3)
        truth = (np.maximum(grid_normals @ dirs.T, 0.0) * omega) @ radiance
        for normals, fit_order in photos:
            photo = (np.maximum(normals @ dirs.T, 0.0) * omega) @ radiance / math.pi
            photo = photo * (1.0 + INVERSE_NOISE * rng.standard_normal(photo.shape))
            for b, beta in enumerate(INVERSE_BETA_GRID):
                try:
                    coeffs, _, _, _ = inverse_lighting_with_prior(normals, photo, fit_order, prior, beta=beta)
                except InputError:
                    log_errors[b] += math.log(10.0)   # a failed solve counts as a 1000 % error
                    continue
                model = eval_sh(irradiance_sh(coeffs), grid_normals.astype(np.float32))
                log_errors[b] += math.log(max(irradiance_error(model, truth)["mean"], 1e-12))
    table = np.exp(log_errors / (len(chosen) * len(photos)))
    best = int(np.argmin(table))
    return INVERSE_BETA_GRID[best], [{"beta": b, "mean_error": float(e)} for b, e in zip(INVERSE_BETA_GRID, table)]
