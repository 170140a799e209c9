"""Experiment 3, ``lighting``: SH order × probe → irradiance error against brute force, ringing, time, models.

Probes: every light probe in ``data/`` — the four Poly Haven lat-longs of
``data/equirect`` (1024 × 512, box-downsampled ×2 to 512 × 256; ×8 with
``--quick``), the five Debevec lat-longs of ``data/probes`` (256 × 128) and
``beach_probe.hdr`` (an angular map; its caption lies outside the disc).

Reference: :func:`fitting.lighting.brute_force_irradiance`, the sum over every
probe pixel of ``L(ω) max(0, n·ω) Ω`` at the 32 × 16 lat-long grid of normals.
Model: ``E_lm = Â_l L_lm`` from :func:`fitting.project_sh` truncated to order L
(Ramamoorthi & Hanrahan 2001). Error: :func:`fitting.lighting.irradiance_error`
(Rec. 709 luminance, mean and max absolute error over the normals divided by
the mean reference luminance). Ringing: the most negative SH irradiance over
4096 Fibonacci directions, divided by the mean irradiance (0 = none), and the
same for the SH radiance reconstruction itself (divided by the mean radiance).

Also: windows (Hann, Lanczos, Sloan's deringing) at orders 4, 8, 16; the
directional-light + order-2 SH model (``fit_lighting(order=2, lights=K)``,
K = 1 on every probe, K = 2 on the two probes with several sources)
against plain SH; ``fit_lighting(order="auto")`` against the oracle, the
smallest order of the sweep meeting the tolerance. Times: the median of 3
warm calls of ``project_sh`` at each order on the first probe (compilation
excluded), and the wall time of each ``fit_lighting`` call.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

import irradiance

from ._common import Result, downsample, log_progress, markdown_table, new_figure, save_figure, time_call, write_report

NAME = "lighting"
ORDERS = tuple(range(1, 17))
WINDOW_ORDERS = (4, 8, 16)
WINDOWS = ("none", "hann", "lanczos", "dering")
TOLERANCES = (0.01, 0.05)


def probes(quick: bool):
    """``[(name, image, mapping)]`` of every probe in data/ (module doc)."""
    out = []
    factor = 8 if quick else 2
    folder = irradiance.sample_data("equirect")
    for path in sorted(Path(folder).glob("*.hdr")):
        out.append((path.stem.replace("_1k", ""), downsample(irradiance.read_hdr(path), factor), "equirect"))
    folder = Path(irradiance.sample_data("probes"))
    for path in sorted(folder.glob("*.hdr")):
        mapping = "angular" if path.stem == "beach_probe" else "equirect"
        image = irradiance.read_hdr(path)
        if quick:
            image = downsample(image, 2)
        out.append((path.stem, image, mapping))
    if quick:
        out = [p for p in out if p[0] in ("quarry_01", "pedestrian_overpass", "grace", "beach_probe")]
    return out


def run(out: Path, *, quick: bool = False) -> Result:
    from fitting import lighting as fl
    from fitting import sh as fsh

    start_all = time.perf_counter()
    orders = (1, 2, 4, 8) if quick else ORDERS
    top = max(orders)
    window_orders = (4, 8) if quick else WINDOW_ORDERS
    light_counts = (1,) if quick else (1, 2)
    normals = fl.normal_grid()
    check = fsh.fibonacci_directions(1024 if quick else 4096).astype(np.float32)
    rows = []          # (probe, order, mean, max, ringing)
    window_rows = []   # (probe, order, window, mean, max, ringing)
    light_rows = []    # (probe, model, parameters, mean, max, time)
    auto_rows = []     # (probe, tolerance, oracle order, auto order, auto error, meets, time)
    all_probes = probes(quick)
    for name, image, mapping in all_probes:
        reference = fl.brute_force_irradiance(image, normals, mapping)
        full = fsh.project_sh(image, top, mapping)
        mean_ref = float(np.mean(reference @ fl.LUMINANCE_WEIGHTS))
        mean_radiance = float(full[0] @ fl.LUMINANCE_WEIGHTS) / np.sqrt(4 * np.pi)  # L_00 Y_00 = mean radiance
        sweep = {}
        for order in (0,) + tuple(orders):
            c = full[: (order + 1) ** 2]
            e = fsh.irradiance_sh(c)
            err = fl.irradiance_error(fsh.eval_sh(e, normals.astype(np.float32)), reference)
            ring = float(np.min(fsh.eval_sh(e, check) @ fl.LUMINANCE_WEIGHTS)) / mean_ref
            ring_radiance = float(np.min(fsh.eval_sh(c, check) @ fl.LUMINANCE_WEIGHTS)) / mean_radiance
            sweep[order] = err["mean"]
            if order > 0:
                rows.append((name, order, err["mean"], err["max"], min(ring, 0.0), min(ring_radiance, 0.0)))
        for order in window_orders:
            for window in WINDOWS:
                c = full[: (order + 1) ** 2]
                if window != "none":
                    c = fsh.window_sh(c, window, target="irradiance")
                e = fsh.irradiance_sh(c)
                err = fl.irradiance_error(fsh.eval_sh(e, normals.astype(np.float32)), reference)
                ring = float(np.min(fsh.eval_sh(e, check) @ fl.LUMINANCE_WEIGHTS)) / mean_ref
                window_rows.append((name, order, window, err["mean"], err["max"], min(ring, 0.0)))
        for k in light_counts:
            if k > 1 and name not in ("quarry_01", "royal_esplanade"):
                continue  # several lights only where there are several sources (time: each fit recompiles)
            t0 = time.perf_counter()
            try:
                fit = fl.fit_lighting(image, mapping, order=2, lights=k)
                light_rows.append((name, f"{k} light(s) + SH 2", fit.parameters, fit.error["mean"],
                                   fit.error["max"], time.perf_counter() - t0))
            except Exception as exc:  # noqa: BLE001 - recorded: the table says which probe and why
                light_rows.append((name, f"{k} light(s) + SH 2", None, None, None, f"{type(exc).__name__}: {exc}"))
        for order in (2, 4, 8):
            if order in sweep:
                match = next(r for r in rows if r[0] == name and r[1] == order)
                light_rows.append((name, f"SH {order}", 3 * (order + 1) ** 2, match[2], match[3], None))
        for tol in TOLERANCES:
            oracle = next((o for o in sorted(sweep) if sweep[o] <= tol), None)
            t0 = time.perf_counter()
            try:
                fit = fl.fit_lighting(image, mapping, order="auto", tolerance=tol, max_order=top)
                auto_rows.append((name, tol, oracle, fit.order, fit.error["mean"], fit.error["meets_tolerance"],
                                  oracle == fit.order if oracle is not None else None, time.perf_counter() - t0))
            except Exception as exc:  # noqa: BLE001
                auto_rows.append((name, tol, oracle, f"{type(exc).__name__}: {exc}", None, None, None, None))
        log_progress(NAME, f"{name} done")

    # projection time per order on the first probe
    name0, image0, mapping0 = all_probes[0]
    time_rows = []
    for order in orders:
        seconds, _ = time_call(lambda: fsh.project_sh(image0, order, mapping0), repeats=1 if quick else 3)
        time_rows.append((name0, f"{image0.shape[1]}×{image0.shape[0]}", order, (order + 1) ** 2, seconds))
    seconds, _ = time_call(lambda: fl.brute_force_irradiance(image0, normals, mapping0), repeats=1 if quick else 3)
    time_rows.append((name0, f"{image0.shape[1]}×{image0.shape[0]}", "brute force", len(normals), seconds))
    log_progress(NAME, "timing done")

    # plot
    fig, axes = new_figure(1, 3, (16, 4.5))
    names = [p[0] for p in all_probes]
    for name in names:
        pts = [(r[1], r[2]) for r in rows if r[0] == name]
        axes[0, 0].plot(*zip(*pts), "o-", ms=3, label=name)
        pts = [(r[1], -r[5]) for r in rows if r[0] == name]
        axes[0, 1].plot(*zip(*pts), "o-", ms=3, label=name)
    axes[0, 0].set_yscale("log")
    axes[0, 0].set_xlabel("SH order L")
    axes[0, 0].set_ylabel("mean irradiance error / mean")
    for tol in TOLERANCES:
        axes[0, 0].axhline(tol, color="k", ls=":", lw=0.8)
    axes[0, 0].legend(fontsize=6)
    axes[0, 1].set_xlabel("SH order L")
    axes[0, 1].set_ylabel("radiance ringing: −min L_SH / mean L")
    axes[0, 1].set_yscale("symlog", linthresh=1e-3)
    for i, window in enumerate(WINDOWS):
        vals = [np.median([r[3] for r in window_rows if r[1] == o and r[2] == window]) for o in window_orders]
        axes[0, 2].bar(np.arange(len(window_orders)) + 0.2 * i, vals, 0.2, label=window)
    axes[0, 2].set_xticks(np.arange(len(window_orders)) + 0.3, [f"L={o}" for o in window_orders])
    axes[0, 2].set_yscale("log")
    axes[0, 2].set_ylabel("median mean error over probes")
    axes[0, 2].set_title("windows")
    axes[0, 2].legend(fontsize=7)
    plot = save_figure(fig, out, NAME)

    # tables
    show = [o for o in orders if o in (1, 2, 3, 4, 6, 8, 10, 12, 14, 16)]
    pivot = [(name, *[next(r[2] for r in rows if r[0] == name and r[1] == o) for o in show]) for name in names]
    pivot_max = [(name, *[next(r[3] for r in rows if r[0] == name and r[1] == o) for o in show]) for name in names]
    pivot_ring = [(name, *[next(r[4] for r in rows if r[0] == name and r[1] == o) for o in show]) for name in names]
    pivot_ring_rad = [(name, *[next(r[5] for r in rows if r[0] == name and r[1] == o) for o in show])
                      for name in names]
    head = ["probe", *[f"L={o}" for o in show]]
    sections = [
        ("Mean irradiance error (fraction of the mean) by order", markdown_table(head, pivot)),
        ("Max irradiance error by order", markdown_table(head, pivot_max)),
        ("Ringing: most negative SH irradiance / mean irradiance", markdown_table(head, pivot_ring)),
        ("Ringing of the radiance itself: most negative SH radiance / mean radiance",
         markdown_table(head, pivot_ring_rad)),
        ("Windows", markdown_table(["probe", "order", "window", "mean error", "max error", "ringing"], window_rows)),
        ("Directional lights + SH against SH", markdown_table(
            ["probe", "model", "parameters", "mean error", "max error", "fit time (s)"], light_rows)),
        ("order='auto' against the oracle", markdown_table(
            ["probe", "tolerance", "oracle order", "auto order", "auto mean error", "meets", "agrees", "time (s)"],
            auto_rows)),
        ("Projection time (warm)", markdown_table(["probe", "size", "order", "coefficients", "time (s)"], time_rows)),
        ("Every order", markdown_table(["probe", "order", "mean error", "max error", "irradiance ringing",
                                       "radiance ringing"], rows)),
    ]
    o2 = [r for r in rows if r[1] == 2]
    worst2 = max(o2, key=lambda r: r[2])
    best2 = min(o2, key=lambda r: r[2])
    agree = [r for r in auto_rows if r[6] is not None]
    lights_better = [r for r in light_rows if r[1].startswith("1 light") and r[3] is not None]
    findings = (f"order-2 irradiance is {100 * best2[2]:.2g} % (mean) from brute force for {best2[0]} but "
                f"{100 * worst2[2]:.2g} % for {worst2[0]}")
    o8 = [r for r in rows if r[1] == 8]
    if o8:
        findings += f"; order 8 brings the worst to {100 * max(r[2] for r in o8):.2g} %"
    rings = [r for r in rows if r[1] == top]
    if rings:
        findings += (f"; SH irradiance never rings below zero from order 2 on (worst at order {top}: "
                     f"{min(r[4] for r in rings):.2g} of the mean), but the SH radiance does (worst "
                     f"{min(r[5] for r in rings):.2g} of the mean at order {top})")
    if lights_better:
        med = np.median([r[3] for r in lights_better])
        findings += f"; one light + SH 2 (32 parameters) has median error {100 * med:.2g} %"
    if agree:
        findings += f"; auto agrees with the oracle in {sum(bool(r[6]) for r in agree)}/{len(agree)} cases"
    findings += "."
    path = write_report(out, NAME, title="SH lighting: order × probe, ringing, windows, lights, auto",
                        setup=__doc__.split("\n\n", 1)[1], sections=sections, findings=findings, quick=quick,
                        elapsed_s=time.perf_counter() - start_all)
    return Result(NAME, path, plot, findings, rows)
