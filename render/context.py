"""OpenGL contexts for the renderer: headless (EGL) for stills and tests, a glfw window for the preview.

Everything the renderer creates on the GPU is released deterministically: the
context helpers are context managers, and each renderer object has ``release()``
and works as a context manager itself (:class:`Releasable`). The renderer needs
OpenGL 3.3 core; without it a :class:`RenderError` says what is missing and how
to get it.

Public: :class:`RenderError`, :func:`headless_context`, :func:`open_headless`,
:func:`window_context`, :func:`load_program`, :func:`attach_cube_face`,
:class:`Releasable`, :class:`ResourceList`.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import re
from pathlib import Path
from typing import Iterator, Mapping

import moderngl
import numpy as np

from irradiance import InputError

REQUIRED_GL = 330
SHADER_DIR = Path(__file__).resolve().parent / "shaders"
_MESA_HINT = (
    "install Mesa's EGL and software OpenGL drivers (Debian/Ubuntu: "
    "apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri) or a GPU driver with OpenGL 3.3"
)


class RenderError(InputError):
    """The renderer cannot run: no OpenGL 3.3 context, a bad mesh, a bad render parameter."""


# --- contexts ----------------------------------------------------------------


def headless_context(*, require: int = REQUIRED_GL) -> moderngl.Context:
    """A standalone OpenGL context through EGL (no window, no X server).

    Raises :class:`RenderError` naming the missing libraries when EGL or an
    OpenGL ``require`` (e.g. 330 for 3.3) core context is not available.
    The caller releases it (``ctx.release()``) or uses :func:`open_headless`.
    """
    try:
        ctx = moderngl.create_standalone_context(backend="egl", require=require)
    except Exception as exc:  # moderngl raises plain Exceptions for a missing EGL/driver
        raise RenderError(
            f"cannot create a headless OpenGL {require // 100}.{require % 100 // 10} context "
            f"through EGL ({exc}); {_MESA_HINT}"
        ) from None
    _check_version(ctx, require)
    _enable_seamless_cubes(ctx)
    return ctx


@contextlib.contextmanager
def open_headless(*, require: int = REQUIRED_GL) -> Iterator[moderngl.Context]:
    """``with open_headless() as ctx:``: a headless context released on exit."""
    ctx = headless_context(require=require)
    try:
        yield ctx
    finally:
        ctx.release()


@contextlib.contextmanager
def window_context(size: tuple[int, int], title: str = "sonda", *, visible: bool = True,
                   require: int = REQUIRED_GL):
    """Open a glfw window with an OpenGL 3.3 core context; yield ``(window, ctx)``.

    Works under Xvfb with Mesa (GLX, software rasteriser). The window and the
    context are destroyed on exit.
    """
    import glfw

    if not glfw.init():
        raise RenderError(
            "cannot initialise glfw: no display. Run under X (or Xvfb: apt-get install xvfb; "
            "xvfb-run -s '-screen 0 1280x1024x24' python -m render preview ...)"
        )
    window = None
    try:
        glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, require // 100)
        glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, require % 100 // 10)
        glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
        glfw.window_hint(glfw.OPENGL_FORWARD_COMPAT, True)
        glfw.window_hint(glfw.VISIBLE, bool(visible))
        glfw.window_hint(glfw.RESIZABLE, True)
        window = glfw.create_window(int(size[0]), int(size[1]), title, None, None)
        if not window:
            raise RenderError(
                f"glfw could not open a window with OpenGL {require // 100}.{require % 100 // 10} "
                f"core; {_MESA_HINT} (and libgl1 libglx-mesa0 for GLX)"
            )
        glfw.make_context_current(window)
        glfw.swap_interval(0)
        ctx = moderngl.create_context(require=require)
        _check_version(ctx, require)
        _enable_seamless_cubes(ctx)
        try:
            yield window, ctx
        finally:
            ctx.release()
    finally:
        if window:
            glfw.destroy_window(window)
        glfw.terminate()


def _check_version(ctx: moderngl.Context, require: int) -> None:
    if ctx.version_code < require:
        found = ctx.version_code
        renderer = ctx.info.get("GL_RENDERER", "?")
        ctx.release()
        raise RenderError(
            f"OpenGL {found // 100}.{found % 100 // 10} ({renderer}) is too old: the renderer needs "
            f"{require // 100}.{require % 100 // 10} core; {_MESA_HINT}"
        )


_GL_TEXTURE_CUBE_MAP_SEAMLESS = 0x884F


def _enable_seamless_cubes(ctx: moderngl.Context) -> None:
    # Core since 3.2: filtering across cube faces, which the prefiltered mips need.
    ctx.enable_direct(_GL_TEXTURE_CUBE_MAP_SEAMLESS)


# --- raw GL entry points moderngl lacks (render into a cube-map face/level) ---

_GL_FRAMEBUFFER = 0x8D40
_GL_COLOR_ATTACHMENT0 = 0x8CE0
_GL_TEXTURE_CUBE_MAP_POSITIVE_X = 0x8515
_raw: dict[str, object] = {}


def _gl_proc(name: str, restype, *argtypes):
    if name in _raw:
        return _raw[name]
    address = None
    # glvnd's libOpenGL dispatches core entry points to the current context (EGL or GLX).
    for lib in ("libOpenGL.so.0", "libGL.so.1"):
        try:
            handle = ctypes.CDLL(lib)
            address = ctypes.cast(getattr(handle, name), ctypes.c_void_p).value
            break
        except (OSError, AttributeError):
            continue
    if not address:
        try:
            egl = ctypes.CDLL("libEGL.so.1")
            egl.eglGetProcAddress.restype = ctypes.c_void_p
            egl.eglGetProcAddress.argtypes = [ctypes.c_char_p]
            address = egl.eglGetProcAddress(name.encode())
        except OSError:
            address = None
    if not address:
        raise RenderError(f"OpenGL entry point {name} not found; {_MESA_HINT}")
    fn = ctypes.CFUNCTYPE(restype, *argtypes)(address)
    _raw[name] = fn
    return fn


def attach_cube_face(ctx: moderngl.Context, cube: moderngl.TextureCube, face: int,
                     level: int = 0, *, depth=None) -> moderngl.Framebuffer:
    """A framebuffer whose colour attachment is ``face`` (GL order +X..-Z) at mip ``level`` of ``cube``.

    moderngl 5 cannot attach a cube face, so the framebuffer is made with a
    placeholder texture of the level's size (which sets its viewport) and its
    attachment is swapped with ``glFramebufferTexture2D``. Release it with
    :func:`release_cube_face_target` (also releases the placeholder).
    """
    w = max(1, cube.size[0] >> level)
    h = max(1, cube.size[1] >> level)
    placeholder = ctx.texture((w, h), cube.components, dtype=cube.dtype)
    fbo = ctx.framebuffer(color_attachments=[placeholder], depth_attachment=depth)
    fbo.use()
    attach = _gl_proc("glFramebufferTexture2D", None, ctypes.c_uint, ctypes.c_uint,
                      ctypes.c_uint, ctypes.c_uint, ctypes.c_int)
    attach(_GL_FRAMEBUFFER, _GL_COLOR_ATTACHMENT0, _GL_TEXTURE_CUBE_MAP_POSITIVE_X + face,
           cube.glo, level)
    fbo.extra = placeholder
    return fbo


def park_framebuffer(ctx: moderngl.Context) -> None:
    """Bind a small framebuffer kept for the context's lifetime.

    moderngl re-binds the framebuffer it last bound after creating a new one; if
    that one was released in between, GL reports GL_INVALID_OPERATION. Parking
    on a live framebuffer before a release avoids it.
    """
    extra = ctx.extra if isinstance(ctx.extra, dict) else None
    if extra is None:
        extra = ctx.extra = {}
    fbo = extra.get("sonda_park")
    if fbo is None:
        tex = ctx.texture((1, 1), 4)
        fbo = extra["sonda_park"] = ctx.framebuffer([tex])
        fbo.extra = tex
    fbo.use()


def release_cube_face_target(fbo: moderngl.Framebuffer) -> None:
    placeholder = fbo.extra
    park_framebuffer(fbo.ctx)
    fbo.release()
    if placeholder is not None:
        placeholder.release()


# --- shader programs -----------------------------------------------------------

_INCLUDE = re.compile(r'^\s*#include\s+"([^"]+)"\s*$', re.MULTILINE)


def _resolve_includes(text: str, seen: tuple[str, ...] = ()) -> str:
    def replace(match: re.Match) -> str:
        name = match.group(1)
        if name in seen:
            raise RenderError(f"shader include cycle through {name}")
        return _resolve_includes((SHADER_DIR / name).read_text(), seen + (name,))

    return _INCLUDE.sub(replace, text)


def shader_source(name: str, stage: str, defines: Mapping[str, object] | None = None) -> str:
    """GLSL 330 source of stage ``VERTEX_SHADER``/``FRAGMENT_SHADER`` of ``shaders/<name>.glsl``.

    Features are compile-time defines (``{"SH_ORDER": 2, "USE_AO": 1}``), injected
    before the file's text, as the glTF sample viewer does.
    """
    path = SHADER_DIR / f"{name}.glsl"
    if not path.is_file():
        raise RenderError(f"no shader program {name!r} (expected {path})")
    lines = ["#version 330 core", f"#define {stage}"]
    for key, value in sorted((defines or {}).items()):
        if value is False or value is None:
            continue
        lines.append(f"#define {key} {'' if value is True else value}".rstrip())
    return "\n".join(lines) + "\n" + _resolve_includes(path.read_text())


def load_program(ctx: moderngl.Context, name: str,
                 defines: Mapping[str, object] | None = None) -> moderngl.Program:
    """Compile ``shaders/<name>.glsl`` with ``defines``; cached per context and define set."""
    cache = _program_cache(ctx)
    key = (name, tuple(sorted((k, str(v)) for k, v in (defines or {}).items())))
    program = cache.get(key)
    if program is None:
        program = ctx.program(
            vertex_shader=shader_source(name, "VERTEX_SHADER", defines),
            fragment_shader=shader_source(name, "FRAGMENT_SHADER", defines),
        )
        cache[key] = program
    return program


def release_programs(ctx: moderngl.Context) -> None:
    """Release every program :func:`load_program` compiled for ``ctx`` (and the parking framebuffer)."""
    extra = ctx.extra if isinstance(ctx.extra, dict) else {}
    park = extra.pop("sonda_park", None)
    if park is not None:
        park.release()
        park.extra.release()
    cache = _program_cache(ctx)
    for program in cache.values():
        program.release()
    cache.clear()


def _program_cache(ctx: moderngl.Context) -> dict:
    extra = ctx.extra if isinstance(ctx.extra, dict) else None
    if extra is None:
        extra = {}
        ctx.extra = extra
    return extra.setdefault("sonda_programs", {})


# --- deterministic release ------------------------------------------------------


class ResourceList:
    """GL objects released together, newest first."""

    def __init__(self) -> None:
        self._items: list = []

    def add(self, obj):
        self._items.append(obj)
        return obj

    def remove(self, obj) -> None:
        """Forget ``obj`` (the caller releases it now)."""
        self._items = [o for o in self._items if o is not obj]

    def release(self) -> None:
        while self._items:
            obj = self._items.pop()
            release = getattr(obj, "release", None)
            if release is not None:
                release()


class Releasable:
    """Mixin: ``release()`` and use as a context manager."""

    def release(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def set_uniform(program: moderngl.Program, name: str, value) -> None:
    """Set a uniform if the compiled program kept it (drivers drop unused ones)."""
    import numpy as np

    if name not in program:
        return
    member = program[name]
    if isinstance(value, np.ndarray):
        member.write(np.ascontiguousarray(value, dtype="f4").tobytes())
    else:
        member.value = value


def mat_bytes(matrix) -> bytes:
    """A 4×4 (or 3×3) row-major NumPy matrix as GL's column-major float32 bytes."""
    import numpy as np

    return np.ascontiguousarray(np.asarray(matrix, dtype="f4").T).tobytes()


