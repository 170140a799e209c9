"""The Mitsuba scene builder of experiments/ground_truth.py agrees with sonda's conventions.

Camera (pose, vertical fov, image orientation), the lat-long envmap mapping, the plane's placement
and the diffuse scale are checked with scenes whose answers are known in closed form:

* a linear environment L(d) = a + b·d (positive everywhere): the bare environment through the camera
  must equal L at :meth:`render.OrbitCamera.ray_directions` (a mirrored or rotated convention is
  off by up to 2|b|);
* a diffuse sphere under it: the irradiance is exactly E(n) = π a + (2π/3) b·n (the clamped cosine's
  SH coefficients Â_0 = π, Â_1 = 2π/3, Ramamoorthi & Hanrahan 2001; L has no band above 1), so the
  sphere reads albedo/π · E(n) at the normal of each pixel's hit point; sonda's renderer at SH
  order 2 must read the same;
* the ground plane under a uniform environment (the white furnace): plane pixels read the albedo
  and the sky reads 1, in Mitsuba's image and sonda's, exactly where :func:`plane_coverage` says.
"""

from __future__ import annotations

import numpy as np
import pytest

from _gl import gl_context, gl_module_context  # noqa: F401  (fixtures)
from experiments import _mitsuba_scene as ms

mi = ms.import_mitsuba(threads=2)
needs_mitsuba = pytest.mark.skipif(mi is None, reason="Mitsuba 3 not installed (pip install -e '.[test]')")

A = np.array([1.0, 0.8, 0.6])               # constant part per channel
B = np.array([[0.5, 0.3, -0.2],             # b per channel: rows R, G, B; columns x, y, z
              [-0.1, 0.4, 0.3],
              [0.2, -0.3, 0.4]])


def linear_env(h: int = 128, w: int = 256) -> np.ndarray:
    from irradiance import probe

    d = probe.directions(h, w, "equirect")
    return (A + d @ B.T).astype(np.float32)


def _camera():
    from render import OrbitCamera

    return OrbitCamera(azimuth=30.0, elevation=15.0, distance=2.4, fov=40.0, target=(0.0, 0.4, 0.0))


def _sphere_hits(camera, size, centre, radius):
    """Per pixel centre: (hit mask, world normal) of the camera ray against the sphere."""
    d = camera.ray_directions(size)
    o = np.asarray(camera.eye, np.float64) - np.asarray(centre, np.float64)
    b = d @ o
    c = o @ o - radius * radius
    disc = b * b - c
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    n = (o + t[..., None] * d) / radius
    return (disc > 0) & (t > 0), n


def _sphere_desc(probe, size):
    from render import sphere_mesh

    mesh = sphere_mesh(0.5, subdivisions=5, centre=(0.0, 0.5, 0.0))
    return ms.SceneDescription(mesh, probe, _camera(), size, object_albedo=(0.6, 0.6, 0.6))


@needs_mitsuba
def test_bare_environment_through_the_camera_matches_the_lat_long_convention():
    size = (40, 32)
    desc = _sphere_desc(linear_env(), size)
    spp = 32
    ref = ms.render_mitsuba(desc, spp=spp, max_depth=1, objects=False, plane=False, cache=False)
    expected = A + desc.camera.ray_directions(size) @ B.T
    # Each pixel is the mean of `spp` uniform positions in its box: L changes by at most |b|·Δ across it
    # (Δ = fov/height radians), so the mean's deviation from L at the centre has σ ≤ |b|Δ/√(12 spp);
    # allow 6σ (3840 values) plus 1e-3 for the envmap's bilinear lookup of a linear function on
    # 128 × 256 texels (second order: (π/128)²·|b|).
    sigma = np.linalg.norm(B, axis=1).max() * np.radians(desc.camera.fov) / size[1] / np.sqrt(12 * spp)
    assert np.abs(ref.image - expected).max() < 6 * sigma + 1e-3
    mirrored = A + (desc.camera.ray_directions(size) * np.array([-1, 1, 1])) @ B.T  # the failure this catches
    assert np.abs(mirrored - expected).max() > 0.3


@needs_mitsuba
def test_diffuse_sphere_reads_albedo_over_pi_times_the_closed_form_irradiance():
    size = (32, 32)
    desc = _sphere_desc(linear_env(), size)
    ref = ms.render_mitsuba(desc, spp=64, max_depth=2, plane=False, cache=False)
    hit, n = _sphere_hits(desc.camera, size, (0.0, 0.5, 0.0), 0.5)
    inside = ms.erode(hit, 1)
    expected = 0.6 / np.pi * (np.pi * A + (2 * np.pi / 3) * (n @ B.T))
    rel = (ref.image - expected)[inside] / expected[inside]
    sigma = (ref.noise_sigma()[inside] / expected[inside])
    # Bias: the mean over ~500 pixels of errors with per-pixel noise σ has standard error σ/√N;
    # 5 of those plus 0.5 % for the icosphere's facets (subdivision 5: the silhouette and the
    # interpolated normal's tilt) bound it.
    assert abs(rel.mean()) < 5 * np.sqrt(np.mean(sigma ** 2) / rel.size) + 5e-3
    # Per pixel: within 5 σ of the MC noise estimate, plus the same 0.5 % geometry allowance.
    assert np.all(np.abs(rel) < 5 * np.sqrt(np.mean(sigma ** 2)) + 5e-3)


