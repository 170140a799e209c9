"""The HDR post chain: Reinhard 2002 against its formula, GPU log-average, exposure, glare, switches."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from _gl import gl_context, gl_module_context  # noqa: F401  (fixtures)
from render import PostChain, PostSettings, StageTimer

pytestmark = pytest.mark.gl


def _srgb(c):
    c = np.clip(c, 0, 1)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)


def _run(ctx, hdr, settings, timer=None):
    h, w = hdr.shape[:2]
    rgba = np.concatenate([hdr, np.ones((h, w, 1), np.float32)], -1)[::-1]  # GL rows bottom first
    tex = ctx.texture((w, h), 4, np.ascontiguousarray(rgba, np.float16).tobytes(), dtype="f2")
    with PostChain(ctx, (w, h), timer=timer) as chain:
        chain.run(tex, settings)
        out = chain.read_output()
        lum = chain.adapted_luminance() if settings.tonemap else None
    tex.release()
    return out, lum


def test_reinhard_matches_formula(gl_context, rng):
    # A scene of random luminances; L_avg = exp(mean log(δ + L_w)) over every pixel (Reinhard eq. 1).
    hdr = np.repeat(rng.uniform(0.05, 8.0, size=(48, 80, 1)), 3, axis=2).astype(np.float32)
    hdr = hdr.astype(np.float16).astype(np.float32)  # what the RGBA16F texture holds
    s = PostSettings(glare=False, key=0.18, white=2.0)
    out, lum = _run(gl_context, hdr, s)
    lw = hdr[..., 0] * (0.2126 + 0.7152 + 0.0722)
    l_avg = np.exp(np.mean(np.log(s.delta + lw)))
    assert lum == pytest.approx(l_avg, rel=1e-4)  # float32 sums and mip averages of 3840 logs
    l = s.key / l_avg * lw
    ld = l * (1 + l / s.white ** 2) / (1 + l)
    expected = np.round(_srgb(hdr * (ld / lw)[..., None]) * 255)
    # 8-bit quantisation: GL rounds to nearest, so ±1 code
    assert np.abs(out.astype(int) - expected).max() <= 1


def test_log_average_of_a_large_scene(gl_context, rng):
    # Bigger than the 256² reduction target and not a multiple of it: blocks still partition the scene.
    hdr = np.repeat(rng.uniform(0.01, 50.0, size=(300, 517, 1)), 3, axis=2).astype(np.float16).astype(np.float32)
    _, lum = _run(gl_context, hdr, PostSettings(glare=False))
    expected = np.exp(np.mean(np.log(1e-4 + hdr[..., 0])))
    assert lum == pytest.approx(expected, rel=1e-4)


def test_exposure_without_tonemap_doubles(gl_context):
    hdr = np.full((16, 16, 3), 0.2, np.float32)
    one, _ = _run(gl_context, hdr, PostSettings(glare=False, tonemap=False, exposure_ev=1.0))
    expected = np.round(_srgb(0.4) * 255)
    assert np.all(np.abs(one.astype(int) - expected) <= 1)


def test_glare_spreads_a_bright_spot_and_switches_off(gl_context):
    hdr = np.full((128, 128, 3), 0.05, np.float32)
    hdr[62:66, 62:66] = 200.0
    timer = StageTimer(gl_context, "gpu")
    on, _ = _run(gl_context, hdr, PostSettings(glare=True, tonemap=False), timer)
    assert {"bright", "downsample", "blur", "tonemap"} <= set(timer.ms)
    off, _ = _run(gl_context, hdr, PostSettings(glare=False, tonemap=False))
    gain = on.astype(float) - off.astype(float)
    near, mid, far = gain[54:58, 62:66].mean(), gain[30:34, 62:66].mean(), gain[0:4, 0:4].mean()
    # glare falls off with distance from the spot (Gaussians of growing radius, weights decreasing)
    assert near > mid > far >= 0, (near, mid, far)
    assert near > 20
    # with glare off the background is the exposed scene itself
    np.testing.assert_array_equal(off[:50, :50], np.round(_srgb(0.05) * 255).astype(np.uint8))


def test_timer_modes(gl_context):
    hdr = np.full((32, 32, 3), 1.0, np.float32)
    timer = StageTimer(gl_context, "wall")
    _run(gl_context, hdr, PostSettings(), timer)
    assert set(timer.ms) >= {"luminance", "adapt", "bright", "downsample", "blur", "tonemap"}
    assert all(v >= 0 for v in timer.ms.values())


def test_bad_settings_are_rejected():
    from render import RenderError

    with pytest.raises(RenderError, match="key"):
        PostSettings(key=0.0)
    with pytest.raises(RenderError, match="glare_weights"):
        PostSettings(glare_weights=(1.0, 1.0))


def test_post_process_of_an_array_matches_the_texture_path(gl_context, rng):
    from render import Environment, Renderer

    hdr = rng.uniform(0.0, 3.0, size=(24, 40, 3)).astype(np.float16).astype(np.float32)
    with Environment.uniform(gl_context, 1.0) as env, Renderer(gl_context, env) as r:
        out = r.post_process(hdr, PostSettings(glare=False))
    direct, _ = _run(gl_context, hdr, PostSettings(glare=False))
    np.testing.assert_array_equal(out, direct)


def test_temporal_adaptation_follows_exponential_decay(gl_context):
    # L_a <- L_a + (L_avg - L_a)(1 - exp(-dt/tau)): one step from a dark to a bright scene.
    dark = np.full((16, 16, 3), 0.1, np.float32)
    bright = np.full((16, 16, 3), 2.0, np.float32)
    settings = PostSettings(glare=False, adaptation=True, adaptation_tau=0.5)
    textures = []
    for img in (dark, bright):
        rgba = np.concatenate([img, np.ones((16, 16, 1), np.float32)], -1)
        textures.append(gl_context.texture((16, 16), 4, rgba.astype(np.float16).tobytes(), dtype="f2"))
    with PostChain(gl_context, (16, 16)) as chain:
        chain.run(textures[0], settings, dt=0.1)  # first frame: starts at the scene's own value
        first = chain.adapted_luminance()
        chain.run(textures[1], settings, dt=0.1)
        second = chain.adapted_luminance()
    for t in textures:
        t.release()
    y = 0.2126 + 0.7152 + 0.0722  # luminance of a grey pixel of value 1
    l_dark, l_bright = 1e-4 + 0.1 * y, 1e-4 + 2.0 * y  # exp(mean log(δ + L)) of a constant scene
    assert first == pytest.approx(l_dark, rel=1e-3)
    expected = l_dark + (l_bright - l_dark) * (1 - np.exp(-0.1 / 0.5))
    assert second == pytest.approx(expected, rel=1e-3)


def test_blur_is_the_gaussian(gl_context):
    # One blur pass over an impulse reproduces the normalised Gaussian kernel (σ = 2, |x| ≤ 6).
    import moderngl

    from render.context import load_program, park_framebuffer

    w = 32
    img = np.zeros((1, w, 4), np.float32)
    img[0, 16, :3] = 1.0
    src = gl_context.texture((w, 1), 4, img.astype(np.float16).tobytes(), dtype="f2")
    src.filter = (moderngl.LINEAR, moderngl.LINEAR)
    src.repeat_x = src.repeat_y = False
    dst = gl_context.texture((w, 1), 4, dtype="f4")
    fbo = gl_context.framebuffer([dst])
    prog = load_program(gl_context, "blur")
    vao = gl_context.vertex_array(prog, [])
    fbo.use()
    src.use(0)
    prog["u_source"].value = 0
    prog["u_step"].value = (1.0 / w, 0.0)
    prog["u_sigma"].value = 2.0
    vao.render(moderngl.TRIANGLES, vertices=3)
    out = np.frombuffer(dst.read(), np.float32).reshape(w, 4)[:, 0]
    park_framebuffer(gl_context)
    for obj in (vao, fbo, dst, src):
        obj.release()
    x = np.arange(-6, 7)
    kernel = np.exp(-x ** 2 / 8.0)
    kernel /= kernel.sum()
    # bilinear weights are 8-bit fixed point in llvmpipe's sampler (and GPUs'): ~1/256 of each tap
    np.testing.assert_allclose(out[10:23], kernel, atol=2e-3)
    assert abs(out.sum() - 1.0) < 1e-3


def _glare_levels(ctx, hdr, settings):
    """The blurred glare levels and the combined glare the tone map reads (float32, GL rows)."""
    h, w = hdr.shape[:2]
    rgba = np.concatenate([hdr, np.ones((h, w, 1), np.float32)], -1)[::-1]
    tex = ctx.texture((w, h), 4, np.ascontiguousarray(rgba, np.float16).tobytes(), dtype="f2")
    with PostChain(ctx, (w, h)) as chain:
        chain.run(tex, settings)
        levels = [np.frombuffer(t.read(), np.float16).reshape(t.size[1], t.size[0], 4).astype(np.float32)
                  for t in [*chain.blurred, chain.glare]]
        out = chain.read_output()
    tex.release()
    return levels, out


@pytest.mark.parametrize("size, sigma", [((203, 117), 2.0), ((160, 96), 3.3), ((96, 64), 0.6)],
                         ids=["odd-size", "wide", "narrow"])
def test_sparse_glare_is_the_dense_glare_bit_for_bit(gl_context, rng, size, sigma):
    """The sparse blur (marked cells only, the rest the clear's zeros) gives the dense blur's glare exactly:
    spots at the corners and edges (where the blur clamps), in the middle, and a scene bright everywhere."""
    w, h = size
    hdr = np.full((h, w, 3), 0.05, np.float32)
    for y, x in ((0, 0), (h - 1, w - 1), (0, w - 1), (h // 2, 3), (h // 3, w // 2)):
        hdr[max(0, y - 1): y + 2, max(0, x - 1): x + 2] = rng.uniform(20.0, 200.0, 3)
    bright = rng.uniform(0.0, 40.0, (h, w, 3)).astype(np.float32)
    # the bright scene without the key's normalisation, so that most of it passes the threshold
    for scene, zeros, tonemap in ((hdr, 0.3, True), (bright, 0.0, False)):
        settings = PostSettings(glare_sigma=sigma, tonemap=tonemap)
        dense, dense_out = _glare_levels(gl_context, scene, dataclasses.replace(settings, sparse_glare=False))
        sparse, sparse_out = _glare_levels(gl_context, scene, settings)
        assert dense[0][..., :3].max() > 0.1 and dense[3][..., :3].max() > 0.0  # glare at every level
        for a, b in zip(dense, sparse):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(dense_out, sparse_out)
        # the dark scene's first level is mostly the exact zero that the sparse blur does not compute
        assert np.mean(sparse[0][..., :3].max(-1) == 0.0) >= zeros


def test_odd_sizes_keep_every_row_and_column_of_the_glare_chain(gl_context):
    """Halving an odd size box-filters up to 3 texels (a one-texel line is not skipped, as a single
    bilinear tap at each block centre skipped it): every chain level keeps the bright pass's mean."""
    from render.post import GLARE_LEVELS

    h, w = 117, 203
    hdr = np.full((h, w, 3), 0.01, np.float32)
    hdr[50:53, 100:103] = 100.0  # a 3 x 3 spot: one column of the first level after the halving
    rgba = np.concatenate([hdr, np.ones((h, w, 1), np.float32)], -1)[::-1]
    tex = gl_context.texture((w, h), 4, np.ascontiguousarray(rgba, np.float16).tobytes(), dtype="f2")
    with PostChain(gl_context, (w, h)) as chain:
        chain.run(tex, PostSettings(tonemap=False))
        means = [np.frombuffer(t.read(), np.float16).astype(np.float64).reshape(-1, 4)[:, :3].mean(0)
                 for t in chain.chain]
    tex.release()
    assert len(means) == GLARE_LEVELS and means[0].max() > 0.01
    for m in means[1:]:
        np.testing.assert_allclose(m, means[0], rtol=5e-3)
