"""The preview's ImGui panel (render.panel): drawn by moderngl, and its widgets change the settings.

Headless: the panel is drawn into an offscreen framebuffer of a standalone context and clicked by
feeding ImGui the pointer at a widget's recorded rectangle; and once through ``render preview`` under Xvfb.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from _gl import gl_context, gl_module_context  # noqa: F401  (fixtures)
from render import Environment, Material, OrbitCamera, PostSettings, Renderer, RenderSettings, sphere_mesh
from render.panel import SWITCHES, Panel
from render.preview import PreviewState

pytestmark = pytest.mark.gl
SIZE = (640, 480)


class _Frames:
    """A panel over an offscreen RGBA8 target, drawn frame by frame."""

    def __init__(self, ctx, renderer=None):
        self.ctx = ctx
        self.tex = ctx.texture(SIZE, 4)
        self.fbo = ctx.framebuffer([self.tex])
        self.panel = Panel(ctx, {"probe": "white.hdr", "mesh": "sphere"})
        self.state = PreviewState(RenderSettings(), PostSettings(), OrbitCamera())
        self.obj = renderer.objects[0] if renderer is not None else None

    def frame(self, stages=None):
        self.fbo.use()
        self.ctx.viewport = (0, 0, *SIZE)
        self.fbo.clear(0.0, 0.0, 0.0, 1.0)
        self.panel.draw(self.state, stages or {"scene": 12.0, "tonemap": 3.0}, 16.0, SIZE, 1 / 60, self.obj)
        return np.frombuffer(self.fbo.read(components=3), np.uint8).reshape(SIZE[1], SIZE[0], 3)[::-1]

    def click(self, name, where=0.5):
        """Press and release the left button inside the widget ``name`` (``where``: along its width)."""
        x0, y0, x1, y1 = self.panel.rects[name]
        x, y = x0 + (x1 - x0) * where, (y0 + y1) / 2
        self.panel.mouse(x, y)
        self.frame()
        self.panel.mouse(x, y, button=0, down=True)
        self.frame()
        self.panel.mouse(x, y, button=0, down=False)
        self.frame()

    def release(self):
        from render.context import park_framebuffer

        self.panel.release()
        park_framebuffer(self.ctx)  # moderngl rebinds its last framebuffer: not a released one
        self.fbo.release()
        self.tex.release()


def test_panel_is_drawn_in_the_top_right_corner(gl_context):
    f = _Frames(gl_context)
    try:
        f.frame()  # ImGui lays a new window out on its first frame and draws it on the second
        image = f.frame()
    finally:
        f.release()
    drawn = image.max(axis=-1) > 0
    x0, y0, x1, y1 = (round(v) for v in f.panel.window_rect)
    assert SIZE[0] - 400 < x0 and x1 == SIZE[0] - 8 and y0 == 8 and y1 < SIZE[1]  # top right, 8 px in
    assert drawn[y0:y1, x0:x1].mean() > 0.9           # the window's background and its text
    assert not drawn[:, : x0 - 1].any() and not drawn[y1 + 1:].any()  # nothing outside it


def test_panel_switches_and_sliders_change_the_settings(gl_context):
    f = _Frames(gl_context)
    try:
        f.frame()
        f.frame()
        assert set(f.panel.rects) >= {label for label, _, _ in SWITCHES} | {"exposure (EV)", "SH order"}
        assert f.state.post.glare and f.state.settings.ao
        f.click("glare", where=0.05)
        assert not f.state.post.glare
        f.click("AO", where=0.05)
        assert not f.state.settings.ao
        f.click("SH order", where=0.99)       # the slider's right end: the largest order
        assert f.state.settings.sh_order == 8
        f.click("exposure (EV)", where=0.01)  # the left end: -8 EV
        assert f.state.post.exposure_ev == pytest.approx(-8.0, abs=0.2)
    finally:
        f.release()


def test_panel_edits_the_first_objects_material(gl_context):
    with Environment.uniform(gl_context, (1.0, 1.0, 1.0)) as env, Renderer(gl_context, env, timer=None) as r:
        r.add_object(sphere_mesh(0.5), Material((0.5, 0.5, 0.5), 0.04, 0.5))
        f = _Frames(gl_context, r)
        try:
            f.frame()
            f.frame()
            f.click("metallic", where=0.99)
            f.click("roughness", where=0.01)
            m = r.objects[0].material
        finally:
            f.release()
    assert m.metallic == pytest.approx(1.0, abs=0.02) and m.roughness == pytest.approx(0.0, abs=0.02)
    assert m.albedo == (0.5, 0.5, 0.5)


def test_preview_with_the_panel_under_xvfb(tmp_path, data_dir):
    xvfb_run = shutil.which("xvfb-run")
    assert xvfb_run, "the preview test needs Xvfb: apt-get install xvfb (Debian package 'xvfb')"
    with_panel, without = tmp_path / "panel.png", tmp_path / "bare.png"
    common = [xvfb_run, "-a", "-s", "-screen 0 800x600x24", sys.executable, "-m", "render", "preview",
              "--probe", str(data_dir / "probes" / "grace.hdr"), "--size", "480x320", "--ao", "0",
              "--cube-size", "32", "--frames", "3"]
    env = dict(os.environ, SONDA_CACHE=str(tmp_path / "cache"))
    for extra, shot in (([], with_panel), (["--no-panel"], without)):
        result = subprocess.run(common + extra + ["--screenshot", str(shot)], capture_output=True, text=True,
                                timeout=240, env=env)
        assert result.returncode == 0, result.stderr[-2000:]
        assert "3 frames, mean" in result.stdout
    a, b = cv2.imread(str(with_panel)).astype(int), cv2.imread(str(without)).astype(int)
    differs = np.abs(a - b).max(axis=-1) > 8
    assert differs[:, 480 - 150:].mean() > 0.2  # the panel, top right
    assert differs[80:, :100].mean() < 0.002    # elsewhere the same picture (the time text, top left, aside)
