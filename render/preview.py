"""The preview window: orbit with the mouse, zoom with the wheel, keys toggle the pipeline.

A panel (:mod:`render.panel`, Dear ImGui) in the top-right corner has the same switches and more
(exposure, SH order, the first object's material, a frame-time graph, each stage's time).
Keys: G glare · A ambient occlusion · T tone mapping · P shadowed transfer ·
S next SH order (0..8) · + / − exposure ±½ EV · R reset the camera · Esc / Q quit.
The frame time (and each stage's GPU time) is shown in the window title, as a bar
along the top edge (a coloured segment per stage, 1 px per ms) and as on-screen text
("12.3 ms") drawn by the blit shader from a 3×5 pixel font.
Temporal adaptation of the tone-mapping luminance is on.

Runs under Xvfb with Mesa (the tests do, with ``frames=`` and ``screenshot=``).
"""

from __future__ import annotations

import time

import moderngl
import numpy as np

from .mesh import OrbitCamera
from .post import PostSettings
from .renderer import RenderSettings

_STAGE_COLOURS = [(0.9, 0.3, 0.2), (0.2, 0.7, 0.3), (0.2, 0.4, 0.9), (0.9, 0.8, 0.2),
                  (0.7, 0.3, 0.8), (0.2, 0.8, 0.8), (0.9, 0.5, 0.1), (0.6, 0.6, 0.6), (1.0, 1.0, 1.0)]


class PreviewState:
    """What the keys change; ``handle_key`` is the mapping (tested without a window)."""

    def __init__(self, settings: RenderSettings, post: PostSettings, camera: OrbitCamera):
        self.settings = settings
        self.post = post
        self.camera = camera
        self.home = OrbitCamera(**{f: getattr(camera, f) for f in camera.__dataclass_fields__})
        self.quit = False

    def handle_key(self, name: str) -> None:
        import dataclasses as dc

        s, p = self.settings, self.post
        if name == "g":
            self.post = dc.replace(p, glare=not p.glare)
        elif name == "a":
            self.settings = dc.replace(s, ao=not s.ao)
        elif name == "t":
            self.post = dc.replace(p, tonemap=not p.tonemap)
        elif name == "p":
            self.settings = dc.replace(s, prt=not s.prt)
        elif name == "s":
            self.settings = dc.replace(s, sh_order=(s.sh_order + 1) % 9)
        elif name in ("+", "="):
            self.post = dc.replace(p, exposure_ev=p.exposure_ev + 0.5)
        elif name == "-":
            self.post = dc.replace(p, exposure_ev=p.exposure_ev - 0.5)
        elif name == "r":
            self.camera = OrbitCamera(**{f: getattr(self.home, f) for f in self.home.__dataclass_fields__})
        elif name in ("escape", "q"):
            self.quit = True

    def title(self, frame_ms: float, stages: dict[str, float]) -> str:
        s, p = self.settings, self.post
        flags = (f"SH {s.sh_order} | AO {'on' if s.ao else 'off'}{' PRT' if s.prt else ''} | "
                 f"glare {'on' if p.glare else 'off'} | tonemap {'on' if p.tonemap else 'off'} | "
                 f"EV {p.exposure_ev:+.1f}")
        stage_text = " ".join(f"{k} {v:.1f}" for k, v in stages.items() if np.isfinite(v))
        return f"sonda preview | {frame_ms:.1f} ms ({1000.0 / max(frame_ms, 1e-3):.1f} fps) | {flags} | {stage_text}"


_KEYS = {"G": "g", "A": "a", "T": "t", "P": "p", "S": "s", "R": "r", "Q": "q", "ESCAPE": "escape",
         "EQUAL": "=", "KP_ADD": "+", "MINUS": "-", "KP_SUBTRACT": "-"}


