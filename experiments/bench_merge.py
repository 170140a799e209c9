"""How fast irradiance.merge merges 8-bit brackets, against OpenCV and a memory-bandwidth floor.

    python experiments/bench_merge.py [--sizes 12 24] [--exposures 7] [--repeats 3]

For each size (megapixels) one deterministic 8-bit bracket is made: the real HDR
``data/equirect/quarry_01_1k.hdr`` photographed by the simulated camera
(sRGB response, 2 stops apart, half a code of noise, seed 0) and tiled to the size.
Every method gets the same codes and the same response. Rows (warm timings, the
median of ``--repeats`` runs, seconds; the first call, which compiles the XLA kernel,
is reported apart):

* ``sonda merge``: :func:`irradiance.merge` (hat weights, the fused XLA kernel).
* ``numpy take``: the same lookup-table merge in NumPy (row chunks, complex64 pair
  tables, ``np.take`` with channel offsets, two threads): the alternative that
  lost, kept here as evidence for the choice in ``irradiance/merge.py``.
* ``OpenCV MergeDebevec``: ``cv2.createMergeDebevec().process(images, times,
  response)`` with ``response = exp(g)`` (OpenCV takes the linear inverse response).
* ``floor``: read the input bytes once (a uint64 sum over the uint8 stack) plus
  write the float32 output once (``fill``, pages already touched), one thread:
  the least any merge can cost.

Both wall time and process CPU time (all threads) are printed: on a shared
machine other jobs inflate wall time, CPU time is the work done.

The machine is shared: timings are noisy, hence medians; the ratios compare runs
made moments apart. OpenCV is a test/benchmark-only peer, not a sonda dependency.
"""

from __future__ import annotations

import argparse
import statistics
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

import irradiance
from irradiance import Response, Stack, camera, merge
from irradiance.merge import _tables, merge_weights


def _median_time(fn, repeats: int, cpu: list | None = None) -> tuple[float, object]:
    """Median wall time of ``repeats`` calls (and, appended to ``cpu``, the median CPU time)."""
    times, cpu_times, result = [], [], None
    for _ in range(repeats):
        result = None
        start, start_cpu = time.perf_counter(), time.process_time()
        result = fn()
        times.append(time.perf_counter() - start)
        cpu_times.append(time.process_time() - start_cpu)
    if cpu is not None:
        cpu.append(statistics.median(cpu_times))
    return statistics.median(times), result


