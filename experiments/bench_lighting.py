"""Speed of SH projection and brute-force irradiance: JAX (jitted, warm) against plain NumPy.

Run: ``python -m experiments.bench_lighting [--probe PATH] [--repeats N]``; with ``--fits``, the warm
``fit_lighting`` time of every family on each 1k sample probe instead (the README's 1k fit times);
with ``--inverse``, the time of ``inverse_lighting`` with a prior against the pixel count
of the photo (a box corner, a ball, the bunny, 47 622 random normals).

Both sides get the same precomputed pixel directions and solid-angle weights
``L·Ω`` of a 1024×512 lat-long and do the same quadrature ``c_k = Σ_i Y_k(ω_i) L_i Ω_i``
(the same recurrence, NumPy in float64 over pixel chunks). Ours, in float32:
``project_sh`` (for a full lat-long, the same sum taken separably, rows ×
columns: see ``fitting.sh._project_latlong``) and, for comparison, the generic
path any mapping takes (``project_weighted``: a jitted scan over pixel blocks
of ``basis.T @ (L Ω)``). The brute-force irradiance is
``E(n) = Σ_i L_i max(0, n·ω_i) Ω_i`` for 32×16 normals (NumPy: chunked matrix
products). Times are the median of ``--repeats`` runs after one warm-up call
(which for JAX includes compilation, reported separately).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

import irradiance
from irradiance import probe


def numpy_basis(d: np.ndarray, order: int) -> np.ndarray:
    """The same recurrence as fitting.sh, written plainly in NumPy (float64)."""
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    n = (order + 1) ** 2
    out = np.empty((len(d), n))
    cos_m, sin_m = [np.ones_like(x)], [np.zeros_like(x)]
    for _ in range(order):
        c, s = cos_m[-1], sin_m[-1]
        cos_m.append(x * c - y * s)
        sin_m.append(x * s + y * c)
    p_mm = 1 / math.sqrt(4 * math.pi)
    for m in range(order + 1):
        if m:
            p_mm *= math.sqrt((2 * m + 1) / (2 * m))
        prev2, prev = None, np.full_like(x, p_mm)
        for l in range(m, order + 1):
            if l == m:
                p = prev
            elif l == m + 1:
                p = math.sqrt(2 * m + 3) * z * prev
            else:
                a = math.sqrt((4 * l * l - 1) / (l * l - m * m))
                b = math.sqrt(((l - 1) ** 2 - m * m) / (4 * (l - 1) ** 2 - 1))
                p = a * (z * prev - b * prev2)
            if l > m:
                prev2, prev = prev, p
            k = l * (l + 1)
            if m == 0:
                out[:, k] = p
            else:
                out[:, k + m] = math.sqrt(2) * p * cos_m[m]
                out[:, k - m] = math.sqrt(2) * p * sin_m[m]
    return out


def numpy_project(d, w, order, chunk=65536):
    acc = np.zeros(((order + 1) ** 2, w.shape[1]))
    for i in range(0, len(d), chunk):
        acc += numpy_basis(d[i:i + chunk], order).T @ w[i:i + chunk]
    return acc


def numpy_brute_force(normals, d, w, chunk=32768):
    acc = np.zeros((len(normals), w.shape[1]))
    for i in range(0, len(d), chunk):
        acc += np.maximum(normals @ d[i:i + chunk].T, 0.0) @ w[i:i + chunk]
    return acc


def timed(fn, repeats):
    t0 = time.perf_counter()
    first = fn()
    warm = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return first, warm, float(np.median(times))


#: the fits ``--fits`` times: (label, fit_lighting keywords)
FIT_CONFIGS = (("sh, order auto", {}), ("sh + lights auto", {"lights": "auto"}), ("zh3", {"family": "zh3"}),
               ("ambient_cube", {"family": "ambient_cube"}), ("sg", {"family": "sg"}),
               ("sg_nonnegative", {"family": "sg_nonnegative"}),
               ("family auto + lights auto", {"family": "auto", "lights": "auto"}))


def fit_times(repeats: int) -> None:
    """Warm ``fit_lighting`` of every family on each 1k sample probe (the reference irradiance included),
    median of ``repeats`` after a warm-up call: the table the README's 1k fit times come from."""
    from pathlib import Path

    from fitting import fit_lighting

    paths = sorted(Path(irradiance.sample_data("equirect")).glob("*_1k.hdr"))
    images = [irradiance.read_hdr(path) for path in paths]
    names = [path.stem.replace("_1k", "") for path in paths]
    print(f"fit_lighting, warm, ms (median of {repeats} after a warm-up call)")
    print(f"{'fit':<28}" + "".join(f"{n[:20]:>22}" for n in names))
    for label, kwargs in FIT_CONFIGS:
        ms = [timed(lambda: fit_lighting(image, **kwargs), repeats)[2] * 1e3 for image in images]
        print(f"{label:<28}" + "".join(f"{t:22.1f}" for t in ms))