def run_preview(renderer_factory, *, size=(800, 600), settings=RenderSettings(), post=PostSettings(adaptation=True),
                camera: OrbitCamera | None = None, frames: int | None = None, screenshot=None,
                visible: bool = True, panel: bool = True, labels: dict | None = None, events=None) -> dict:
    """Open the window and loop. ``renderer_factory(ctx) -> (Renderer, releasables)`` builds the scene on the
    window's context. ``frames``: stop after that many; ``screenshot``: save the last frame (PNG);
    ``panel``: draw the ImGui panel (:mod:`render.panel`; ``labels``: its probe and mesh names);
    ``events(frame_index, panel)``: called before each frame (tests feed the panel's pointer with it).
    Returns a summary (frames drawn, mean frame time, the final settings)."""
    import glfw

    from .context import window_context

    state = PreviewState(settings, post, camera or OrbitCamera())
    drag = {"on": False, "x": 0.0, "y": 0.0}
    with window_context(size, "sonda preview", visible=visible) as (window, ctx):
        renderer, extras = renderer_factory(ctx)
        gui = None
        try:
            if panel:
                from .panel import Panel

                gui = Panel(ctx, labels)

            def on_key(win, key, scancode, action, mods):
                if action != glfw.PRESS:
                    return
                for name, value in _KEYS.items():
                    if key == getattr(glfw, f"KEY_{name}"):
                        state.handle_key(value)

            def on_button(win, button, action, mods):
                x, y = glfw.get_cursor_pos(win)
                if gui is not None:
                    gui.mouse(x, y, button=button, down=action == glfw.PRESS)
                if button == glfw.MOUSE_BUTTON_LEFT:
                    # a press on the panel works its widgets, not the camera
                    drag["on"] = action == glfw.PRESS and not (gui is not None and gui.wants_mouse)
                    drag["x"], drag["y"] = x, y

            def on_move(win, x, y):
                if gui is not None:
                    gui.mouse(x, y)
                if drag["on"]:
                    state.camera.orbit(-(x - drag["x"]) * 0.4, (y - drag["y"]) * 0.4)
                    drag["x"], drag["y"] = x, y

            def on_scroll(win, dx, dy):
                if gui is not None:
                    gui.mouse(*glfw.get_cursor_pos(win), wheel=dy)
                    if gui.wants_mouse:
                        return
                state.camera.zoom(0.9 ** dy)

            glfw.set_key_callback(window, on_key)
            glfw.set_mouse_button_callback(window, on_button)
            glfw.set_cursor_pos_callback(window, on_move)
            glfw.set_scroll_callback(window, on_scroll)
            bar = _Bar(ctx)
            drawn, total, last = 0, 0.0, time.perf_counter()
            frame_ms = 0.0
            image = None
            while not glfw.window_should_close(window) and not state.quit:
                now = time.perf_counter()
                dt, last = now - last, now
                w, h = glfw.get_framebuffer_size(window)
                if w == 0 or h == 0:
                    glfw.wait_events()
                    continue
                if events is not None:
                    events(drawn, gui)
                renderer.timer.begin_frame()
                tex = renderer.render_hdr_texture(state.camera, (w, h), state.settings)
                chain = renderer._post_chain((w, h))
                out = chain.run(tex, state.post, dt=dt)
                stages = renderer.timer.ms
                screen = ctx.detect_framebuffer()
                screen.use()
                ctx.viewport = (0, 0, w, h)
                bar.draw(out, stages, (w, h), f"{frame_ms:.1f} ms" if drawn else "")
                if gui is not None:
                    gui.draw(state, stages, frame_ms if drawn else 0.0, (w, h), dt,
                             renderer.objects[0] if renderer.objects else None)
                if screenshot is not None and frames is not None and drawn == frames - 1:
                    image = np.frombuffer(screen.read(components=3, viewport=(0, 0, w, h)), np.uint8)
                    image = image.reshape(h, w, 3)[::-1].copy()
                glfw.swap_buffers(window)
                glfw.poll_events()
                ctx.finish()
                frame_ms = (time.perf_counter() - now) * 1e3
                glfw.set_window_title(window, state.title(frame_ms, stages))
                drawn += 1
                total += frame_ms
                if frames is not None and drawn >= frames:
                    break
            bar.release()
            if screenshot is not None and image is not None:
                from PIL import Image

                from irradiance import atomic_output

                with atomic_output(screenshot, overwrite=True) as tmp:
                    Image.fromarray(image, "RGB").save(tmp, format="PNG")
            return {"frames": drawn, "mean_frame_ms": total / max(drawn, 1), "title": state.title(frame_ms, stages)
                    if drawn else "", "settings": state.settings, "post": state.post}
        finally:
            if gui is not None:
                gui.release()
            renderer.release()
            for obj in extras:
                obj.release()


