"""Arguments and scene set-up shared by the render subcommands (still, preview; composite later)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path


from irradiance import InputError


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(f"--size {text!r}: give WIDTHxHEIGHT, e.g. 640x480") from None
    if not (1 <= w <= 16384 and 1 <= h <= 16384):
        raise InputError(f"--size {text!r}: width and height must be in 1..16384")
    return w, h


def parse_floats(name: str, text: str, count: int | tuple[int, ...]) -> tuple[float, ...]:
    counts = (count,) if isinstance(count, int) else count
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"{name} {text!r}: give {' or '.join(map(str, counts))} comma-separated numbers") from None
    if len(values) not in counts or not all(math.isfinite(v) for v in values):
        raise InputError(f"{name} {text!r}: give {' or '.join(map(str, counts))} finite comma-separated numbers")
    return values


def parse_albedo(text: str) -> tuple[float, float, float]:
    values = parse_floats("--albedo", text, (1, 3))
    rgb = values * 3 if len(values) == 1 else values
    if not all(0.0 <= v <= 1.0 for v in rgb):
        raise InputError(f"--albedo {text!r}: reflectances must be in [0, 1]")
    return rgb  # type: ignore[return-value]


def parse_light(text: str):
    """``directional:X,Y,Z:R,G,B`` or ``point:X,Y,Z:R,G,B``."""
    from .renderer import Light

    parts = text.split(":")
    if len(parts) != 3 or parts[0] not in ("directional", "point"):
        raise InputError(f"--light {text!r}: give directional:X,Y,Z:R,G,B or point:X,Y,Z:R,G,B")
    return Light(parts[0], parse_floats("--light", parts[1], 3), parse_floats("--light", parts[2], 3))


def add_scene_arguments(p: argparse.ArgumentParser) -> None:
    """Probe, mesh, material, lighting and camera options (shared by still and preview)."""
    g = p.add_argument_group("scene")
    g.add_argument("--probe", required=True, type=Path, help="light probe (.hdr, .exr, .pfm, .tif)")
    g.add_argument("--mapping", default="equirect",
                   help="probe mapping: equirect, angular, mirrorball, cross_vertical, cross_horizontal")
    g.add_argument("--mesh", type=Path, action="append",
                   help="OBJ/PLY/glTF mesh (default: a sphere); repeat it for several objects, set in a row "
                        "on the plane, each shadowing the others")
    g.add_argument("--material", choices=("file", "custom", "diffuse", "mirror"), default="file",
                   help="file (default): the mesh's own materials and vertex colours (OBJ's MTL, glTF's PBR "
                        "material, PLY colours), or the flags below where it has none or where one is given; "
                        "diffuse: Lambertian (specular 0); mirror: F0 = 1, roughness 0; custom: the flags below")
    g.add_argument("--albedo", default=None,
                   help="diffuse albedo: one value or R,G,B in [0, 1] (default 0.5); overrides the mesh's material")
    g.add_argument("--specular", type=float, default=None,
                   help="Schlick F0 in [0, 1] (default 0: no specular lobe); overrides the mesh's material")
    g.add_argument("--roughness", type=float, default=None,
                   help="GGX roughness in [0, 1] (default 0.4); overrides the mesh's material")
    g.add_argument("--ao", type=int, default=64, metavar="N",
                   help="bake ambient occlusion from N directions (0: off)")
    g.add_argument("--prt", action="store_true", help="shadowed SH transfer (order 2) instead of AO")
    g.add_argument("--no-bent-normals", action="store_true",
                   help="look SH irradiance up along the surface normal instead of the AO bake's bent normal "
                        "(the model before bent normals became the default)")
    g.add_argument("--sh-order", type=int, default=2, help="SH order of the diffuse lighting (0..8)")
    g.add_argument("--lighting", type=Path, default=None, metavar="LIGHT_JSON",
                   help="a light.json from 'python -m fitting light' (any --family): its model lights the diffuse "
                        "terms instead of the probe's own SH (the probe still gives the sky and the reflections; "
                        "the model holds the sun, so no sun shadow map, local ground, PRT or plane bounce)")
    g.add_argument("--no-plane", action="store_true", help="no ground plane")
    g.add_argument("--plane-albedo", default="0.5", help="ground plane albedo (one value or R,G,B)")
    g.add_argument("--no-local-ground", action="store_true",
                   help="objects on the plane see the probe's photographed ground below the horizon (the old model: AO baked with the ground occluding) instead of the plane's own radiance (render.ground)")
    g.add_argument("--no-sun-shadows", action="store_true",
                   help="no sun shadow map: the probe's dominant light (render.sun) stays in the diffuse SH, softly shadowed by AO only (the model before render.shadow)")
    g.add_argument("--no-plane-bounce", action="store_true",
                   help="the plane does not get the light the object bounces onto it (RenderSettings.plane_bounce)")
    g.add_argument("--no-ibl", action="store_true", help="no image-based lighting (analytic lights only)")
    g.add_argument("--light", action="append", default=[], type=str, metavar="KIND:X,Y,Z:R,G,B",
                   help="analytic light (Blinn-Phong), repeatable: directional:0.3,1,0.5:3,3,3")
    g.add_argument("--dynamic-env", action="store_true",
                   help="re-render the object's reflections from its centre (plane and other objects)")
    g.add_argument("--cube-size", type=int, default=128, help="probe cube-map face size (texels)")
    g.add_argument("--env-format", default="rgba16f",
                   choices=("rgba32f", "rgba16f", "r11g11b10f", "rgbe8", "rgbm8", "logluv"),
                   help="how the sky and the prefiltered reflections are stored on the GPU: float, or encoded in "
                        "8-bit RGBA and decoded (then filtered) in the shaders (render.environment; "
                        "experiments/results/texture_formats.md measures the trade)")
    g.add_argument("--env-scale", type=float, default=1.0, help="multiply the probe's radiance")
    g.add_argument("--camera", default="30,15,2.4", help="orbit camera AZ,EL,DIST (degrees, degrees, units)")
    g.add_argument("--fov", type=float, default=40.0, help="vertical field of view (degrees)")
    g.add_argument("--cache-dir", type=Path, help="AO bake cache (default $SONDA_CACHE or ~/.cache/sonda)")


def add_post_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("post chain")
    g.add_argument("--no-glare", action="store_true", help="switch the glare (bloom) stage off")
    g.add_argument("--no-tonemap", action="store_true", help="no Reinhard tone map: clamp(2^EV · L)")
    g.add_argument("--exposure", type=float, default=0.0, metavar="EV", help="exposure in EV (stops)")
    g.add_argument("--key", type=float, default=0.18, help="Reinhard key a")
    g.add_argument("--white", type=float, default=4.0, help="Reinhard L_white (exposed units)")


#: the material flags' values where neither they nor the mesh say otherwise
DEFAULT_ALBEDO, DEFAULT_SPECULAR, DEFAULT_ROUGHNESS = "0.5", 0.0, 0.4


def material_from_args(args):
    """The material the flags ask for, or None: draw the mesh's own (``--material file`` and none of
    ``--albedo/--specular/--roughness`` given; a mesh without materials then gets the flags' defaults)."""
    from .renderer import Material

    albedo = getattr(args, "albedo", None)
    specular = getattr(args, "specular", None)
    roughness = getattr(args, "roughness", None)
    if args.material == "mirror":
        return Material.mirror()
    if args.material == "file" and albedo is None and specular is None and roughness is None:
        return None
    albedo = parse_albedo(DEFAULT_ALBEDO if albedo is None else albedo)
    if args.material == "diffuse":
        return Material.diffuse(albedo)
    return Material(albedo, DEFAULT_SPECULAR if specular is None else specular,
                    DEFAULT_ROUGHNESS if roughness is None else roughness)


