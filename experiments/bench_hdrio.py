"""How fast irradiance reads and writes HDR files, against OpenCV on the same files.

    python experiments/bench_hdrio.py [--repeats 7] [--clock wall|cpu]

Prints one table (best of the repeats, milliseconds): for each bundled 1024×512
Poly Haven RGBE map, read_hdr vs cv2.imread and write_hdr vs cv2.imwrite, then
the other formats' read/write times on the same image. OpenCV is a test-only
peer (not a sonda dependency); the column is left empty without it. Best-of
rather than median because the machine is shared: the minimum is the least
disturbed run. ``--clock cpu`` times with ``time.process_time`` instead (CPU
seconds of this process: steadier when other jobs share the cores; both
decoders are single-threaded).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

import irradiance
from irradiance import read_hdr, write_hdr


CLOCK = {"wall": time.perf_counter, "cpu": time.process_time}
clock = time.perf_counter


def _best_ms(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = clock()
        fn()
        best = min(best, clock() - start)
    return best * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--clock", choices=sorted(CLOCK), default="wall")
    args = parser.parse_args()
    global clock
    clock = CLOCK[args.clock]
    print(f"best of {args.repeats}, {args.clock} clock, milliseconds")
    try:
        import cv2
    except ImportError:
        cv2 = None
    folder = Path(irradiance.sample_data("equirect"))
    out = Path(tempfile.mkdtemp(prefix="bench_hdrio."))
    print(f"{'RGBE file (1024x512)':30s} {'read_hdr':>9s} {'cv2.imread':>10s} {'write_hdr':>9s} {'cv2.imwrite':>11s}")
    for path in sorted(folder.glob("*.hdr")):
        image = read_hdr(path)
        ours_r = _best_ms(lambda: read_hdr(path), args.repeats)
        ours_w = _best_ms(lambda: write_hdr(out / "us.hdr", image, overwrite=True), args.repeats)
        if cv2 is not None:
            bgr = np.ascontiguousarray(image[..., ::-1])
            cv_r = f"{_best_ms(lambda: cv2.imread(str(path), cv2.IMREAD_UNCHANGED), args.repeats):10.1f}"
            cv_w = f"{_best_ms(lambda: cv2.imwrite(str(out / 'cv.hdr'), bgr), args.repeats):11.1f}"
        else:
            cv_r, cv_w = f"{'-':>10s}", f"{'-':>11s}"
        print(f"{path.name:30s} {ours_r:9.1f} {cv_r} {ours_w:9.1f} {cv_w}")
    image = read_hdr(sorted(folder.glob("*.hdr"))[0])
    print(f"\n{'other formats, same image':30s} {'read_hdr':>9s} {'write_hdr':>10s}")
    for name, options in [
        ("x.exr", {"pixel_type": "half", "compression": "zip"}),
        ("x.exr", {"pixel_type": "float", "compression": "piz"}),
        ("x.pfm", {}),
        ("x.tif", {}),
    ]:
        target = out / name
        ours_w = _best_ms(lambda: write_hdr(target, image, overwrite=True, **options), args.repeats)
        ours_r = _best_ms(lambda: read_hdr(target), args.repeats)
        label = name[2:] + (f" {options['pixel_type']} {options['compression']}" if options else "")
        print(f"{label:30s} {ours_r:9.1f} {ours_w:10.1f}")


if __name__ == "__main__":
    main()
