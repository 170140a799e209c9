"""``python -m render demo`` end to end at a reduced size: every output exists, reads back, and the
report's numbers are sane; a failure writes nothing; existing files need --force."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from render import demo as demo_module
from _exr import read_exr_rgb

pytestmark = pytest.mark.gl


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    from render.cli import main

    out = tmp_path_factory.mktemp("demo") / "out"
    rc = main(["demo", "--out", str(out), "--quick", "--size", "96x72"])
    assert rc == 0
    return out


def test_demo_writes_every_file(demo_run):
    import cv2

    assert sorted(p.name for p in demo_run.iterdir()) == sorted(demo_module.DEMO_FILES)
    for name in demo_module.DEMO_FILES:
        path = demo_run / name
        if name.endswith(".png"):
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            assert image is not None and image.dtype == np.uint8 and image.std() > 1, name
        elif name.endswith(".exr"):
            image = read_exr_rgb(path)
            assert np.all(np.isfinite(image)) and np.all(image >= 0) and image.max() > 0, name
    assert read_exr_rgb(demo_run / "composite.exr").shape == (72, 96, 3)
    assert read_exr_rgb(demo_run / "memorial_radiance.exr").shape == (768, 512, 3)
    response = json.loads((demo_run / "memorial_response.json").read_text())
    assert response  # a Response JSON (schema checked by irradiance.Response.load below)
    from irradiance import Response

    g = Response.load(demo_run / "memorial_response.json").log_exposure
    assert g.shape == (256, 3)
    assert np.all(g[200] > g[50])  # the curve rises with the code value


def test_demo_report_numbers_are_sane(demo_run):
    text = (demo_run / "report.md").read_text()
    for section in ("Calibration", "SH lighting", "Ambient occlusion", "Composite", "Timings"):
        assert section in text
    rows = dict(re.findall(r"\| (\d) \| \d+ \| ([\d.]+) % \|", text))
    errors = {int(k): float(v) / 100 for k, v in rows.items()}
    assert set(errors) == {0, 1, 2, 3, 4}
    # Order 2 captures irradiance well (Ramamoorthi & Hanrahan: ~1-10 % for real probes; this sunny
    # quarry at low resolution is at the upper end) and far better than order 0.
    assert errors[2] < 0.15 and errors[2] < errors[0] / 3
    assert errors[4] <= errors[2] + 1e-9
    albedo = [float(v) for v in re.search(r"\(Huber\): ([\d.]+), ([\d.]+), ([\d.]+)", text).groups()]
    assert all(0.02 < a < 1.0 for a in albedo)  # sand: a plausible reflectance
    near = float(re.search(r"next to the bunny ([\d.]+) \(AO\)", text).group(1))
    far = [float(v) for v in re.search(r"square\) ([\d.]*\d) \(AO\), ([\d.]*\d) \(PRT\)", text).groups()]
    # next to the bunny: its contact shadow plus the light it bounces onto the sand (the renderer's plane
    # bounce, sun included). Under quarry's 10°-high sun the bunny's sunlit side is several times brighter
    # than the sky it hides, so the mean comes out above the plate (quick mode measured 1.17 AO; 0.93 before
    # the plane bounce, whose uniform L̄ left the sun out); the shadow's core is checked by `darkest` below
    assert 0.8 < near < 1.5
    assert all(f > 0.98 for f in far)  # and the plate is left alone far from it
    darkest = [float(v) for v in re.search(r"square ([\d.]*\d) \(AO\), ([\d.]*\d) \(PRT\)\.", text).groups()]
    # both shadow models cast a real shadow somewhere; the bunny, lit from below by the plane (the local
    # ground, render.ground), bounces more light into it: quick mode measured 0.903 (AO), 0.80 (PRT)
    assert all(d < 0.93 for d in darkest)
    total = float(re.search(r"\| total \| ([\d.]+) \|", text).group(1))
    assert 0 < total < 600
    stops = float(re.search(r"covers ([\d.]+) stops", text).group(1))
    lo, hi = (int(v) for v in re.search(r"merged over codes (\d+)\.\.(\d+)", text).groups())
    assert 0 <= lo < 64 and 192 < hi <= 255  # fitting.merge_bracket drops only a few codes at each end
    assert 8 < stops < 25  # Memorial spans about 18 stops (Debevec & Malik 1997)


def test_demo_failure_leaves_nothing(tmp_path, monkeypatch):
    out = tmp_path / "demo"

    def broken(stage, numbers, steps, quick, sample_data):
        (stage / "memorial_response.png").write_bytes(b"half")
        raise RuntimeError("simulated failure in step 1")

    monkeypatch.setattr(demo_module, "_calibrate", broken)
    with pytest.raises(RuntimeError, match="simulated"):
        demo_module.run_demo(out, quick=True, progress=lambda m: None)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_demo_refuses_to_overwrite(tmp_path, capsys, monkeypatch):
    from render.cli import main

    out = tmp_path / "demo"
    out.mkdir()
    (out / "report.md").write_text("mine")
    called = []
    monkeypatch.setattr(demo_module, "_calibrate", lambda *a: called.append(1))
    rc = main(["demo", "--out", str(out), "--quick"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error: ") and "--force" in err
    assert not called  # refused before any work
    assert (out / "report.md").read_text() == "mine"
    (tmp_path / "file").write_text("x")
    assert main(["demo", "--out", str(tmp_path / "file")]) == 2
    assert "is a file" in capsys.readouterr().err
