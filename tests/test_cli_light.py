"""``python -m fitting light``: outputs read back independently, and every bad input."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from fitting import cli
from irradiance import probe


def write_pfm(path, image):
    """A little-endian colour PFM, bottom row first (the format's order), written by hand."""
    h, w, _ = image.shape
    with open(path, "wb") as f:
        f.write(f"PF\n{w} {h}\n-1.0\n".encode())
        f.write(np.ascontiguousarray(image[::-1], "<f4").tobytes())


def test_light_writes_json_and_png(tmp_path, data_dir, capsys):
    out = tmp_path / "sh.json"
    rc = cli.main(["light", str(data_dir / "probes" / "grace.hdr"), "--mapping", "equirect", "--order", "2",
                   "--out", str(out)])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["order"] == 2 and doc["mapping"] == "equirect" and doc["lights"] == []
    radiance = np.array(doc["coefficients"]["radiance"])
    irr = np.array(doc["coefficients"]["irradiance"])
    assert radiance.shape == (9, 3) and irr.shape == (9, 3)
    # Independent check: cv2 reads the probe, NumPy does the quadrature.
    image = cv2.imread(str(data_dir / "probes" / "grace.hdr"), cv2.IMREAD_UNCHANGED)[..., ::-1].astype(np.float64)
    omega = probe.solid_angle(128, 256)
    d = probe.directions(128, 256)
    l00 = np.einsum("hwc,hw->c", image, omega) / math.sqrt(4 * math.pi)
    l10 = np.einsum("hwc,hw->c", image, omega * d[..., 2]) * 0.4886025119029199  # k = 2: z
    np.testing.assert_allclose(radiance[0], l00, rtol=1e-4)  # float32 quadrature in the tool
    np.testing.assert_allclose(radiance[2], l10, rtol=1e-3, atol=1e-4 * abs(l00).max())
    np.testing.assert_allclose(irr[0], math.pi * radiance[0], rtol=1e-6)  # Â_0 = π
    np.testing.assert_allclose(irr[4:], radiance[4:] * math.pi / 4, rtol=1e-6)  # Â_2 = π/4
    assert "Condon-Shortley" in doc["basis"] and "+Y up" in doc["frame"]
    err = doc["error"]
    assert 0 < err["mean"] < err["max"] and err["tolerance"] == 0.01
    assert [c["order"] for c in doc["candidates"]] == [2]
    png = cv2.imread(str(tmp_path / "sh.png"), cv2.IMREAD_UNCHANGED)
    assert png.shape[0] == 128 and png.shape[1] == 3 * 256 + 8 and png.dtype == np.uint8
    assert png[:, :256].std() > 10  # the probe panel is not blank
    assert "wrote" in capsys.readouterr().out


def test_light_auto_order_with_a_light_and_dering(tmp_path, data_dir):
    out = tmp_path / "auto.json"
    rc = cli.main(["light", str(data_dir / "probes" / "grace.hdr"), "--mapping", "equirect", "--order", "auto",
                   "--max-order", "4", "--tolerance", "0.05", "--lights", "1", "--window", "dering",
                   "--out", str(out)])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert len(doc["lights"]) == 1
    light = doc["lights"][0]
    assert abs(np.linalg.norm(light["direction"]) - 1) < 1e-6 and min(light["irradiance"]) > 0
    assert doc["window"] == "dering"
    chosen = [c for c in doc["candidates"] if c["meets_tolerance"]]
    assert chosen and doc["error"]["mean"] <= 0.05 and doc["error"]["meets_tolerance"]
    assert doc["parameters"] == 3 * (doc["order"] + 1) ** 2 + 5


def test_light_angular_probe(tmp_path, data_dir):
    # The CLI's handling of an angular map, not the numbers: the beach probe box-filtered
    # 4 × 4 (640² → 160², still an angular map of the same sky), written by OpenCV.
    image = cv2.imread(str(data_dir / "probes" / "beach_probe.hdr"), cv2.IMREAD_UNCHANGED).astype(np.float32)
    small = image.reshape(160, 4, 160, 4, 3).mean((1, 3))
    beach = tmp_path / "beach_160.hdr"
    assert cv2.imwrite(str(beach), small)
    out = tmp_path / "beach.json"
    rc = cli.main(["light", str(beach), "--mapping", "angular", "--order", "1", "--out", str(out)])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["mapping"] == "angular" and np.array(doc["coefficients"]["radiance"]).shape == (4, 3)
    # The beach sky is above the horizon: the mean direction of light (band 1, k = 1 is y) points up.
    assert np.array(doc["coefficients"]["radiance"])[1].mean() > 0


@pytest.mark.parametrize("argv_tail,message", [
    (["--mapping", "fisheye"], "invalid choice: 'fisheye'"),
    (["--mapping", "angular"], "does not fit mapping 'angular'"),
    (["--mapping", "cross"], "not a cube cross"),
    (["--mapping", "equirect", "--order", "two"], "--order 'two'"),
    (["--mapping", "equirect", "--tolerance", "0"], "--tolerance"),
    (["--mapping", "equirect", "--lights", "-1"], "--lights"),
])
def test_light_bad_arguments(tmp_path, data_dir, capsys, argv_tail, message):
    out = tmp_path / "sh.json"
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(cli.main(["light", str(data_dir / "probes" / "grace.hdr"), "--out", str(out), *argv_tail]))
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_light_nan_pixels_and_missing_file(tmp_path, capsys):
    image = np.ones((8, 16, 3), np.float32)
    image[3, 4, 1] = np.nan
    bad = tmp_path / "nan.pfm"
    write_pfm(bad, image)
    assert cli.main(["light", str(bad), "--mapping", "equirect", "--order", "1", "--out", str(tmp_path / "a.json")]) == 2
    assert "non-finite" in capsys.readouterr().err
    assert cli.main(["light", str(tmp_path / "none.hdr"), "--mapping", "equirect", "--order", "1",
                     "--out", str(tmp_path / "b.json")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["nan.pfm"]


def test_light_refuses_to_overwrite_without_force(tmp_path, data_dir, capsys):
    out = tmp_path / "sh.json"
    png = tmp_path / "sh.png"
    png.write_bytes(b"keep me")  # only the PNG exists: still nothing may be written
    argv = ["light", str(data_dir / "probes" / "grace.hdr"), "--mapping", "equirect", "--order", "1", "--out", str(out)]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "already exists" in err and "--force" in err
    assert not out.exists() and png.read_bytes() == b"keep me"
    assert cli.main(argv + ["--force"]) == 0
    assert out.exists() and cv2.imread(str(png)) is not None


def test_the_preview_of_a_large_probe_is_its_power_binned_into_the_lat_long(data_dir):
    """Funston Beach (640² angular map) is shown as its pixels' power binned into the preview's lat-long:
    the same power as the probe's own pixels, to 1e-5, and the same picture as the general resampler's
    (a supersampled box filter) to a few per cent of the mean radiance, pixel by pixel on average."""
    import irradiance
    from fitting import _cli_light
    from fitting.sh import _probe_samples

    image = irradiance.read_hdr(data_dir / "probes" / "beach_probe.hdr")
    assert _cli_light._binnable(image, "angular", 128)
    binned = _cli_light._binned_preview(image, "angular", None, 128)
    assert binned.shape == (128, 256, 3) and binned.dtype == np.float32 and np.all(np.isfinite(binned))
    dirs, omega, radiance = _probe_samples(image, "angular")
    omega_ll = probe.solid_angle(128, 256, "equirect")[..., None]
    np.testing.assert_allclose((binned * omega_ll).sum(axis=(0, 1), dtype=np.float64),
                               (radiance * omega[:, None]).sum(axis=0), rtol=1e-5)
    resampled = probe.resample(image, "angular", "equirect", (128, 256))
    assert np.mean(np.abs(binned - resampled)) < 0.05 * np.mean(resampled)
    # a probe with fewer than 4 pixels per preview pixel goes to the resampler (bins would be left empty)
    small = probe.resample(image, "angular", "angular", (200, 200))
    assert not _cli_light._binnable(small, "angular", 128)
