"""irradiance.Response: constructors against closed forms, JSON round trip, application, EMoR, DoRF."""

from __future__ import annotations

import json

import numpy as np
import pytest

from irradiance import InputError, Response, dorf_curves, emor_basis, load_dorf

CODES = np.arange(256)


def _srgb_decode(b):
    b = np.asarray(b, dtype=np.float64)
    return np.where(b <= 0.04045, b / 12.92, ((b + 0.055) / 1.055) ** 2.4)


# --- constructors ----------------------------------------------------------------
def test_srgb_matches_iec_61966_2_1_at_known_points():
    r = Response.srgb(anchor=None)
    g = r.log_exposure[:, 0]
    # code 10 is on the linear segment (10/255 = 0.039 ≤ 0.04045), 200 on the power segment
    assert g[10] == pytest.approx(np.log(10 / 255 / 12.92), abs=1e-12)
    assert g[200] == pytest.approx(np.log(((200 / 255 + 0.055) / 1.055) ** 2.4), abs=1e-12)
    assert g[255] == 0.0  # white: x = 1
    # the standard's own table value: decode(0.5) = 0.214041 (to its 6 printed digits)
    assert np.exp(Response.srgb(16, 1, anchor=None).inverse(np.array([0.5 * 65535]))[0]) == pytest.approx(
        0.214041, abs=1e-6)
    # code 0 is floored at half a code (documented), so g is finite
    assert g[0] == pytest.approx(np.log(0.5 / 255 / 12.92), abs=1e-12)


def test_anchor_pins_mid_code_and_shifts_only():
    free = Response.srgb(anchor=None).log_exposure
    pinned = Response.srgb().log_exposure
    assert np.all(pinned[128] == 0.0)
    np.testing.assert_allclose(pinned, free - free[128], atol=1e-14)
    np.testing.assert_allclose(Response.srgb(anchor=200).log_exposure, free - free[200], atol=1e-14)


def test_gamma_and_linear_closed_forms():
    g = Response.gamma(2.2, channels=1, anchor=None).log_exposure[:, 0]
    np.testing.assert_allclose(g[1:], 2.2 * np.log(CODES[1:] / 255), atol=1e-12)
    assert g[0] == pytest.approx(2.2 * np.log(0.5 / 255), abs=1e-12)
    lin = Response.linear(bit_depth=10, channels=("Y",), anchor=None).log_exposure[:, 0]
    np.testing.assert_allclose(lin[1:], np.log(np.arange(1, 1024) / 1023), atol=1e-12)
    # a linear curve is the polynomial x = b (Mitsunaga & Nayar with c = (0, 1))
    np.testing.assert_allclose(Response.polynomial([0.0, 1.0]).log_exposure, Response.linear().log_exposure,
                               atol=1e-12)


def test_emor_zero_coefficients_give_the_mean_curve_f0():
    e, f0, h = emor_basis(25)
    assert e.shape == f0.shape == (1024,) and h.shape == (25, 1024)
    np.testing.assert_allclose(e, np.linspace(0, 1, 1024), atol=1e-6)  # printed to 7 digits in the file
    assert f0[0] == 0.0 and f0[-1] == 1.0
    assert not e.flags.writeable  # cached constants must not be mutable
    r = Response.emor(np.zeros(5), anchor=None)
    x = np.exp(r.log_exposure[1:, 0])
    # inverting the piecewise-linear f0 and evaluating it again is exact up to float64 rounding
    np.testing.assert_allclose(np.interp(x, e, f0), CODES[1:] / 255, atol=1e-12)
    assert r.model == "emor" and r.parameters == {"coefficients": [0.0] * 5}


def test_emor_coefficients_change_the_curve_as_the_basis_says():
    e, f0, h = emor_basis(3)
    c = np.array([0.5, -0.2, 0.1])
    r = Response.emor(c, channels=1, anchor=None)
    x = np.exp(r.log_exposure[1:, 0])
    np.testing.assert_allclose(np.interp(x, e, f0 + c @ h), CODES[1:] / 255, atol=1e-9)


def test_emor_file_parse_errors_name_the_block(tmp_path):
    bad = tmp_path / "emor.txt"
    bad.write_text("E = \n0 1 2\nf0 = \n1 2\n")
    with pytest.raises(InputError, match=r"emor.txt: block 'E' must hold 1024 numbers; found 3"):
        emor_basis(2, path=bad)


