"""``python -m fitting calibrate`` and ``python -m fitting merge``.

``calibrate INPUTS... --out DIR`` reads a bracket (a folder, image files or RAW
files), recovers its response (:func:`fitting.recover_response`), merges it
over the codes its own residuals support (:func:`fitting._consistency.merge_bracket`:
codes whose median residual is off by more than 0.05 stops, such as a black
pedestal or noisy clipping, are left out) and writes, through a staging folder
so that a failure leaves nothing in DIR:

- ``DIR/response.json``: the :class:`irradiance.Response` document (schema
  ``sonda.response`` v1: ``model``, ``parameters``, ``bit_depth``,
  ``channels``, ``smoothness`` (λ), ``g`` per channel, ``diagnostics`` with the
  residuals, pixels used, condition numbers, timings, the solve's usable code
  range ``code_range``, the merge's ``merge_code_range`` and the merged
  radiance's ``self_consistency``);
- ``DIR/response.png``: the curves per channel over a sample of the data
  (``g(Z) = ln E + ln Δt`` of merged pixels);
- ``DIR/radiance.exr``: the merged radiance (half float, via
  :func:`irradiance.write_hdr`).

It prints a short summary, including the median self-consistency residual
``|g(Z_ij) − ln Δt_j − ln E_i|`` per channel in stops over every equation the
merge used, plain and weighted by the merge's hat weights
(:data:`SELF_CONSISTENCY_DEFINITION`, also in ``response.json``). ``merge INPUTS... --response response.json --out radiance.exr``
merges a bracket with a saved response over its ``merge_code_range``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from irradiance import InputError

from ._consistency import SELF_CONSISTENCY_DEFINITION, calibrated_code_range, merge_bracket, self_consistency

_MODELS = ("debevec", "gamma", "polynomial", "emor", "auto")


def _samples(text: str):
    if text == "all":
        return "all"
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--samples {text!r}: give a number of pixels or 'all'") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"--samples {n}: give a positive number of pixels or 'all'")
    return n


def _nonnegative(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: give a finite value ≥ 0")
    return v


def _lambda_text(response) -> str:
    """``", λ = 0.03"`` for smoothed models, ``""`` for parametric ones (no λ)."""
    return "" if response.smoothness is None else f", λ = {response.smoothness:.3g}"


def _smoothness(text: str):
    return "auto" if text.strip().lower() == "auto" else _nonnegative(text)


def _add_inputs(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", metavar="INPUTS",
                   help="a folder holding the bracket, or its image/RAW files")
    t = p.add_mutually_exclusive_group()
    t.add_argument("--times", nargs="+", metavar="T",
                   help="exposure times in seconds, one per file (decimals or fractions such as 1/1024)")
    t.add_argument("--times-file", metavar="F", help="file with one exposure time a line")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("calibrate", help="recover a camera response from a bracket and merge it",
                              description=__doc__.split("\n\n")[1])
    _add_inputs(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if needed)")
    add_calibrate_options(p)
    p.add_argument("--uncertainty-out", metavar="FILE", default=None,
                   help="also write the per-pixel σ(ln E) of the merged radiance (.exr, .pfm, .tif, .hdr)")
    p.add_argument("--force", action="store_true", help="replace existing files in DIR")
    p.set_defaults(func=run_calibrate)

    m = subparsers.add_parser("merge", help="merge a bracket with a saved response into radiance.exr")
    _add_inputs(m)
    m.add_argument("--response", required=True, metavar="JSON", help="response.json written by calibrate")
    m.add_argument("--out", required=True, metavar="EXR", help="output radiance file (.exr, .hdr, .pfm, .tif)")
    m.add_argument("--force", action="store_true", help="replace an existing output")
    m.set_defaults(func=run_merge)


def add_calibrate_options(p) -> None:
    """The calibration's options, shared by ``calibrate`` and ``batch calibrate``."""
    p.add_argument("--model", default="debevec", choices=_MODELS, help="response model (default debevec)")
    p.add_argument("--smoothness", type=_smoothness, default=None, metavar="λ|auto",
                   help="smoothness λ of the normalised Debevec–Malik objective (default auto: "
                        "0.03·s⁶ for exposures s stops apart, 0.03 at one stop)")
    p.add_argument("--samples", type=_samples, default="all", metavar="N|all",
                   help="pixels used by the solve (default: all usable pixels)")
    p.add_argument("--seed", type=int, default=0, help="seed of sampling and cross-validation (default 0)")
    p.add_argument("--knots", type=int, default=None,
                   help="spline knots for 10–16-bit data and RAW (default 64, log-spaced: fitting._knots)")
    p.add_argument("--monotone", action="store_true", help="constrain the curve to be non-decreasing")
    p.add_argument("--refine-exposures", action="store_true",
                   help="also estimate the true exposure ratios (nominal EXIF times)")
    p.add_argument("--prior", default="none", metavar="dorf|none|PATH",
                   help="learned response prior (debevec: MAP curve; emor/polynomial/gamma: a Gaussian on their coefficients): 'dorf' (bundled, learned from DoRF), "
                        "a prior .npz from `learn-prior`, or 'none' (default)")


