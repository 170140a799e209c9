"""``python -m render``: still (headless) and preview (under Xvfb), outputs read back by other libraries."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import OpenEXR
import pytest

from irradiance import write_hdr
from render.cli import main

pytestmark = pytest.mark.gl


@pytest.fixture
def uniform_probe(tmp_path):
    path = tmp_path / "uniform.hdr"
    write_hdr(path, np.ones((32, 64, 3), np.float32))  # RGBE holds 1.0 exactly
    return path


def _exr(path):
    with OpenEXR.File(str(path)) as f:
        channels = f.channels()
        if "RGB" in channels:
            return np.asarray(channels["RGB"].pixels, np.float32)
        return np.stack([np.asarray(channels[c].pixels, np.float32) for c in "RGB"], -1)


def test_still_white_furnace_through_the_cli(tmp_path, uniform_probe, capsys):
    out, hdr = tmp_path / "furnace.png", tmp_path / "furnace.exr"
    code = main(["still", "--probe", str(uniform_probe), "--material", "diffuse", "--albedo", "0.5",
                 "--ao", "0", "--no-plane", "--size", "64x48", "--supersample", "1", "--camera", "0,0,3",
                 "--cube-size", "16", "--out", str(out), "--hdr-out", str(hdr)])
    assert code == 0
    assert "wrote" in capsys.readouterr().out
    png = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert png.shape == (48, 64, 3) and png.dtype == np.uint8
    linear = _exr(hdr)
    assert linear.shape == (48, 64, 3)
    centre, corner = linear[24, 32], linear[0, 0]
    np.testing.assert_allclose(centre, 0.5, rtol=1e-3)  # float16 target, see test_render_shading
    np.testing.assert_allclose(corner, 1.0, rtol=1e-3)


def test_still_is_deterministic_and_needs_force(tmp_path, data_dir, capsys):
    probe = data_dir / "probes" / "uffizi.hdr"
    mesh = data_dir / "meshes" / "bunny.obj"
    args = ["still", "--probe", str(probe), "--mesh", str(mesh), "--size", "80x60", "--ao", "16",
            "--specular", "0.04", "--roughness", "0.3", "--cube-size", "32", "--cache-dir", str(tmp_path / "c")]
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    assert main([*args, "--out", str(a)]) == 0
    assert main([*args, "--out", str(b)]) == 0
    np.testing.assert_array_equal(cv2.imread(str(a)), cv2.imread(str(b)))
    capsys.readouterr()
    assert main([*args, "--out", str(a)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main([*args, "--out", str(a), "--force", "--no-glare", "--exposure", "1"]) == 0
    assert not np.array_equal(cv2.imread(str(a)), cv2.imread(str(b)))


@pytest.mark.parametrize("extra,message", [
    (["--size", "big"], "--size"),
    (["--albedo", "2"], "--albedo"),
    (["--camera", "1,2"], "--camera"),
    (["--sh-order", "12"], "SH order"),
    (["--mapping", "nonsense"], "mapping"),
    (["--light", "spot:1,2,3:1,1,1"], "--light"),
    (["--prt", "--ao", "0"], "--prt"),
])
def test_still_user_mistakes(tmp_path, uniform_probe, capsys, extra, message):
    code = main(["still", "--probe", str(uniform_probe), "--ao", "0", "--size", "16x16",
                 "--out", str(tmp_path / "x.png"), *extra])
    err = capsys.readouterr().err
    assert code == 2
    last = err.strip().splitlines()[-1]  # progress lines may come first
    assert last.startswith("error: ") and message in last
    assert not (tmp_path / "x.png").exists()


def test_missing_probe(tmp_path, capsys):
    assert main(["still", "--probe", str(tmp_path / "none.hdr"), "--out", str(tmp_path / "x.png")]) == 2
    assert "--probe" in capsys.readouterr().err


def test_argparse_errors_are_one_line(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["still"])
    assert exc.value.code == 2
    assert capsys.readouterr().err.startswith("error: ")


def test_preview_keys_change_the_pipeline():
    from render import OrbitCamera, PostSettings, RenderSettings
    from render.preview import PreviewState

    s = PreviewState(RenderSettings(sh_order=8), PostSettings(), OrbitCamera())
    for key in ("g", "a", "t", "s", "+", "+", "-"):
        s.handle_key(key)
    assert (s.post.glare, s.settings.ao, s.post.tonemap) == (False, False, False)
    assert s.settings.sh_order == 0 and s.post.exposure_ev == 0.5
    s.camera.orbit(30, 10)
    s.handle_key("r")
    assert s.camera.azimuth == OrbitCamera().azimuth
    s.handle_key("escape")
    assert s.quit
    assert "ms" in s.title(12.5, {"scene": 3.0})


def test_preview_window_under_xvfb(tmp_path, data_dir):
    xvfb_run = shutil.which("xvfb-run")
    assert xvfb_run, "the preview test needs Xvfb: apt-get install xvfb (Debian package 'xvfb')"
    shot = tmp_path / "shot.png"
    cmd = [xvfb_run, "-a", "-s", "-screen 0 640x480x24", sys.executable, "-m", "render", "preview",
           "--probe", str(data_dir / "probes" / "grace.hdr"), "--size", "96x72", "--ao", "0",
           "--cube-size", "32", "--frames", "3", "--screenshot", str(shot), "--no-panel"]  # test_panel: the panel
    env = dict(os.environ, SONDA_CACHE=str(tmp_path / "cache"))
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "3 frames" in result.stdout
    image = cv2.imread(str(shot))
    assert image.shape == (72, 96, 3)
    # the sphere in the middle differs from the background at the edge, and the frame-time bar is drawn
    assert np.abs(image[36, 48].astype(int) - image[36, 2].astype(int)).sum() > 10
    assert image.std() > 5
    # the frame-time text ("… ms", white 3×5-pixel glyphs at 2×) is drawn below the bar
    assert np.all(image[8:18, 4:60] == 255, axis=-1).sum() > 20


def test_preview_font_encodes_the_frame_time():
    from render.preview import GLYPHS, encode_text

    codes = encode_text("12.5 ms")
    assert codes[:7] == [GLYPHS[c] for c in "12.5 ms"] and len(codes) == 24
    assert GLYPHS["8"] == 0b111101111101111 and GLYPHS[" "] == 0


def test_scene_switches_map_to_render_settings():
    import argparse

    from render._cli_common import add_scene_arguments, settings_from_args
    from render.renderer import RenderSettings

    parser = argparse.ArgumentParser()
    add_scene_arguments(parser)
    base = settings_from_args(parser.parse_args(["--probe", "p.hdr"]))
    # the CLI's defaults are the renderer's (bent normals, sun shadows, plane bounce, local ground on)
    assert base == RenderSettings()
    off = settings_from_args(parser.parse_args(["--probe", "p.hdr", "--no-bent-normals", "--no-sun-shadows",
                                                "--no-plane-bounce", "--no-local-ground", "--prt"]))
    assert (off.bent_normals, off.sun_shadows, off.plane_bounce, off.local_ground, off.prt) == (
        False, False, False, False, True)