def test_dorf_loads_201_monotone_curves(data_dir):
    irradiance, brightness = dorf_curves(data_dir / "crf" / "dorf" / "201_CRF_data.mat")
    assert irradiance.shape == brightness.shape == (201, 1024)
    curves = load_dorf()
    assert len(curves) == 201
    g = np.stack([r.log_exposure[:, 0] for r in curves])
    assert np.all(np.isfinite(g))
    assert np.all(np.diff(g, axis=1) >= 0)  # measured curves are monotone: so is their inverse
    assert np.all(g[:, 128] == 0.0)
    assert curves[7].model == "dorf" and curves[7].parameters == {"index": 7}
    # the inverse really inverts the measured curve: B(I(z)) = z/255 for z ≥ 1
    x = np.exp(curves[7].log_exposure[1:, 0] - curves[7].log_exposure[255, 0])
    np.testing.assert_allclose(np.interp(x, irradiance[7], brightness[7]), CODES[1:] / 255, atol=1e-6)


def test_from_curve_collapses_flat_runs_and_refuses_unnormalised_curves():
    i = np.linspace(0, 1, 11)
    b = np.array([0, 51, 51, 51, 102, 0.5 * 255, 0.6 * 255, 0.7 * 255, 0.8 * 255, 0.9 * 255, 255]) / 255
    r = Response.from_curve(i, b, channels=1, anchor=None)
    # the flat run B = 51/255 over I ∈ [0.1, 0.3] maps to its middle: code 51 ↦ I = 0.2
    assert np.exp(r.inverse(np.array([51]))[0]) == pytest.approx(0.2, abs=1e-12)
    with pytest.raises(InputError, match="brightness spans .* normalise it to \\[0, 1\\]"):
        Response.from_curve(i, b * 255)
    with pytest.raises(InputError, match="irradiance holds NaN"):
        Response.from_curve(np.full(11, np.nan), b)


# --- application -------------------------------------------------------------------
@pytest.mark.parametrize("response", [Response.srgb(), Response.gamma(1.8), Response.emor([0.3, 0.1]),
                                      Response.linear(bit_depth=12)], ids=["srgb", "gamma", "emor", "linear12"])
def test_forward_inverts_inverse_exactly_at_every_code(response):
    z = np.stack([np.arange(response.levels)] * 3, axis=-1)
    np.testing.assert_array_equal(response.forward(response.inverse(z)), z)


def test_inverse_interpolates_float_codes_and_exposure_divides_by_time():
    r = Response.gamma(2.2)
    g = r.log_exposure
    mid = r.inverse(np.array([[127.5, 10.25, 0.0]]))[0]
    assert mid[0] == pytest.approx(0.5 * (g[127, 0] + g[128, 0]), abs=1e-14)
    assert mid[1] == pytest.approx(0.75 * g[10, 1] + 0.25 * g[11, 1], abs=1e-14)
    np.testing.assert_allclose(r.exposure(np.array([[200, 200, 200]]), 0.25)[0], np.exp(g[200]) / 0.25, rtol=1e-14)


def test_forward_uses_the_monotone_envelope_and_clips():
    g = Response.srgb(channels=1).log_exposure[:, 0].copy()
    g[100:110] = g[99] - 0.01  # a dip, as a noisy recovered curve may have
    r = Response(g, 8, ("Y",), model="debevec")
    codes = r.forward(np.linspace(g.min() - 1, g.max() + 1, 5001))
    assert np.all(np.diff(codes) >= 0)
    assert codes[0] == 0.0 and codes[-1] == 255.0  # below g(0) → 0, above g(255) → 255
    # the envelope is flat over codes 99..109 (value g[99]): forward(g[99]) is the run's middle
    assert r.forward(np.array([g[99]]))[0] == pytest.approx(104.0)
    assert r.forward(np.array([-np.inf]))[0] == 0.0


def test_application_errors_name_the_problem():
    r = Response.srgb()
    with pytest.raises(InputError, match="codes span 0..256; a 8-bit response takes 0..255"):
        r.inverse(np.array([[0, 256, 3]]))
    with pytest.raises(InputError, match="last axis must hold the response's 3 channels"):
        r.inverse(np.zeros((4, 2), dtype=np.uint8))
    with pytest.raises(InputError, match="log_exposure holds NaN"):
        r.forward(np.full((2, 3), np.nan))
    with pytest.raises(InputError, match="time must be positive"):
        r.exposure(np.zeros((1, 3), dtype=np.uint8), -1.0)