def calibrate_options(args) -> dict:
    """The calibration options of ``args`` (:func:`add_calibrate_options`) as plain JSON values."""
    return {"model": args.model, "smoothness": args.smoothness, "samples": args.samples, "seed": args.seed,
            "knots": args.knots, "monotone": bool(args.monotone), "refine_exposures": bool(args.refine_exposures),
            "prior": args.prior}


def _load(args):
    from irradiance import load_stack

    source = args.inputs[0] if len(args.inputs) == 1 and Path(args.inputs[0]).is_dir() else args.inputs
    if len(args.inputs) == 1 and not Path(args.inputs[0]).exists():
        raise InputError(f"{args.inputs[0]} does not exist; give a folder or image files")
    times = args.times if args.times is not None else args.times_file
    return load_stack(source, times=times, min_exposures=2)


def plot_response(path: Path, response, stack, radiance, seed: int = 0) -> None:
    """The curves ``g(z)`` per channel over a seeded sample of ``ln E + ln Δt`` of merged pixels."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rng = np.random.default_rng(seed)
    colours = {"R": "tab:red", "G": "tab:green", "B": "tab:blue"}
    fig = Figure(figsize=(6.4, 4.4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    h, w, c = stack.shape
    pick = rng.choice(h * w, size=min(h * w, 400), replace=False)
    codes = np.arange(response.levels)
    for ch, name in enumerate(response.channels):
        colour = colours.get(name, None)
        ln_e = np.log(radiance.reshape(-1, c)[pick, ch].astype(np.float64))
        z = stack.images.reshape(stack.count, -1, c)[:, pick, ch]          # (N, 400)
        ax.scatter(z.ravel(), (ln_e[None, :] + stack.log_times[:, None]).ravel(), s=1, alpha=0.15,
                   color=colour, linewidths=0)
        ax.plot(codes, response.log_exposure[:, ch], color=colour, lw=1.5, label=f"g ({name})")
        sigma = response.diagnostics.get("posterior", {}).get("sigma_g", {}).get(name)
        if sigma is not None:   # the posterior's 95 % band (often thinner than the line at 8 bits)
            g = response.log_exposure[:, ch]
            band = 1.96 * np.asarray(sigma)
            ax.fill_between(codes, g - band, g + band, color=colour, alpha=0.3, linewidth=0,
                            label=f"95 % band ({name}, median ±{np.median(band):.3f})")
    ax.set_xlabel("code value z")
    ax.set_ylabel("g(z) = ln(E·Δt)")
    ax.set_title(f"response ({response.model})" + _lambda_text(response))
    ax.legend(loc="upper left")
    # fixed margins rather than tight_layout, which lays the text out once more to measure it: on
    # Memorial the plot takes 0.116 s instead of 0.155 s
    fig.subplots_adjust(left=0.11, right=0.98, bottom=0.11, top=0.93)
    fig.savefig(path)


def calibrate_stack(stack, options: dict, staging: Path, *, started: float, progress=None):
    """Recover the response of ``stack`` with ``options`` (:func:`calibrate_options`), merge it, and
    write ``response.json``, ``response.png`` and ``radiance.exr`` into ``staging``.

    Returns ``(response, stack, radiance, consistency, weighted, merge_info)`` (``stack`` with the
    refined exposure times when ``refine_exposures``).
    """
    import irradiance

    from ._prior import resolve_prior
    from .response import recover_response

    step = progress or (lambda text: None)
    prior = resolve_prior(options["prior"])
    step("recovering the response")
    response = recover_response(stack, model=options["model"], smoothness=options["smoothness"],
                                samples=options["samples"], seed=options["seed"], monotone=options["monotone"],
                                knots=options["knots"], refine_exposures=options["refine_exposures"],
                                prior=prior)
    step("merging")
    if "exposure_times" in response.parameters:
        stack = stack.with_times(response.parameters["exposure_times"])
    radiance, merge_info = merge_bracket(stack, response)
    if stack.linear:
        consistency, weighted = {}, {}
    else:
        lo, hi = merge_info["merge_code_range"]
        consistency, weighted = self_consistency(stack, response, radiance, lo, hi)
    step("writing")
    diagnostics = dict(response.diagnostics)
    if merge_info:
        diagnostics["merge_code_range"] = merge_info["merge_code_range"]
        if "note" in merge_info:
            diagnostics["merge_note"] = merge_info["note"]
    diagnostics["self_consistency_median_stops"] = consistency
    diagnostics["self_consistency_weighted_median_stops"] = weighted
    if consistency:
        diagnostics["self_consistency"] = {
            "definition": SELF_CONSISTENCY_DEFINITION,
            "merge_code_range": [lo, hi],
            "calibrated_code_range": merge_info["calibrated_code_range"],
            "merge_code_range_rule": (
                f"the widest run of codes around mid-grey whose median residual is within "
                f"{merge_info['tolerance_stops']} stops in every channel (fitting._consistency)"),
            "median_stops": consistency,
            "hat_weighted_median_stops": weighted,
        }
    diagnostics["wall_time_s"] = round(time.perf_counter() - started, 3)
    response = type(response)(response.log_exposure, response.bit_depth, response.channels,
                              response.model, response.parameters, response.smoothness, diagnostics)
    response.save(staging / "response.json")
    plot_response(staging / "response.png", response, stack, radiance, seed=options["seed"])
    irradiance.write_hdr(staging / "radiance.exr", radiance)
    return response, stack, radiance, consistency, weighted, merge_info


def run_calibrate(args) -> int:
    from tqdm import tqdm

    import irradiance
    from irradiance import atomic_directory

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is a file; give a folder")
    if not args.force:
        for name in ("response.json", "response.png", "radiance.exr"):
            if (out / name).exists():
                raise InputError(f"{out / name} already exists; pass --force to replace it")
    from ._prior import resolve_prior
    from irradiance._atomic import check_destination

    options = calibrate_options(args)
    resolve_prior(options["prior"])  # a bad --prior fails before any file is read
    if args.uncertainty_out is not None:
        check_destination(args.uncertainty_out, overwrite=args.force)
    t0 = time.perf_counter()
    steps = tqdm(total=4, desc="calibrate", unit="step", file=sys.stderr, leave=False,
                 disable=not sys.stderr.isatty())

    def progress(text):
        steps.update()
        steps.set_postfix_str(text)

    with atomic_directory(out, overwrite=args.force) as staging:
        steps.set_postfix_str("loading")
        stack = _load(args)
        response, stack, radiance, consistency, weighted, merge_info = calibrate_stack(
            stack, options, staging, started=t0, progress=progress)
        if args.uncertainty_out is not None:
            from ._uncertainty import radiance_uncertainty

            sigma_map = radiance_uncertainty(stack, response)
            irradiance.write_hdr(args.uncertainty_out, np.where(np.isfinite(sigma_map), sigma_map, 65504.0)
                                 .astype(np.float32), overwrite=args.force)
        steps.update()
    steps.close()
    residuals = response.diagnostics.get("residuals", {})
    print(f"calibrated {stack.count} exposures of {stack.shape[1]}×{stack.shape[0]} "
          f"({stack.bit_depth}-bit, {stack.times[0]:g}…{stack.times[-1]:g} s): model {response.model}"
          f"{_lambda_text(response)}, {response.diagnostics.get('pixels_used')} pixels")
    for name in response.channels:
        fit = residuals.get(name, {}).get("median_abs_stops")
        sc, sw = consistency.get(name), weighted.get(name)
        print(f"  {name}: fit residual median {fit:.4f} stops"
              + (f"; merged self-consistency |g(Z) − ln Δt − ln E| median {sc:.4f} stops"
                 f" over every merged equation, {sw:.4f} weighted as the merge weights them"
                 if sc is not None else ""))
    if merge_info.get("merge_code_range"):
        lo, hi = merge_info["merge_code_range"]
        print(f"merged over codes {lo}..{hi} (those whose median residual is within "
              f"{merge_info['tolerance_stops']:g} stops)" if "note" not in merge_info else
              f"merged over codes {lo}..{hi}")
    if "note" in merge_info:
        print(f"warning: {merge_info['note']}", file=sys.stderr)
    post = response.diagnostics.get("posterior", {})
    if post.get("sigma_g"):
        lo_c, hi_c = (merge_info.get("merge_code_range") or [1, response.levels - 2])
        med = {name: float(np.median(np.asarray(v)[lo_c:hi_c + 1])) for name, v in post["sigma_g"].items()}
        print("posterior σ_g median over the merged codes: "
              + ", ".join(f"{k} {v:.4f}" for k, v in med.items()) + " ln"
              + (f" (prior: {response.parameters['prior']['components']} factors)"
                 if "components" in response.parameters.get("prior", {}) else ""))
    extra = f", {args.uncertainty_out}" if args.uncertainty_out else ""
    print(f"wrote {out / 'response.json'}, {out / 'response.png'}, {out / 'radiance.exr'}{extra} "
          f"in {time.perf_counter() - t0:.2f} s")
    return 0


def run_merge(args) -> int:
    import irradiance
    from irradiance import Response

    from irradiance._atomic import check_destination

    check_destination(args.out, overwrite=args.force)
    response = Response.load(args.response)
    stack = _load(args)
    if stack.linear:
        radiance = irradiance.merge(stack)
    else:
        lo, hi = calibrated_code_range(response)   # the range calibrate chose (merge_code_range)
        radiance = irradiance.merge(stack, response, min_code=lo, max_code=hi)
    irradiance.write_hdr(args.out, radiance, overwrite=args.force)
    print(f"merged {stack.count} exposures into {args.out} ({radiance.shape[1]}×{radiance.shape[0]})")
    return 0
