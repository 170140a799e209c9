"""The white furnace for every combination of render settings, and through still, preview and composite.

Under a uniform environment of radiance 1 a diffuse convex object with no ground reads its albedo
exactly (ρ/π · E, E = π: nothing occludes it); on a white plane of albedo 1 under the same sky nothing
can exceed radiance 1 (every surface sees at most radiance 1 over its hemisphere and reflects at most
all of it), the object no more than its albedo. The bug this holds: ``still --no-plane`` with AO baked
the absent ground in and rendered the sphere at 0.31 instead of 0.5.
"""

from __future__ import annotations

import itertools
import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from _gl import gl_context, gl_module_context  # noqa: F401  (fixtures)
from test_render_cli import _exr, uniform_probe  # noqa: F401  (a white probe of radiance 1, EXR reader)
from render import Environment, Material, OrbitCamera, Renderer, RenderSettings, sphere_mesh
from render.ao import AOSettings, bake_ao, ground_occludes

pytestmark = pytest.mark.gl

F16_REL = 2.0 ** -10  # the RGBA16F target's relative spacing just below 1
# PRT's order-2 transfer is a quadrature over the bake's directions: for an unoccluded vertex it
# integrates max(n·ω, 0) to π within this (128 directions; measured 0.6 %)
PRT_REL = 0.02
ALBEDO = 0.5
SIZE = (64, 64)
CAMERA = OrbitCamera(azimuth=25.0, elevation=20.0, distance=3.0, fov=40.0, target=(0.0, 0.5, 0.0))
SWITCHES = ("local_ground", "bent_normals", "prt", "sun_shadows", "plane_bounce", "dynamic_env")


@pytest.fixture(scope="module")
def sphere_bakes(gl_module_context):
    mesh = sphere_mesh(0.5, subdivisions=4, centre=(0.0, 0.5, 0.0))  # resting on y = 0
    s = dict(directions=128, resolution=128, plane_resolution=32)
    return mesh, {g: bake_ao(gl_module_context, mesh, AOSettings(ground=g, **s), cache=False)
                  for g in (False, True)}


def test_ground_occludes_only_in_the_old_model_with_a_plane():
    assert ground_occludes(plane=True, local_ground=False)
    assert not ground_occludes(plane=True, local_ground=True)
    assert not ground_occludes(plane=False, local_ground=False)  # the bug: no plane, no ground in the bake
    assert not ground_occludes(plane=False, local_ground=True)


@pytest.mark.parametrize("plane", [False, True], ids=["no-plane", "white-plane"])
@pytest.mark.parametrize("sh_order", [2, 4])
def test_white_furnace_for_every_switch(gl_context, sphere_bakes, plane, sh_order):
    mesh, bakes = sphere_bakes
    failures = []
    with Environment.uniform(gl_context, (1.0, 1.0, 1.0)) as env, Renderer(gl_context, env, timer=None) as r:
        obj = r.add_object(mesh, Material.diffuse(ALBEDO))
        if plane:
            r.set_plane(3.0, 1.0)
        for values in itertools.product((False, True), repeat=len(SWITCHES)):
            settings = RenderSettings(sh_order=sh_order, dynamic_env_size=16, shadow_resolution=256,
                                      **dict(zip(SWITCHES, values)))
            bake = bakes[ground_occludes(plane, settings.local_ground)]  # what the CLIs bake
            obj.set_ao(bake)
            if plane:
                r.plane.set_ao(bake)
            hdr = r.render_hdr(CAMERA, SIZE, settings)
            inside = hdr[..., 3] == 1.0
            rgb = hdr[..., :3]
            label = ", ".join(f"{k}={v}" for k, v in zip(SWITCHES, values))
            rel = PRT_REL if settings.prt else F16_REL
            if inside.sum() < 0.1 * inside.size:
                failures.append(f"{label}: the object covers {inside.sum()} pixels")
                continue
            if not np.all(np.isfinite(rgb)):
                failures.append(f"{label}: non-finite pixels")
            elif not plane:
                err = np.abs(rgb[inside] / ALBEDO - 1.0).max()
                if err > rel:
                    failures.append(f"{label}: the object reads {rgb[inside].min():.4f}..{rgb[inside].max():.4f}, "
                                    f"not its albedo {ALBEDO}")
                if not np.allclose(rgb[hdr[..., 3] == 0.0], 1.0, rtol=F16_REL):
                    failures.append(f"{label}: the sky is not 1")
            else:
                top = rgb.max()
                if top > 1.0 + F16_REL:
                    failures.append(f"{label}: a pixel reaches {top:.4f} > 1 on a white plane under a white sky")
                if rgb[inside].max() > ALBEDO * (1 + rel):
                    failures.append(f"{label}: the object reaches {rgb[inside].max():.4f} > its albedo")
                # the top rows are the plane far away, towards the horizon: it sees the whole sky, 1
                far = rgb[:4].reshape(-1, 3)
                if not np.allclose(far, 1.0, rtol=2 * F16_REL):
                    failures.append(f"{label}: the open plane reads {far.min():.4f}, not 1")
    assert not failures, f"{len(failures)} of {2 ** len(SWITCHES)} combinations:\n" + "\n".join(failures)


