"""``python -m fitting light``: SH lighting (and directional lights) from a light probe.

Writes ``--out sh.json`` and a PNG beside it (same stem): the probe, the SH
reconstruction of its radiance and the diffuse irradiance ``E/π``, as lat-longs
side by side, tone-mapped with one exposure. With ``--observed`` and ``--prior``
the probe shown is the completed one, and ``sh.json`` holds the posterior
uncertainty of the coefficients and of the irradiance.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

import irradiance
from irradiance import InputError, probe
from irradiance._atomic import check_destination

BASIS_TEXT = (
    "real orthonormal spherical harmonics, index k = l(l+1)+m, no Condon-Shortley phase, evaluated on "
    "the unit world direction (x, y, z); band 1 is 0.488603*(y, z, x) for m = -1, 0, 1"
)
FRAME_TEXT = (
    "world frame: right-handed, +Y up, the camera looks down -Z (OpenGL); lat-long pixel (i, j) of HxW "
    "looks along (sin t sin p, cos t, -sin t cos p) with p = 2 pi (j+0.5)/W, t = pi (i+0.5)/H"
)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("light", help="fit SH lighting (and directional lights) to a light probe",
                              description=__doc__.splitlines()[0])
    p.add_argument("probe", help="HDR light probe (.hdr, .exr, .pfm, .tif)")
    add_fit_options(p)
    p.add_argument("--out", required=True, help="output JSON; the PNG preview goes beside it")
    p.add_argument("--force", action="store_true", help="replace existing outputs")
    p.set_defaults(func=run)


def add_fit_options(p) -> None:
    """The fit's options, shared by ``light`` and ``batch light``."""
    p.add_argument("--mapping", required=True, choices=["equirect", "angular", "mirrorball", "cross"],
                   help="probe mapping (cross: vertical 3:4 or horizontal 4:3, told by the aspect ratio)")
    p.add_argument("--distance", type=float, default=None,
                   help="mirror ball only: camera distance in ball radii (default: orthographic)")
    p.add_argument("--mask-rect", type=int, nargs=4, metavar=("ROW0", "ROW1", "COL0", "COL1"), default=None,
                   help="exclude a rectangle of the probe (e.g. a caption), half-open rows/cols")
    p.add_argument("--order", default="auto", help="SH order L (an integer) or 'auto' (default)")
    p.add_argument("--max-order", type=int, default=16, help="largest order tried by --order auto (default 16)")
    p.add_argument("--tolerance", type=float, default=0.01,
                   help="mean relative irradiance error to meet (default 0.01 = 1%%)")
    p.add_argument("--window", default="none", choices=["hann", "lanczos", "dering", "none"],
                   help="SH window against ringing (dering keeps the irradiance non-negative)")
    p.add_argument("--lights", default="0", help="directional lights: a count K or 'auto' (default 0)")
    p.add_argument("--family", default="sh", choices=["sh", "auto", "zh3", "ambient_cube", "sg", "sg_nonnegative"],
                   help="lighting model family: sh (SH of --order plus --lights, default), auto (the cheapest "
                        "model within --tolerance across SH, SH + lights, ZH3, ambient cube and spherical "
                        "Gaussians, a sun beside SG lobes), or one family alone (with --lights K: the remainder "
                        "of K lights)")
    p.add_argument("--prefer", default="parameters", choices=["parameters", "shader"],
                   help="what 'cheapest' means for --family auto: fewest stored numbers (default) or the lowest "
                        "shader cost (ALU + 4 per texture read)")
    p.add_argument("--observed", default=None, choices=["upper", "view90", "photographer"],
                   help="only part of the sphere was seen: the upper hemisphere (a sky capture), a 90-degree "
                        "view facing -Z, or all but a 30-degree cone at the nadir (the photographer masked)")
    p.add_argument("--prior", default=None, metavar="default|NPZ",
                   help="fill what was not --observed from a lighting prior (the bundled 'default', or a .npz "
                        "from learn-lighting-prior) and report the fit's posterior uncertainty")


def _parse_count(name: str, text: str, allow_auto: bool = True):
    if allow_auto and text == "auto":
        return "auto"
    try:
        value = int(text)
    except ValueError:
        raise InputError(f"--{name} {text!r} must be a non-negative integer or 'auto'") from None
    if value < 0:
        raise InputError(f"--{name} {text!r} must be a non-negative integer or 'auto'")
    return value


