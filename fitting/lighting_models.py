"""Diffuse lighting model families beside SH, fitted to the same irradiance and compared on the same error.

Every family is linear in its colours, so each fit is one least-squares solve (lineax
Cholesky on the normal equations, float64) of the model's irradiance against the brute-force
irradiance ``E(n) = Σ_i L(ω_i) max(0, n·ω_i) Ω_i`` at the 64 × 32 lat-long grid of normals
(:func:`fitting.lighting.normal_grid`, the light-fit grid of :func:`fitting.fit_lighting`), and
is scored by :func:`fitting.irradiance_error` on the 32 × 16 error grid. Families (irradiance
models, not divided by π):

- ``sh1``, ``sh2``: SH of order 1 or 2, ``E(n) = Σ_k e_k Y_k(n)`` (the basis of :mod:`fitting.sh`);
  4 and 9 coefficients per channel.
- ``zh3``: quadratic zonal harmonics (Roughton et al., "ZH3: Quadratic Zonal Harmonics",
  i3D 2024): SH order 1 plus one zonal band-2 term along the axis ``a`` of the luminance's
  order-1 band, ``E(n) = Σ_{k<4} e_k Y_k(n) + z · (3 (a·n)² − 1) / 2``; 5 numbers per channel
  (the axis comes from the order-1 coefficients, so it costs none).
- ``ambient_cube``: Valve's ambient cube (McTaggart, "Half-Life 2 / Source Shading", GDC 2004),
  ``E(n) = n_x² C_{±x} + n_y² C_{±y} + n_z² C_{±z}`` with the sign of each component of ``n``
  choosing the colour; 6 colours.
- ``sg``, ``sg_nonnegative``: K spherical Gaussians (:mod:`fitting._sg`: axis, sharpness, RGB amplitude;
  exact irradiance of each lobe), added greedily and refined by Levenberg–Marquardt, K the smallest
  whose error on the fit grid is within :data:`SG_TOLERANCE`, at most :data:`MAX_SG_LOBES`;
  amplitudes free (projected out of the refinement, then least squares) or non-negative (refined
  with the lobes, as squares), so that the lobes are a physical radiance. ``2 + 1 + C`` numbers per lobe.

Shader cost (:data:`SHADER_COST`): the vector instructions of a direct GLSL evaluation
(one vec3 multiply-add counts 1, a scalar operation 1) and the texture reads per pixel.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np

from irradiance import InputError

from .lighting import _reference_irradiance, irradiance_error, normal_grid
from .sh import _basis_jit, _probe_samples

__all__ = ["FAMILIES", "LINEAR_FAMILIES", "AUTO_FAMILIES", "SHADER_COST", "LIGHT_SHADER_ALU", "TEXTURE_READ_ALU", "shader_cost", "FamilyFit", "fit_family", "compare_families", "sh_shader_alu"]

FAMILIES = ("sh1", "sh2", "zh3", "ambient_cube", "sg", "sg_nonnegative")
#: the families that are one linear solve (the default of :func:`compare_families`; SG fits refine)
LINEAR_FAMILIES = ("sh1", "sh2", "zh3", "ambient_cube")
#: what ``fit_lighting(family="auto")`` tries beside its SH search (SH orders 1 and 2 are in that search
#: already, as projections; non-negative SG only with fewer lobes than free SG met the tolerance with)
AUTO_FAMILIES = ("zh3", "ambient_cube", "sg", "sg_nonnegative")
#: the most spherical-Gaussian lobes a fit may use, and the error (on the fit grid) that stops adding them
MAX_SG_LOBES = 8
SG_TOLERANCE = 0.01

#: GLSL cost per pixel of evaluating each family: vector ALU instructions and texture reads.
#: sh1: 3 MADs on the constant term. sh2: the 5 quadratic monomials (5), 8 MADs. zh3: sh1's 3,
#: the axis dot product, t² and 1.5 t² − 0.5 (2), 1 MAD. ambient_cube: n² (1), 3 selects, 3 MADs.
SHADER_COST = {
    "sh1": {"alu": 3, "texture_reads": 0},
    "sh2": {"alu": 13, "texture_reads": 0},
    "zh3": {"alu": 7, "texture_reads": 0},
    "ambient_cube": {"alu": 7, "texture_reads": 0},
}
#: per SG lobe: the dot product with the axis, the table coordinate and a MAD; one read of the
#: (cos α, ln λ) table (:func:`fitting._sg.lobe_irradiance`)
SG_LOBE_COST = {"alu": 3, "texture_reads": 1}
_NUMBERS_PER_CHANNEL = {"sh1": 4, "sh2": 9, "zh3": 5, "ambient_cube": 6}


#: what one texture read costs in ALU instructions when models are ranked by :func:`shader_cost`: a bilinear
#: fetch of a small, cached 2-D table is about four vector instructions of throughput on current GPUs (a
#: stated convention, so that a model that reads textures is not counted as free)
TEXTURE_READ_ALU = 4


def shader_cost(alu: int, texture_reads: int) -> int:
    """One number to rank models by: ``alu + TEXTURE_READ_ALU · texture_reads``."""
    return int(alu) + TEXTURE_READ_ALU * int(texture_reads)


def sh_shader_alu(order: int) -> int:
    """Vector ALU instructions of evaluating SH irradiance of ``order`` in GLSL: :data:`SHADER_COST`'s
    counts for orders 1 and 2; above, ``(L+1)² − 1`` MADs plus about ``(L+1)²`` for the basis."""
    if order <= 0:
        return 0
    if order <= 2:
        return SHADER_COST[f"sh{order}"]["alu"]
    return 2 * (order + 1) ** 2 - 1


#: A directional light in a shader: a dot product, a max and a MAD.
LIGHT_SHADER_ALU = 3
_Y00 = 0.5 / math.sqrt(math.pi)
_Y1 = math.sqrt(3.0 / (4.0 * math.pi))


@dataclasses.dataclass(frozen=True)
class FamilyFit:
    """One family fitted to one probe.

    ``coefficients``: ``(P, C)`` — the irradiance coefficients in the family's own basis
    (:func:`design`; the lobes' amplitudes for SG); ``axis``: the zonal axis (``zh3``), the lobes'
    axes and sharpness ``(K, 4)`` (SG) or None; ``converged``: whether every refinement converged
    (SG); ``refine_steps``: the Levenberg–Marquardt steps of each K tried (SG); ``parameters``: numbers a
    shader stores; ``error``: ``{"mean", "max"}`` against the brute-force irradiance;
    ``fit_s``: seconds for the solve (the reference irradiance excluded).
    """

    family: str
    coefficients: np.ndarray
    axis: np.ndarray | None
    parameters: int
    error: dict
    fit_s: float
    shader: dict
    converged: bool = True
    refine_steps: tuple = ()

    def irradiance_at(self, normals) -> np.ndarray:
        """The model's irradiance ``E(n)`` at unit normals ``(M, 3)``: ``(M, C)`` float64."""
        return design(self.family, np.asarray(normals, np.float64), self.axis) @ self.coefficients


def design(family: str, normals: np.ndarray, axis=None) -> np.ndarray:
    """The family's irradiance basis at unit ``normals (M, 3)``: ``(M, P)`` float64 columns."""
    normals = np.asarray(normals, np.float64)
    x, y, z = normals[:, 0], normals[:, 1], normals[:, 2]
    if family in ("sh1", "sh2"):
        order = 1 if family == "sh1" else 2
        with jax.enable_x64(True):
            return np.asarray(_basis_jit(jnp.asarray(normals), order), np.float64)
    if family == "zh3":
        if axis is None:
            raise InputError("zh3 needs its zonal axis (a unit 3-vector)")
        t = normals @ np.asarray(axis, np.float64)
        return np.stack([np.full_like(x, _Y00), _Y1 * y, _Y1 * z, _Y1 * x, 0.5 * (3 * t * t - 1)], -1)
    if family in ("sg", "sg_nonnegative"):
        from . import _sg

        lobes = np.asarray(axis, np.float64).reshape(-1, 4)
        return _sg.design_numpy(normals, lobes[:, :3], lobes[:, 3])
    if family == "ambient_cube":
        columns = []
        for c in (x, y, z):
            columns += [np.where(c > 0, c * c, 0.0), np.where(c < 0, c * c, 0.0)]
        return np.stack(columns, -1)  # +x, −x, +y, −y, +z, −z
    raise InputError(f"unknown lighting family {family!r}; use one of {', '.join(FAMILIES)}")


@jax.jit
def _normal_equations_solve(a, b):
    gram = a.T @ a
    gram = gram + 1e-12 * jnp.trace(gram) / gram.shape[0] * jnp.eye(gram.shape[0], dtype=gram.dtype)
    operator = lx.MatrixLinearOperator(gram, lx.positive_semidefinite_tag)
    sol = jax.vmap(lambda rhs: lx.linear_solve(operator, rhs, lx.Cholesky(), throw=False), in_axes=1)(a.T @ b)
    return sol.value.T, jnp.all(sol.result == lx.RESULTS.successful)


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least squares ``min ‖A x − b‖`` per column of ``b``: one lineax Cholesky solve, float64."""
    scale = float(np.mean(np.abs(b))) or 1.0
    with jax.enable_x64(True):
        value, ok = _normal_equations_solve(jnp.asarray(a), jnp.asarray(b / scale))
        value, ok = np.asarray(value), bool(ok)
    if not ok or not np.all(np.isfinite(value)):
        raise RuntimeError("lighting family fit: the least-squares solve failed")
    return value * scale


def _zonal_axis(fit_normals, target) -> np.ndarray:
    """The luminance's order-1 direction (ZH3's axis): from an order-1 fit of the luminance irradiance."""
    luminance = target @ np.array([0.2126, 0.7152, 0.0722]) if target.shape[1] == 3 else target.mean(1)
    e1 = _solve(design("sh1", fit_normals), luminance[:, None])[:, 0]
    axis = np.array([e1[3], e1[1], e1[2]])  # band 1 is (y, z, x)
    norm = np.linalg.norm(axis)
    return axis / norm if norm > 0 else np.array([0.0, 1.0, 0.0])


#: The rows and columns of the 64 × 32 fit grid that SG's refinement reads (:func:`_refinement_samples`): every
#: other row and every fourth column, 16 × 16 normals. On the 10 probes of ``lighting_models`` (sg and
#: sg_nonnegative, alternating): 1.05 s in all against 1.47 s with every other column (32 × 16), the same 85
#: lobes in all (Funston Beach's free SG 4 instead of 6, Pisa's non-negative 8 instead of 6), every fit within
#: 1 %; every fourth row too (128 normals) took 0.80 s but 89 lobes, and missed 1 % on Funston Beach
REFINEMENT_STRIDE = (2, 4)


def _refinement_samples(values: np.ndarray, count: int) -> np.ndarray:
    """The rows and columns :data:`REFINEMENT_STRIDE` of a 2:1 lat-long grid of ``count`` samples."""
    height = int(round(math.sqrt(count / 2)))
    rows, cols = REFINEMENT_STRIDE
    return values.reshape(height, 2 * height, -1)[::rows, ::cols].reshape(-1, values.shape[-1])


def fit_family(family: str, references, *, max_lobes: int = MAX_SG_LOBES, fixed=None,
               tolerance: float = SG_TOLERANCE) -> FamilyFit:
    """Fit ``family`` to precomputed ``references = (fit_normals, fit_target, error_normals, error_target)``
    (SG: at most ``max_lobes`` lobes, as few as meet ``tolerance``).

    ``fixed = (at fit normals, at error normals)``: irradiance the model is added to (directional lights
    fitted before it): the family fits the remainder ``target − fixed``, and its error (and SG's stopping
    rule) is that of ``fixed + model`` against the whole target. ``parameters`` counts the family's
    numbers alone."""
    fit_normals, fit_target, error_normals, error_target = references
    fit_fixed, error_fixed = (0.0, 0.0) if fixed is None else fixed
    whole_fit_target = fit_target
    fit_target = fit_target - fit_fixed
    t0 = time.perf_counter()
    channels = fit_target.shape[1]
    converged, refine_steps = True, ()
    if family in ("sg", "sg_nonnegative"):
        from . import _sg

        def enough(fit):
            axes_k, sharp_k, amps_k = fit[:3]
            model = _sg.evaluate(fit_normals, axes_k, sharp_k, amps_k) + fit_fixed
            return irradiance_error(model, whole_fit_target)["mean"] <= tolerance

        # the lobes are refined on a subset of the fit grid (REFINEMENT_STRIDE, 16 × 16 normals): the
        # irradiance is smooth, each Levenberg–Marquardt step costs with the normals, and whether K lobes
        # are enough is still judged on the whole grid (enough)
        sub_normals, sub_target = (_refinement_samples(a, fit_normals.shape[0]) for a in (fit_normals, fit_target))
        fits = _sg.fit_lobes(sub_normals, sub_target, max_lobes, nonnegative=family == "sg_nonnegative",
                             enough=enough)
        axes, sharpness, coefficients = fits[-1][:3]
        converged = fits[-1][3]  # the model kept; earlier K are starting points
        refine_steps = tuple(f[4] for f in fits)
        axis = np.column_stack([axes, sharpness])
        k = axes.shape[0]
        parameters, shader = k * (3 + channels), {key: k * v for key, v in SG_LOBE_COST.items()}
    else:
        axis = _zonal_axis(fit_normals, fit_target) if family == "zh3" else None
        coefficients = _solve(design(family, fit_normals, axis), fit_target)
        parameters, shader = _NUMBERS_PER_CHANNEL[family] * channels, dict(SHADER_COST[family])
    fit_s = time.perf_counter() - t0
    model = design(family, error_normals, axis) @ coefficients + error_fixed
    return FamilyFit(family=family, coefficients=coefficients, axis=axis, parameters=parameters,
                     error=irradiance_error(model, error_target), fit_s=fit_s, shader=shader, converged=converged,
                     refine_steps=refine_steps)


#: what each family's ``axis`` holds in a lighting file (``model_document``)
_AXIS_MEANING = {
    "zh3": "the zonal axis (unit 3-vector, world frame)",
    "sg": "one row per lobe: unit axis x, y, z and sharpness lambda; G(w) = amplitude * exp(lambda (axis.w - 1))",
}
_AXIS_MEANING["sg_nonnegative"] = _AXIS_MEANING["sg"]
_BASIS_MEANING = {
    "sh1": "E(n) = sum_k c_k Y_k(n), the real SH of order 1 (the file's 'basis')",
    "sh2": "E(n) = sum_k c_k Y_k(n), the real SH of order 2 (the file's 'basis')",
    "zh3": "E(n) = c_0 Y_00 + c_1 Y_1,-1(n) + c_2 Y_10(n) + c_3 Y_11(n) + c_4 (3 (axis.n)^2 - 1) / 2",
    "ambient_cube": "E(n) = n_x^2 C(+-x) + n_y^2 C(+-y) + n_z^2 C(+-z), rows +x, -x, +y, -y, +z, -z, the sign "
                    "of each component of n choosing the row",
    "sg": "E(n) = sum_k c_k E_SG(axis_k.n; lambda_k), E_SG the exact irradiance of a unit-amplitude lobe "
          "(fitting._sg.exact_irradiance); c_k the lobe's RGB amplitude (radiance units)",
}
_BASIS_MEANING["sg_nonnegative"] = _BASIS_MEANING["sg"]


def model_document(fit: FamilyFit) -> dict:
    """The JSON block of a family model in a lighting file (what :func:`model_from_document` reads)."""
    doc = {"family": fit.family, "coefficients": np.round(fit.coefficients, 9).tolist(),
           "meaning": _BASIS_MEANING[fit.family] + "; irradiance not divided by pi",
           "shader": dict(fit.shader), "error": dict(fit.error)}
    if fit.axis is not None:
        doc["axis"] = np.round(np.asarray(fit.axis, np.float64), 9).tolist()
        doc["axis_meaning"] = _AXIS_MEANING[fit.family]
    return doc


def model_from_document(doc, where: str = "model") -> FamilyFit:
    """A :class:`FamilyFit` from :func:`model_document`'s block, every field checked: :class:`InputError`
    naming ``where`` and what is wrong."""
    if not isinstance(doc, dict):
        raise InputError(f"{where} must be an object with family and coefficients")
    family = doc.get("family")
    if family not in FAMILIES:
        raise InputError(f"{where}.family {family!r} is not one of {', '.join(FAMILIES)}")
    try:
        coefficients = np.asarray(doc["coefficients"], np.float64)
        axis = None if doc.get("axis") is None else np.asarray(doc["axis"], np.float64)
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{where}: coefficients (and axis) must be arrays of numbers") from None
    if coefficients.ndim != 2 or coefficients.shape[1] not in (1, 3) or coefficients.shape[0] > 3 * MAX_SG_LOBES:
        raise InputError(f"{where}.coefficients must be rows of 1 or 3 numbers, not shape {coefficients.shape}")
    if not np.all(np.isfinite(coefficients)) or (axis is not None and not np.all(np.isfinite(axis))):
        raise InputError(f"{where}: coefficients and axis must be finite numbers")
    rows = coefficients.shape[0]
    if family.startswith("sg"):
        if axis is None or axis.shape != (rows, 4):
            raise InputError(f"{where}.axis must be {rows} rows of (x, y, z, sharpness), one per lobe")
        if not np.allclose(np.linalg.norm(axis[:, :3], axis=1), 1.0, atol=1e-3) or np.any(axis[:, 3] <= 0):
            raise InputError(f"{where}.axis: each lobe needs a unit axis and a positive sharpness")
        axis = np.column_stack([axis[:, :3] / np.linalg.norm(axis[:, :3], axis=1, keepdims=True), axis[:, 3]])
        shader = {key: rows * v for key, v in SG_LOBE_COST.items()}
    else:
        expected = _NUMBERS_PER_CHANNEL[family]
        if rows != expected:
            raise InputError(f"{where}.coefficients of {family} must have {expected} rows, not {rows}")
        if family == "zh3":
            if axis is None or axis.shape != (3,) or abs(float(np.linalg.norm(axis)) - 1.0) > 1e-3:
                raise InputError(f"{where}.axis of zh3 must be a unit 3-vector")
            axis = axis / np.linalg.norm(axis)
        else:
            axis = None
        shader = dict(SHADER_COST[family])
    parameters = rows * (coefficients.shape[1] + (3 if family.startswith("sg") else 0))
    error = doc.get("error") if isinstance(doc.get("error"), dict) else {}
    error = {k: float(v) for k, v in error.items() if k in ("mean", "max") and isinstance(v, (int, float))}
    return FamilyFit(family=family, coefficients=coefficients, axis=axis, parameters=parameters, error=error,
                     fit_s=0.0, shader=shader)


def references(envmap, mapping: str = "equirect", *, distance=None, mask=None):
    """The brute-force irradiance on the fit grid (64 × 32) and the error grid (32 × 16):
    ``(fit_normals, fit_target, error_normals, error_target)``."""
    samples = _probe_samples(envmap, mapping, distance, mask)
    error_target, fit_target = _reference_irradiance(envmap, mapping, mask, samples, distance=distance)
    return normal_grid(64, 32), fit_target, normal_grid(), error_target


def compare_families(envmap, mapping: str = "equirect", *, families=LINEAR_FAMILIES, distance=None,
                     mask=None) -> list:
    """Every family in ``families`` fitted to one probe, in order: a list of :class:`FamilyFit`."""
    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        raise InputError(f"unknown lighting family {unknown[0]!r}; use one of {', '.join(FAMILIES)}")
    refs = references(envmap, mapping, distance=distance, mask=mask)
    return [fit_family(f, refs) for f in families]
