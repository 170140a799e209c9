"""Measured worst relative errors of the GPU encodings against their derived bounds.

    python experiments/encoding_errors.py [--n 1000000] [--seed 0]

Prints one table: for each encoding, the range it was sampled on, the error
measure, the bound derived in irradiance.encodings' docstrings, the worst
measured value and their ratio. Samples are log-uniform in magnitude (seeded).
"""

from __future__ import annotations

import argparse

import numpy as np

from irradiance import encodings as enc


def _peak_rel(decoded, original):
    d, o = decoded.astype(np.float64), original.astype(np.float64)
    return np.abs(d.max(-1) - o.max(-1)) / o.max(-1), np.abs(d - o).max(-1) / o.max(-1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1_000_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    n = args.n
    rows = []

    def log_uniform(lo, hi, shape):
        return np.exp(rng.uniform(np.log(lo), np.log(hi), shape))

    rgb = log_uniform(1e-30, 1e30, (n, 3)).astype(np.float32)
    peak, chan = _peak_rel(enc.decode_rgbe(enc.encode_rgbe(rgb)), rgb)
    rows += [("RGBE", "1e-30..1e30", "max channel", 1 / 129, peak.max()),
             ("RGBE", "1e-30..1e30", "any channel / max", 2.0**-7, chan.max())]
    for sqrt, lo, bound in [(False, 6 / 255, 1 / 255), (True, 6 / 255**2, (1 + 1 / 255) ** 2 - 1)]:
        rgb = (log_uniform(lo, 6.0, (n, 1)) * rng.uniform(0, 1, (n, 3))).astype(np.float32)
        rgb[:, 0] = log_uniform(lo, 6.0, n)
        peak, chan = _peak_rel(enc.decode_rgbm(enc.encode_rgbm(rgb, sqrt=sqrt), sqrt=sqrt), rgb)
        rows.append((f"RGBM{' sqrt' if sqrt else ''} R=6", f"{lo:.2g}..6", "any channel / max", bound, chan.max()))
    rgb = rng.uniform(0.05, 1, (n, 3)) * log_uniform(1e-18, 1e18, (n, 1))
    back = enc.decode_logluv32(enc.encode_logluv32(rgb)).astype(np.float64)
    weights = enc._RGB_TO_XYZ[1]
    inside = np.all(back > 0, axis=-1)
    y_rel = np.abs((back @ weights) / (rgb @ weights) - 1)
    rows += [("LogLuv 32", "Y 1e-18..1e18", "Y (decoded in gamut)", 2 ** (1 / 512) - 1, y_rel[inside].max()),
             ("LogLuv 32", "Y 1e-18..1e18", "any channel / max", float("nan"), _peak_rel(back, rgb)[1].max())]
    x = (log_uniform(2.0**-14, 65504, n) * rng.choice([-1, 1], n)).astype(np.float32)
    back = enc.half_bits_to_float(enc.float_to_half_bits(x)).astype(np.float64)
    rows.append(("half", "±2^-14..65504", "relative", 2.0**-11, (np.abs(back - x) / np.abs(x)).max()))
    x = rng.uniform(0, 2.0**-14, n).astype(np.float32)
    back = enc.half_bits_to_float(enc.float_to_half_bits(x)).astype(np.float64)
    rows.append(("half subnormal", "0..2^-14", "absolute", 2.0**-25, np.abs(back - x).max()))

    print(f"{'encoding':16s} {'range':>16s} {'measure':>22s} {'bound':>10s} {'measured':>10s} {'ratio':>6s}")
    for name, rng_text, measure, bound, worst in rows:
        ratio = worst / bound if np.isfinite(bound) else float("nan")
        print(f"{name:16s} {rng_text:>16s} {measure:>22s} {bound:10.3e} {worst:10.3e} {ratio:6.3f}")


if __name__ == "__main__":
    main()