def _resolve_mapping(mapping: str, shape) -> str:
    if mapping != "cross":
        return mapping
    h, w = shape[:2]
    if 4 * w == 3 * h:
        return "cross_vertical"
    if 3 * w == 4 * h:
        return "cross_horizontal"
    raise InputError(
        f"a {h}x{w} (height x width) image is not a cube cross: a vertical cross is 3:4 (width:height), "
        "a horizontal one 4:3; check --mapping"
    )


def _tonemap(images: list[np.ndarray]) -> list[np.ndarray]:
    """One exposure for all panels: key 0.18 on the probe's log-average luminance, Reinhard, sRGB-ish gamma."""
    lum = np.maximum(images[0] @ np.array([0.2126, 0.7152, 0.0722]), 0)
    log_avg = float(np.exp(np.mean(np.log(lum + 1e-6))))
    exposure = 0.18 / max(log_avg, 1e-12)
    out = []
    for im in images:
        x = np.maximum(im, 0) * exposure
        out.append(np.clip((x / (1 + x)) ** (1 / 2.2), 0, 1))
    return out


#: The fewest probe pixels per preview pixel for :func:`_binned_preview`: fewer leave bins that no pixel reaches
PREVIEW_PIXELS_PER_BIN = 4


def _binnable(image, mapping: str, height: int) -> bool:
    h, w = probe.check_image(image, mapping)
    pixels = (6 if mapping == "cube" and np.ndim(image) == 4 else 1) * int(h) * int(w)
    return pixels >= PREVIEW_PIXELS_PER_BIN * 2 * height * height


def _binned_preview(image, mapping: str, distance, height: int) -> np.ndarray:
    """The probe as an ``(h, 2h)`` lat-long for the preview: each pixel's power ``L Ω`` spread over the
    lat-long pixel centres round it (``fitting.lighting._binned_power``, bilinear) over each lat-long pixel's
    solid angle, a box filter by solid angle. A 640² angular map: 0.1 s, where the general resampler
    (``irradiance.probe.resample``, supersampled) took 2.5 s of a 6 s ``light`` call."""
    from .lighting import _binned_power
    from .sh import _probe_samples

    dirs, omega, radiance = _probe_samples(image, mapping, distance)
    power = _binned_power(dirs, radiance * omega[:, None], height=height)
    omega_row = probe.solid_angle(height, 2 * height, "equirect")[:, :1, None]
    return (power / omega_row).astype(np.float32)


def _preview(image, mapping, fit, distance, mask, width=256) -> np.ndarray:
    h = width // 2
    if mapping == "equirect" and image.shape[:2] == (h, width):
        latlong = image
    elif mapping == "equirect" and mask is None and image.shape[0] % h == 0 and image.shape[1] == 2 * image.shape[0]:
        # An integer factor: the exact solid-angle box mean of each f × f block (what the
        # general resampler approximates by sub-sampling), in one vectorised pass.
        f = image.shape[0] // h
        theta = np.pi * np.arange(image.shape[0] + 1) / image.shape[0]
        omega_row = (np.cos(theta[:-1]) - np.cos(theta[1:])).reshape(h, f)  # Δφ is the same in every column
        channels = image.shape[2]
        # the f columns of each block summed first (contiguous, float32: 3.5× faster than one
        # float64 reshape-sum over both axes, 17 → 5 ms on a 1k probe), then the rows by their Ω
        columns = np.add.reduceat(np.asarray(image, np.float32), np.arange(0, image.shape[1], f), axis=1)
        blocks = np.einsum("af,afk->ak", omega_row, columns.reshape(h, f, width * channels).astype(np.float64))
        latlong = blocks.reshape(h, width, channels) / (f * omega_row.sum(1))[:, None, None]
    elif mask is None and _binnable(image, mapping, h):
        latlong = _binned_preview(image, mapping, distance, h)
    else:
        src_mask = None if mask is None else mask
        latlong = probe.resample(image, mapping, "equirect", (h, width), src_distance=distance, src_mask=src_mask)
    recon = fit.radiance_latlong(h)
    diffuse = fit.irradiance_latlong(h) / math.pi
    panels = _tonemap([latlong[..., :3], recon[..., :3], diffuse[..., :3]])
    gap = np.ones((h, 4, 3))
    return np.concatenate([panels[0], gap, panels[1], gap, panels[2]], axis=1)


