"""Diffuse lighting families on every probe: irradiance error, parameters, fit time, shader cost.

Probes: the four Poly Haven lat-longs of ``data/equirect`` (512 × 256, 2 × 2 box means of
the 1k files; 128 × 64 with ``--quick``) and the Debevec probes of ``data/probes`` (Funston
Beach as an angular map). Families (:mod:`fitting.lighting_models`): SH order 1 and 2, ZH3 and
the ambient cube, each fitted by linear least squares to the brute-force irradiance on the
64 × 32 normal grid; and :func:`fitting.fit_lighting` with ``order="auto"`` (SH only) and with
``lights="auto"`` (directional lights + an SH remainder), tolerance 1 %; and ``family="auto"``
(the choice across families, ``lights="auto"``: SH, SH + lights, ZH3, ambient cube, SG), with
``prefer="parameters"`` (the fewest stored numbers, then the shader cost) and ``prefer="shader"``
(the shader cost first), each against its oracle: the cheapest by the same rule of every other row of
the probe within 1 % (non-negative SG included, which auto tries only with fewer lobes than free SG
met 1 % with). Errors: mean and max luminance irradiance error relative to the mean (:func:`fitting.irradiance_error`) on the
32 × 16 grid. The choice ranks models by that luminance error alone, so the table also gives each
model's colour error: the mean over normals and over R, G and B of ``|E_c − E_ref,c|``, relative to
the same mean luminance (lobes refined to the luminance alone met 1 % with fewer lobes, and missed the
colour by 2–11 %). Fit time: the solve alone for the families (the reference irradiance, which every
family shares, is timed on its own), the whole call for ``fit_lighting``; warm, median of 3 (SG: one
warm call, after one that compiles).
Shader cost: vector ALU instructions and texture reads per pixel, ranked as ALU + 4 per read
(:data:`fitting.lighting_models.SHADER_COST`; SH of order L > 2: ``(L+1)² − 1`` MADs and about
``(L+1)²`` for its basis, :func:`~fitting.lighting_models.sh_shader_alu`; a directional light: a dot
product, a max and a MAD).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

import irradiance

from ._common import Result, downsample, log_progress, markdown_table, new_figure, save_figure, time_call, write_report

NAME = "lighting_models"


def _probes(quick: bool):
    out = []
    for path in sorted(Path(irradiance.sample_data("equirect")).glob("*.hdr")):
        out.append((path.stem.replace("_1k", ""), downsample(irradiance.read_hdr(path), 8 if quick else 2), "equirect"))
    for path in sorted(Path(irradiance.sample_data("probes")).glob("*.hdr")):
        image = irradiance.read_hdr(path)
        out.append((path.stem, downsample(image, 2) if quick else image,
                    "angular" if path.stem == "beach_probe" else "equirect"))
    return out


def _win_counts(winners: dict) -> dict:
    """How many probes each kind of model wins (SH auto / lights auto + SH grouped over orders)."""
    counts = {}
    for w in winners.values():
        kind = "none" if w is None else w[1].split(" (")[0]
        counts[kind] = counts.get(kind, 0) + 1
    return counts


def run(out: Path, *, quick: bool = False) -> Result:
    from fitting import fit_lighting
    from fitting import lighting_models as lm

    start = time.perf_counter()
    rows = []   # probe, model, parameters, mean, max, fit ms, alu, texture reads
    auto_rows = []  # probe, prefer, choice, parameters, cost, error, ms, oracle, its parameters, its cost, as good
    winners = {}
    for name, image, mapping in _probes(quick):
        ref_s, refs = time_call(lambda: lm.references(image, mapping), repeats=3)
        for family in lm.FAMILIES:
            # an SG fit refines by Levenberg–Marquardt for seconds: one warm call is its time
            repeats = 1 if family.startswith("sg") else 3
            fit_s, fit = time_call(lambda: lm.fit_family(family, refs), repeats=repeats)
            rows.append((name, family, fit.parameters, fit.error["mean"], fit.error["max"], 1000 * fit_s,
                         fit.shader["alu"], fit.shader["texture_reads"],
                         _colour_error(lm.design(family, refs[2], fit.axis) @ fit.coefficients, refs[3])))
        for label, kwargs in (("SH auto", {}), ("lights auto + SH", {"lights": "auto"})):
            fit_s, fit = time_call(lambda: fit_lighting(image, mapping, order="auto", tolerance=0.01, **kwargs),
                                   repeats=3)
            model = f"{label} (order {fit.order}" + (f", {len(fit.lights)} light(s))" if fit.lights else ")")
            rows.append((name, model, fit.parameters, fit.error["mean"], fit.error["max"], 1000 * fit_s,
                         lm.sh_shader_alu(fit.order) + lm.LIGHT_SHADER_ALU * len(fit.lights), 0,
                         _colour_error(fit.irradiance_at(refs[2]), refs[3])))
        meeting = [r for r in rows if r[0] == name and r[3] <= 0.01]
        winners[name] = min(meeting, key=lambda r: (lm.shader_cost(r[6], r[7]), r[2])) if meeting else None
        for prefer in ("parameters", "shader"):
            fit_s, fit = time_call(lambda: fit_lighting(image, mapping, family="auto", lights="auto", tolerance=0.01,
                                                        prefer=prefer), repeats=1 if quick else 2)
            alu, reads = _shader(fit, lm)
            rows.append((name, f"auto ({prefer}): {_describe(fit)}", fit.parameters, fit.error["mean"],
                         fit.error["max"], 1000 * fit_s, alu, reads, _colour_error(fit.irradiance_at(refs[2]), refs[3])))
            key = (lambda r: (r[2], lm.shader_cost(r[6], r[7]))) if prefer == "parameters" else \
                (lambda r: (lm.shader_cost(r[6], r[7]), r[2]))
            oracle = min(meeting, key=key) if meeting else None
            auto_rows.append((name, prefer, _describe(fit), fit.parameters, lm.shader_cost(alu, reads),
                              fit.error["mean"], 1000 * fit_s, oracle[1] if oracle else "none within 1 %",
                              oracle[2] if oracle else None, lm.shader_cost(oracle[6], oracle[7]) if oracle else None,
                              bool(oracle) and key(rows[-1]) <= key(oracle)))
        rows.append((name, "(reference irradiance, shared)", None, None, None, 1000 * ref_s, None, None, None))
        log_progress(NAME, f"{name} done")

    headers = ["probe", "model", "parameters", "mean error", "max error", "fit ms", "shader ALU", "texture reads",
               "colour error"]
    by_family = {}
    for r in rows:
        if r[3] is not None and r[1] in lm.FAMILIES:
            by_family.setdefault(r[1], []).append(r[3])
    summary_rows = [(f, len(v), float(np.median(v)), float(np.max(v)), sum(e <= 0.01 for e in v))
                    for f, v in by_family.items()]
    win_rows = [(n, w[1] if w else "none within 1 %", w[2] if w else None, w[6] if w else None,
                 w[7] if w else None, lm.shader_cost(w[6], w[7]) if w else None, w[3] if w else None)
                for n, w in winners.items()]
    zh3_better = [n for n in winners if _err(rows, n, "zh3") < _err(rows, n, "sh1")]
    findings = (f"ZH3 (15 numbers) beats SH order 1 (12) on {len(zh3_better)}/{len(winners)} probes, at 7 ALU "
                f"against 3; median mean error sh1 {np.median(by_family['sh1']):.3f}, zh3 "
                f"{np.median(by_family['zh3']):.3f}, ambient cube {np.median(by_family['ambient_cube']):.3f}, "
                f"sh2 {np.median(by_family['sh2']):.3f}. Probes within 1 %: "
                + ", ".join(f"{f} {sum(e <= 0.01 for e in v)}/{len(v)}" for f, v in by_family.items())
                + f"; lights + SH within 1 % on {sum(bool(r[3] is not None and r[3] <= 0.01) for r in rows if r[1].startswith('lights'))}"
                f"/{len(winners)}. The cheapest model within 1 % (the lowest shader cost, ALU + "
                f"{lm.TEXTURE_READ_ALU} per texture read, then the fewest parameters) is in the first table: "
                + ", ".join(f"{m} {c}" for m, c in _win_counts(winners).items()) + ".")
    params_auto = [r for r in auto_rows if r[1] == "parameters"]
    sh_choice = {r[0]: r[2] for r in rows if r[1].startswith("lights auto + SH")}
    findings += (f" fit_lighting(family=\"auto\") meets 1 % on {sum(r[5] <= 0.01 for r in params_auto)}/"
                 f"{len(params_auto)} probes; by parameters it is as cheap as its oracle on "
                 f"{sum(r[10] for r in params_auto)}/{len(params_auto)} and stores fewer numbers than the SH-only "
                 f"choice (lights auto) on {sum(r[3] < sh_choice[r[0]] for r in params_auto)}/{len(params_auto)} "
                 f"(median {np.median([r[3] for r in params_auto]):.0f} against "
                 f"{np.median([sh_choice[r[0]] for r in params_auto]):.0f}); its median time "
                 f"{np.median([r[6] for r in params_auto]):.0f} ms.")
    within = [r for r in rows if r[3] is not None and r[3] <= 0.01]
    worst = max(within, key=lambda r: r[8])
    findings += (f" The models within 1 % (luminance) have a colour error of median {np.median([r[8] for r in within]):.4f},"
                 f" worst {worst[8]:.4f} ({worst[0]}, {worst[1]}).")
    sections = [
        ("The choice across families against its oracle", markdown_table(
            ["probe", "prefer", "auto's choice", "parameters", "cost", "mean error", "fit ms", "oracle",
             "oracle parameters", "oracle cost", "as cheap as the oracle"], auto_rows)),
        ("Cheapest model within 1 % per probe", markdown_table(
            ["probe", "model", "parameters", "shader ALU", "texture reads", "cost", "mean error"], win_rows)),
        ("Families over all probes", markdown_table(
            ["family", "probes", "median mean error", "worst mean error", "probes within 1 %"], summary_rows)),
        ("Every probe × model", markdown_table(headers, rows)),
    ]
    fig, axes = new_figure(1, 1, (10, 4))
    ax = axes[0, 0]
    names = list(winners)
    for k, family in enumerate(lm.FAMILIES):
        ax.bar(np.arange(len(names)) + 0.2 * k - 0.3, [_err(rows, n, family) for n in names], width=0.2, label=family)
    ax.axhline(0.01, color="k", lw=0.8, ls="--")
    ax.set_yscale("log")
    ax.set_xticks(np.arange(len(names)), names, rotation=30, ha="right")
    ax.set_ylabel("mean irradiance error")
    ax.legend()
    plot = save_figure(fig, out, NAME)
    path = write_report(out, NAME, title="Diffuse lighting families: error, parameters, fit time, shader cost",
                        setup=__doc__.split("\n\n", 1)[1], sections=sections, findings=findings, quick=quick,
                        elapsed_s=time.perf_counter() - start)
    return Result(NAME, path, plot, findings, rows)


def _colour_error(model, reference) -> float:
    """The mean over normals and channels of ``|E_c − E_ref,c|`` over the mean reference luminance (the same
    scale as :func:`fitting.irradiance_error`'s luminance error)."""
    from fitting.lighting import _reference_scale

    reference = np.asarray(reference, np.float64)
    return float(np.mean(np.abs(np.asarray(model, np.float64) - reference)) / _reference_scale(reference)[1])


def _describe(fit) -> str:
    if fit.model is not None:
        lobes = f" ({fit.model.axis.shape[0]} lobes)" if fit.family.startswith("sg") else ""
        return fit.family + lobes + (f" + {len(fit.lights)} light(s)" if fit.lights else "")
    return f"SH order {fit.order}" + (f" + {len(fit.lights)} light(s)" if fit.lights else "")


def _shader(fit, lm) -> tuple[int, int]:
    if fit.model is not None:
        return fit.model.shader["alu"] + lm.LIGHT_SHADER_ALU * len(fit.lights), fit.model.shader["texture_reads"]
    return lm.sh_shader_alu(fit.order) + lm.LIGHT_SHADER_ALU * len(fit.lights), 0


def _err(rows, probe, model):
    return next(r[3] for r in rows if r[0] == probe and r[1] == model)