# --- timing ------------------------------------------------------------------------


class StageTimer:
    """Per-stage timings in milliseconds: GPU timer queries and/or CPU wall clock.

    ``mode="gpu"``: one ``ctx.query(time=True)`` per stage (GL_TIME_ELAPSED), read
    after the frame; a result the driver marks as unavailable (Mesa's llvmpipe
    returns 2³²−1 on a context's first query) is NaN. ``mode="wall"``: the stage
    is bracketed by ``ctx.finish()`` and timed with ``perf_counter`` (serialises
    the pipeline: for benchmarks on a software rasteriser, where GPU time is CPU
    time). ``mode="both"`` records both (``gpu_ms``, ``wall_ms``). ``None``: off.
    """

    def __init__(self, ctx: moderngl.Context, mode: str | None = "gpu"):
        if mode not in (None, "gpu", "wall", "both"):
            raise RenderError(f"timer mode {mode!r} must be None, 'gpu', 'wall' or 'both'")
        self.ctx = ctx
        self.mode = mode
        self._queries: dict[str, moderngl.Query] = {}
        self._used: list[str] = []
        self.wall_ms: dict[str, float] = {}
        self._gpu_ms: dict[str, float] = {}

    def begin_frame(self) -> None:
        self._used = []
        self.wall_ms = {}
        self._gpu_ms = {}

    @contextlib.contextmanager
    def stage(self, name: str):
        if self.mode is None:
            yield
            return
        import time

        gpu = self.mode in ("gpu", "both")
        wall = self.mode in ("wall", "both")
        if wall:
            self.ctx.finish()
            t0 = time.perf_counter()
        if gpu:
            query = self._queries.get(name)
            if query is None:
                query = self._queries[name] = self.ctx.query(time=True)
            with query:
                yield
            self._used.append(name)
        else:
            yield
        if wall:
            self.ctx.finish()
            self.wall_ms[name] = self.wall_ms.get(name, 0.0) + (time.perf_counter() - t0) * 1e3

    @property
    def gpu_ms(self) -> dict[str, float]:
        """GPU time per stage of the last frame (reads the queries: waits for the GPU)."""
        for name in self._used:
            if name in self._gpu_ms:
                continue
            elapsed = self._queries[name].elapsed
            self._gpu_ms[name] = float("nan") if elapsed >= 0xFFFFFFFF else elapsed / 1e6
        return dict(self._gpu_ms)

    @property
    def ms(self) -> dict[str, float]:
        """The preferred timing per stage: GPU time when measured, else wall time."""
        return self.gpu_ms if self.mode in ("gpu", "both") else dict(self.wall_ms)