def make_bracket(megapixels: float, exposures: int, response: Response) -> Stack:
    """A deterministic bracket of about ``megapixels`` MP (4:3), tiled from a real HDR."""
    radiance = irradiance.read_hdr(irradiance.sample_data("equirect", "quarry_01_1k.hdr"))
    times = camera.bracket_times(center=1 / 8, stops=2.0, count=exposures)
    small = camera.simulate_bracket(radiance, times, response, code_noise=0.5, seed=0).images
    height = int(round(np.sqrt(megapixels * 1e6 * 3 / 4)))
    width = int(round(height * 4 / 3))
    reps = (1, -(-height // small.shape[1]), -(-width // small.shape[2]), 1)
    images = np.ascontiguousarray(np.tile(small, reps)[:, :height, :width])
    return Stack(images, times, 8)


def numpy_take_merge(stack: Stack, tables: np.ndarray, rows: int = 16, threads: int = 2) -> np.ndarray:
    """The NumPy alternative: per row chunk, per exposure ``take`` of (w, w·(g − ln Δt)) pairs."""
    n, h, w, c = stack.images.shape
    levels = tables.shape[1] // c
    pairs = (tables[..., 1] + 1j * tables[..., 0]).astype(np.complex64)  # real: numerator, imag: weight
    offsets = (np.arange(c) * levels).astype(np.intp)
    out = np.empty((h, w, c), dtype=np.float32)

    def chunk(r0: int) -> None:
        r1 = min(r0 + rows, h)
        idx = np.empty((r1 - r0, w, c), dtype=np.intp)
        acc = np.zeros((r1 - r0) * w * c, dtype=np.complex64)
        tmp = np.empty_like(acc)
        for i in range(n):
            np.add(stack.images[i, r0:r1], offsets, out=idx, casting="unsafe")
            np.take(pairs[i], idx.reshape(-1), out=tmp, mode="clip")
            acc += tmp
        out[r0:r1] = np.exp2(acc.real / acc.imag).reshape(r1 - r0, w, c)  # tables are in log2 units

    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(chunk, range(0, h, rows)))
    return out


def bandwidth_floor(stack: Stack, repeats: int) -> tuple[float, float]:
    """(wall, CPU) seconds to read the stack once and write a float32 output once, one thread."""
    images = stack.images.reshape(-1)
    words = images[: images.size - images.size % 8].view(np.uint64)
    out = np.empty(stack.shape, dtype=np.float32)
    out.fill(0.0)  # first touch: page faults are not bandwidth
    cpu: list = []
    read, _ = _median_time(lambda: np.add.reduce(words), repeats, cpu)
    write, _ = _median_time(lambda: out.fill(1.0), repeats, cpu)
    return read + write, sum(cpu)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=float, nargs="+", default=[12, 24], help="megapixels")
    parser.add_argument("--exposures", type=int, default=7)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-opencv", action="store_true")
    args = parser.parse_args()
    try:
        import cv2
    except ImportError:
        cv2 = None
    if args.no_opencv:
        cv2 = None

    response = Response.srgb(8)
    header = (f"{'bracket':>15s} {'method':>22s} {'wall s':>7s} {'× floor':>8s} {'OpenCV ×':>9s}"
              f" {'CPU s':>7s} {'OpenCV × CPU':>12s} {'|Δ ln E| vs sonda':>18s}")
    print(header)
    print("-" * len(header))
    for mp in args.sizes:
        stack = make_bracket(mp, args.exposures, response)
        n, h, w, c = stack.images.shape
        label = f"{h * w / 1e6:.1f} MP × {n}"
        floor, floor_cpu = bandwidth_floor(stack, args.repeats)

        cpu: list = []
        first, _ = _median_time(lambda: merge(stack, response), 1, cpu)
        t_ours, ours = _median_time(lambda: merge(stack, response), args.repeats, cpu)
        ln_ours = np.log(ours)

        rows = [("sonda merge (first)", first, cpu[0], None), ("sonda merge", t_ours, cpu[1], None)]
        tables = _tables(stack, response, merge_weights(response, "hat"), 1, 254)
        t_np, res_np = _median_time(lambda: numpy_take_merge(stack, tables), args.repeats, cpu)
        rows.append(("numpy take, 2 threads", t_np, cpu[2], np.abs(np.log(res_np) - ln_ours).max()))
        del res_np
        t_cv = cpu_cv = None
        if cv2 is not None:
            cv_images = [stack.images[i] for i in range(n)]
            cv_response = np.exp(response.log_exposure).astype(np.float32).reshape(256, 1, c)
            cv_times = stack.times.astype(np.float32)
            merger = cv2.createMergeDebevec()
            t_cv, res_cv = _median_time(lambda: merger.process(cv_images, cv_times, cv_response),
                                        args.repeats, cpu)
            cpu_cv = cpu[-1]
            # OpenCV's own triangle weights and clipping differ slightly: a median, not a max
            rows.append(("OpenCV MergeDebevec", t_cv, cpu_cv,
                         float(np.median(np.abs(np.log(np.maximum(res_cv, 1e-30)) - ln_ours)))))
            del res_cv
        rows.append(("floor (read + write)", floor, floor_cpu, None))
        for name, seconds, cpu_seconds, diff in rows:
            speedup = f"{t_cv / seconds:9.1f}" if t_cv is not None else f"{'':9s}"
            speedup_cpu = f"{cpu_cv / cpu_seconds:12.1f}" if cpu_cv is not None else f"{'':12s}"
            diff_text = f"{diff:18.2e}" if diff is not None else f"{'':18s}"
            print(f"{label:>15s} {name:>22s} {seconds:7.3f} {seconds / floor:8.1f} {speedup} "
                  f"{cpu_seconds:7.3f} {speedup_cpu} {diff_text}", flush=True)
        del ours, ln_ours, stack
    print("\nOpenCV × = OpenCV's wall time / the row's; × floor = the row's wall time / the floor's.\n"
          "CPU s = process CPU time (all threads): less sensitive to other jobs on a shared machine.")


if __name__ == "__main__":
    main()
