"""The preview's on-screen panel: Dear ImGui (imgui-bundle) drawn with moderngl.

:class:`ImGuiRenderer` draws ImGui's draw data on the current framebuffer with moderngl (imgui-bundle's
own Python renderers need PyOpenGL): one vertex and index buffer refilled per draw list, one draw call
per command with its clip rectangle as the scissor box, and ImGui's textures (the font atlas) created,
updated and destroyed as ImGui asks (its ``RendererHasTextures`` protocol). :class:`Panel` is the
window itself: the switches the keys toggle, exposure, the SH order, the material of the first object,
a frame-time graph with each stage's time, and the probe and mesh names. Each widget's rectangle is
kept in :attr:`Panel.rects`, so that tests can click it.

Public: :class:`ImGuiRenderer`, :class:`Panel`.
"""

from __future__ import annotations

import collections
import ctypes
import dataclasses

import moderngl
import numpy as np

from .context import RenderError

_VERTEX_SHADER = """#version 330 core
in vec2 in_position;
in vec2 in_uv;
in vec4 in_color;
uniform mat4 u_projection;
out vec2 v_uv;
out vec4 v_color;
void main() {
    v_uv = in_uv;
    v_color = in_color;
    gl_Position = u_projection * vec4(in_position, 0.0, 1.0);
}"""
_FRAGMENT_SHADER = """#version 330 core
in vec2 v_uv;
in vec4 v_color;
uniform sampler2D u_texture;
out vec4 f_color;
void main() { f_color = v_color * texture(u_texture, v_uv); }"""


def _imgui():
    try:
        from imgui_bundle import imgui
    except ImportError as exc:  # a broken install: the panel is part of the preview's dependencies
        raise RenderError(f"the preview's panel needs imgui-bundle ({exc}); reinstall sonda, or pass --no-panel") \
            from None
    return imgui


