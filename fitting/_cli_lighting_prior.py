"""``python -m fitting learn-lighting-prior PROBE... --out prior.npz``: learn a lighting prior from panoramas.

PROBE: lat-long HDR panoramas (``.hdr``/``.exr``, any resolution) or folders of them.
Writes the prior (``.npz``, no pickle) and a plot beside it (``prior.png``: the mean
lighting and two draws from the prior as lat-longs, and the cross-validation table), and
prints what was learned. The bundled prior is ``python -m fitting learn-lighting-prior
data/lighting_probes --out fitting/data/lighting_prior.npz``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from irradiance import InputError


def _auto_int(name: str):
    def parse(text: str):
        if text == "auto":
            return "auto"
        try:
            return int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"--{name} {text!r}: give a whole number or 'auto'") from None
    return parse


def _auto_float(text: str):
    if text == "auto":
        return "auto"
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--beta {text!r}: give a positive number or 'auto'") from None


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("learn-lighting-prior", help="learn a lighting prior from HDR panoramas",
                              description=__doc__.split("\n\n")[1])
    p.add_argument("probes", nargs="+", metavar="PROBE", help="lat-long .hdr/.exr panoramas or folders of them")
    p.add_argument("--out", required=True, metavar="NPZ", help="output prior file (.npz)")
    p.add_argument("--order", type=int, default=6, help="SH order of the log-radiance field, 2..8 (default 6)")
    p.add_argument("--components", type=_auto_int("components"), default="auto", metavar="K|auto",
                   help="principal directions kept (default auto: leave-one-probe-out cross-validation)")
    p.add_argument("--beta", type=_auto_float, default="auto", metavar="B|auto",
                   help="the likelihood's data weight (default auto: cross-validated with --components)")
    p.add_argument("--exclude", nargs="*", default=[], metavar="NAME", help="probe names (file stems) to leave out")
    p.add_argument("--force", action="store_true", help="replace an existing output")
    p.set_defaults(func=run)


def _plot(path: Path, prior) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from irradiance import probe

    from .sh import sh_basis

    h, w = 64, 128
    basis = np.asarray(sh_basis(probe.directions(h, w, "equirect").reshape(-1, 3).astype(np.float32),
                                prior.order), np.float64)
    fields = [prior.mean, *prior.sample(2, seed=0)]
    fig = Figure(figsize=(12, 5.5), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 3)
    for ax, coeffs, title in zip(axes[0], fields, ["prior mean", "a draw (seed 0)", "another draw"]):
        radiance = np.exp(basis @ coeffs).reshape(h, w, 3)
        key = np.exp(np.mean(np.log(radiance @ np.array([0.2126, 0.7152, 0.0722]))))
        x = radiance * 0.18 / key
        ax.imshow(np.clip((x / (1 + x)) ** (1 / 2.2), 0, 1))
        ax.set_title(title)
        ax.axis("off")
    rows = prior.info.get("cross_validation", [])
    ax = axes[1, 0]
    if rows:
        ks = sorted({r["components"] for r in rows})
        for k in ks:
            pts = sorted((r["beta"], r["mean_error"]) for r in rows if r["components"] == k)
            ax.semilogx([p[0] for p in pts], [p[1] for p in pts], marker="o", label=f"k = {k}")
        best = min(r["mean_error"] for r in rows)
        ax.set_ylim(0.0, min(1.0, 3.0 * best))
        ax.set_xlabel("data weight beta")
        ax.set_ylabel("CV irradiance error")
        ax.legend(fontsize=7)
    else:
        ax.axis("off")
    q = np.sqrt(np.diag(prior.covariance)).reshape(-1, 3)
    ax = axes[1, 1]
    ax.semilogy(q[1:, 1], ".")
    ax.set_xlabel("SH index k (green)")
    ax.set_ylabel("prior std of the log field")
    axes[1, 2].axis("off")
    fig.tight_layout()
    fig.savefig(path)


def run(args) -> int:
    from irradiance._atomic import atomic_output, check_destination

    from ._lighting_prior import learn_lighting_prior

    out = check_destination(args.out, overwrite=args.force)
    if out.suffix != ".npz":
        raise InputError(f"--out {out}: a lighting prior is written as .npz")
    plot_path = out.with_name(out.stem + ".png")
    check_destination(plot_path, overwrite=args.force)
    prior = learn_lighting_prior([Path(p) for p in args.probes], order=args.order, components=args.components,
                                 beta=args.beta, exclude=tuple(args.exclude))
    prior.save(out, overwrite=args.force)
    with atomic_output(plot_path, overwrite=args.force) as tmp:
        _plot(tmp, prior)
    info = prior.info
    print(f"learned a lighting prior (log-radiance SH, order {prior.order}) from {len(info['probes'])} probes x "
          f"{info['rotations'] * (2 if info['mirror'] else 1)} headings: {info['components']} components explain "
          f"{100 * info['variance_explained']:.1f} % of the standardised variance; data weight beta = {prior.beta:g}, "
          f"posterior scale {prior.posterior_scale:.3g}, inverse-lighting data weight "
          f"{info['inverse_beta']:g} per pixel")
    rows = info.get("cross_validation", [])
    if rows:
        best = min(rows, key=lambda r: r["mean_error"])
        print(f"  leave-one-probe-out error of the choice: {best['mean_error']:.4f} "
              f"({len(rows)} settings tried)")
    print(f"wrote {out} and {plot_path}")
    return 0
