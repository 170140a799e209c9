"""``python -m fitting learn-prior SOURCE... --out prior.npz``: learn a response prior from measured curves.

SOURCE: DoRF's ``201_CRF_data.mat``, ``response.json`` files written by
``calibrate``, or folders of them (a lab learning from its own cameras). Writes
the prior (``.npz``, no pickle) and a plot beside it (``prior.png``: the mean
curve, its ±2σ band and the factors), and prints what was learned.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from irradiance import InputError


def _components(text: str):
    if text == "auto":
        return "auto"
    try:
        k = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--components {text!r}: give a number of factors or 'auto'") from None
    if k < 1:
        raise argparse.ArgumentTypeError(f"--components {k}: give at least 1")
    return k


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("learn-prior", help="learn a response prior from measured curves",
                              description=__doc__.split("\n\n")[1])
    p.add_argument("sources", nargs="+", metavar="SOURCE", help="DoRF .mat, response .json files or folders")
    p.add_argument("--out", required=True, metavar="NPZ", help="output prior file (.npz)")
    p.add_argument("--components", type=_components, default="auto", metavar="K|auto",
                   help="number of factors (default auto: 5-fold held-out log-likelihood, one-SE rule)")
    p.add_argument("--hold-out-odd", action="store_true",
                   help="leave out every odd-indexed curve (DoRF's fixed test split)")
    p.add_argument("--seed", type=int, default=0, help="seed of the cross-validation folds")
    p.add_argument("--force", action="store_true", help="replace an existing output")
    p.set_defaults(func=run)


def _plot(path: Path, prior) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax, ax2 = fig.subplots(1, 2)
    b = prior.brightness
    ax.plot(b, prior.mean, color="k", label="mean μ(b)")
    ax.fill_between(b, prior.mean - 2 * prior.std(), prior.mean + 2 * prior.std(), alpha=0.25, label="±2σ")
    ax.set_ylim(max(float(prior.mean.min()) - 1, -12), 2)
    ax.set_xlabel("normalised brightness b")
    ax.set_ylabel("g(b) = ln f⁻¹(b) − ln f⁻¹(½)")
    ax.legend()
    for k in range(min(prior.components, 6)):
        ax2.plot(b, prior.loadings[:, k], label=f"factor {k + 1}")
    ax2.plot(b, np.sqrt(prior.noise), color="k", linestyle="--", label="residual σ ψ(b)^½")
    ax2.set_xlabel("normalised brightness b")
    ax2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)


def run(args) -> int:
    from irradiance._atomic import atomic_output, check_destination

    from ._prior import _curve_matrix, learn_response_prior

    out = check_destination(args.out, overwrite=args.force)
    if out.suffix != ".npz":
        raise InputError(f"--out {out}: a response prior is written as .npz")
    plot_path = out.with_name(out.stem + ".png")
    check_destination(plot_path, overwrite=args.force)
    curves, _ = _curve_matrix([Path(s) for s in args.sources])
    exclude = range(1, curves.shape[0], 2) if args.hold_out_odd else ()
    prior = learn_response_prior(curves, components=args.components, seed=args.seed, exclude=exclude)
    prior.info["source"] = ", ".join(args.sources) + (" (odd rows held out)" if args.hold_out_odd else "")
    prior.save(out, overwrite=args.force)
    with atomic_output(plot_path, overwrite=args.force) as tmp:
        _plot(tmp, prior)
    print(f"learned a response prior from {prior.info['curves']} curves: {prior.components} factors "
          f"explain {100 * prior.info['variance_explained']:.2f} % of their variance")
    for row in prior.info.get("component_selection", []):
        print(f"  k = {row['components']:2d}: held-out log-likelihood {row['heldout_loglik']:.1f} "
              f"± {row['heldout_se']:.1f}")
    print(f"wrote {out} and {plot_path}")
    return 0