# --- validation ------------------------------------------------------------------------
def test_constructor_validation():
    with pytest.raises(InputError, match=r"not finite at code 5, channel 0"):
        g = np.zeros((256, 1))
        g[5, 0] = -np.inf
        Response(g, 8)
    with pytest.raises(InputError, match=r"a 8-bit response needs \(256, C\)"):
        Response(np.zeros((255, 3)), 8)
    with pytest.raises(InputError, match="channels names 2 channels but log_exposure has 3"):
        Response(np.zeros((256, 3)), 8, ("R", "G"))
    with pytest.raises(InputError, match="parameters.gamma is nan"):
        Response(np.zeros((256, 1)), 8, parameters={"gamma": float("nan")})
    with pytest.raises(InputError, match="gamma=-1.0"):
        Response.gamma(-1.0)


def test_log_exposure_is_a_read_only_copy():
    g = np.linspace(-5, 1, 256)
    r = Response(g, 8)
    g[0] = 100.0
    assert r.log_exposure[0, 0] == -5.0
    with pytest.raises(ValueError):
        r.log_exposure[0, 0] = 1.0


# --- JSON --------------------------------------------------------------------------------
def _recovered_like() -> Response:
    rng = np.random.default_rng(3)
    g = np.cumsum(rng.uniform(0.001, 0.05, size=(256, 3)), axis=0)
    g -= g[128]
    return Response(g, 8, ("R", "G", "B"), model="debevec", parameters={"samples": np.int64(5000)},
                    smoothness=12.5, diagnostics={"residual_rms": np.float32(0.031), "per_channel": np.ones(3),
                                                  "condition": float("inf"), "timings": {"solve_s": 0.02}})


def test_json_round_trip_is_exact(tmp_path):
    r = _recovered_like()
    # NumPy values become JSON types; a non-finite diagnostic becomes null (documented)
    assert r.parameters == {"samples": 5000}
    assert r.diagnostics["condition"] is None and r.diagnostics["per_channel"] == [1.0, 1.0, 1.0]
    path = r.save(tmp_path / "response.json")
    back = Response.load(path)
    assert back == r
    np.testing.assert_array_equal(back.log_exposure, r.log_exposure)  # bit-exact float64
    doc = json.loads(path.read_text())
    assert doc["schema"] == "sonda.response" and doc["version"] == 1
    assert len(doc["g"]) == 3 and len(doc["g"][0]) == 256 and doc["smoothness"] == 12.5
    assert Response.from_dict(r.to_dict()) == r
    for made in (Response.srgb(12), Response.emor([0.1]), load_dorf(bit_depth=10, channels=1)[3]):
        assert Response.from_dict(json.loads(made.to_json())) == made


def test_save_is_atomic_and_does_not_overwrite(tmp_path):
    path = tmp_path / "response.json"
    Response.srgb().save(path)
    with pytest.raises(InputError, match="already exists; pass overwrite=True"):
        Response.linear().save(path)
    assert Response.load(path).model == "srgb"
    Response.linear().save(path, overwrite=True)
    assert Response.load(path).model == "linear"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["response.json"]  # no temporary left


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("g"), r"missing key 'g'"),
    (lambda d: d.update(schema="other"), r"key 'schema' is 'other'"),
    (lambda d: d.update(version=7), r"key 'version' is 7"),
    (lambda d: d.update(bit_depth=10), r"key 'g' must hold 3 lists \(one per channel\) of 1024 numbers"),
    (lambda d: d.update(channels=["R", "G"]), r"key 'g' must hold 2 lists"),
    (lambda d: d["g"][1].__setitem__(4, "x"), r"key 'g' holds values that are not numbers"),
    (lambda d: d.update(smoothness="big"), r"key 'smoothness' must be a number or null"),
    (lambda d: d.update(parameters=[1]), r"key 'parameters' must be a JSON object"),
])
def test_bad_json_names_the_file_and_key(tmp_path, edit, message):
    doc = Response.srgb().to_dict()
    edit(doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=rf"bad.json: {message}"):
        Response.load(path)


def test_unreadable_and_invalid_json_files(tmp_path):
    with pytest.raises(InputError, match=r"cannot read response .*missing.json"):
        Response.load(tmp_path / "missing.json")
    path = tmp_path / "broken.json"
    path.write_text('{"schema": "sonda.response", ')
    with pytest.raises(InputError, match=r"broken.json is not valid JSON"):
        Response.load(path)


def test_dorf_bad_files(tmp_path):
    with pytest.raises(InputError, match=r"cannot read DoRF file .*nothing.mat"):
        dorf_curves(tmp_path / "nothing.mat")
    import scipy.io

    scipy.io.savemat(tmp_path / "other.mat", {"I": np.zeros((2, 4))})
    with pytest.raises(InputError, match=r"other.mat: no variable 'B'"):
        dorf_curves(tmp_path / "other.mat")