def fit_options(args: argparse.Namespace) -> dict:
    """The validated fit options of ``args`` (:func:`add_fit_options`), as plain JSON values."""
    order = _parse_count("order", args.order)
    lights = _parse_count("lights", args.lights)
    if not (args.tolerance > 0 and math.isfinite(args.tolerance)):
        raise InputError(f"--tolerance {args.tolerance} must be a positive number (0.01 = 1 %)")
    if args.distance is not None and args.mapping != "mirrorball":
        raise InputError("--distance applies to --mapping mirrorball only")
    prior = getattr(args, "prior", None)
    if prior is not None:
        from ._lighting_prior import resolve_lighting_prior

        resolve_lighting_prior(prior)  # a missing or damaged prior fails before any fit
    return {"mapping": args.mapping, "distance": args.distance,
            "mask_rect": None if args.mask_rect is None else list(args.mask_rect), "order": order,
            "max_order": args.max_order, "tolerance": args.tolerance, "window": args.window, "lights": lights,
            "observed": getattr(args, "observed", None), "prior": None if prior is None else str(prior),
            "family": getattr(args, "family", "sh"), "prefer": getattr(args, "prefer", "parameters")}


def read_probe(path: Path, options: dict):
    """The probe image and its resolved mapping, checked for the fit."""
    if not path.is_file():
        raise InputError(f"probe {path} does not exist (or is not a file); check the path")
    image = irradiance.read_hdr(path)
    mapping = _resolve_mapping(options["mapping"], image.shape)
    try:
        probe.check_image(image, mapping)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    if image.shape[-1] != 3:
        raise InputError(f"{path} has {image.shape[-1]} channel(s); the lighting fit needs RGB")
    return image, mapping