def settings_from_args(args, **overrides):
    from .renderer import RenderSettings

    lights = tuple(parse_light(t) for t in args.light)
    kw = dict(sh_order=args.sh_order, ao=args.ao > 0, bent_normals=not args.no_bent_normals, prt=args.prt,
              ibl=not args.no_ibl, lights=lights, dynamic_env=args.dynamic_env, env_scale=args.env_scale,
              local_ground=not args.no_local_ground, sun_shadows=not getattr(args, "no_sun_shadows", False),
              plane_bounce=not getattr(args, "no_plane_bounce", False))
    kw.update(overrides)
    return RenderSettings(**kw)


def post_from_args(args, **overrides):
    from .post import PostSettings

    kw = dict(exposure_ev=args.exposure, tonemap=not args.no_tonemap, glare=not args.no_glare,
              key=args.key, white=args.white)
    kw.update(overrides)
    return PostSettings(**kw)


def camera_from_args(args):
    from .mesh import OrbitCamera

    az, el, dist = parse_floats("--camera", args.camera, 3)
    if dist <= 0:
        raise InputError(f"--camera {args.camera!r}: the distance must be positive")
    if not 1.0 <= args.fov <= 170.0:
        raise InputError(f"--fov {args.fov}: give a field of view in 1..170 degrees")
    return OrbitCamera(azimuth=az, elevation=el, distance=dist, fov=args.fov)