@needs_mitsuba
@pytest.mark.gl
def test_sonda_sh_order_2_matches_mitsuba_on_the_sphere(gl_context):
    from render import RenderSettings

    size = (32, 32)
    desc = _sphere_desc(linear_env(), size)
    ref = ms.render_mitsuba(desc, spp=64, max_depth=2, plane=False, cache=False)
    renderer, env, _ = ms.sonda_renderer(gl_context, desc, ao=None)
    try:
        renderer.set_plane(None)
        hdr = renderer.render_hdr(desc.camera, size, RenderSettings(sh_order=2, ao=False))
    finally:
        renderer.release()
        env.release()
    inside = ms.erode(hdr[..., 3] >= 0.999, 1)
    mre, bias = ms.relative_error(hdr, ref.image, inside)
    sigma = np.mean(ref.noise_sigma().sum(-1)[inside] / ref.image.sum(-1)[inside])
    # SH order 2 is exact for a linear environment; what is left is float16 output (5e-4), the SH
    # projection's quadrature on 128×256 texels (< 1e-3) and MC noise: the bias within 1 %, the
    # per-pixel mean relative error within the noise's E|N(0, σ)| = 0.8 σ plus 1 %.
    assert abs(bias) < 0.01
    assert mre < 0.8 * sigma + 0.01


def _furnace_desc(size):
    from render import sphere_mesh

    probe = np.ones((16, 32, 3), np.float32)
    return ms.SceneDescription(sphere_mesh(0.5), probe, _camera(), size, plane_albedo=(0.5, 0.5, 0.5))


@needs_mitsuba
def test_plane_placement_matches_plane_coverage_in_mitsuba():
    size = (48, 32)
    desc = _furnace_desc(size)
    ref = ms.render_mitsuba(desc, spp=64, max_depth=2, objects=False, cache=False)
    cover = ms.plane_coverage(desc.camera, size, desc.plane_half_size)
    assert cover.sum() > 200 and (~cover).sum() > 200  # both the plane and the sky are in view
    inner, outer = ms.erode(cover, 1), ~ms.erode(~cover, 1)  # away from the edge (box filter mixes there)
    # White furnace: E = π on the plane, so it reads the albedo 0.5 on average; the MIS mix of BSDF
    # and envmap samples (half of the latter fall below the horizon) leaves per-pixel noise, whose
    # σ the two halves estimate: the plane's mean within 5 standard errors of 0.5, every pixel
    # within 0.2 (far below the 0.5 step to the sky). The sky is the emitter seen directly: exactly 1.
    plane = ref.image[inner]
    stderr = np.sqrt(np.mean(ref.noise_sigma()[inner] ** 2) / plane.size)
    assert abs(plane.mean() - 0.5) < 5 * stderr
    assert np.abs(plane - 0.5).max() < 0.2
    np.testing.assert_allclose(ref.image[~outer], 1.0, atol=1e-5)


@needs_mitsuba
@pytest.mark.gl
def test_sonda_and_mitsuba_cameras_see_the_plane_at_the_same_pixels(gl_context):
    from render import RenderSettings

    size = (48, 32)
    desc = _furnace_desc(size)
    ref = ms.render_mitsuba(desc, spp=64, max_depth=2, objects=False, cache=False)
    renderer, env, obj = ms.sonda_renderer(gl_context, desc, ao=None)
    try:
        obj.visible = False
        hdr = renderer.render_hdr(desc.camera, size, RenderSettings(sh_order=2, ao=False))
    finally:
        renderer.release()
        env.release()
    # Both read 0.5 on the plane and 1 in the sky; classify at 0.75 and compare pixel by pixel.
    # The box-filtered edge pixels may fall either side: allow one pixel per image column.
    a, b = hdr[..., :3].mean(-1) < 0.75, ref.image.mean(-1) < 0.75
    assert (a != b).sum() <= size[0]
    inner = ms.erode(ms.plane_coverage(desc.camera, size, desc.plane_half_size), 1)
    np.testing.assert_allclose(hdr[inner][:, :3], 0.5, atol=2e-3)  # float16 target: 2⁻¹¹ relative


def test_region_masks_split_object_and_plane():
    size = (40, 32)
    camera = _camera()
    alpha = np.zeros((size[1], size[0]))
    alpha[10:20, 15:25] = 1.0
    alpha[10, 15:25] = 0.5  # an antialiased edge row
    m = ms.region_masks(alpha, camera, size, 3.0)
    assert not (m["object"] & m["plane"]).any()
    assert m["object"].sum() == 7 * 8  # alpha = 1 on rows 11..19, columns 15..24; eroded by one pixel: 12..18 × 16..23
    assert not m["plane"][9:21, 14:26].any()  # no plane pixel touches the object's coverage
    cover = ms.plane_coverage(camera, size, 3.0)
    assert m["plane"].sum() < cover.sum() and m["plane"].sum() > 0.5 * cover.sum()


def test_relative_error_on_known_images():
    ref = np.full((4, 4, 3), 2.0, np.float32)
    img = ref.copy()
    img[0] *= 1.1   # one row 10 % too bright
    img[1] *= 0.8   # one row 20 % too dark
    mask = np.ones((4, 4), bool)
    mre, bias = ms.relative_error(img, ref, mask)
    assert mre == pytest.approx((0.1 + 0.2) / 4, rel=1e-6)
    assert bias == pytest.approx((0.1 - 0.2) / 4, rel=1e-6)
