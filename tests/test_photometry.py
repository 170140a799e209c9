"""Photometry: luminance weights, the log-average key, EV100 and the meter equation, against hand numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from irradiance import InputError, Stack, ShotMetadata, load_stack
from irradiance.photometry import (METER_K, calibrate_absolute, ev100, log_average_luminance, luminance,
                                   reflected_meter_luminance)


def test_luminance_uses_rec709_weights():
    rgb = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [2.0, 3.0, 5.0]], np.float32)
    # By hand: 2*0.2126 + 3*0.7152 + 5*0.0722 = 0.4252 + 2.1456 + 0.361 = 2.9318
    np.testing.assert_allclose(luminance(rgb), [0.2126, 0.7152, 0.0722, 2.9318], rtol=1e-6)  # float32
    assert luminance(np.ones((4, 5, 3))).shape == (4, 5)
    np.testing.assert_array_equal(luminance(np.full((2, 2, 1), 7.0)), np.full((2, 2), 7.0))


def test_luminance_refuses_nan_and_wrong_shape():
    with pytest.raises(InputError, match="rgb holds 1 non-finite"):
        luminance(np.array([[np.nan, 0.0, 0.0]]))
    with pytest.raises(InputError, match=r"rgb must have shape \(\.\.\., 3\)"):
        luminance(np.ones((3, 4)))


def test_log_average_luminance_reinhard_eq1():
    # Two pixels of luminance 1 and 100 (grey RGB): exp(mean(log(δ + L))).
    lum = np.array([[1.0, 100.0]])
    expected = math.exp((math.log(1e-4 + 1.0) + math.log(1e-4 + 100.0)) / 2)  # ≈ 10
    assert log_average_luminance(lum) == pytest.approx(expected, rel=1e-12)
    rgb = np.repeat(lum[..., None], 3, axis=-1)
    assert log_average_luminance(rgb) == pytest.approx(expected, rel=1e-6)  # float32 weights sum
    # A black pixel stays finite thanks to δ: log-average of (0, 1) is sqrt(δ·(1+δ)).
    assert log_average_luminance(np.array([[0.0, 1.0]]), delta=1e-2) == pytest.approx(math.sqrt(1e-2 * 1.01))
    mask = np.array([[False, True]])
    assert log_average_luminance(lum, mask=mask) == pytest.approx(100.0 + 1e-4)


def test_log_average_luminance_bad_input():
    with pytest.raises(InputError, match="delta must be a small positive"):
        log_average_luminance(np.ones((2, 2)), delta=0)
    with pytest.raises(InputError, match="negative luminance"):
        log_average_luminance(-np.ones((2, 2)))
    with pytest.raises(InputError, match="mask selects no pixels"):
        log_average_luminance(np.ones((2, 2)), mask=np.zeros((2, 2), bool))


def test_ev100_hand_values():
    assert ev100(1.0, 1.0, 100) == 0.0  # the definition's origin
    assert ev100(16, 1 / 100, 100) == pytest.approx(math.log2(25600))  # 14.6439
    assert ev100(16, 1 / 100, 100) == pytest.approx(14.64, abs=5e-3)
    assert ev100(2.0, 1.0, 100) == pytest.approx(2.0)  # N² = 4: two stops
    assert ev100(1.0, 1.0, 200) == pytest.approx(-1.0)  # twice the sensitivity, one stop less light
    # Sunny 16: f/16 at t = 1/S is the same EV100 (and scene) for every ISO.
    isos = np.array([50.0, 100.0, 400.0, 3200.0])
    np.testing.assert_allclose(ev100(16, 1 / isos, isos), math.log2(25600), rtol=1e-12)


def test_meter_equation_hand_values():
    # L = K N² / (t S): f/1, 1 s, ISO 100 → 12.5/100 = 0.125 cd/m².
    assert reflected_meter_luminance(1, 1, 100) == pytest.approx(0.125)
    # Sunny 16 at ISO 100: 12.5·256/(0.01·100) = 3200 cd/m², the order of a sunlit grey card.
    assert reflected_meter_luminance(16, 1 / 100, 100) == pytest.approx(3200.0)
    # L = (K/100)·2^EV100 holds everywhere.
    assert reflected_meter_luminance(5.6, 1 / 60, 400) == pytest.approx(0.125 * 2 ** ev100(5.6, 1 / 60, 400))
    assert reflected_meter_luminance(1, 1, 100, K=14) == pytest.approx(0.14)  # Minolta's constant
    assert METER_K == 12.5


def test_ev_bad_settings_name_the_parameter():
    with pytest.raises(InputError, match="exposure_time must be positive"):
        ev100(2.8, 0, 100)
    with pytest.raises(InputError, match="iso must be positive"):
        reflected_meter_luminance(2.8, 1.0, -100)


def test_calibrate_absolute_from_tuple():
    # A pixel at the middle code of the 1/100 s, f/16, ISO 100 exposure has relative radiance
    # 1/t = 100 (g(z_mid) = 0); it must come out at the meter's 3200 cd/m².
    radiance = np.array([[[100.0, 100.0, 100.0], [1.0, 2.0, 3.0]]], np.float32)
    calibrated, factor = calibrate_absolute(radiance, (16, 1 / 100, 100))
    assert factor == pytest.approx(12.5 * 256 / 100)  # K N² / S: the time cancels
    np.testing.assert_allclose(calibrated[0, 0], 3200.0, rtol=1e-6)  # float32
    assert luminance(calibrated)[0, 0] == pytest.approx(3200.0, rel=1e-6)
    assert calibrated.dtype == np.float32
    # With an explicit middle grey the time matters: value 0.18 ↔ the meter's luminance.
    _, factor2 = calibrate_absolute(radiance, (16, 1 / 100, 100), middle_grey=0.18)
    assert factor2 == pytest.approx(3200.0 / 0.18)


def test_calibrate_absolute_from_stack_metadata():
    images = np.zeros((3, 2, 2, 3), np.uint8)
    meta = tuple(ShotMetadata("Test", 200.0, 4.0, t) for t in (0.01, 0.1, 1.0))
    stack = Stack(images, [0.01, 0.1, 1.0], metadata=meta)
    _, factor = calibrate_absolute(np.ones((2, 2, 3)), stack)
    assert factor == pytest.approx(12.5 * 16 / 200)
    # Any reference exposure gives the same factor when only the shutter varied.
    for ref in range(3):
        assert calibrate_absolute(np.ones((2, 2, 3)), stack, reference=ref)[1] == pytest.approx(factor)


def test_calibrate_absolute_refuses_varying_iso():
    meta = (ShotMetadata(iso=100.0, f_number=4.0), ShotMetadata(iso=400.0, f_number=4.0))
    stack = Stack(np.zeros((2, 2, 2, 3), np.uint8), [0.1, 1.0], metadata=meta)
    with pytest.raises(InputError, match="ISO varies"):
        calibrate_absolute(np.ones((2, 2, 3)), stack)


def test_calibrate_absolute_missing_exif_names_the_values(data_dir):
    # colorchart.dng's EXIF stores 0 for exposure time, aperture and ISO.
    stack = load_stack([data_dir / "raw" / "colorchart.dng"], times=["1/100"])
    assert stack.metadata[0].f_number is None and stack.metadata[0].iso is None
    with pytest.raises(InputError, match=r"lacks the aperture \(EXIF FNumber\), ISO .*colorchart|"
                                         r"colorchart.*lacks the aperture \(EXIF FNumber\), ISO"):
        calibrate_absolute(np.ones((2, 2, 3)), stack)
    with pytest.raises(InputError, match=r"lacks the aperture.*exposure time.*ISO.*\(f_number, exposure_time_s, iso\)"):
        calibrate_absolute(np.ones((2, 2, 3)), stack.metadata[0])
    # The remedy the message gives works.
    _, factor = calibrate_absolute(np.ones((2, 2, 3)), (8.0, 1 / 100, 100))
    assert factor == pytest.approx(12.5 * 64 / 100)


def test_calibrate_absolute_stlouis_knows_aperture_but_not_iso(data_dir):
    stack = load_stack(data_dir / "ldr_brackets" / "stlouis_arch")
    with pytest.raises(InputError, match=r"lacks the ISO") as info:
        calibrate_absolute(np.ones((2, 2, 3)), stack)
    assert "aperture" not in str(info.value).split("needed")[0]  # f/2.7 is in the EXIF