def load_meshes(paths, *, materials: bool = True):
    """The ``--mesh`` files (one or several, each normalised to a unit box on the ground) as one mesh:
    several are set in a row along x (:func:`render.mesh.combine_meshes`)."""
    from .mesh import combine_meshes, load_mesh

    paths = [paths] if isinstance(paths, (str, Path)) else list(paths)
    return combine_meshes([load_mesh(p, materials=materials) for p in paths])


def build_scene(ctx, args, *, progress=None):
    """Load the probe and mesh, bake AO, and return ``(renderer, environment)`` ready to render."""
    from irradiance import read_hdr

    from .ao import AOSettings, bake_ao, ground_occludes
    from .environment import Environment
    from .mesh import sphere_mesh
    from .renderer import Renderer

    say = progress or (lambda msg: None)
    if not args.probe.is_file():
        raise InputError(f"--probe {args.probe}: no such file; give an HDR light probe (.hdr, .exr)")
    from irradiance import probe as probe_mappings

    if args.mapping not in probe_mappings.MAPPINGS:
        raise InputError(f"--mapping {args.mapping!r}: unknown mapping; use one of "
                         f"{', '.join(probe_mappings.MAPPINGS)}")
    if not 4 <= args.cube_size <= 4096:
        raise InputError(f"--cube-size {args.cube_size}: give a face size in 4..4096")
    if args.ao < 0:
        raise InputError(f"--ao {args.ao}: give a number of directions >= 0 (0: off)")
    if args.prt and args.ao == 0:
        raise InputError("--prt needs visibility samples: give --ao N with N > 0")
    material = material_from_args(args)
    settings_from_args(args)  # validate before the slow steps
    lighting = None
    if getattr(args, "lighting", None) is not None:
        from fitting import load_lighting

        lighting = load_lighting(args.lighting)
        if args.prt:
            raise InputError("--prt needs the probe's SH radiance; it does not combine with --lighting")
    say(f"reading probe {args.probe}")
    image = read_hdr(args.probe)[..., :3]
    mesh = load_meshes(args.mesh, materials=material is None) if args.mesh else sphere_mesh(0.5)
    if material is None and not (mesh.has_materials or mesh.colors is not None):
        material = material_from_args(argparse.Namespace(material="custom", albedo=None, specular=None,
                                                         roughness=None))
    if material is not None:
        say(f"material: albedo {', '.join(f'{v:g}' for v in material.albedo)}, specular {material.specular:g}, "
            f"roughness {material.roughness:g}")
    else:
        say(f"materials from {mesh.name}: " + ", ".join(p.material.name for p in mesh.parts if p.material)
            if mesh.parts else f"vertex colours from {mesh.name}")
    say("loading the probe onto the GPU (cube map, prefiltered mips, SH)")
    env = Environment.from_probe(ctx, image, args.mapping, cube_size=args.cube_size,
                                 env_format=getattr(args, "env_format", "rgba16f"))
    renderer = Renderer(ctx, env)
    if lighting is not None:
        say(f"diffuse lighting: {lighting.family} from {args.lighting}")
        try:
            renderer.set_diffuse_lighting(lighting)
        except Exception:
            renderer.release()
            env.release()
            raise
    bake = None
    if args.ao > 0:
        say(f"baking AO from {args.ao} directions")
        cache = args.cache_dir if args.cache_dir else True
        # a fitted model has no ground-aware SH: the bake then has the ground occluding, as without local ground
        ground = ground_occludes(plane=not args.no_plane, local_ground=not args.no_local_ground and lighting is None)
        bake = bake_ao(ctx, mesh, AOSettings(directions=args.ao, ground=ground), cache=cache)
    renderer.add_object(mesh, material, ao=bake)
    if not args.no_plane:
        renderer.set_plane(3.0, parse_albedo(args.plane_albedo), ao=bake)
    return renderer, env
