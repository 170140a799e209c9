"""High-bit and RAW calibration: log-spaced knots, and ``python -m fitting calibrate`` on DNG files.

Ground truth: (1) a simulated 14-bit linear sensor, whose curve is ``ln z`` exactly; (2) a real
RAW bracket made from ``data/raw/colorchart.dng`` by scaling its sensor counts above the black level
by 1, ½ and ¼ (the exposures 1, ½, ¼ s) and re-packing them into copies of the file, so LibRaw
reads three genuine DNGs whose only difference is the exposure. The merged radiance is checked
against the CFA values read independently with tifffile.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import tifffile

import fitting
import irradiance
from fitting import _knots
from irradiance import Response, camera

from _exr import read_exr_rgb
from fitting.cli import main as _main

# colorchart.dng's DNG tags (BlackLevel, WhiteLevel, ActiveArea): asserted in the fixture
BLACK, WHITE = 2056, 15000
ACTIVE = (slice(26, 1182), slice(152, 1886))


def main(argv):
    try:
        return _main(argv)
    except SystemExit as exc:
        return exc.code


def _log_curve_spread(g: np.ndarray, lo: float, hi: float) -> float:
    """max − min of ``g(z) − ln z`` over 300 log-spaced codes in [lo, hi]: 0 for a linear sensor."""
    z = np.unique(np.geomspace(lo, hi, 300).astype(int))
    d = g[z] - np.log(z)
    return float(d.max() - d.min())


def test_log_warped_knots_hold_a_linear_sensor(data_dir):
    radiance = irradiance.read_hdr(data_dir / "equirect" / "royal_esplanade_1k.hdr")[::8, ::8]
    times = 2.0 ** np.arange(-4, 4) / np.median(radiance) / 64   # median pixel ~ 1/64 of white
    stack = camera.simulate_bracket(radiance, times, Response.linear(bit_depth=14), code_noise=2.0)
    log = fitting.recover_response(stack)   # default above 8 bits: 64 log-spaced knots
    assert log.diagnostics["basis"] == {"kind": "linear", "size": 64}
    uniform_basis = _knots.Basis("linear", 1 << 14, 64, "uniform")
    # ln z over 64 to 16000 codes (8 stops): log knots interpolate it to 1e-4 ln (module doc of
    # fitting._knots); measured spread 0.014, at the dark end (codes 32-128), where the penalty on
    # g'' with its z-space strength still pulls a little
    for ch in range(3):
        assert _log_curve_spread(log.log_exposure[:, ch], 64, 16000) < 0.025
    # the same interpolation with uniform knots (one per 260 codes) cannot follow ln z at the dark end
    z = np.arange(1, 1 << 14, dtype=np.float64)
    phi = uniform_basis.matrix()[1:]
    best = np.linalg.lstsq(phi, np.log(z), rcond=None)[0]
    assert _log_curve_spread(np.concatenate([[0.0], phi @ best]), 64, 16000) > 0.3


def test_warped_knot_positions_round_trip():
    basis = _knots.make_basis(1 << 12, 32, "cubic")
    assert basis.warp == "log"
    x = np.linspace(0, 4095, 50)
    np.testing.assert_allclose(basis.warped(np, basis.unwarped(x)), x, atol=1e-9)
    codes = basis.knot_codes()
    assert np.all(np.diff(codes) > 0) and codes[-2] <= 4095 <= codes[-1] + 1e-9
    assert _knots.make_basis(256, 16, "linear").warp == "uniform"   # 8-bit keeps Debevec's spacing
    with pytest.raises(irradiance.InputError, match="knot_spacing"):
        _knots.make_basis(1 << 12, 32, "linear", warp="sqrt")


def _pack14(values: np.ndarray) -> bytes:
    """Rows of 14-bit samples packed MSB first (TIFF BitsPerSample 14; rows end on a byte)."""
    bits = (values.astype(np.uint16)[..., None] >> np.arange(13, -1, -1, dtype=np.uint16)) & 1
    return np.packbits(bits.astype(np.uint8).reshape(values.shape[0], -1), axis=1).tobytes()


@pytest.fixture(scope="module")
def raw_bracket(tmp_path_factory, data_dir):
    source = data_dir / "raw" / "colorchart.dng"
    with tifffile.TiffFile(source) as tif:
        page = tif.pages[0]
        assert page.bitspersample == 14 and page.compression == 1 and len(page.dataoffsets) == 1
        tags = {t.name: t.value for t in page.tags.values()}
        assert tags["BlackLevel"] == BLACK and tags["WhiteLevel"] == WHITE
        assert tuple(tags["ActiveArea"]) == (26, 152, 1182, 1886)
        offset, size = page.dataoffsets[0], page.databytecounts[0]
        counts = page.asarray().astype(np.float64)
    data = source.read_bytes()
    assert _pack14(counts) == data[offset:offset + size]   # the packing reproduces the file's bytes
    folder = tmp_path_factory.mktemp("raw_bracket")
    paths = []
    for k, scale in enumerate((1.0, 0.5, 0.25)):
        scaled = np.clip(np.rint((counts - BLACK) * scale + BLACK), 0, WHITE)
        patched = bytearray(data)
        patched[offset:offset + size] = _pack14(scaled)
        path = folder / f"shot{k}.dng"
        path.write_bytes(bytes(patched))
        paths.append(path)
    linear = (counts[ACTIVE] - BLACK) / (WHITE - BLACK)
    # the loader's default RAW mode: each 2×2 RGGB block is one pixel (greens averaged)
    reference = np.stack([linear[0::2, 0::2], 0.5 * (linear[0::2, 1::2] + linear[1::2, 0::2]),
                          linear[1::2, 1::2]], axis=-1)
    return paths, reference


def test_calibrate_cli_on_a_raw_bracket(raw_bracket, tmp_path, capsys):
    paths, reference = raw_bracket
    out = tmp_path / "cal"
    argv = ["calibrate", *map(str, paths), "--times", "1", "1/2", "1/4", "--out", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "calibrated 3 exposures of 867×578 (14-bit" in printed
    doc = json.loads((out / "response.json").read_text())
    assert doc["bit_depth"] == 14 and doc["diagnostics"]["basis"]["size"] == 64
    g = np.asarray(doc["g"], dtype=np.float64).T   # (levels, C)
    # a linear sensor: g(z) = ln z + const over 8 stops (measured spread 0.006–0.008 ln; with
    # uniform knots it was 0.3–0.9 ln)
    for ch in range(3):
        assert _log_curve_spread(g[:, ch], 64, 14000) < 0.01
    radiance = read_exr_rgb(out / "radiance.exr")
    assert radiance.shape == reference.shape
    # where the 1 s frame is well exposed, E = X / 1 s: half-float storage (2^-11) and the
    # re-quantised ½, ¼ frames (≤ 0.5 count in 13 000) bound the difference
    ok = (reference.max(axis=-1) < 0.9) & (reference.min(axis=-1) > 0.02)
    assert ok.mean() > 0.3
    rel = np.abs(radiance[ok] - reference[ok]) / reference[ok]
    assert np.median(rel) < 1e-3 and rel.max() < 5e-3
    # a second run refuses to overwrite, with one line and nothing changed
    before = (out / "response.json").read_bytes()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "already exists" in err[0]
    assert (out / "response.json").read_bytes() == before


def test_calibrate_cli_rejects_a_truncated_raw(raw_bracket, tmp_path, capsys):
    paths, _ = raw_bracket
    broken = tmp_path / "broken.dng"
    broken.write_bytes(paths[1].read_bytes()[:4096])
    out = tmp_path / "cal"
    assert main(["calibrate", str(paths[0]), str(broken), "--times", "1", "1/2", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "broken.dng" in err[0]
    assert not out.exists()
