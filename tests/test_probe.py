"""Probe mappings: directions, inverses, exact solid angles, resampling, GL cube faces."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from irradiance import InputError, probe

SHAPES = {
    "equirect": (32, 64),
    "angular": (40, 40),
    "mirrorball": (40, 40),
    "cross_vertical": (48, 36),
    "cross_horizontal": (36, 48),
    "cube": (12, 12),
}


def read_hdr_cv2(path):
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[..., ::-1].astype(np.float32)


def centres(h, w):
    return np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")


# --------------------------------------------------------------------------- solid angles
@pytest.mark.parametrize("mapping", list(SHAPES))
def test_solid_angles_sum_to_4pi(mapping):
    h, w = SHAPES[mapping]
    omega = probe.solid_angle(h, w, mapping)
    # Closed forms and shared edge integrals: exact up to float64 rounding.
    assert abs(omega.sum() - 4 * np.pi) < 1e-10
    assert np.all(omega >= 0)
    assert np.array_equal(probe.valid_mask(h, w, mapping), omega > 0)


def test_finite_distance_mirror_ball_covers_all_but_the_hidden_cone():
    d = 3.0
    omega = probe.solid_angle(64, 64, "mirrorball", distance=d)
    alpha_max = math.asin(1 / d)
    assert abs(omega.sum() - 2 * np.pi * (1 + math.cos(alpha_max))) < 1e-10


def test_equirect_solid_angle_formula():
    h, w = 8, 16
    omega = probe.solid_angle(h, w, "equirect")
    theta = np.pi * np.arange(h + 1) / h
    expected = (2 * np.pi / w) * (np.cos(theta[:-1]) - np.cos(theta[1:]))
    np.testing.assert_allclose(omega, np.repeat(expected[:, None], w, 1), rtol=1e-13)


def test_orthographic_mirror_ball_has_uniform_solid_angle_inside_the_disc():
    # θ = 2 asin ρ gives dΩ = 4 da db: every pixel wholly inside the disc is 4 (2/W)².
    n = 32
    omega = probe.solid_angle(n, n, "mirrorball")
    r, c = centres(n, n)
    a, b = 2 * c / n - 1, 1 - 2 * r / n
    inside = np.hypot(np.abs(a) + 1 / n, np.abs(b) + 1 / n) < 1  # farthest corner inside
    np.testing.assert_allclose(omega[inside], 4 * (2 / n) ** 2, rtol=1e-12)


def _midpoint_solid_angle(mapping, h, w, i, j, n=200, **kw):
    """Independent check: Σ over an n×n sub-grid of (sub-pixel area) · |∂d/∂row × ∂d/∂col|."""
    sub = (np.arange(n) + 0.5) / n
    rr, cc = np.meshgrid(i + sub, j + sub, indexing="ij")
    eps = 1e-5

    def dirs(r, c):
        plane_h = 6 * h if mapping == "cube" else h
        return probe._dirs_at(r, c, plane_h, w, mapping, kw.get("distance"))

    dr = (dirs(rr + eps, cc) - dirs(rr - eps, cc)) / (2 * eps)
    dc = (dirs(rr, cc + eps) - dirs(rr, cc - eps)) / (2 * eps)
    return np.linalg.norm(np.cross(dr, dc), axis=-1).sum() / n**2


@pytest.mark.parametrize("mapping,i,j", [
    ("angular", 5, 9), ("angular", 20, 20), ("angular", 0, 18),
    ("mirrorball", 3, 17), ("cube", 0, 0), ("cube", 5, 7), ("cross_vertical", 17, 14),
])
def test_pixel_solid_angles_match_jacobian_integration(mapping, i, j):
    h, w = SHAPES[mapping]
    omega = probe.solid_angle(h, w, mapping).reshape(-1, w)
    expected = _midpoint_solid_angle(mapping, h, w, i, j)
    # Midpoint rule on 200² sub-pixels: relative error ~ (1/200)² ≈ 3e-5 for a smooth
    # integrand; (0, 18) is cut by the angular map's rim, where the Jacobian drops to 0.
    assert abs(omega[i, j] - expected) < 1e-4 * expected


def test_mirror_ball_finite_distance_pixel_solid_angle():
    omega = probe.solid_angle(24, 24, "mirrorball", distance=2.5)
    expected = _midpoint_solid_angle("mirrorball", 24, 24, 7, 15, distance=2.5)
    assert abs(omega[7, 15] - expected) < 1e-4 * expected  # midpoint rule, as above


# --------------------------------------------------------------------------- directions
def test_equirect_convention():
    h, w = 16, 32
    d = probe.directions(h, w, "equirect")
    # Mitsuba: d = (sin θ sin φ, cos θ, −sin θ cos φ); the centre column looks to +Z.
    centre = probe._dirs_at(np.array(h / 2), np.array(w / 2), h, w, "equirect", None)
    np.testing.assert_allclose(centre, [0, 0, 1], atol=1e-15)
    edge = probe._dirs_at(np.array(h / 2), np.array(0.0), h, w, "equirect", None)
    np.testing.assert_allclose(edge, [0, 0, -1], atol=1e-15)
    quarter = probe._dirs_at(np.array(h / 2), np.array(w / 4), h, w, "equirect", None)
    np.testing.assert_allclose(quarter, [1, 0, 0], atol=1e-15)
    assert np.all(d[0, :, 1] > 0.99)  # row 0 is +Y


def test_angular_and_mirror_ball_centre_looks_back_to_the_camera():
    for mapping in ("angular", "mirrorball"):
        n = 64
        at = lambda r, c: probe._dirs_at(np.array(r), np.array(c), n, n, mapping, None)
        np.testing.assert_allclose(at(32, 32), [0, 0, 1], atol=1e-15)  # centre: +Z
        rim = at(32, 64)
        np.testing.assert_allclose(rim, [0, 0, -1], atol=1e-7)  # rim: −Z
    # Angular map: θ = πρ, so ρ = 1/2 to the right is +X and up is +Y.
    at = lambda r, c: probe._dirs_at(np.array(r), np.array(c), 64, 64, "angular", None)
    np.testing.assert_allclose(at(32, 48), [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(at(16, 32), [0, 1, 0], atol=1e-15)
    # Mirror ball: the normal at ρ = sin 45° is tilted 45°, reflecting −Z view rays to +X.
    at = lambda r, c: probe._dirs_at(np.array(r), np.array(c), 64, 64, "mirrorball", None)
    np.testing.assert_allclose(at(32, 32 + 32 * math.sqrt(0.5)), [1, 0, 0], atol=1e-12)


def test_mirror_ball_at_distance_is_a_physical_reflection():
    # Trace one ray by hand: camera at (0, 0, D), pixel at ρ = 0.6 to the right.
    dist, n = 4.0, 100
    rho = 0.6
    tan_a = rho / math.sqrt(dist**2 - 1)
    ray = np.array([tan_a, 0.0, -1.0]) / math.hypot(tan_a, 1)
    origin = np.array([0, 0, dist])
    b = origin @ ray
    t = -b - math.sqrt(b * b - (origin @ origin - 1))
    normal = origin + t * ray
    reflected = ray - 2 * (ray @ normal) * normal
    got = probe._dirs_at(np.array(50.0), np.array(50 + 50 * rho), n, n, "mirrorball", dist)
    np.testing.assert_allclose(got, reflected, atol=1e-12)


@pytest.mark.parametrize("mapping", list(SHAPES))
def test_pixels_inverts_directions(mapping):
    h, w = SHAPES[mapping]
    d = probe.directions(h, w, mapping)
    px = probe.pixels(d, h, w, mapping)
    valid = probe.valid_mask(h, w, mapping)
    if mapping == "cube":
        f, r, c = np.meshgrid(np.arange(6), np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
        np.testing.assert_allclose(px, np.stack([f, r, c], -1), atol=1e-9)
        return
    r, c = centres(h, w)
    if mapping in ("angular", "mirrorball"):
        valid &= np.hypot(2 * c / w - 1, 1 - 2 * r / h) < 1  # rim-cut pixels map to the rim
    np.testing.assert_allclose(px[valid], np.stack([r, c], -1)[valid], atol=1e-9)
    # And directions → pixels → directions on random directions.
    rng = np.random.default_rng(3)
    v = rng.normal(size=(500, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    back = probe._dirs_at(*probe.pixels(v, h, w, mapping).T, h, w, mapping, None)
    np.testing.assert_allclose(back, v, atol=1e-9)


def test_finite_distance_round_trip():
    h = w = 48
    d = probe.directions(h, w, "mirrorball", distance=2.0)
    px = probe.pixels(d, h, w, "mirrorball", distance=2.0)
    r, c = centres(h, w)
    inside = np.hypot(2 * c / w - 1, 1 - 2 * r / h) < 1
    np.testing.assert_allclose(px[inside], np.stack([r, c], -1)[inside], atol=1e-9)


def test_gl_cube_faces_follow_the_spec_major_axis_table():
    """The contract the renderer relies on: face k, row i, column j of cube data
    is GL's (s, t) = ((j+0.5)/S, (i+0.5)/S) on face k of +X, −X, +Y, −Y, +Z, −Z."""
    size = 8
    d = probe.directions(size, size, "cube")
    # Independent implementation of OpenGL 4.6 Table 8.19.
    for face in range(6):
        x, y, z = np.moveaxis(d[face], -1, 0)
        ax = np.argmax(np.abs(d[face]), -1)
        sign = np.sign(np.take_along_axis(d[face], ax[..., None], -1)[..., 0])
        gl_face = 2 * ax + (sign < 0)
        assert np.all(gl_face == face)
        sc, tc, ma = {
            0: (-z, -y, x), 1: (z, -y, -x), 2: (x, z, y),
            3: (x, -z, -y), 4: (x, -y, z), 5: (-x, -y, -z),
        }[face]
        s = (sc / np.abs(ma) + 1) / 2
        t = (tc / np.abs(ma) + 1) / 2
        rows, cols = centres(size, size)
        np.testing.assert_allclose(s, cols / size, atol=1e-12)
        np.testing.assert_allclose(t, rows / size, atol=1e-12)
    np.testing.assert_allclose(d[0, size // 2 - 1: size // 2 + 1, size // 2 - 1: size // 2 + 1].mean((0, 1)) /
                               np.linalg.norm(d[0, size // 2 - 1: size // 2 + 1, size // 2 - 1: size // 2 + 1].mean((0, 1))),
                               [1, 0, 0], atol=1e-12)
    # Top-left texel of +X (s, t ≈ 0): sc = −z = −1, tc = −y = −1 → direction ∝ (1, 1, 1).
    np.testing.assert_allclose(probe._dirs_at(np.array(0.0), np.array(0.0), 6 * size, size, "cube", None),
                               np.ones(3) / math.sqrt(3), atol=1e-12)


@pytest.mark.parametrize("mapping", ["cross_vertical", "cross_horizontal"])
def test_cross_is_an_unfolded_cube_centred_on_plus_z(mapping):
    h, w = SHAPES[mapping]
    s = w // 3 if mapping == "cross_vertical" else w // 4
    d = probe.directions(h, w, mapping)
    centre = d[s + s // 2 - 1: s + s // 2 + 1, s + s // 2 - 1: s + s // 2 + 1].mean((0, 1))
    np.testing.assert_allclose(centre / np.linalg.norm(centre), [0, 0, 1], atol=1e-12)
    # Seen from inside, upright and not mirrored: facing +Z with +Y up, the right is −X.
    assert d[s + s // 2, 2 * s - 1, 0] < 0 and d[s, s + s // 2, 1] > 0
    # Neighbouring pixels across every cell edge look in nearly the same direction:
    # adjacent texels are about one texel (≤ π/2 / s · √2) apart on the sphere.
    valid = probe.valid_mask(h, w, mapping)
    limit = math.cos(2.0 * (math.pi / 2) / s)
    for axis in (0, 1):
        a = d[:-1] if axis == 0 else d[:, :-1]
        b = d[1:] if axis == 0 else d[:, 1:]
        both = (valid[:-1] & valid[1:]) if axis == 0 else (valid[:, :-1] & valid[:, 1:])
        assert np.all(np.sum(a * b, -1)[both] > limit)
    # The faces a cross folds along but shows apart (e.g. −Z's edges) stay one texel off too.
    faces = {tuple(np.round(c)) for c in [d[s + s // 2, s // 2], d[s // 2, s + s // 2], d[2 * s + s // 2, s + s // 2]]}
    assert faces == {(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0)}


def test_beach_probe_mask_drops_the_caption(data_dir):
    image = read_hdr_cv2(data_dir / "probes" / "beach_probe.hdr")
    h, w = image.shape[:2]
    valid = probe.valid_mask(h, w, "angular")
    caption = image.max(-1) > 0
    caption[:560] = False
    caption[:, :440] = False  # the caption is in the bottom-right corner
    assert caption.sum() > 1000  # there is a caption
    r, c = centres(h, w)
    text = caption & (np.hypot(2 * c / w - 1, 1 - 2 * r / h) > 1.01)
    assert text.sum() > 1000 and not np.any(valid & text)
    # A rectangle can be masked on top of the disc.
    rect = probe.valid_mask(h, w, "angular", mask_rect=(100, 110, 300, 320))
    assert rect.sum() == valid.sum() - 200


# --------------------------------------------------------------------------- resampling
def _smooth(d):
    """A smooth positive test radiance, exact at any direction."""
    x, y, z = np.moveaxis(d, -1, 0)
    return np.stack([1.5 + 0.5 * x, 1.5 + 0.4 * y * z + 0.3 * y, 1.2 + 0.3 * x * y + 0.2 * z], -1)


def _make(mapping, h, w):
    d = probe.directions(h, w, mapping)
    v = _smooth(d)
    return np.where(probe.valid_mask(h, w, mapping)[..., None], v, 0).astype(np.float32)


@pytest.mark.parametrize("src", list(SHAPES))
@pytest.mark.parametrize("dst", ["equirect", "angular", "cube", "cross_vertical", "mirrorball"])
def test_resample_smooth_function_between_mappings(src, dst):
    sh = {"equirect": (64, 128), "angular": (96, 96), "mirrorball": (96, 96),
          "cross_vertical": (128, 96), "cross_horizontal": (96, 128), "cube": (32, 32)}[src]
    dh, dw = SHAPES[dst]
    out = probe.resample(_make(src, *sh), src, dst, (dh, dw))
    expected = _smooth(probe.directions(dh, dw, dst))
    valid = probe.valid_mask(dh, dw, dst)
    if dst in ("angular", "mirrorball"):
        r, c = centres(dh, dw)
        # Near the rim a pixel's footprint stretches over tens of degrees (the mirror
        # ball's dθ/dρ = 2/√(1−ρ²)), so its box mean is not its centre value: compare ρ < 0.9.
        valid &= np.hypot(2 * c / dw - 1, 1 - 2 * r / dh) < 0.9
    if src == "mirrorball":
        # The ball squeezes the 25° around −Z into its outer 1.2 pixels: no detail there.
        valid &= probe.directions(dh, dw, dst)[..., 2] > -math.cos(math.radians(25))
    # Box-filtered over a destination pixel, a function of curvature ≤ 1 differs from
    # its centre value by ≲ (pixel angle)²/24 ≈ 0.01; bilinear source error is smaller.
    np.testing.assert_allclose(out[valid], expected[valid], atol=0.02)


def test_round_trip_upsample_then_downsample_is_near_identity():
    src = _make("equirect", 32, 64)
    up = probe.resample(src, "equirect", "cube", 64)
    back = probe.resample(up, "cube", "equirect", (32, 64))
    # Two interpolations of a smooth field: second-order error at 32x64, ≈ 1e-3, except
    # the pole rows, whose box mean sits at the wedge's centroid (θ = 2/3 of the
    # row, not 1/2): ~1° × gradient 0.5 ≈ 0.009.
    np.testing.assert_allclose(back[2:-2], src[2:-2], atol=3e-3)
    np.testing.assert_allclose(back, src, atol=1.5e-2)


@pytest.mark.parametrize("dst,shape", [("cube", (32, 32)), ("angular", (128, 128)),
                                        ("equirect", (64, 128)), ("cross_horizontal", (96, 128))])
def test_resample_keeps_the_power_of_a_small_sun(data_dir, dst, shape):
    image = read_hdr_cv2(data_dir / "equirect" / "quarry_01_1k.hdr")
    omega = probe.solid_angle(512, 1024)
    power = np.einsum("hwc,hw->c", image.astype(np.float64), omega)
    lum = image.mean(-1) * omega
    top = np.sort(lum.ravel())[::-1][: lum.size // 1000]
    assert top.sum() > 0.5 * lum.sum()  # the sun: > 50 % of the power in 0.1 % of pixels
    out = probe.resample(image, "equirect", dst, shape)
    out_omega = probe.solid_angle(*shape, dst)
    out_power = out.reshape(-1, 3).astype(np.float64).T @ out_omega.ravel()
    np.testing.assert_allclose(out_power, power, rtol=5e-3)  # the 0.5 % budget


def test_cube_faces_for_the_renderer():
    # Radiance that encodes its own direction: each texel must hold its GL direction.
    d = probe.directions(64, 128, "equirect")
    image = (d + 2.0).astype(np.float32)
    faces = probe.cube_faces(image, "equirect", 16)
    assert faces.shape == (6, 16, 16, 3) and faces.dtype == np.float32
    expected = probe.directions(16, 16, "cube") + 2.0
    # Box filter of a linear field over a curved texel footprint: ≲ 1e-2.
    np.testing.assert_allclose(faces, expected, atol=1e-2)
    np.testing.assert_allclose(faces[0, 7:9, 7:9].mean((0, 1)), [3, 2, 2], atol=1e-2)  # +X centre


def test_masked_source_pixels_are_not_used():
    image = _make("equirect", 32, 64)
    image[10:12, 20:24] = 1e6  # a hot spot, masked away
    mask = np.ones((32, 64), bool)
    mask[10:12, 20:24] = False
    out = probe.resample(image, "equirect", "equirect", (16, 32), src_mask=mask)
    assert out.max() < 3


# --------------------------------------------------------------------------- errors
def test_bad_inputs():
    with pytest.raises(InputError, match="unknown mapping 'fisheye'"):
        probe.directions(8, 8, "fisheye")
    with pytest.raises(InputError, match="width = 2 × height"):
        probe.solid_angle(8, 8, "equirect")
    with pytest.raises(InputError, match="square"):
        probe.directions(8, 10, "angular")
    with pytest.raises(InputError, match="3:4"):
        probe.valid_mask(30, 30, "cross_vertical")
    bad = np.ones((8, 16, 3), np.float32)
    bad[2, 3, 1] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        probe.resample(bad, "equirect", "cube", 4)
    with pytest.raises(InputError, match="six faces"):
        probe.check_image(np.ones((5, 4, 4, 3)), "cube")
    with pytest.raises(InputError, match="distance"):
        probe.directions(8, 8, "mirrorball", distance=0.5)


@pytest.mark.parametrize("size", [32, 128])
def test_cube_faces_fast_path_keeps_power_and_constants(data_dir, size):
    image = read_hdr_cv2(data_dir / "equirect" / "quarry_01_1k.hdr")
    power = np.einsum("hwc,hw->c", image.astype(np.float64), probe.solid_angle(512, 1024))
    faces = probe.cube_faces(image, "equirect", size)
    out_power = faces.reshape(-1, 3).astype(np.float64).T @ probe.solid_angle(size, size, "cube").ravel()
    np.testing.assert_allclose(out_power, power, rtol=5e-3)  # the 0.5 % budget
    flat = probe.cube_faces(np.full((512, 1024, 3), 0.75, np.float32), "equirect", size)
    np.testing.assert_allclose(flat, 0.75, rtol=1e-6)  # rows of the plan sum to Ω_p: float32 rounding


@pytest.mark.parametrize("mapping, size, distance", [("angular", 64, None), ("mirrorball", 48, None),
                                                     ("mirrorball", 40, 2.5)])
def test_disc_solid_angles_from_one_quadrant_equal_the_whole_images_edge_integrals(mapping, size, distance):
    """The disc maps' solid angles are one quadrant's edge integrals, mirrored about both image axes:
    equal to the integrals over the whole image to 1e-12 of the largest pixel, exactly symmetric, and
    summing to 4π where the whole sphere is seen."""
    from irradiance.probe import _solid_angle_edges

    omega = probe.solid_angle(size, size, mapping, distance=distance)
    whole = _solid_angle_edges(np.arange(size + 1.0), np.arange(size + 1.0), size, size, mapping, distance)
    np.testing.assert_allclose(omega, whole, rtol=0, atol=1e-12 * whole.max())
    np.testing.assert_array_equal(omega, omega[::-1])
    np.testing.assert_array_equal(omega, omega[:, ::-1])
    if distance is None:
        assert omega.sum() == pytest.approx(4 * np.pi, rel=1e-12)
