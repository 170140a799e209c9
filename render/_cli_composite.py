"""``python -m render composite`` (differential rendering into a plate) and ``python -m render demo``."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path


from irradiance import InputError
from irradiance._atomic import check_destination

from . import _cli_common as common


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "composite", help="render an object into a photograph (or a view of the probe) by differential rendering",
        description="Differential rendering (Debevec 1998): the object and its shadow on a ground plane, "
                    "lit by the probe, added to a background plate in linear HDR before the post chain.")
    add_composite_arguments(p)
    common.add_post_arguments(p)
    p.add_argument("--out", help="output PNG (8-bit sRGB after the post chain); required unless --preview")
    p.add_argument("--hdr-out", help="also write the linear composite before the post chain (.exr, .hdr, .pfm)")
    p.add_argument("--background-out", help="also write the linear background plate used (.exr, .hdr, .pfm)")
    p.add_argument("--preview", action="store_true",
                   help="open the preview window on the composite (arrow keys or drag move the object) "
                        "instead of writing files")
    p.add_argument("--frames", type=int, help="with --preview: stop after N frames")
    p.add_argument("--screenshot", help="with --preview and --frames: save the last frame (PNG)")
    p.add_argument("--timings", action="store_true", help="print the time of each step")
    p.add_argument("--force", action="store_true", help="replace existing outputs")
    p.set_defaults(func=run)

    d = subparsers.add_parser(
        "demo", help="the whole pipeline on bundled data: calibrate, fit SH lighting, bake AO, composite",
        description="Calibrate the Memorial bracket, fit SH lighting to a bundled probe, bake AO for the bunny "
                    "and composite it into a view of the probe; PNGs, EXRs and report.md into --out.")
    d.add_argument("--out", required=True, type=Path, help="output folder (created; files inside it are "
                                                           "replaced only with --force)")
    d.add_argument("--quick", action="store_true", help="small sizes and few samples (for tests)")
    d.add_argument("--size", help="composite WIDTHxHEIGHT (default 640x480, --quick 160x120)")
    d.add_argument("--force", action="store_true", help="replace existing files in --out")
    d.set_defaults(func=run_demo)


def add_composite_arguments(p: argparse.ArgumentParser) -> None:
    """The scene of a composite (shared with the preview's ``--composite`` option)."""
    g = p.add_argument_group("probe and plate")
    g.add_argument("--probe", required=True, type=Path, help="light probe taken where the object stands (.hdr, .exr)")
    g.add_argument("--mapping", default="equirect",
                   help="probe mapping: equirect, angular, mirrorball, cross_vertical, cross_horizontal")
    g.add_argument("--background", type=Path, help="background plate: HDR (.exr .hdr .pfm) or LDR (.png .jpg) photo; "
                                                  "default: a view cut from the probe (--view)")
    g.add_argument("--response", type=Path, help="response.json (python -m fitting) to linearise an LDR plate "
                                                 "(default: sRGB)")
    g.add_argument("--plate-exposure", type=float, default=0.0, metavar="EV",
                   help="scale the plate by 2^EV into the probe's units")
    g.add_argument("--camera", default="30,15,2.4",
                   help="with --background: the plate's orbit camera AZ,EL,DIST around the object")
    g.add_argument("--camera-fov", type=float, default=40.0, help="with --background: vertical field of view (deg)")
    g.add_argument("--view", help="without --background: AZ,EL,FOV of the view cut from the probe "
                                  "(degrees; az 0 looks to -Z, negative elevation looks down; default 0,-20,45)")
    g.add_argument("--camera-height", type=float, default=1.5,
                   help="with --view: camera height above the plane (the object is about 1 unit tall)")
    g.add_argument("--size", help="output WIDTHxHEIGHT (default: the plate's size, or 640x480 for a view)")
    s = p.add_argument_group("object and local scene")
    s.add_argument("--mesh", type=Path, action="append",
                   help="OBJ/PLY/glTF object (default: a sphere); repeat it for several, set in a row")
    s.add_argument("--no-object", action="store_true", help="no object: the composite is the plate")
    s.add_argument("--albedo", default=None,
                   help="object's diffuse albedo: one value or R,G,B in [0, 1] (default 0.7, or the mesh's own "
                        "material where it has one and none of --albedo/--specular/--roughness is given)")
    s.add_argument("--specular", type=float, default=None, help="object's Schlick F0 in [0, 1] (default 0)")
    s.add_argument("--roughness", type=float, default=None, help="object's GGX roughness in [0, 1] (default 0.4)")
    s.add_argument("--ao", type=int, default=64, metavar="N", help="bake AO from N directions (0: no shadows)")
    s.add_argument("--prt", action="store_true", help="shadowed SH transfer (shadows follow the light)")
    s.add_argument("--sh-order", type=int, default=2, help="SH order of the diffuse lighting (0..8)")
    s.add_argument("--lighting", type=Path, default=None, metavar="LIGHT_JSON",
                   help="light the object and the plane with a fitted model (python -m fitting light --out "
                        "LIGHT_JSON) instead of the probe's SH; the plate, the sky and the reflections stay the "
                        "probe's, and the local ground and the plane bounce, which need the probe, are off")
    s.add_argument("--plane-albedo", help="ground-plane albedo (one value or R,G,B); default: fitted to the plate")
    s.add_argument("--plane-size", type=float, default=3.0, help="half size of the ground-plane proxy")
    s.add_argument("--no-local-ground", action="store_true",
                   help="objects on the plane see the probe's photographed ground below the horizon (the old model: AO baked with the ground occluding) instead of the plane's own radiance (render.ground)")
    s.add_argument("--no-sun-shadows", action="store_true",
                   help="no sun shadow map: the probe's dominant light (render.sun) stays in the diffuse SH, softly shadowed by AO only (the model before render.shadow)")
    s.add_argument("--robust", choices=("none", "huber", "trimmed"), default="huber",
                   help="plane-albedo fit: ordinary, Huber or trimmed least squares")
    s.add_argument("--supersample", type=int, default=2, metavar="K", help="antialias edges: K x K samples")
    s.add_argument("--cube-size", type=int, default=128, help="probe cube-map face size (texels)")
    s.add_argument("--cache-dir", type=Path, help="AO bake cache (default $SONDA_CACHE or ~/.cache/sonda)")


class Setup:
    """What ``add_composite_arguments`` describes, validated and loaded (no GL yet)."""

    def __init__(self, args, *, say=lambda m: None):
        from irradiance import Response, read_hdr
        from irradiance import probe as probe_module

        from .composite import CompositeScene, ProbeView, load_plate, view_camera
        from .mesh import sphere_mesh
        from .renderer import Material, RenderSettings

        # Cheap checks first, so a bad argument costs nothing.
        if not args.probe.is_file():
            raise InputError(f"--probe {args.probe}: no such file; give an HDR light probe (.hdr, .exr)")
        if args.mapping not in probe_module.MAPPINGS or args.mapping == "cube":
            raise InputError(f"--mapping {args.mapping!r}: choose equirect, angular, mirrorball, "
                             "cross_vertical or cross_horizontal")
        size = common.parse_size(args.size) if args.size else None
        if args.background is not None and args.view is not None:
            raise InputError("give --background (a photo) or --view (a view of the probe), not both")
        view = ProbeView.parse(args.view) if args.view else ProbeView(0.0, -20.0, 45.0)
        if args.background is None:
            view_camera(view, camera_height=args.camera_height)  # a view that cannot see the plane fails here
        if args.ao < 0:
            raise InputError(f"--ao {args.ao}: give a number of directions >= 0 (0: off)")
        if args.prt and args.ao == 0:
            raise InputError("--prt needs visibility samples: give --ao N with N > 0")
        if not 4 <= args.cube_size <= 4096:
            raise InputError(f"--cube-size {args.cube_size}: give a face size in 4..4096")
        self.lighting = None
        if getattr(args, "lighting", None) is not None:
            from fitting import load_lighting

            if args.prt:
                raise InputError("--prt needs the probe's SH radiance; it does not combine with --lighting")
            self.lighting = load_lighting(args.lighting)
            say(f"diffuse lighting: {self.lighting.family} from {args.lighting}")
        model = self.lighting is not None
        self.settings = RenderSettings(sh_order=args.sh_order, ao=args.ao > 0, prt=args.prt,
                                       supersample=args.supersample,
                                       local_ground=not args.no_local_ground and not model,
                                       plane_bounce=not model,
                                       sun_shadows=not getattr(args, "no_sun_shadows", False))
        # None: the mesh's own materials (when it has any: decided once the mesh is read)
        material = None if (args.albedo is None and args.specular is None and args.roughness is None) else Material(
            common.parse_albedo("0.7" if args.albedo is None else args.albedo),
            0.0 if args.specular is None else args.specular, 0.4 if args.roughness is None else args.roughness)
        plane_albedo = None
        if args.plane_albedo is not None:
            values = common.parse_floats("--plane-albedo", args.plane_albedo, (1, 3))
            plane_albedo = tuple(values * 3 if len(values) == 1 else values)
        response = Response.load(args.response) if args.response else None
        # Slow steps.
        say(f"reading probe {args.probe}")
        self.probe_image = read_hdr(args.probe)[..., :3]
        probe_module.check_image(self.probe_image, args.mapping)
        self.mapping = args.mapping
        self.plate = None
        if args.background is not None:
            say(f"reading background {args.background}")
            self.plate = load_plate(args.background, response=response, exposure_ev=args.plate_exposure)
            ph, pw = self.plate.shape[:2]
            if size is not None and size != (pw, ph):
                raise InputError(f"--size {args.size}: the plate {args.background} is {pw}x{ph}; "
                                 "leave --size out or give the plate's size")
            camera = common.camera_from_args(argparse.Namespace(camera=args.camera, fov=args.camera_fov))
            self.scene = CompositeScene(camera, (pw, ph), plane_half_size=args.plane_size,
                                        plane_albedo=plane_albedo, material=material)
        else:
            self.scene = CompositeScene.from_view(view, size or (640, 480), camera_height=args.camera_height,
                                                  plane_half_size=args.plane_size, plane_albedo=plane_albedo,
                                                  material=material)
        self.mesh = None
        if not args.no_object:
            self.mesh = (common.load_meshes(args.mesh, materials=material is None) if args.mesh
                         else sphere_mesh(0.5))
            if material is None and not (self.mesh.has_materials or self.mesh.colors is not None):
                self.scene = dataclasses.replace(self.scene, material=Material.diffuse((0.7, 0.7, 0.7)))
        self.ao = args.ao
        self.cube_size = args.cube_size
        self.cache = args.cache_dir if args.cache_dir else True
        self.robust = args.robust


def run(args) -> int:
    from PIL import Image

    from irradiance import atomic_output, write_hdr

    say = lambda m: print(m, file=sys.stderr)  # noqa: E731
    outputs = [args.out] + [p for p in (args.hdr_out, args.background_out) if p]
    if args.preview and (args.out or args.hdr_out or args.background_out):
        raise InputError("--preview writes no files: leave out --out, --hdr-out and --background-out "
                         "(use --screenshot with --frames)")
    if not args.preview:
        if not args.out:
            raise InputError("give --out composite.png (or --preview for the window)")
        if not str(args.out).lower().endswith(".png"):
            raise InputError(f"--out {args.out}: the composite is written as PNG; give a .png name")
        for path in outputs:
            check_destination(path, overwrite=args.force)
        if len(set(map(str, outputs))) != len(outputs):
            raise InputError("--out, --hdr-out and --background-out must be different files")
    if args.frames is not None and args.frames < 1:
        raise InputError(f"--frames {args.frames}: give a positive number of frames")
    if args.screenshot and not (args.preview and args.frames):
        raise InputError("--screenshot needs --preview and --frames N (the screenshot is the last frame)")
    post = common.post_from_args(args)
    setup = Setup(args, say=say)
    if args.preview:
        return _preview(setup, post, args, say)

    from .ao import AOSettings, bake_ao, ground_occludes
    from .composite import composite
    from .context import open_headless
    from .environment import Environment

    with open_headless() as ctx:
        say("loading the probe onto the GPU (cube map, prefiltered mips, SH)")
        env = Environment.from_probe(ctx, setup.probe_image, setup.mapping, cube_size=setup.cube_size)
        try:
            bake = None
            if setup.mesh is not None and setup.ao > 0:
                say(f"baking AO from {setup.ao} directions")
                bake = bake_ao(ctx, setup.mesh, AOSettings(directions=setup.ao, ground=ground_occludes(True, setup.settings.local_ground)),
                               cache=setup.cache)
            say("compositing (plane albedo, two passes, post chain)")
            result = composite(ctx, env, setup.scene, plate=setup.plate, probe_image=setup.probe_image,
                               mapping=setup.mapping, mesh=setup.mesh, bake=bake, settings=setup.settings,
                               post=post, robust=setup.robust, lighting=setup.lighting)
        finally:
            env.release()
    w, h = setup.scene.size
    if result.albedo_fit is not None:
        fit = result.albedo_fit
        print(f"plane albedo {', '.join(f'{v:.4f}' for v in fit.albedo)} (fitted, {fit.robust}, "
              f"{fit.pixels} plate pixels)")
        if not fit.physical:
            print("warning: the fitted plane albedo is outside [0, 1] (used clipped): the plate is brighter "
                  "than the probe's light allows; check --plate-exposure", file=sys.stderr)
    with atomic_output(args.out, overwrite=args.force) as tmp:
        Image.fromarray(result.image, "RGB").save(tmp, format="PNG")
    print(f"wrote {args.out} ({w}x{h})")
    if args.hdr_out:
        write_hdr(args.hdr_out, result.linear, overwrite=args.force)
        print(f"wrote {args.hdr_out} (linear composite before the post chain)")
    if args.background_out:
        write_hdr(args.background_out, result.plate, overwrite=args.force)
        print(f"wrote {args.background_out} (linear background plate)")
    if args.timings:
        for name, ms in result.timings_ms.items():
            print(f"  {name:12s} {ms:9.1f} ms")
    return 0


def _preview(setup, post, args, say) -> int:
    import dataclasses

    from .composite import preview_factory
    from .preview import run_preview

    factory = preview_factory(setup.probe_image, setup.mapping, setup.scene, mesh=setup.mesh,
                              ao_directions=setup.ao, plate=setup.plate, settings=setup.settings,
                              cube_size=setup.cube_size, cache=setup.cache, robust=setup.robust, progress=say,
                              lighting=setup.lighting)
    settings = dataclasses.replace(setup.settings, supersample=1)
    summary = run_preview(factory, size=setup.scene.size, settings=settings,
                          post=dataclasses.replace(post, adaptation=True), frames=args.frames,
                          screenshot=args.screenshot)
    print(f"{summary['frames']} frames, mean {summary['mean_frame_ms']:.1f} ms/frame")
    if args.screenshot:
        print(f"wrote {args.screenshot}")
    return 0


# --------------------------------------------------------------------------- the preview's --composite


def add_preview_composite_arguments(p: argparse.ArgumentParser) -> None:
    """The options ``python -m render preview --composite`` needs beyond the preview's own scene options
    (``--probe --mapping --mesh --albedo --ao --prt --camera --fov --size …`` keep their meaning)."""
    g = p.add_argument_group("composite (--composite)")
    g.add_argument("--composite", action="store_true",
                   help="show the object composited into a view of the probe (or --background) by differential "
                        "rendering; arrow keys or a left-button drag move it on the plane")
    g.add_argument("--background", type=Path, help="with --composite: a photo taken with --camera/--fov")
    g.add_argument("--response", type=Path, help="with --composite: response.json linearising an LDR --background")
    g.add_argument("--plate-exposure", type=float, default=0.0, metavar="EV", help="scale the plate by 2^EV")
    g.add_argument("--view", help="with --composite: AZ,EL,FOV of the view cut from the probe (default 0,-20,45)")
    g.add_argument("--camera-height", type=float, default=1.5, help="with --view: camera height above the plane")
    g.add_argument("--robust", choices=("none", "huber", "trimmed"), default="huber",
                   help="with --composite: the plane-albedo fit")
    g.add_argument("--composite-plane-albedo", metavar="RGB",
                   help="with --composite: the plane albedo (default: fitted to the plate)")


def composite_preview_factory(args, *, progress=lambda m: None):
    """From the preview's parsed arguments (with :func:`add_preview_composite_arguments`): ``(factory,
    size, settings)`` for :func:`render.preview.run_preview`; the factory returns the
    :class:`render.composite.CompositePreview` stand-in and the environment to release."""
    from .composite import preview_factory

    mirror = getattr(args, "material", "custom") == "mirror"
    namespace = argparse.Namespace(
        probe=args.probe, mapping=args.mapping, size=None if args.background else args.size,
        background=args.background, response=args.response, plate_exposure=args.plate_exposure,
        view=args.view, camera_height=args.camera_height, camera=args.camera, camera_fov=args.fov,
        mesh=args.mesh, no_object=False, albedo="0" if mirror else args.albedo,
        specular=1.0 if mirror else (0.0 if args.material == "diffuse" else args.specular),
        roughness=0.0 if mirror else args.roughness, ao=args.ao, prt=args.prt, sh_order=args.sh_order,
        plane_albedo=args.composite_plane_albedo, plane_size=3.0, robust=args.robust, supersample=1,
        cube_size=args.cube_size, cache_dir=args.cache_dir,
        no_local_ground=getattr(args, "no_local_ground", False),
        no_sun_shadows=getattr(args, "no_sun_shadows", False), lighting=getattr(args, "lighting", None))
    setup = Setup(namespace, say=progress)
    factory = preview_factory(setup.probe_image, setup.mapping, setup.scene, mesh=setup.mesh,
                              ao_directions=setup.ao, plate=setup.plate, settings=setup.settings,
                              cube_size=setup.cube_size, cache=setup.cache, robust=setup.robust,
                              progress=progress, lighting=setup.lighting)
    return factory, setup.scene.size, setup.settings


def run_demo(args) -> int:
    from .demo import run_demo as demo

    size = common.parse_size(args.size) if args.size else None
    demo(args.out, quick=args.quick, size=size, overwrite=args.force,
         progress=lambda m: print(m, file=sys.stderr, flush=True))
    return 0
