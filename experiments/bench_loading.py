"""How fast load_stack reads the bundled brackets: prints a table (median of repeats, seconds).

    python experiments/bench_loading.py

Columns: the bracket, its shape, decode threads, median wall time, and OpenCV's imread of the same
files in one thread as a reference decoder (OpenCV is a test-only peer, not a sonda dependency).
"""

from __future__ import annotations

import statistics
import time

import irradiance
from irradiance import load_stack


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    try:
        import cv2
    except ImportError:  # the reference column is optional
        cv2 = None
    cases = [
        ("memorial (16 PNG)", irradiance.sample_data("memorial"), None, 7),
        ("stlouis_arch (2 JPEG, EXIF)", irradiance.sample_data("ldr_brackets", "stlouis_arch"), None, 5),
        ("colorchart.dng (RAW)", [irradiance.sample_data("raw", "colorchart.dng")], [0.01], 5),
    ]
    print(f"{'bracket':30s} {'shape':>22s} {'threads':>7s} {'load_stack s':>12s} {'cv2.imread s':>12s}")
    for name, source, times, repeats in cases:
        stack = load_stack(source, times)
        shape = "×".join(map(str, stack.images.shape)) + f" {stack.images.dtype}"
        reference = ""
        if cv2 is not None and not stack.linear:
            reference = f"{_median_time(lambda: [cv2.imread(p) for p in stack.paths], repeats):12.3f}"
        for workers in (1, 4):
            seconds = _median_time(lambda: load_stack(source, times, workers=workers), repeats)
            print(f"{name:30s} {shape:>22s} {workers:7d} {seconds:12.3f} {reference:>12s}")


if __name__ == "__main__":
    main()
