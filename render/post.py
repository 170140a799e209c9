"""The HDR post chain: linear scene (RGBA16F) → glare → tone map → 8-bit sRGB.

Stages (each switchable in :class:`PostSettings`, each timed by :class:`~render.context.StageTimer`):

1. ``luminance``: log(δ + L_w) of the scene summed over blocks into a 256×256
   RG32F target (sum, count) whose mip chain reduces it on the GPU to the exact
   log-average over all scene pixels (Reinhard et al. 2002, eq. 1);
   ``adapt``: a 1×1 target follows it with L_a ← L_a + (L̄_w − L_a)(1 − e^(−Δt/τ))
   (temporal adaptation, preview only; stills use the current frame).
2. ``downsample`` + ``bright``: half resolution with the soft-knee bright pass in
   exposed units (threshold T, knee K·T), then a chain of further halvings (box filters: an odd size
   gives ⌊size/2⌋ texels, each the overlap-weighted mean of the up to 3 texels under it).
3. ``blur``: a separable Gaussian (σ = ``glare_sigma`` texels of each level) at four
   levels of the chain (1/2 … 1/16: four radii); with ``sparse_glare`` (default) each level first marks
   the cells of C × C texels (C = max(8, ⌈3σ⌉), the blur's reach) that hold a non-zero texel, dilated by
   one cell, and the two passes write the Gaussian's exact 0 without reading the level wherever their
   cell is unmarked (shaders/glare_mask.glsl; the bright pass is zero over most of a sunny frame, and the
   marks cost one read per texel); ``combine``: their sum weighted by ``glare_weights``,
   at half resolution, so that the tone map reads one glare texture (not four).
4. ``tonemap``: L = a/L̄_w · 2^EV · L_w, L_d = L (1 + L/L_white²)/(1 + L) (eq. 2, 4),
   plus the glare, then the sRGB transfer function into an RGBA8 target.

Public: :class:`PostSettings`, :class:`PostChain`.
"""

from __future__ import annotations

import dataclasses
import math

import moderngl
import numpy as np

from .context import Releasable, RenderError, ResourceList, StageTimer, load_program, park_framebuffer

GLARE_LEVELS = 4
_LUMINANCE_SIZE = 256


@dataclasses.dataclass(frozen=True)
class PostSettings:
    """Post-chain switches and parameters (units in the field comments)."""

    exposure_ev: float = 0.0        # 2^EV multiplies the scene
    tonemap: bool = True            # Reinhard 2002 with the log-average key; off: clamp(2^EV · L)
    key: float = 0.18               # Reinhard's key a
    white: float = 4.0              # L_white in exposed units (maps to display white)
    delta: float = 1e-4             # δ of the log average
    glare: bool = True
    threshold: float = 1.0          # bright pass threshold, exposed units
    knee: float = 0.5               # soft knee width as a fraction of the threshold
    glare_sigma: float = 2.0        # Gaussian σ in texels of each chain level
    glare_weights: tuple[float, float, float, float] = (0.08, 0.06, 0.04, 0.03)
    sparse_glare: bool = True       # blur only where a level is non-zero (the same image, faster)
    adaptation: bool = False        # temporal adaptation (preview)
    adaptation_tau: float = 0.5     # seconds
    srgb: bool = True

    def __post_init__(self):
        for name in ("exposure_ev", "key", "white", "delta", "threshold", "knee", "glare_sigma", "adaptation_tau"):
            if not math.isfinite(getattr(self, name)):
                raise RenderError(f"post setting {name}={getattr(self, name)!r} must be finite")
        if self.key <= 0 or self.white <= 0 or self.delta <= 0 or self.glare_sigma <= 0:
            raise RenderError("post settings key, white, delta and glare_sigma must be positive")
        if len(self.glare_weights) != GLARE_LEVELS:
            raise RenderError(f"glare_weights needs {GLARE_LEVELS} weights (one per chain level)")


