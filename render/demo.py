"""``python -m render demo``: the whole pipeline on bundled data, in one command.

1. Calibrate the Memorial bracket (Debevec & Malik 1997: :func:`fitting.response.recover_response`),
   plot the recovered curves ``g(z) = ln(E·Δt)`` and merge the radiance map over the codes whose
   residuals support the curve (:func:`fitting.merge_bracket`, as the calibrate CLI does).
2. Fit SH lighting to a bundled probe (``data/equirect/quarry_01_1k.hdr``: projection
   :func:`fitting.sh.project_sh`, irradiance ``E_lm = Â_l L_lm``, Ramamoorthi & Hanrahan 2001) and
   measure its irradiance error against the brute-force sum over every probe pixel, per order.
3. Bake ambient occlusion and plane contact shadows for the Stanford bunny (:func:`render.ao.bake_ao`)
   (the bunny's self-occlusion: the ground is in its lighting, :mod:`render.ground`) and show it in the
   white furnace (uniform radiance 1, albedo 1: the image is the AO).
4. Composite the bunny into a view cut from the probe (differential rendering, :mod:`render.composite`),
   with AO contact shadows and with shadowed transfer.

Everything lands in ``out`` at once (:func:`irradiance.atomic_directory`): a failure leaves nothing
half-written. ``quick=True`` shrinks sizes and sample counts (for tests). Public: :func:`run_demo`,
:data:`DEMO_FILES`, :func:`demo_scene`.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from irradiance import InputError

PROBE = ("equirect", "quarry_01_1k.hdr")
VIEW = (0.0, -20.0, 45.0)
CAMERA_HEIGHT = 1.5
DEMO_FILES = (
    "memorial_response.png", "memorial_response.json", "memorial_radiance.exr", "memorial_radiance.png",
    "sh_irradiance.png", "sh_coefficients.json", "bunny_ao.png",
    "plate.exr", "plate.png", "composite.png", "composite.exr", "composite_prt.png", "composite_prt.exr",
    "report.md",
)


def _srgb(linear: np.ndarray) -> np.ndarray:
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def _tonemap(linear: np.ndarray, key: float = 0.18) -> np.ndarray:
    """Reinhard 2002 global operator (eq. 1-3, L_white = ∞) on the luminance, to 8-bit sRGB (previews)."""
    from irradiance import log_average_luminance, luminance

    lum = np.asarray(luminance(linear), np.float64)
    avg = float(log_average_luminance(linear))
    scaled = key / max(avg, 1e-12) * lum
    ratio = np.where(lum > 0, (scaled / (1.0 + scaled)) / np.maximum(lum, 1e-30), 0.0)
    return (np.round(_srgb(linear * ratio[..., None]) * 255)).astype(np.uint8)


def _save_png(path: Path, image: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(np.ascontiguousarray(image), "RGB").save(path, format="PNG")


def demo_scene(size: tuple[int, int] = (640, 480)):
    """The demo's composite scene (probe view, camera height, default plane): for reuse, e.g. by the
    path-tracer comparison (``experiments/ground_truth.py``) with the bunny and another probe."""
    from .composite import CompositeScene, ProbeView

    return CompositeScene.from_view(ProbeView(*VIEW), tuple(size), camera_height=CAMERA_HEIGHT)


class _Steps:
    def __init__(self, total: int, progress):
        self.total = total
        self.say = progress or (lambda m: None)
        self.index = 0
        self.timings: dict[str, float] = {}

    def start(self, name: str, text: str):
        self.index += 1
        self.say(f"[{self.index}/{self.total}] {text}")
        self._name, self._t0 = name, time.perf_counter()

    def done(self):
        seconds = time.perf_counter() - self._t0
        self.timings[self._name] = seconds
        self.say(f"      done in {seconds:.1f} s")


def run_demo(out: str | os.PathLike, *, quick: bool = False, size: tuple[int, int] | None = None,
             overwrite: bool = False, progress=print) -> dict:
    """Run the four steps (module docstring), write :data:`DEMO_FILES` into ``out``; return the numbers.

    Raises :class:`irradiance.InputError` before any work when a file would be replaced without
    ``overwrite``, or when ``out`` is a file.
    """
    from irradiance import atomic_directory, sample_data

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is a file; give a folder")
    if out.is_dir() and not overwrite:
        clashes = [n for n in DEMO_FILES if (out / n).exists()]
        if clashes:
            raise InputError(f"{out / clashes[0]} already exists; pass --force to replace the demo's files")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise InputError(f"cannot write into {out}: folder {parent} does not exist")
    size = tuple(size) if size else ((160, 120) if quick else (640, 480))
    numbers: dict = {"quick": quick, "size": list(size)}
    steps = _Steps(4, progress)
    started = time.perf_counter()
    with atomic_directory(out, overwrite=overwrite) as stage:
        _calibrate(stage, numbers, steps, quick, sample_data)
        probe_image = _sh_lighting(stage, numbers, steps, quick, sample_data)
        _render_steps(stage, numbers, steps, quick, size, probe_image, sample_data)
        numbers["total_s"] = time.perf_counter() - started
        numbers["timings_s"] = steps.timings
        (stage / "report.md").write_text(_report(numbers))
        written = sorted(p.name for p in stage.iterdir())
    progress(f"wrote {len(written)} files to {out}: {', '.join(written)}")
    progress(f"total {numbers['total_s']:.1f} s; see {out / 'report.md'}")
    return numbers


# --------------------------------------------------------------------------- 1. calibration


def _calibrate(stage: Path, numbers: dict, steps: _Steps, quick: bool, sample_data) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from irradiance import load_stack, write_hdr
    from fitting import merge_bracket, recover_response

    steps.start("calibrate", "calibrating the Memorial bracket (Debevec-Malik) and merging its radiance map")
    stack = load_stack(sample_data("memorial"))
    # every usable pixel, as the calibrate CLI does (~1 s): a sampled solve (500-4000 pixels) leaves the
    # blue curve ~0.1 stops off at mid-grey, and merge_bracket's residual test then keeps only code 128
    samples = "all"
    response = recover_response(stack, samples=samples, seed=0)
    response.save(stage / "memorial_response.json")
    radiance, merge_info = merge_bracket(stack, response)
    write_hdr(stage / "memorial_radiance.exr", radiance)
    _save_png(stage / "memorial_radiance.png", _tonemap(radiance))
    g = response.log_exposure
    fig, ax = plt.subplots(figsize=(5, 3.6), dpi=100)
    for c, colour in enumerate(("tab:red", "tab:green", "tab:blue")[: g.shape[1]]):
        ax.plot(np.arange(g.shape[0]), g[:, c], color=colour, lw=1.2, label=response.channels[c])
    ax.set_xlabel("code value z")
    ax.set_ylabel("g(z) = ln(E·Δt)")
    ax.set_title(f"Memorial: recovered response ({stack.count} exposures)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(stage / "memorial_response.png", format="png")
    plt.close(fig)
    lum = radiance @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    positive = lum[lum > 0]
    numbers["calibration"] = {
        "exposures": int(stack.count), "image": f"{stack.shape[1]}x{stack.shape[0]}", "samples": samples,
        "g_range": [float(g.min()), float(g.max())],
        "dynamic_range_stops": float(np.log2(np.percentile(positive, 99.9) / np.percentile(positive, 0.1))),
        "merge_code_range": [int(v) for v in merge_info["merge_code_range"]],
    }
    steps.done()


# --------------------------------------------------------------------------- 2. SH lighting


def _sh_lighting(stage: Path, numbers: dict, steps: _Steps, quick: bool, sample_data) -> np.ndarray:
    from fitting import brute_force_irradiance, eval_sh, irradiance_error, irradiance_sh, normal_grid, project_sh
    from irradiance import probe, read_hdr

    steps.start("sh_lighting", f"fitting SH lighting to {PROBE[1]} and checking it against brute force")
    image = read_hdr(sample_data(*PROBE))[..., :3]
    if quick:
        image = probe.resample(image, "equirect", "equirect", (128, 256))
    normals = normal_grid(32, 16)
    reference = np.asarray(brute_force_irradiance(image, normals, "equirect"), np.float64)
    coeffs = np.asarray(project_sh(image, 4, "equirect"), np.float64)
    errors = {}
    for order in range(5):
        e = np.asarray(irradiance_sh(coeffs[: (order + 1) ** 2]), np.float64)
        model = np.asarray(eval_sh(e, normals), np.float64)
        err = irradiance_error(model, reference)
        errors[order] = {"mean": err["mean"], "max": err["max"], "parameters": 3 * (order + 1) ** 2}
    e2 = np.asarray(irradiance_sh(coeffs[:9]), np.float64)
    grid_ref = reference.reshape(16, 32, 3)
    grid_sh = np.asarray(eval_sh(e2, normals), np.float64).reshape(16, 32, 3)
    both = np.concatenate([grid_ref, np.full((16, 1, 3), grid_ref.max()), grid_sh], 1)
    big = np.repeat(np.repeat(both, 8, 0), 8, 1)
    _save_png(stage / "sh_irradiance.png", _tonemap(big.astype(np.float32)))
    (stage / "sh_coefficients.json").write_text(json.dumps({
        "probe": "/".join(PROBE), "mapping": "equirect", "basis": "real orthonormal, k = l(l+1)+m, no CS phase",
        "radiance_L_k": coeffs[:9].tolist(), "irradiance_E_k": e2.tolist()}, indent=1))
    numbers["sh"] = {"probe": "/".join(PROBE), "probe_size": f"{image.shape[1]}x{image.shape[0]}",
                     "errors": errors, "normals": int(normals.shape[0])}
    steps.done()
    return image


# --------------------------------------------------------------------------- 3-4. AO and composite


def _render_steps(stage: Path, numbers: dict, steps: _Steps, quick: bool, size, probe_image, sample_data) -> None:
    from irradiance import write_hdr

    from .ao import AOSettings, bake_ao
    from .composite import composite, plate_from_probe
    from .context import open_headless
    from .environment import Environment
    from .mesh import OrbitCamera, load_mesh
    from .post import PostSettings
    from .renderer import Material, RenderSettings, Renderer

    with open_headless() as ctx:
        steps.start("ao_bake", "baking ambient occlusion and contact shadows for the bunny")
        mesh = load_mesh(sample_data("meshes", "bunny.obj"))
        # ground=False: the composite lights the bunny with the plane in its lower hemisphere (the
        # renderer's default local ground), so the bake keeps its self-occlusion only
        ao_settings = AOSettings(directions=32 if quick else 128, resolution=128 if quick else 256, ground=False)
        t0 = time.perf_counter()
        bake = bake_ao(ctx, mesh, ao_settings, cache=False)
        bake_s = time.perf_counter() - t0
        furnace = Environment.uniform(ctx, (1.0, 1.0, 1.0))
        ao_size = (160, 120) if quick else (480, 360)
        with Renderer(ctx, furnace, timer=None) as r:
            r.add_object(mesh, Material.diffuse((1.0, 1.0, 1.0)), ao=bake)
            r.set_plane(1.5, (1.0, 1.0, 1.0), ao=bake)
            frame = r.render(OrbitCamera(azimuth=30, elevation=25, distance=2.4, target=(0, 0.35, 0)),
                             ao_size, RenderSettings(supersample=2),
                             PostSettings(tonemap=False, glare=False))
        furnace.release()
        _save_png(stage / "bunny_ao.png", frame.image)
        numbers["ao"] = {"vertices": mesh.vertex_count, "directions": ao_settings.directions,
                         "resolution": ao_settings.resolution, "bake_s": bake_s,
                         "vertex_ao_mean": float(bake.vertex_ao.mean()), "vertex_ao_min": float(bake.vertex_ao.min()),
                         "plane_ao_min": float(bake.plane_ao.min())}
        steps.done()

        steps.start("composite", f"compositing the bunny into a {size[0]}x{size[1]} view of the probe")
        env = Environment.from_probe(ctx, probe_image, "equirect", cube_size=32 if quick else 128)
        try:
            scene = demo_scene(size)
            plate = plate_from_probe(probe_image, "equirect", scene.camera, size)
            results = {}
            for name, prt in (("composite", False), ("composite_prt", True)):
                t0 = time.perf_counter()
                res = composite(ctx, env, scene, plate=plate, mesh=mesh, bake=bake,
                                settings=RenderSettings(supersample=2, prt=prt))
                results[name] = (res, time.perf_counter() - t0)
                _save_png(stage / f"{name}.png", res.image)
                write_hdr(stage / f"{name}.exr", res.linear)
            write_hdr(stage / "plate.exr", plate)
            res0 = composite(ctx, env, scene, plate=plate, mesh=None,
                             settings=RenderSettings(supersample=2))
            _save_png(stage / "plate.png", res0.image)
            sun = env.sun
        finally:
            env.release()
        res, seconds = results["composite"]
        camera = scene.render_camera()
        ratio = _shadow_ratio(res, plate, camera, scene.plane_half_size, bake.plane_extent, sun=sun, mesh=mesh)
        ratio_prt = _shadow_ratio(results["composite_prt"][0], plate, camera, scene.plane_half_size,
                                  bake.plane_extent, sun=sun, mesh=mesh)
        fit = res.albedo_fit
        numbers["composite"] = {
            "view": list(VIEW), "camera_height": CAMERA_HEIGHT, "scene": scene.describe(),
            "plane_albedo": [float(v) for v in fit.albedo], "albedo_pixels": fit.pixels,
            "albedo_rms": [float(v) for v in fit.rms], "object_pixels": float(res.alpha.sum()),
            "shadow_ratio_ao": ratio, "shadow_ratio_prt": ratio_prt,
            "seconds_ao": seconds, "seconds_prt": results["composite_prt"][1],
            "step_ms_ao": {k: float(v) for k, v in res.timings_ms.items()},
        }
        steps.done()


def _shadow_ratio(res, plate, camera, half_size: float, extent: float, *, sun=None, mesh=None) -> dict:
    """Composite / plate luminance over ground pixels not covered by the object: ``near`` within 0.45
    units of the bunny's foot (its contact shadow), ``far`` beyond the baked contact-shadow square
    (``extent`` < max(|x|, |z|) < 0.95 ``half_size``) and outside the sun's shadow (``sun``, render.sun: the
    ray towards it misses ``mesh``'s bounding sphere by more than its penumbra), where differential
    rendering must leave the plate;
    ``darkest`` the 2nd percentile of the per-pixel ratio inside the square (the core of the shadow)."""
    h, w = res.alpha.shape
    d = camera.ray_directions((w, h))
    eye = camera.eye
    down = d[..., 1] < 0
    t = np.where(down, -eye[1] / np.where(down, d[..., 1], -1.0), np.inf)
    gx, gz = eye[0] + t * d[..., 0], eye[2] + t * d[..., 2]
    free = down & (res.alpha == 0)
    reach = np.maximum(np.abs(gx), np.abs(gz))
    lum = np.array([0.2126, 0.7152, 0.0722])
    comp_y, plate_y = res.linear @ lum, plate @ lum

    def mean_ratio(mask):
        return float(comp_y[mask].sum() / max(plate_y[mask].sum(), 1e-30)) if mask.any() else float("nan")

    sunlit = np.ones_like(free)
    if sun is not None and mesh is not None:
        g = np.stack([gx, np.zeros_like(gx), gz], -1)
        rel = np.asarray(mesh.centre, np.float64)[None, None, :] - np.where(free[..., None], g, 0.0)
        along = rel @ sun.direction
        miss = np.linalg.norm(rel - along[..., None] * sun.direction, axis=-1)
        sunlit = (along < 0) | (miss > mesh.bounding_radius + along * np.tan(sun.angular_radius) + 0.05)
    baked = free & (reach < extent) & (plate_y > 0)
    darkest = float(np.percentile(comp_y[baked] / plate_y[baked], 2)) if baked.any() else float("nan")
    return {"near": mean_ratio(free & (np.hypot(gx, gz) < 0.45)),
            "far": mean_ratio(free & sunlit & (reach > extent * 1.05) & (reach < 0.95 * half_size)),
            "darkest": darkest}


# --------------------------------------------------------------------------- report


def _report(n: dict) -> str:
    cal, sh, ao, comp, t = n["calibration"], n["sh"], n["ao"], n["composite"], n["timings_s"]
    lines = [
        "# sonda demo", "",
        f"Run {time.strftime('%Y-%m-%d %H:%M:%S')} on {platform.node()} ({os.cpu_count()} CPUs, "
        f"load average {', '.join(f'{v:.1f}' for v in os.getloadavg())}); "
        f"{'quick mode; ' if n['quick'] else ''}composite {n['size'][0]}x{n['size'][1]}.", "",
        "## 1. Calibration (Debevec & Malik 1997)", "",
        f"Memorial bracket: {cal['exposures']} exposures of {cal['image']}, {cal['samples']} usable pixels in the solve. "
        f"g(z) spans {cal['g_range'][0]:.2f} .. {cal['g_range'][1]:.2f} (ln units, g(128) = 0); the merged "
        f"radiance map covers {cal['dynamic_range_stops']:.1f} stops (0.1 to 99.9 percentile of luminance), "
        f"merged over codes {cal['merge_code_range'][0]}..{cal['merge_code_range'][1]} (those whose "
        "self-consistency residuals support the curve, `fitting.merge_bracket`).",
        "Files: `memorial_response.png` (curves), `memorial_response.json`, `memorial_radiance.exr` "
        "(linear), `memorial_radiance.png` (Reinhard preview).", "",
        "## 2. SH lighting", "",
        f"Probe `{sh['probe']}` ({sh['probe_size']}). Irradiance from SH of order L against the brute-force "
        f"sum over every probe pixel at {sh['normals']} normals (relative luminance error):", "",
        "| order L | parameters | mean error | max error |", "| --- | --- | --- | --- |",
    ]
    for order, e in sh["errors"].items():
        lines.append(f"| {order} | {e['parameters']} | {100 * e['mean']:.2f} % | {100 * e['max']:.2f} % |")
    lines += [
        "", "Files: `sh_irradiance.png` (left brute force, right SH order 2, lat-long of normals), "
        "`sh_coefficients.json`.", "",
        "## 3. Ambient occlusion", "",
        f"Bunny, {ao['vertices']} vertices, {ao['directions']} directions, {ao['resolution']}² depth maps: "
        f"baked in {ao['bake_s']:.2f} s. Vertex AO mean {ao['vertex_ao_mean']:.3f}, min "
        f"{ao['vertex_ao_min']:.3f}; plane contact shadow down to {ao['plane_ao_min']:.3f}.",
        "File: `bunny_ao.png` (white furnace: radiance 1 everywhere, albedo 1 for the bunny and the plane, "
        "so the image is the AO: the bunny's self-occlusion, lit from below by the white plane, which is "
        "darker only in its contact shadow; the bake leaves the ground out, the lighting has it).", "",
        "## 4. Composite (differential rendering, Debevec 1998)", "",
        f"View az {comp['view'][0]:g}°, el {comp['view'][1]:g}°, fov {comp['view'][2]:g}° cut from the probe, "
        f"camera {comp['camera_height']:g} units above the plane. Plane albedo fitted from "
        f"{comp['albedo_pixels']} plate pixels (Huber): "
        f"{', '.join(f'{v:.3f}' for v in comp['plane_albedo'])} (RGB).",
        f"Shadow: composite/plate luminance next to the bunny {comp['shadow_ratio_ao']['near']:.3f} (AO), "
        f"{comp['shadow_ratio_prt']['near']:.3f} (shadowed transfer); far away (outside the sun's shadow, beyond the baked "
        f"contact-shadow square) {comp['shadow_ratio_ao']['far']:.4f} (AO), {comp['shadow_ratio_prt']['far']:.4f} (PRT); "
        f"darkest 2 % of the baked square {comp['shadow_ratio_ao']['darkest']:.3f} (AO), "
        f"{comp['shadow_ratio_prt']['darkest']:.3f} (PRT). The object's bounced light is included "
        "(`RenderSettings.plane_bounce`: its exit radiance as seen from each plane point, the sun included); next "
        "to the sunlit side of the bunny under this low sun it outweighs the sky the bunny hides, so the sand "
        "there can come out brighter than the plate, as in the path-traced reference (experiments/ground_truth).",
        f"Time per composite: {comp['seconds_ao']:.2f} s (AO), {comp['seconds_prt']:.2f} s (PRT), including the "
        "albedo fit and the post chain.",
        "Files: `plate.exr` / `plate.png` (the background), `composite.png` / `composite.exr` (AO contact "
        "shadows), `composite_prt.png` / `composite_prt.exr` (shadowed transfer).", "",
        "## Timings", "", "| step | seconds |", "| --- | --- |",
    ]
    for name, seconds in t.items():
        lines.append(f"| {name} | {seconds:.1f} |")
    lines += [f"| total | {n['total_s']:.1f} |", ""]
    return "\n".join(lines)