# 3×5 pixel glyphs, rows top to bottom, bit 14 = top-left.
_GLYPH_ROWS = {
    "0": "111 101 101 101 111", "1": "010 110 010 010 111", "2": "111 001 111 100 111",
    "3": "111 001 111 001 111", "4": "101 101 111 001 001", "5": "111 100 111 001 111",
    "6": "111 100 111 101 111", "7": "111 001 001 001 001", "8": "111 101 111 101 111",
    "9": "111 101 111 001 111", ".": "000 000 000 000 010", " ": "000 000 000 000 000",
    "m": "000 000 110 111 101", "s": "000 011 110 011 110", "f": "011 100 110 100 100",
    "p": "000 110 101 110 100", "/": "001 001 010 100 100",
}
GLYPHS = {c: int(rows.replace(" ", ""), 2) for c, rows in _GLYPH_ROWS.items()}
_MAX_TEXT = 24


def encode_text(text: str) -> list[int]:
    """Glyph bit patterns of ``text`` (unknown characters become blanks), padded to the shader's length."""
    codes = [GLYPHS.get(c, 0) for c in text[:_MAX_TEXT]]
    return codes + [0] * (_MAX_TEXT - len(codes))


class _Bar:
    """Blit the post chain's output to the window; draw the per-stage time bar and the frame-time text."""

    _VS = """#version 330 core
    out vec2 v_uv;
    void main() { vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
                  v_uv = p; gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0); }"""
    _FS = """#version 330 core
    in vec2 v_uv; out vec4 f_color;
    uniform sampler2D u_image; uniform float u_edges[10]; uniform vec3 u_colours[9]; uniform vec2 u_size;
    uniform int u_text[24]; uniform int u_text_length;
    void main() {
        vec3 c = texture(u_image, v_uv).rgb;
        float x = gl_FragCoord.x, y = u_size.y - gl_FragCoord.y;   // y down from the top edge
        if (y < 6.0) for (int i = 0; i < 9; ++i) if (x >= u_edges[i] && x < u_edges[i + 1]) c = u_colours[i];
        // text: glyph cells of 8 x 12 px (3 x 5 pixels scaled 2x) from (4, 8), on a dark box
        ivec2 p = ivec2(int(x) - 4, int(y) - 8);
        if (p.x >= -2 && p.y >= -2 && p.x < 8 * u_text_length && p.y < 12) {
            c *= 0.25;
            int cell = p.x / 8, gx = (p.x % 8) / 2, gy = p.y / 2;
            if (p.x >= 0 && p.y >= 0 && gx < 3 && gy < 5 && ((u_text[cell] >> (14 - (gy * 3 + gx))) & 1) == 1)
                c = vec3(1.0);
        }
        f_color = vec4(c, 1.0);
    }"""

    def __init__(self, ctx: moderngl.Context):
        self.ctx = ctx
        self.prog = ctx.program(vertex_shader=self._VS, fragment_shader=self._FS)
        self.vao = ctx.vertex_array(self.prog, [])

    def draw(self, image: moderngl.Texture, stages: dict[str, float], size, text: str = "") -> None:
        ms = [v if np.isfinite(v) else 0.0 for v in list(stages.values())[:9]]
        edges = np.concatenate([[0.0], np.cumsum(ms)]) * 1.0  # 1 px per ms
        edges = np.pad(edges, (0, 10 - len(edges)), constant_values=edges[-1])
        self.ctx.disable(moderngl.DEPTH_TEST | moderngl.BLEND)
        image.use(0)
        self.prog["u_image"].value = 0
        self.prog["u_edges"].write(edges.astype("f4").tobytes())
        self.prog["u_colours"].write(np.asarray(_STAGE_COLOURS, "f4").tobytes())
        self.prog["u_size"].value = (float(size[0]), float(size[1]))
        self.prog["u_text"].write(np.asarray(encode_text(text), "i4").tobytes())
        self.prog["u_text_length"].value = min(len(text), _MAX_TEXT)
        self.vao.render(moderngl.TRIANGLES, vertices=3)

    def release(self) -> None:
        self.vao.release()
        self.prog.release()