def inverse_times(repeats: int) -> None:
    """Warm ``inverse_lighting(..., prior=...)`` against the photo's pixel count: white objects under
    royal_esplanade (1 % noise), order 6, with the residual over the noise and the irradiance error. The prior
    is the bundled one's set-up (components, β, inverse β) learned without royal_esplanade, so the error is
    held out; the time is the bundled prior's (the same shapes)."""
    from fitting import LightingPrior, learn_lighting_prior
    from fitting import _lighting_prior as lp
    from fitting import brute_force_irradiance, eval_sh, inverse_lighting, irradiance_error, irradiance_sh, normal_grid
    from .lighting_prior import _bunny_normals

    held_out = "royal_esplanade"
    bundled = LightingPrior.default()
    prior = learn_lighting_prior(irradiance.sample_data("lighting_probes"), exclude=[held_out],
                                 components=bundled.components, beta=bundled.beta,
                                 inverse_beta=bundled.info["inverse_beta"])
    image = irradiance.read_hdr(irradiance.sample_data("lighting_probes", f"{held_out}.hdr"))
    h, w = image.shape[:2]
    dirs = probe.directions(h, w, "equirect").reshape(-1, 3)
    omega = probe.solid_angle(h, w, "equirect").reshape(-1)
    rng = np.random.default_rng(0)
    scattered = rng.standard_normal((100_000, 3))
    scattered /= np.linalg.norm(scattered, axis=1, keepdims=True)
    photos = (("box corner (3 faces x 4)", np.repeat(np.eye(3), 4, axis=0)), ("ball, front half", lp._ball_normals()),
              ("bunny, front-facing", _bunny_normals()), ("random, front half", scattered[scattered[:, 2] > 0.05]))
    truth = brute_force_irradiance(image)
    grid = normal_grid().astype(np.float32)
    print(f"inverse_lighting(prior=bundled set-up without {held_out}, order 6) under {held_out}, 1 % noise; "
          f"median of {repeats} after a warm-up call")
    print(f"{'photo':<26} {'pixels':>7} {'1st s':>7} {'warm s':>7} {'residual/noise':>15} {'E error':>8}")
    for label, normals in photos:
        photo = (np.maximum(normals @ dirs.T, 0.0) * omega) @ image.reshape(-1, 3).astype(np.float64) / math.pi
        photo = photo * (1.0 + 0.01 * rng.standard_normal(photo.shape))
        fit, first, warm = timed(lambda: inverse_lighting(normals, photo, 6, prior=prior), repeats)
        noise = 0.01 * math.sqrt(float(np.mean(photo ** 2)))
        error = irradiance_error(eval_sh(irradiance_sh(fit.coefficients), grid), truth)["mean"]
        print(f"{label:<26} {len(normals):7d} {first:7.2f} {warm:7.2f} {fit.residual_rms / noise:15.2f} {error:8.4f}")


def main(argv=None) -> int:
    from fitting import lighting, sh

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--probe", default=str(irradiance.sample_data("equirect", "quarry_01_1k.hdr")))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--fits", action="store_true",
                        help="time fit_lighting of every family on the 1k sample probes instead")
    parser.add_argument("--inverse", action="store_true",
                        help="time inverse_lighting with a held-out prior against the photo's pixel count instead")
    args = parser.parse_args(argv)
    if args.inverse:
        inverse_times(max(1, args.repeats))
        return 0
    if args.fits:
        fit_times(max(1, args.repeats))
        return 0
    image = irradiance.read_hdr(args.probe)
    h, w = image.shape[:2]
    d = probe.directions(h, w).reshape(-1, 3)
    weights = image.reshape(-1, image.shape[-1]).astype(np.float64) * probe.solid_angle(h, w).reshape(-1, 1)
    d32, w32 = d.astype(np.float32), weights.astype(np.float32)

    print(f"probe {args.probe} ({w}x{h}), median of {args.repeats} after a warm-up call")
    print(f"{'task':<28} {'numpy s':>9} {'jax s':>9} {'jax 1st s':>10} {'speed-up':>9} {'max rel diff':>13}")
    for order in (2, 8, 16):
        ref, _, t_np = timed(lambda: numpy_project(d, weights, order), args.repeats)
        for label, fn in (("project_sh", lambda: sh.project_sh(image, order)),
                          ("  generic blocks", lambda: sh.project_weighted(d32, w32, order))):
            ours, t_first, t_jax = timed(fn, args.repeats)
            diff = np.abs(ours - ref).max() / np.abs(ref).max()
            print(f"{label + ' order ' + str(order):<28} {t_np:9.3f} {t_jax:9.3f} {t_first:10.3f} "
                  f"{t_np / t_jax:8.1f}x {diff:13.2e}")
    normals = lighting.normal_grid(32, 16)
    ref, _, t_np = timed(lambda: numpy_brute_force(normals, d, weights), args.repeats)
    ours, t_first, t_jax = timed(lambda: lighting._brute_force_samples(d, weights, normals), args.repeats)
    diff = np.abs(ours - ref).max() / np.abs(ref).max()
    print(f"{'brute-force E, 32x16 normals':<28} {t_np:9.3f} {t_jax:9.3f} {t_first:10.3f} "
          f"{t_np / t_jax:8.1f}x {diff:13.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