def fit_probe(path: Path, image, mapping: str, options: dict, timings: dict | None = None):
    """Fit the probe: ``(document, preview, fit)``; ``document`` is what ``sh.json`` holds."""
    from .lighting import fit_lighting

    from ._lighting_prior import observation_masks

    mask = None
    h, w = image.shape[:2]
    if options["mask_rect"] is not None:
        mask = probe.valid_mask(h, w, mapping, distance=options["distance"], mask_rect=options["mask_rect"])
    if options.get("observed") is not None:
        seen = observation_masks(probe.directions(h, w, mapping, distance=options["distance"]))[options["observed"]]
        mask = seen if mask is None else mask & seen
    prior = options.get("prior")
    if prior is not None:  # completed once: the fit uses it and the preview shows it
        from ._lighting_prior import complete_probe

        prior = complete_probe(image, mask, prior, mapping, distance=options["distance"])
    fit = fit_lighting(image, mapping, order=options["order"], tolerance=options["tolerance"],
                       window=options["window"], lights=options["lights"], max_order=options["max_order"],
                       distance=options["distance"], mask=mask, timings=timings, prior=prior,
                       family=options.get("family", "sh"), prefer=options.get("prefer", "parameters"))
    document = {
        "format": "sonda SH lighting v1",
        "source": str(path),
        "mapping": mapping,
        "order": fit.order,
        "basis": BASIS_TEXT,
        "frame": FRAME_TEXT,
        "window": fit.window,
        "coefficients": {
            "radiance": np.round(fit.coefficients, 9).tolist(),
            "irradiance": np.round(fit.irradiance, 9).tolist(),
            "units": "radiance: the probe's radiance units; irradiance E(n) = integral of L max(0, n.w) dw "
                     "(not divided by pi: a white Lambertian surface has exit radiance E/pi); shape "
                     "((order+1)^2, 3), RGB; with lights, the SH part is the remainder",
        },
        "lights": [
            {"direction": [round(float(v), 9) for v in light.direction],
             "irradiance": [round(float(v), 9) for v in light.irradiance],
             "solid_angle": light.solid_angle,
             "angular_radius": round(float(light.angular_radius), 9),
             "meaning": "distant light towards 'direction'; 'irradiance' is RGB E at normal incidence "
                        "(adds irradiance * max(0, n.direction)); 'angular_radius' (rad) the uniform disk of "
                        "its luminance-weighted spread, for soft shadows; 'solid_angle' (sr) the pixels it "
                        "was taken from"}
            for light in fit.lights
        ],
        "family": fit.family,
        "parameters": fit.parameters,
        "error": {
            "mean": fit.error["mean"], "max": fit.error["max"],
            "meets_tolerance": fit.error["meets_tolerance"], "tolerance": options["tolerance"],
            "definition": "Rec.709 luminance of the model irradiance vs brute-force sum over the probe's "
                          "pixels, |dE|/mean(E) on a 32x16 lat-long grid of normals: mean and max",
        },
        "observed": {"mask": options.get("observed"), "fraction": fit.observed_fraction,
                     "prior": options.get("prior")},
        "candidates": [
            {"family": c.family, "order": c.order, "lights": c.lights, "parameters": c.parameters,
             "mean": c.error["mean"], "max": c.error["max"], "meets_tolerance": c.meets_tolerance,
             "refined": c.refined, "converged": c.converged, "shader_alu": c.shader_alu,
             "texture_reads": c.texture_reads}
            for c in fit.candidates
        ],
    }
    if fit.model is not None:
        from .lighting_models import model_document

        document["model"] = model_document(fit.model)
        document["coefficients"]["units"] += ("; with a 'model' (family other than sh) the lighting is the model "
                                              "and these are the probe's SH of order 2, for readers of SH alone")
    if fit.covariance is not None:
        std = np.sqrt(np.maximum(np.diag(fit.covariance), 0.0)).reshape(-1, 3)
        document["error"]["reference"] = "the probe completed by the prior (what was not observed is the prior's)"
        document["uncertainty"] = {
            "radiance_std": np.round(std, 9).tolist(),
            "irradiance_std": np.round(fit.irradiance_sigma(normal_grid_for_json()), 9).tolist(),
            "meaning": "posterior standard deviations from the lighting prior: radiance_std per SH coefficient "
                       "(shape of coefficients.radiance); irradiance_std of E(n) at the 32x16 lat-long grid "
                       "of normals (row-major, see 'frame'), RGB",
        }
    # with a prior, show the probe the fit saw: the observed pixels, the rest completed
    shown = image if prior is None else prior.image
    preview = _preview(shown, mapping, fit, options["distance"], None if prior is not None else mask)
    return document, preview, fit


def normal_grid_for_json() -> np.ndarray:
    from .lighting import normal_grid

    return normal_grid()


def write_outputs(json_path: Path, png_path: Path, document: dict, preview: np.ndarray, *, overwrite: bool) -> None:
    """``sh.json`` and its PNG preview, each written whole (:func:`irradiance.atomic_output`). The PNG is
    encoded by imagecodecs (already the TIFF codecs' dependency): importing matplotlib to save it was
    0.4 s of a cold ``light`` call."""
    import imagecodecs

    with irradiance.atomic_output(json_path, overwrite=overwrite) as tmp_json, \
            irradiance.atomic_output(png_path, overwrite=overwrite) as tmp_png:
        tmp_json.write_text(json.dumps(document, indent=2) + "\n")
        tmp_png.write_bytes(imagecodecs.png_encode(np.ascontiguousarray((preview * 255 + 0.5).astype(np.uint8))))


def run(args: argparse.Namespace) -> int:
    options = fit_options(args)
    out = Path(args.out)
    if out.suffix.lower() != ".json":
        raise InputError(f"--out {out} must end in .json (the PNG preview goes beside it)")
    png = out.with_suffix(".png")
    check_destination(out, overwrite=args.force)
    check_destination(png, overwrite=args.force)
    path = Path(args.probe)
    image, mapping = read_probe(path, options)
    document, preview, fit = fit_probe(path, image, mapping, options)

    write_outputs(out, png, document, preview, overwrite=args.force)
    lights_text = f" + {len(fit.lights)} light(s)" if fit.lights else ""
    what = f"order {fit.order}{lights_text}" if fit.model is None else fit.family
    print(f"{what}: irradiance error mean {fit.error['mean']:.4f}, max {fit.error['max']:.4f} "
          f"({fit.parameters} parameters); wrote {out} and {png}")
    return 0