_GL_TEXTURE_2D_ARRAY = 0x8C1A
_GL_RGB, _GL_RGBA = 0x1907, 0x1908
_GL_UNSIGNED_BYTE, _GL_FLOAT = 0x1401, 0x1406
_GL_UNPACK_ALIGNMENT = 0x0CF5


def upload_level(texture, level: int, data: np.ndarray, face: int | None = None) -> None:
    """Write mip ``level`` of a cube map (one ``face``, data (S, S, C)) or of a 2D array texture (every
    layer, data (L, S, S, C)) from uint8 or float32 texels: moderngl 5 writes level 0 of those only.
    The level must be allocated (``build_mipmaps`` allocates every level)."""
    data = np.ascontiguousarray(data)
    kind = _GL_UNSIGNED_BYTE if data.dtype == np.uint8 else _GL_FLOAT
    if kind == _GL_FLOAT:
        data = np.ascontiguousarray(data, np.float32)
    fmt = {3: _GL_RGB, 4: _GL_RGBA}[data.shape[-1]]
    texture.use(0)  # binds it to unit 0 on its own target
    _gl_proc("glPixelStorei", None, ctypes.c_uint, ctypes.c_int)(_GL_UNPACK_ALIGNMENT, 1)
    pointer = data.ctypes.data_as(ctypes.c_void_p)
    if face is None:
        layers, h, w = data.shape[:3]
        sub = _gl_proc("glTexSubImage3D", None, ctypes.c_uint, ctypes.c_int, ctypes.c_int, ctypes.c_int,
                       ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_uint, ctypes.c_uint,
                       ctypes.c_void_p)
        sub(_GL_TEXTURE_2D_ARRAY, level, 0, 0, 0, w, h, layers, fmt, kind, pointer)
    else:
        h, w = data.shape[:2]
        sub = _gl_proc("glTexSubImage2D", None, ctypes.c_uint, ctypes.c_int, ctypes.c_int, ctypes.c_int,
                       ctypes.c_int, ctypes.c_int, ctypes.c_uint, ctypes.c_uint, ctypes.c_void_p)
        sub(_GL_TEXTURE_CUBE_MAP_POSITIVE_X + face, level, 0, 0, w, h, fmt, kind, pointer)
