"""Materials from mesh files against Mitsuba 3: a textured glTF and metallic-roughness spheres.

Scenes, no ground plane (so that what differs is the material and the lighting model, not the local
scene), under quarry_01 (its sun drawn as a disk light with a soft shadow) and pedestrian_overpass
(hazy), 256 × 256 pixels (128 × 128 with ``--quick``):

* **textured**: the Khronos glTF sample BoxTextured (``data/meshes/gltf``, its base-colour texture on
  every face; metallic 0), seen from a corner so that three faces show, drawn Lambertian (its F0 set
  from glTF's 0.04 to 0, so that both renderers draw the same BSDF: Mitsuba's ``diffuse`` with the
  texture); and the same box with one constant colour, the texture's mean, to tell the texture's own
  error from the lighting model's;
* **metal-rough**: a sphere as gold metal (base (1.0, 0.78, 0.34), metallic 1) at roughness 0.2 and 0.6,
  and as a dielectric (base 0.6, metallic 0, roughness 0.4).

Mitsuba: ``path`` with ``max_depth`` 3 (a convex object: no interreflection), the same camera, the
probe as its ``envmap``; the box's base colour a ``bitmap`` texture of the same linear texels
(bilinear, repeat), its uvs flipped to Mitsuba's (v down); the spheres' BSDF Mitsuba's ``principled``
(base_color, metallic, roughness, specular = 0.5 so F0 = 0.04; the renderer's split-sum GGX is the
same microfacet model, evaluated with a prefiltered environment and a BRDF table). sonda: the
renderer's default shading (SH order 2, the sun as a light, GGX split sum), AO off (nothing occludes a
convex object with no plane). Error: the mean relative error of the RGB sum per pixel on the object's
pixels (eroded by one pixel), and its mean signed value (negative: too dark).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from . import _mitsuba_scene as ms
from ._common import Result, Skip, gl_context_or_skip, log_progress, markdown_table, new_figure, save_figure, write_report

NAME = "materials"
PROBES = ("quarry_01_1k", "pedestrian_overpass_1k")


def _mitsuba_mesh(mi, mesh, bsdf, uvs=None):
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    shape = mi.Mesh(mesh.name, mesh.vertex_count, int(mesh.faces.shape[0]), props=props,
                    has_vertex_normals=True, has_vertex_texcoords=uvs is not None)
    params = mi.traverse(shape)
    params["vertex_positions"] = np.ascontiguousarray(mesh.positions, np.float32).ravel()
    params["vertex_normals"] = np.ascontiguousarray(mesh.normals, np.float32).ravel()
    params["faces"] = np.ascontiguousarray(mesh.faces, np.uint32).ravel()
    if uvs is not None:
        params["vertex_texcoords"] = np.ascontiguousarray(np.c_[uvs[:, 0], 1.0 - uvs[:, 1]], np.float32).ravel()
    params.update()
    return shape


def _mitsuba(mi, probe, camera, size, shape, spp, seed=0):
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 3, "hide_emitters": False},
        "sensor": ms.sensor_dict(mi, camera, size, spp=spp, seed=seed),
        "env": {"type": "envmap", "bitmap": mi.Bitmap(np.ascontiguousarray(probe, np.float32))},
        "object": shape})
    return np.array(mi.render(scene, spp=spp, seed=seed), np.float32)[..., :3]


def run(out: Path, *, quick: bool = False) -> Result:
    start = time.perf_counter()
    mi = ms.import_mitsuba()
    if mi is None:
        raise Skip("Mitsuba 3 is not installed (pip install -e '.[experiments]')")
    import irradiance
    from irradiance import read_hdr
    from render import Environment, Material, OrbitCamera, Renderer, RenderSettings, load_mesh, sphere_mesh

    size = (128, 128) if quick else (256, 256)
    spp = 64 if quick else 512
    import dataclasses

    box = load_mesh(irradiance.sample_data("meshes", "gltf", "BoxTextured.gltf"))
    texture = box.parts[0].material.base_color_texture
    box = dataclasses.replace(box, parts=(dataclasses.replace(box.parts[0], material=box.parts[0].material.replace(
        specular=0.0)),))
    mean_colour = tuple(float(v) for v in texture.mean())
    sphere = sphere_mesh(0.5, subdivisions=5)
    cam_box = OrbitCamera(azimuth=35.0, elevation=25.0, distance=2.6, fov=40.0, target=(0.0, 0.5, 0.0))
    cam_sphere = OrbitCamera(azimuth=20.0, elevation=10.0, distance=2.2, fov=40.0, target=(0.0, 0.5, 0.0))
    gold = (1.0, 0.78, 0.34)
    cases = [
        ("textured box", box, None, cam_box,
         {"type": "diffuse", "reflectance": {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(
             texture.pixels[::-1], np.float32)), "raw": True, "filter_type": "bilinear", "wrap_mode": "repeat"}},
         box.uvs),
        ("box, texture's mean colour", box.without_materials(), Material(mean_colour, 0.0, 1.0), cam_box,
         {"type": "diffuse", "reflectance": {"type": "rgb", "value": list(mean_colour)}}, None),
        ("gold, roughness 0.2", sphere, Material(gold, 0.04, 0.2, metallic=1.0), cam_sphere,
         {"type": "principled", "base_color": {"type": "rgb", "value": list(gold)}, "metallic": 1.0,
          "roughness": 0.2, "specular": 0.5}, None),
        ("gold, roughness 0.6", sphere, Material(gold, 0.04, 0.6, metallic=1.0), cam_sphere,
         {"type": "principled", "base_color": {"type": "rgb", "value": list(gold)}, "metallic": 1.0,
          "roughness": 0.6, "specular": 0.5}, None),
        ("dielectric 0.6, roughness 0.4", sphere, Material((0.6, 0.6, 0.6), 0.04, 0.4), cam_sphere,
         {"type": "principled", "base_color": {"type": "rgb", "value": [0.6, 0.6, 0.6]}, "metallic": 0.0,
          "roughness": 0.4, "specular": 0.5}, None),
    ]
    rows, examples = [], {}
    ctx = gl_context_or_skip()
    try:
        for probe_name in PROBES:
            probe = read_hdr(irradiance.sample_data("equirect", probe_name + ".hdr"))[..., :3]
            with Environment.from_probe(ctx, probe, "equirect", cube_size=128) as env:
                for label, mesh, material, camera, bsdf, uvs in cases:
                    with Renderer(ctx, env, timer=None) as r:
                        r.add_object(mesh, material)
                        t0 = time.perf_counter()
                        hdr = r.render_hdr(camera, size, RenderSettings(ao=False, supersample=2))
                        sonda_s = time.perf_counter() - t0
                    t0 = time.perf_counter()
                    ref = _mitsuba(mi, probe, camera, size, _mitsuba_mesh(mi, mesh, bsdf, uvs), spp)
                    mitsuba_s = time.perf_counter() - t0
                    mask = ms.erode(hdr[..., 3] >= 0.999, 1)
                    mre, signed = ms.relative_error(hdr, ref, mask)
                    rows.append((probe_name.replace("_1k", ""), label, mre, signed, int(mask.sum()), sonda_s, mitsuba_s))
                    examples[(probe_name, label)] = (hdr[..., :3], ref)
                    log_progress(NAME, f"{probe_name} {label}: {mre:.4f} (Mitsuba {mitsuba_s:.1f} s)")
    finally:
        ctx.release()

    by = {(r[0], r[1]): r for r in rows}
    q, h = "quarry_01", "pedestrian_overpass"
    findings = (
        f"The textured glTF box is {by[(q, 'textured box')][2]:.1%} (sunny) and {by[(h, 'textured box')][2]:.1%} (hazy) "
        f"from Mitsuba, against {by[(q, 'box, texture' + chr(39) + 's mean colour')][2]:.1%} and "
        f"{by[(h, 'box, texture' + chr(39) + 's mean colour')][2]:.1%} for the same box in one colour: the texture "
        f"path adds {by[(q, 'textured box')][2] - by[(q, 'box, texture' + chr(39) + 's mean colour')][2]:+.1%} "
        f"(sunny). Metallic-roughness spheres: gold at roughness 0.2 {by[(q, 'gold, roughness 0.2')][2]:.1%} / "
        f"{by[(h, 'gold, roughness 0.2')][2]:.1%}, at 0.6 {by[(q, 'gold, roughness 0.6')][2]:.1%} / "
        f"{by[(h, 'gold, roughness 0.6')][2]:.1%}, the dielectric {by[(q, 'dielectric 0.6, roughness 0.4')][2]:.1%} / "
        f"{by[(h, 'dielectric 0.6, roughness 0.4')][2]:.1%} (sunny / hazy).")
    fig, axes = new_figure(2, 3, (12, 7))
    for k, (key, title) in enumerate(((q, "textured box"), (q, "gold, roughness 0.2"), (h, "gold, roughness 0.6"))):
        sonda, ref = examples[(key + "_1k", title)]
        for row, (img, who) in enumerate(((sonda, "sonda"), (ref, "Mitsuba"))):
            ax = axes[row, k]
            ax.imshow(np.clip(img / (np.percentile(ref, 99) + 1e-6), 0, 1) ** (1 / 2.2))
            ax.set_title(f"{who}: {title} ({key})", fontsize=9)
            ax.axis("off")
    plot = save_figure(fig, out, NAME)
    headers = ["probe", "scene", "mean relative error", "mean signed", "pixels", "sonda (s)", "Mitsuba (s)"]
    path = write_report(out, NAME, title="Materials from mesh files against Mitsuba 3",
                        setup=__doc__.split("\n\n", 1)[1], sections=[("Scenes × probes", markdown_table(headers, rows))],
                        findings=findings, quick=quick, gl=True, elapsed_s=time.perf_counter() - start)
    return Result(NAME, path, plot, findings, rows)