class ImGuiRenderer:
    """Draws ImGui's draw data with moderngl on ``ctx``'s bound framebuffer."""

    def __init__(self, ctx: moderngl.Context):
        imgui = _imgui()
        self.ctx = ctx
        self.prog = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        self.vbo = ctx.buffer(reserve=1 << 16, dynamic=True)
        self.ibo = ctx.buffer(reserve=1 << 16, dynamic=True)
        if imgui.VERTEX_SIZE != 20:
            raise RenderError(f"imgui-bundle's vertex is {imgui.VERTEX_SIZE} bytes; this renderer reads 20")
        self.vao = ctx.vertex_array(self.prog, [(self.vbo, "2f 2f 4f1", "in_position", "in_uv", "in_color")],
                                    self.ibo, index_element_size=imgui.INDEX_SIZE)
        self.textures: dict[int, moderngl.Texture] = {}
        imgui.get_io().backend_flags |= imgui.BackendFlags_.renderer_has_textures

    def _update_textures(self) -> None:
        imgui = _imgui()
        status = imgui.ImTextureStatus
        for tex in imgui.get_platform_io().textures:
            if tex.status == status.want_create or (tex.status == status.want_updates and tex.tex_id in self.textures):
                pixels = np.asarray(tex.get_pixels_array(), np.uint8).reshape(tex.height, tex.width, 4)
                if tex.status == status.want_create:
                    t = self.ctx.texture((tex.width, tex.height), 4, pixels.tobytes())
                    t.filter = (moderngl.LINEAR, moderngl.LINEAR)
                    t.repeat_x = t.repeat_y = False
                    self.textures[t.glo] = t
                    tex.set_tex_id(t.glo)
                else:  # a few glyphs more: the atlas is small, so it is sent whole
                    self.textures[tex.tex_id].write(pixels.tobytes())
                tex.status = status.ok
            elif tex.status == status.want_destroy:
                t = self.textures.pop(tex.tex_id, None)
                if t is not None:
                    t.release()
                tex.set_tex_id(0)
                tex.status = status.destroyed

    def render(self, draw_data, framebuffer_size: tuple[int, int]) -> None:
        imgui = _imgui()
        self._update_textures()
        fb_w, fb_h = (int(v) for v in framebuffer_size)
        if fb_w == 0 or fb_h == 0 or not draw_data.cmd_lists:
            return
        x0, y0 = draw_data.display_pos
        w, h = draw_data.display_size
        sx, sy = fb_w / max(w, 1e-6), fb_h / max(h, 1e-6)
        # pixels (y down from the top) → clip space, column-major for GLSL
        projection = np.array([[2 / w, 0, 0, 0], [0, -2 / h, 0, 0], [0, 0, -1, 0],
                               [-(2 * x0 + w) / w, (2 * y0 + h) / h, 0, 1]], np.float32)
        self.prog["u_projection"].write(projection.tobytes())
        self.prog["u_texture"].value = 0
        ctx = self.ctx
        ctx.enable(moderngl.BLEND)
        ctx.blend_func = moderngl.SRC_ALPHA, moderngl.ONE_MINUS_SRC_ALPHA
        ctx.disable(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        try:
            for commands in draw_data.cmd_lists:
                for buffer, data in ((self.vbo, commands.vtx_buffer), (self.ibo, commands.idx_buffer)):
                    size = data.size() * (imgui.VERTEX_SIZE if buffer is self.vbo else imgui.INDEX_SIZE)
                    if size > buffer.size:
                        buffer.orphan(max(size, 2 * buffer.size))
                    buffer.write(ctypes.string_at(data.data_address(), size))
                for command in commands.cmd_buffer:
                    texture = self.textures.get(command.tex_ref.get_tex_id())
                    if texture is None or command.elem_count == 0:
                        continue
                    cx0, cy0, cx1, cy1 = command.clip_rect
                    left, right = max(0, int((cx0 - x0) * sx)), min(fb_w, int((cx1 - x0) * sx))
                    top, bottom = max(0, int((cy0 - y0) * sy)), min(fb_h, int((cy1 - y0) * sy))
                    if right <= left or bottom <= top:
                        continue
                    ctx.scissor = (left, fb_h - bottom, right - left, bottom - top)  # GL's origin: bottom-left
                    texture.use(0)
                    self.vao.render(moderngl.TRIANGLES, vertices=command.elem_count, first=command.idx_offset)
        finally:
            ctx.scissor = None
            ctx.disable(moderngl.BLEND)

    def release(self) -> None:
        for t in self.textures.values():
            t.release()
        self.textures.clear()
        for obj in (self.vao, self.vbo, self.ibo, self.prog):
            obj.release()


#: what the panel's switches change: label → (object, field) of PreviewState's settings / post
SWITCHES = (("glare", "post", "glare"), ("tone map", "post", "tonemap"), ("AO", "settings", "ao"),
            ("PRT", "settings", "prt"), ("bent normals", "settings", "bent_normals"),
            ("sun shadows", "settings", "sun_shadows"), ("local ground", "settings", "local_ground"),
            ("plane bounce", "settings", "plane_bounce"))


#: width of the panel's sliders and graphs (pixels)
WIDGET_WIDTH = 170.0


class Panel:
    """The preview's ImGui window (module docstring). ``draw`` builds it for one frame and changes ``state``
    (a :class:`render.preview.PreviewState`) and the first object's material as the widgets are used."""

    def __init__(self, ctx: moderngl.Context, labels: dict[str, str] | None = None, history: int = 120):
        imgui = _imgui()
        self.imgui = imgui
        self.context = imgui.create_context()
        imgui.set_current_context(self.context)
        self.io = imgui.get_io()
        self.io.set_ini_filename("")  # no imgui.ini written next to the user's files
        self.renderer = ImGuiRenderer(ctx)
        self.labels = dict(labels or {})
        self.frame_ms: collections.deque = collections.deque(maxlen=history)
        self.rects: dict[str, tuple[float, float, float, float]] = {}
        self.window_rect = (0.0, 0.0, 0.0, 0.0)  # the panel's own rectangle (x0, y0, x1, y1), pixels, y down

    @property
    def wants_mouse(self) -> bool:
        """Whether the pointer is over the panel (the camera should not orbit then)."""
        return bool(self.io.want_capture_mouse)

    def mouse(self, x: float, y: float, *, button: int | None = None, down: bool = False, wheel: float = 0.0):
        """Feed the pointer: its position, a button change, a wheel step."""
        self.imgui.set_current_context(self.context)
        self.io.add_mouse_pos_event(float(x), float(y))
        if button is not None:
            self.io.add_mouse_button_event(int(button), bool(down))
        if wheel:
            self.io.add_mouse_wheel_event(0.0, float(wheel))

    def _rect(self, name: str, frame_width: float | None = None) -> None:
        """Keep the last widget's rectangle (a slider's or colour edit's frame alone, without its label)."""
        lo, hi = self.imgui.get_item_rect_min(), self.imgui.get_item_rect_max()
        right = lo.x + frame_width if frame_width is not None else hi.x
        self.rects[name] = (lo.x, lo.y, right, hi.y)

    def draw(self, state, stages: dict[str, float], frame_ms: float, size: tuple[int, int], dt: float,
             scene_object=None) -> None:
        """One frame of the panel over the bound framebuffer of ``size`` (pixels, y down)."""
        imgui = self.imgui
        imgui.set_current_context(self.context)
        io = self.io
        io.display_size = imgui.ImVec2(float(size[0]), float(size[1]))
        io.delta_time = max(float(dt), 1e-4)
        if frame_ms > 0:
            self.frame_ms.append(float(frame_ms))
        imgui.new_frame()
        # anchored by its top-right corner to the window's, 8 px in; it sizes itself to its content
        imgui.set_next_window_pos(imgui.ImVec2(size[0] - 8.0, 8.0), imgui.Cond_.always, imgui.ImVec2(1.0, 0.0))
        imgui.begin("sonda", None, imgui.WindowFlags_.always_auto_resize | imgui.WindowFlags_.no_move)
        imgui.push_item_width(WIDGET_WIDTH)
        for key in ("probe", "mesh"):
            if key in self.labels:
                imgui.text(f"{key}: {self.labels[key]}")
        if self.frame_ms:
            ms = np.asarray(self.frame_ms, np.float32)
            imgui.plot_lines("frame", ms, graph_size=imgui.ImVec2(WIDGET_WIDTH, 36.0), scale_min=0.0,
                             scale_max=float(ms.max()) * 1.1,
                             overlay_text=f"{ms[-1]:.1f} ms ({1000.0 / max(float(ms[-1]), 1e-3):.1f} fps)")
        timed = {k: float(v) for k, v in stages.items() if np.isfinite(v)}
        if timed and imgui.collapsing_header("stages"):
            # this frame's stages in pipeline order, one bar each, and their times
            imgui.plot_histogram("##stages", np.asarray(list(timed.values()), np.float32),
                                 graph_size=imgui.ImVec2(WIDGET_WIDTH, 36.0), scale_min=0.0)
            for name, value in timed.items():
                imgui.text(f"{name:<11s}{value:6.1f} ms")
        imgui.separator()
        if imgui.begin_table("switches", 2):
            for label, target, field in SWITCHES:
                imgui.table_next_column()
                holder = getattr(state, target)
                changed, value = imgui.checkbox(label, bool(getattr(holder, field)))
                self._rect(label)
                if changed:
                    setattr(state, target, dataclasses.replace(holder, **{field: value}))
            imgui.end_table()
        width = WIDGET_WIDTH
        changed, ev = imgui.slider_float("exposure (EV)", float(state.post.exposure_ev), -8.0, 8.0, "%.1f")
        self._rect("exposure (EV)", width)
        if changed:
            state.post = dataclasses.replace(state.post, exposure_ev=float(ev))
        changed, order = imgui.slider_int("SH order", int(state.settings.sh_order), 0, 8)
        self._rect("SH order", width)
        if changed:
            state.settings = dataclasses.replace(state.settings, sh_order=int(order))
        if scene_object is not None:
            self._material(scene_object)
        imgui.pop_item_width()
        pos, extent = imgui.get_window_pos(), imgui.get_window_size()
        self.window_rect = (pos.x, pos.y, pos.x + extent.x, pos.y + extent.y)
        imgui.end()
        imgui.render()
        self.renderer.render(imgui.get_draw_data(), size)

    def _material(self, obj) -> None:
        imgui = self.imgui
        m = obj.material
        imgui.separator()
        imgui.text(f"material: {m.name}" + (f" ({len(obj.parts)} parts)" if len(obj.parts) > 1 else ""))
        width = WIDGET_WIDTH
        changed_c, colour = imgui.color_edit3("albedo", list(m.albedo))
        self._rect("albedo", width)
        changed_s, specular = imgui.slider_float("specular F0", float(m.specular), 0.0, 1.0, "%.2f")
        self._rect("specular F0", width)
        changed_r, roughness = imgui.slider_float("roughness", float(m.roughness), 0.0, 1.0, "%.2f")
        self._rect("roughness", width)
        changed_m, metallic = imgui.slider_float("metallic", float(m.metallic), 0.0, 1.0, "%.2f")
        self._rect("metallic", width)
        if changed_c or changed_s or changed_r or changed_m:
            clip = lambda v: float(min(max(v, 0.0), 1.0))  # noqa: E731 (typed values may leave the range)
            obj.set_material(m.replace(albedo=tuple(clip(v) for v in colour[:3]), specular=clip(specular),
                                       roughness=clip(roughness), metallic=clip(metallic)))

    def release(self) -> None:
        self.renderer.release()
        self.imgui.destroy_context(self.context)