def _halving(name: str, source, target) -> tuple[str, tuple[float, float]]:
    """The program that halves ``source`` to ``target`` (sizes): ``name``, or its box-filter variant
    ``name + "_box"`` where a size is odd; and the source texels per target texel along x and y."""
    ratio = (source[0] / target[0], source[1] / target[1])
    return (name if ratio == (2.0, 2.0) else name + "_box"), ratio


class PostChain(Releasable):
    """The GPU post chain for one output size. ``run(hdr_texture)`` → RGBA8 texture (and uint8 readback)."""

    def __init__(self, ctx: moderngl.Context, size: tuple[int, int], *, timer: StageTimer | None = None):
        self.ctx = ctx
        self.size = (int(size[0]), int(size[1]))
        self.timer = timer or StageTimer(ctx, None)
        self._res = ResourceList()
        r = self._res
        self._progs = {
            "loglum": load_program(ctx, "loglum"),
            "adapt": load_program(ctx, "adapt"),
            "down": load_program(ctx, "downsample"),
            "down_box": load_program(ctx, "downsample", {"BOX": 1}),
            "bright": load_program(ctx, "downsample", {"BRIGHT_PASS": 1}),
            "bright_box": load_program(ctx, "downsample", {"BRIGHT_PASS": 1, "BOX": 1}),
            "blur": load_program(ctx, "blur"),
            "blur_sparse": load_program(ctx, "blur", {"SPARSE": 1}),
            "mask_build": load_program(ctx, "glare_mask", {"BUILD": 1}),
            "mask_dilate": load_program(ctx, "glare_mask"),
            "tonemap": load_program(ctx, "tonemap"),
            "tonemap_glare": load_program(ctx, "tonemap", {"GLARE": 1}),
            "combine": load_program(ctx, "glare_combine"),
        }
        self._vaos = {k: r.add(ctx.vertex_array(p, [])) for k, p in self._progs.items()}
        # log-luminance reduction target
        self.loglum = r.add(ctx.texture((_LUMINANCE_SIZE,) * 2, 2, dtype="f4"))
        self.loglum.build_mipmaps()
        self.loglum_top = int(math.log2(_LUMINANCE_SIZE))
        self.loglum.filter = (moderngl.LINEAR_MIPMAP_NEAREST, moderngl.LINEAR)
        self._loglum_fbo = r.add(ctx.framebuffer([self.loglum]))
        self.adapted = [r.add(ctx.texture((1, 1), 1, np.zeros(1, "f4").tobytes(), dtype="f4")) for _ in range(2)]
        self._adapted_fbo = [r.add(ctx.framebuffer([t])) for t in self.adapted]
        self._current = 0
        # glare chain: level i has size / 2^(i+1)
        self.chain, self._chain_fbo, self.blurred, self._blur_fbo, self._tmp, self._tmp_fbo = [], [], [], [], [], []
        w, h = self.size
        for i in range(GLARE_LEVELS):
            w, h = max(1, w // 2), max(1, h // 2)
            for lst, fl in ((self.chain, self._chain_fbo), (self.blurred, self._blur_fbo), (self._tmp, self._tmp_fbo)):
                t = r.add(ctx.texture((w, h), 4, dtype="f2"))
                t.filter = (moderngl.LINEAR, moderngl.LINEAR)
                t.repeat_x = t.repeat_y = False
                lst.append(t)
                fl.append(r.add(ctx.framebuffer([t])))
        # the weighted sum of the blurred levels at the first level's size: the tone map's one glare read
        self.glare = r.add(ctx.texture(self.chain[0].size, 4, dtype="f2"))
        self.glare.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self.glare.repeat_x = self.glare.repeat_y = False
        self._glare_fbo = r.add(ctx.framebuffer([self.glare]))
        self._masks: dict[int, list] = {}  # cell size → per level (marks, dilated marks) and their framebuffers
        self.output = r.add(ctx.texture(self.size, 4, dtype="f1"))
        self._output_fbo = r.add(ctx.framebuffer([self.output]))
        self.log_average: float | None = None

    def reset_adaptation(self) -> None:
        for fbo in self._adapted_fbo:
            fbo.use()
            fbo.clear(0.0, 0.0, 0.0, 0.0)

    def run(self, scene: moderngl.Texture, settings: PostSettings = PostSettings(), *, dt: float = 0.0) -> moderngl.Texture:
        """Post-process the linear ``scene`` texture (size ``self.size``); returns the RGBA8 output texture."""
        if tuple(scene.size) != self.size:
            raise RenderError(f"scene texture is {scene.size}, post chain built for {self.size}")
        ctx = self.ctx
        ctx.disable(moderngl.DEPTH_TEST | moderngl.BLEND | moderngl.CULL_FACE)
        scene.filter = (moderngl.LINEAR, moderngl.LINEAR)
        scene.repeat_x = scene.repeat_y = False
        timer = self.timer
        auto = settings.tonemap
        if auto:
            with timer.stage("luminance"):
                self._loglum_fbo.use()
                scene.use(0)
                p = self._progs["loglum"]
                p["u_source"].value = 0
                p["u_delta"].value = settings.delta
                p["u_target_size"].value = _LUMINANCE_SIZE
                self._vaos["loglum"].render(moderngl.TRIANGLES, vertices=3)
                self.loglum.build_mipmaps()
            with timer.stage("adapt"):
                prev, nxt = self._current, 1 - self._current
                self._adapted_fbo[nxt].use()
                self.loglum.use(0)
                self.adapted[prev].use(1)
                p = self._progs["adapt"]
                p["u_log_luminance"].value = 0
                p["u_top_level"].value = self.loglum_top
                p["u_previous"].value = 1
                rate = 1.0 - math.exp(-dt / settings.adaptation_tau) if settings.adaptation else 1.0
                p["u_rate"].value = float(rate)
                self._vaos["adapt"].render(moderngl.TRIANGLES, vertices=3)
                self._current = nxt
        adapted = self.adapted[self._current]
        exposure = 2.0 ** settings.exposure_ev
        if settings.glare:
            with timer.stage("bright"):
                name, ratio = _halving("bright", scene.size, self.chain[0].size)
                p = self._progs[name]
                self._chain_fbo[0].use()
                scene.use(0)
                adapted.use(1)
                p["u_source"].value = 0
                p["u_adapted"].value = 1
                p["u_key"].value = settings.key
                p["u_exposure"].value = exposure
                p["u_threshold"].value = settings.threshold
                p["u_knee"].value = settings.knee
                p["u_auto_exposure"].value = int(auto)
                if name == "bright_box":
                    p["u_ratio"].value = ratio
                self._vaos[name].render(moderngl.TRIANGLES, vertices=3)
            with timer.stage("downsample"):
                for i in range(1, GLARE_LEVELS):
                    name, ratio = _halving("down", self.chain[i - 1].size, self.chain[i].size)
                    p = self._progs[name]
                    p["u_source"].value = 0
                    if name == "down_box":
                        p["u_ratio"].value = ratio
                    self._chain_fbo[i].use()
                    self.chain[i - 1].use(0)
                    self._vaos[name].render(moderngl.TRIANGLES, vertices=3)
            with timer.stage("blur"):
                name = "blur_sparse" if settings.sparse_glare else "blur"
                p, vao = self._progs[name], self._vaos[name]
                p["u_source"].value = 0
                p["u_sigma"].value = settings.glare_sigma
                masks = self._glare_masks(settings.glare_sigma) if settings.sparse_glare else None
                for i in range(GLARE_LEVELS):
                    w, h = self.chain[i].size
                    draw = {"vertices": 3}
                    if masks is not None:
                        _, dilated, _, _, cell = masks[i]
                        dilated.use(1)
                        p["u_mask"].value = 1
                        p["u_cell"].value = cell
                        p["u_level_size"].value = (float(w), float(h))
                        draw = {"vertices": 6, "instances": dilated.size[0] * dilated.size[1]}
                    for fbo, source, step in ((self._tmp_fbo[i], self.chain[i], (1.0 / w, 0.0)),
                                              (self._blur_fbo[i], self._tmp[i], (0.0, 1.0 / h))):
                        fbo.use()
                        if masks is not None:
                            fbo.clear(0.0, 0.0, 0.0, 1.0)  # what the blur of zeros writes
                        source.use(0)
                        p["u_step"].value = step
                        vao.render(moderngl.TRIANGLES, **draw)
            with timer.stage("combine"):
                p = self._progs["combine"]
                self._glare_fbo.use()
                for i in range(GLARE_LEVELS):
                    self.blurred[i].use(2 + i)
                    p[f"u_glare{i}"].value = 2 + i
                p["u_glare_weights"].value = tuple(float(x) for x in settings.glare_weights)
                self._vaos["combine"].render(moderngl.TRIANGLES, vertices=3)
        with timer.stage("tonemap"):
            p = self._progs["tonemap_glare" if settings.glare else "tonemap"]
            self._output_fbo.use()
            scene.use(0)
            adapted.use(1)
            if settings.glare:
                self.glare.use(2)
                p["u_glare"].value = 2
            p["u_scene"].value = 0
            p["u_adapted"].value = 1
            p["u_exposure"].value = exposure
            p["u_key"].value = settings.key
            p["u_white"].value = settings.white
            p["u_auto_exposure"].value = int(auto)
            p["u_tonemap"].value = int(settings.tonemap)
            p["u_srgb"].value = int(settings.srgb)
            self._vaos["tonemap_glare" if settings.glare else "tonemap"].render(moderngl.TRIANGLES, vertices=3)
        return self.output

    def _glare_masks(self, sigma: float) -> list:
        """Mark, for each chain level, the cells that the blur must compute (module doc, stage 3): the
        level's non-zero cells, then those dilated by one cell. Returns per level (marks, dilated marks,
        their framebuffers, cell size), made once per cell size."""
        ctx = self.ctx
        cell = max(8, int(math.ceil(3.0 * sigma)))
        masks = self._masks.get(cell)
        if masks is None:
            masks = []
            for level in self.chain:
                w, h = level.size
                size = (-(-w // cell), -(-h // cell))
                marks = [self._res.add(ctx.texture(size, 1, dtype="f1")) for _ in range(2)]
                for t in marks:
                    t.filter = (moderngl.NEAREST, moderngl.NEAREST)
                    t.repeat_x = t.repeat_y = False
                fbos = [self._res.add(ctx.framebuffer([t])) for t in marks]
                masks.append((marks[0], marks[1], fbos[0], fbos[1], cell))
            self._masks[cell] = masks
        build, dilate = self._progs["mask_build"], self._progs["mask_dilate"]
        build["u_source"].value = dilate["u_source"].value = 0
        build["u_cell"].value = cell
        for level, (marks, _, marks_fbo, dilated_fbo, _) in zip(self.chain, masks):
            marks_fbo.use()
            level.use(0)
            self._vaos["mask_build"].render(moderngl.TRIANGLES, vertices=3)
            dilated_fbo.use()
            marks.use(0)
            self._vaos["mask_dilate"].render(moderngl.TRIANGLES, vertices=3)
        return masks

    def adapted_luminance(self) -> float:
        """The adapted log-average luminance L̄_w the last tone map used (reads back one texel)."""
        return float(np.frombuffer(self.adapted[self._current].read(), np.float32)[0])

    def read_output(self) -> np.ndarray:
        """The last output as uint8 (H, W, 3), row 0 at the top (GL's bottom-left origin flipped)."""
        w, h = self.size
        data = np.frombuffer(self._output_fbo.read(components=3, dtype="f1"), np.uint8).reshape(h, w, 3)
        return data[::-1].copy()

    def release(self) -> None:
        park_framebuffer(self.ctx)
        self._res.release()
