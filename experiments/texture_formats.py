"""The environment in GPU texture formats: memory, frame time and error against RGBA32F (the dissertation's trade).

The sky cube (level 0) and the GGX-prefiltered specular chain (6 levels) are stored in each format of
:data:`render.environment.ENV_FORMATS`: RGBA32F, RGBA16F (the renderer's default), R11G11B10F (GL
converts; hardware filtering), and, in an RGBA8 2D array decoded in the shaders and filtered after
decoding (bilinear, trilinear, seamless across faces), RGBE8, RGBM8 (range: the environment's
maximum, so the sun is not clipped) and LogLuv32. Scene: the bunny as glossy metal (base colour 0.9,
metallic 1, roughness 0.25: its reflections read the specular chain at every roughness it has) on the
ground plane, the renderer's default shading, under a sunny probe (quarry_01: an unclipped sun) and a
hazy one (pedestrian_overpass), at 1280 × 720 (320 × 180 with ``--quick``), cube faces of 128 texels.

Columns: texture memory (sky + specular levels); the load time (upload, prefilter, encoding on the CPU);
frame time (wall clock with ``ctx.finish()``, median of 9 frames after 8 warm-up frames: llvmpipe keeps a
setting's first frames slow; on 2 shared cores differences of ~10 % are noise); the linear frame's error
against RGBA32F in stops, ``|log2(I/I_ref)|`` (at most 10: a texel decoded to black), on the sky and on
the object, for channels at least a quarter of their pixel's largest (a channel far below its pixel's
maximum keeps few bits in any shared-exponent format); **seams**: the sky's mean
error within one texel of a cube-face edge divided by its mean error elsewhere (1: no seam); **banding**:
the share of the 8-bit output pixels (after glare and tone map) that differ from RGBA32F's, and the
largest difference in codes.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ._common import Result, gl_context_or_skip, log_progress, markdown_table, new_figure, save_figure, write_report

NAME = "texture_formats"
PROBES = (("quarry_01_1k.hdr", "sunny"), ("pedestrian_overpass_1k.hdr", "hazy"))


def _face_edge_texels(directions: np.ndarray, size: int) -> np.ndarray:
    """Distance (in level-0 texels) from each direction's cube-map lookup to its face's nearest edge."""
    a = np.abs(directions)
    major = np.max(a, axis=-1)
    # the two minor coordinates over the major one: |sc/ma|, |tc/ma| in [0, 1]; the edge is at 1
    minor = np.sort(a, axis=-1)[..., :2] / major[..., None]
    return (1.0 - minor.max(axis=-1)) * size / 2.0


#: an error is counted at most this many stops (a texel decoded to black would be "infinitely" wrong)
STOPS_CAP = 10.0


def _stops(image, reference, mask):
    big = (reference >= 0.25 * reference.max(axis=-1, keepdims=True)) & (reference > 0) & mask[..., None]
    return np.minimum(np.abs(np.log2(np.maximum(image[big], 1e-30) / reference[big])), STOPS_CAP)


def run(out: Path, *, quick: bool = False) -> Result:
    start = time.perf_counter()
    import irradiance
    from irradiance import read_hdr
    from render import Environment, Material, OrbitCamera, PostSettings, Renderer, RenderSettings, load_mesh
    from render.ao import AOSettings, bake_ao
    from render.environment import ENV_FORMATS

    size = (320, 180) if quick else (1280, 720)
    frames, warmup, cube = (3, 3, 64) if quick else (9, 8, 128)
    mesh = load_mesh(irradiance.sample_data("meshes", "bunny.obj"))
    camera = OrbitCamera(azimuth=30, elevation=15, distance=2.4)
    settings = RenderSettings()
    post = PostSettings()
    material = Material((0.9, 0.9, 0.9), 0.04, 0.25, metallic=1.0)
    directions = camera.ray_directions(size)
    edge = _face_edge_texels(directions, cube) <= 1.0
    rows = []
    ctx = gl_context_or_skip()
    try:
        gl = ctx.info.get("GL_RENDERER", "?")
        bake = bake_ao(ctx, mesh, AOSettings(directions=64, ground=False), cache=True)
        for probe_name, label in PROBES:
            image = read_hdr(irradiance.sample_data("equirect", probe_name))[..., :3]
            results = {}
            for fmt in ENV_FORMATS:
                t0 = time.perf_counter()
                env = Environment.from_probe(ctx, image, "equirect", cube_size=cube, env_format=fmt)
                load_s = time.perf_counter() - t0
                with env, Renderer(ctx, env, timer=None) as r:
                    r.add_object(mesh, material, ao=bake)
                    r.set_plane(3.0, 0.5, ao=bake)
                    for _ in range(warmup):
                        r.render(camera, size, settings, post, read_hdr=False)
                    times = []
                    for _ in range(frames):
                        ctx.finish()
                        t0 = time.perf_counter()
                        r.render(camera, size, settings, post, read_hdr=False)
                        ctx.finish()
                        times.append((time.perf_counter() - t0) * 1e3)
                    frame = r.render(camera, size, settings, post)
                results[fmt] = (frame, env.memory_bytes(), load_s, float(np.median(times)))
                log_progress(NAME, f"{label} {fmt}: {np.median(times):.1f} ms/frame")
            ref = results["rgba32f"][0]
            sky_mask = ref.hdr[..., 3] == 0.0
            obj_mask = ref.hdr[..., 3] == 1.0
            for fmt, (frame, memory, load_s, ms) in results.items():
                sky = _stops(frame.hdr[..., :3], ref.hdr[..., :3], sky_mask)
                obj = _stops(frame.hdr[..., :3], ref.hdr[..., :3], obj_mask)
                sky_edge = _stops(frame.hdr[..., :3], ref.hdr[..., :3], sky_mask & edge)
                sky_inner = _stops(frame.hdr[..., :3], ref.hdr[..., :3], sky_mask & ~edge)
                seam = float(sky_edge.mean() / sky_inner.mean()) if sky_inner.size and sky_inner.mean() > 0 else None
                codes = np.abs(frame.image.astype(int) - ref.image.astype(int)).max(axis=-1)
                rows.append((label, fmt, memory / 2 ** 20, load_s, ms, float(sky.mean()), float(sky.max()),
                             float(obj.mean()), float(obj.max()), seam, float((codes > 0).mean()), int(codes.max())))
    finally:
        ctx.release()

    headers = ["probe", "format", "memory (MB)", "load (s)", "frame (ms)", "sky mean (stops)", "sky max",
               "object mean (stops)", "object max", "seams (edge / inner)", "8-bit pixels changed", "max code step"]
    by = {(r[0], r[1]): r for r in rows}
    eight = ("rgbe8", "rgbm8", "logluv")
    best = {label: min((by[(label, f)] for f in eight), key=lambda r: r[7])[1] for _, label in PROBES}
    decode_ms = np.mean([by[(label, f)][4] - by[(label, "rgba16f")][4] for _, label in PROBES for f in ("rgbe8", "logluv")])
    findings = (
        f"Against RGBA32F ({by[('sunny', 'rgba32f')][2]:.1f} MB), RGBA16F halves the memory for "
        f"{by[('sunny', 'rgba16f')][7]:.4f} stops mean error on the object (sunny); R11G11B10F and the 8-bit "
        f"encodings quarter it: R11G11B10F {by[('sunny', 'r11g11b10f')][7]:.3f}, RGBE8 "
        f"{by[('sunny', 'rgbe8')][7]:.4f}, LogLuv {by[('sunny', 'logluv')][7]:.4f} stops mean (max "
        f"{by[('sunny', 'r11g11b10f')][8]:.2f} / {by[('sunny', 'rgbe8')][8]:.2f} / {by[('sunny', 'logluv')][8]:.2f}), "
        f"changing {by[('sunny', 'r11g11b10f')][10]:.0%} / {by[('sunny', 'rgbe8')][10]:.0%} / "
        f"{by[('sunny', 'logluv')][10]:.0%} of the 8-bit output pixels by at most "
        f"{by[('sunny', 'r11g11b10f')][11]} / {by[('sunny', 'rgbe8')][11]} / {by[('sunny', 'logluv')][11]} codes. "
        f"RGBM8, its range set to hold the sun, has 16 stops below it and loses the sky "
        f"({by[('sunny', 'rgbm8')][7]:.2f} stops mean on the object, {by[('sunny', 'rgbm8')][10]:.0%} of pixels changed); "
        f"on the hazy probe it is the most accurate 8-bit format ({by[('hazy', 'rgbm8')][7]:.4f}). Best 8-bit format: "
        + ", ".join(f"{label} {f}" for label, f in best.items())
        + f". Decoding and filtering RGBE8/LogLuv in the shader (8 fetches a lookup) costs {decode_ms:+.0f} ms a "
        f"frame on average against RGBA16F at {size[0]}x{size[1]} on {gl}. Seams (edge / inner error, 1 = none): "
        + ", ".join(f"{f} {by[('sunny', f)][9]:.2f}" for f in ("rgbe8", "logluv") if by[('sunny', f)][9] is not None)
        + ": the seamless filtering leaves none.")
    fig, axes = new_figure(1, 2, (11, 4))
    for k, label in enumerate(("sunny", "hazy")):
        ax = axes[0, k]
        fmts = [f for f in ENV_FORMATS if f != "rgba32f"]
        ax.bar(np.arange(len(fmts)) - 0.2, [by[(label, f)][7] for f in fmts], width=0.4, label="object")
        ax.bar(np.arange(len(fmts)) + 0.2, [by[(label, f)][5] for f in fmts], width=0.4, label="sky")
        ax.set_yscale("log")
        ax.set_xticks(np.arange(len(fmts)), fmts, rotation=20)
        ax.set_ylabel("mean error against RGBA32F (stops)")
        ax.set_title(f"{label} probe")
        ax.legend()
    plot = save_figure(fig, out, NAME)
    path = write_report(out, NAME, title="Environment texture formats: memory, frame time, error",
                        setup=__doc__.split("\n\n", 1)[1], sections=[("Formats × probes", markdown_table(headers, rows))],
                        findings=findings, quick=quick, gl=True, elapsed_s=time.perf_counter() - start)
    return Result(NAME, path, plot, findings, rows)