# --------------------------------------------------------------------------- through the CLIs

@pytest.mark.parametrize("extra", [[], ["--prt"], ["--no-bent-normals"], ["--no-local-ground"]])
def test_still_no_plane_with_ao_reads_the_albedo(tmp_path, uniform_probe, capsys, extra):
    from render.cli import main

    hdr = tmp_path / "f.exr"
    code = main(["still", "--probe", str(uniform_probe), "--albedo", "0.5", "--specular", "0", "--no-plane",
                 "--ao", "64", "--size", "64x64", "--supersample", "1", "--cube-size", "16",
                 "--cache-dir", str(tmp_path / "cache"), "--out", str(tmp_path / "f.png"), "--hdr-out", str(hdr),
                 *extra])
    assert code == 0, capsys.readouterr().err
    linear = _exr(hdr)
    sky = np.isclose(linear, 1.0, rtol=1e-3).all(axis=-1)
    sphere = linear[~sky]
    assert sphere.shape[0] > 500
    # the bug read a median of 0.31, darkening towards the bottom
    np.testing.assert_allclose(np.median(sphere, axis=0), 0.5, rtol=2e-3)
    # (the outline's pixels blend with the sky; the sphere's bottom rows are interior)
    bottom = linear[40:44, 28:36]
    np.testing.assert_allclose(bottom, 0.5, rtol=PRT_REL if "--prt" in extra else 2e-3)


def test_still_white_plane_never_exceeds_one(tmp_path, uniform_probe, capsys):
    from render.cli import main

    hdr = tmp_path / "f.exr"
    code = main(["still", "--probe", str(uniform_probe), "--albedo", "0.5", "--specular", "0", "--plane-albedo", "1",
                 "--ao", "64", "--size", "64x48", "--supersample", "1", "--cube-size", "16",
                 "--cache-dir", str(tmp_path / "cache"), "--out", str(tmp_path / "f.png"), "--hdr-out", str(hdr)])
    assert code == 0, capsys.readouterr().err
    linear = _exr(hdr)
    assert linear.max() <= 1.0 + F16_REL
    assert linear.min() < 0.9  # the contact shadow is in view (the check above is not vacuous)


def test_composite_white_furnace_never_exceeds_the_plate(tmp_path, uniform_probe, capsys):
    from render.cli import main

    hdr = tmp_path / "c.exr"
    code = main(["composite", "--probe", str(uniform_probe), "--view", "0,-20,60", "--size", "64x48",
                 "--albedo", "0.5", "--plane-albedo", "1", "--ao", "32", "--cube-size", "16", "--supersample", "1",
                 "--cache-dir", str(tmp_path / "cache"), "--out", str(tmp_path / "c.png"), "--hdr-out", str(hdr)])
    assert code == 0, capsys.readouterr().err
    linear = _exr(hdr)
    # the plate is 1 everywhere; adding the object (albedo 0.5) and its shadow can only darken it
    assert linear.max() <= 1.0 + F16_REL
    assert (linear < 0.6).all(axis=-1).sum() > 20  # the object is in the frame
    assert np.isclose(linear[0], 1.0, rtol=F16_REL).all()  # the sky above is the plate's


def test_preview_white_furnace_under_xvfb(tmp_path, uniform_probe):
    xvfb_run = shutil.which("xvfb-run")
    assert xvfb_run, "the preview test needs Xvfb: apt-get install xvfb (Debian package 'xvfb')"
    shot = tmp_path / "shot.png"
    cmd = [xvfb_run, "-a", "-s", "-screen 0 640x480x24", sys.executable, "-m", "render", "preview",
           "--probe", str(uniform_probe), "--size", "96x96", "--ao", "32", "--no-plane", "--albedo", "0.5",
           "--specular", "0", "--no-glare", "--no-tonemap", "--exposure", "0", "--cube-size", "16",
           "--frames", "2", "--screenshot", str(shot), "--no-panel"]  # the scene's pixels, not the panel's
    env = dict(os.environ, SONDA_CACHE=str(tmp_path / "cache"))
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert result.returncode == 0, result.stderr[-2000:]
    image = cv2.imread(str(shot)).astype(int)
    # linear 0.5 through the sRGB transfer: 0.7354 → code 188 (the bug gave 0.31 → 150 and a dark bottom)
    interior = image[36:62, 38:58]
    assert np.abs(interior - 188).max() <= 1, interior.min()
    assert np.abs(image[90, 48] - 255).max() <= 1  # the sky below the sphere: 1 → 255
