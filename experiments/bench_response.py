"""Response recovery: our full-image calibration (without and with the learned prior) vs. ours at 70 samples vs. OpenCV CalibrateDebevec.

Prints one table, on the same data in one run:

- wall time on the Memorial bracket (16 × 768 × 512, 8-bit): first call (compile
  included) and the median of warm calls, wall and CPU (process) time: the machine
  is shared, so CPU time is the steadier number; ours with the assembly's thread
  pool (``fitting._debevec.THREADS``) and with one thread, OpenCV with its own
  thread count; the methods alternate within each repeat, so they share the load;
- curve error on a simulated DoRF bracket (a measured DoRF curve over a real
  equirect HDRI, 8 exposures one stop apart, half a code of noise): RMS of
  ``g − g_true`` over codes seen ≥ 20 times (the two end codes on each side
  left out, best constant offset), max over channels, in ln units;
- the merged Memorial radiance's median self-consistency residual
  ``|g(Z) − ln Δt − ln E|`` (stops, median over the used equations / hat-weighted),
  each curve merged by :func:`fitting.merge_bracket` as the calibrate CLI does.

Run: ``python experiments/bench_response.py [--repeats 5]``; the table is also
written to ``experiments/results/bench_response.md``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import cv2
import numpy as np

import irradiance
from irradiance import Response, camera

import fitting
from fitting import _debevec
from fitting._consistency import self_consistency


def _opencv_response(stack) -> Response:
    images = [im[..., ::-1].copy() for im in stack.images]  # OpenCV wants BGR
    crf = cv2.createCalibrateDebevec().process(images, stack.times.astype(np.float32))[:, 0, ::-1]
    crf = np.where(np.isfinite(crf) & (crf > 0), crf, np.nan).astype(np.float64)
    g = np.log(crf)
    for c in range(3):  # OpenCV leaves unobserved codes at 0/NaN: fill from neighbours
        col = g[:, c]
        ok = np.isfinite(col)
        g[:, c] = np.interp(np.arange(256), np.flatnonzero(ok), col[ok])
    return Response(g - g[128], 8, stack.channels, "opencv-debevec")


def _curve_error(response, truth, stack, *, min_count=20, trim=2):
    worst = 0.0
    for c in range(3):
        count = np.bincount(stack.images[..., c].ravel(), minlength=256)
        seen = count >= min_count
        seen[:trim] = seen[256 - trim:] = False
        d = (response.log_exposure - truth.log_exposure)[seen, c]
        worst = max(worst, float(np.sqrt(np.mean((d - d.mean()) ** 2))))
    return worst


def _consistency(stack, response, code_range):
    # every curve merged as the calibrate CLI merges: fitting.merge_bracket (the codes its residuals
    # support), starting from the same usable codes (our solve's code_range: OpenCV reports none)
    if "code_range" not in response.diagnostics:
        response = Response(response.log_exposure, response.bit_depth, response.channels, response.model,
                            diagnostics={"code_range": code_range})
    radiance, info = fitting.merge_bracket(stack, response)
    lo, hi = info["merge_code_range"]
    plain, weighted = self_consistency(stack, response, radiance, lo, hi)
    return "/".join(f"{plain[c]:.3f}" for c in "RGB"), "/".join(f"{weighted[c]:.3f}" for c in "RGB")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    memorial = irradiance.load_stack(irradiance.sample_data("memorial"))
    radiance = irradiance.read_hdr(irradiance.sample_data("equirect", "royal_esplanade_1k.hdr"))[::4, ::4]
    times = 2.0 ** np.arange(-4, 4) / np.median(radiance) / 8
    truth = irradiance.load_dorf()[80]
    simulated = camera.simulate_bracket(radiance, times, truth, code_noise=0.5, seed=80)

    def one_thread(s):  # the same solve with the assembly's thread pool off (a loaded machine)
        threads, _debevec.THREADS = _debevec.THREADS, 1
        try:
            return fitting.recover_response(s)
        finally:
            _debevec.THREADS = threads

    methods = {
        f"sonda, all usable pixels ({_debevec.THREADS} threads)": lambda s: fitting.recover_response(s),
        "sonda, all usable pixels (1 thread)": one_thread,
        f"sonda, all usable pixels, prior='dorf' ({_debevec.THREADS} threads)":
            lambda s: fitting.recover_response(s, prior="dorf"),
        "sonda, 70 samples": lambda s: fitting.recover_response(s, samples=70),
        f"OpenCV CalibrateDebevec (70 samples, {cv2.getNumThreads()} threads)": _opencv_response,
    }
    first, out = {}, {}
    for name, fn in methods.items():
        t0 = time.perf_counter()
        out[name] = fn(memorial)
        first[name] = time.perf_counter() - t0
    warm = {name: [] for name in methods}
    cpu = {name: [] for name in methods}
    for _ in range(args.repeats):  # interleaved: every method sees the same machine load
        for name, fn in methods.items():
            t0, c0 = time.perf_counter(), time.process_time()
            fn(memorial)
            warm[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    rows = []
    code_range = next(iter(out.values())).diagnostics["code_range"]
    for name, fn in methods.items():
        response = out[name]
        pixels = response.diagnostics.get("pixels_used", 70)
        err = _curve_error(fn(simulated), truth, simulated)
        plain, weighted = _consistency(memorial, response, code_range)
        rows.append((name, pixels, first[name], statistics.median(warm[name]), statistics.median(cpu[name]),
                     err, plain, weighted))

    header = ("| method | Memorial pixels | first call s | warm median s | warm CPU s "
              "| DoRF #80 curve error (ln RMS) | Memorial self-consistency median, stops R/G/B | hat-weighted |")
    lines = [header, "|" + "---|" * 8]
    for name, pixels, first, warm, cpu, err, plain, weighted in rows:
        lines.append(f"| {name} | {pixels} | {first:.3f} | {warm:.3f} | {cpu:.3f} | {err:.4f} | {plain} "
                     f"| {weighted} |")
    table = "\n".join(lines)
    print(table)
    out = Path(__file__).resolve().parent / "results" / "bench_response.md"
    out.parent.mkdir(exist_ok=True)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    out.write_text(f"# bench_response ({time.strftime('%Y-%m-%d %H:%M')}, repeats={args.repeats}, "
                   f"load average {load:.1f} on {os.cpu_count()} cores)\n\n"
                   + table + "\n")


if __name__ == "__main__":
    main()
