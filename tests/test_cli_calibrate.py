"""``python -m fitting calibrate`` / ``merge`` run in-process: files read back by other libraries,
messages and exit codes."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

import irradiance
from irradiance import Response, camera

from fitting.cli import main as _main
from _exr import read_exr_rgb


def main(argv):
    """Exit status of ``python -m fitting ARGV`` (argparse usage errors raise SystemExit(2))."""
    try:
        return _main(argv)
    except SystemExit as exc:
        return exc.code


@pytest.fixture(scope="module")
def bracket(tmp_path_factory, data_dir):
    """A 64×128 simulated sRGB bracket written as PNGs with a times file."""
    folder = tmp_path_factory.mktemp("bracket")
    radiance = irradiance.read_hdr(data_dir / "equirect" / "royal_esplanade_1k.hdr")[::8, ::8]
    times = 2.0 ** np.arange(-3, 3) / np.median(radiance) / 8
    stack = camera.simulate_bracket(radiance, times, Response.srgb(), code_noise=0.5, seed=0)
    for i, image in enumerate(stack.images):
        cv2.imwrite(str(folder / f"shot{i}.png"), image[..., ::-1])
    (folder / "times.txt").write_text("\n".join(repr(float(t)) for t in times) + "\n")
    return folder, stack


def test_calibrate_writes_response_png_and_exr(bracket, tmp_path, capsys):
    folder, stack = bracket
    out = tmp_path / "calib"
    assert main(["calibrate", str(folder), "--out", str(out), "--samples", "2000", "--seed", "1"]) == 0
    printed = capsys.readouterr().out
    assert "self-consistency" in printed and "response.json" in printed
    doc = json.loads((out / "response.json").read_text())
    assert doc["schema"] == "sonda.response" and doc["model"] == "debevec"
    assert doc["bit_depth"] == 8 and doc["channels"] == ["R", "G", "B"] and len(doc["g"][0]) == 256
    assert doc["diagnostics"]["pixels_used"] == 2000
    sc = doc["diagnostics"]["self_consistency_median_stops"]
    assert set(sc) == {"R", "G", "B"} and max(sc.values()) < 0.1  # half a code of noise in 8 bits
    response = Response.load(out / "response.json")
    assert response.log_exposure[128].tolist() == [0.0, 0.0, 0.0]
    png = cv2.imread(str(out / "response.png"))
    assert png is not None and png.shape[0] > 100
    radiance = read_exr_rgb(out / "radiance.exr")
    # the merge used the codes whose median residual is within 0.05 stops (fitting._consistency),
    # inside the solve's usable range
    lo, hi = doc["diagnostics"]["merge_code_range"]
    assert max(v[0] for v in doc["diagnostics"]["code_range"].values()) <= lo < 128 < hi
    assert hi <= min(v[1] for v in doc["diagnostics"]["code_range"].values())
    assert doc["diagnostics"]["self_consistency"]["merge_code_range"] == [lo, hi]
    expected = irradiance.merge(stack, response, min_code=lo, max_code=hi)
    np.testing.assert_allclose(radiance, expected, rtol=1e-3)  # half-float EXR: 2^-11 relative


def test_calibrate_refuses_to_overwrite_and_leaves_nothing(bracket, tmp_path, capsys):
    folder, _ = bracket
    out = tmp_path / "calib"
    assert main(["calibrate", str(folder), "--out", str(out), "--samples", "500"]) == 0
    capsys.readouterr()
    before = (out / "response.json").read_bytes()
    assert main(["calibrate", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "--force" in err[0]
    assert (out / "response.json").read_bytes() == before
    assert main(["calibrate", str(folder), "--out", str(out), "--samples", "600", "--force"]) == 0
    assert json.loads((out / "response.json").read_text())["diagnostics"]["pixels_used"] == 600


@pytest.mark.parametrize("argv, message", [
    (["calibrate", "/nonexistent/folder", "--out", "OUT"], "does not exist"),
    (["calibrate", "BRACKET", "--out", "OUT", "--samples", "zero"], "--samples"),
    (["calibrate", "BRACKET", "--out", "OUT", "--smoothness", "-1"], "smoothness"),
    (["calibrate", "BRACKET", "--out", "OUT", "--times", "1", "2"], "times"),
    (["calibrate", "BRACKET", "--out", "OUT", "--model", "robertson"], "model"),
])
def test_user_mistakes_exit_2_with_one_line(bracket, tmp_path, capsys, argv, message):
    folder, _ = bracket
    out = tmp_path / "never"
    argv = [str(folder) if a == "BRACKET" else str(out) if a == "OUT" else a for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0]
    assert not out.exists()  # nothing left behind


def test_merge_subcommand(bracket, tmp_path, capsys):
    folder, stack = bracket
    out = tmp_path / "calib"
    assert main(["calibrate", str(folder), "--out", str(out), "--samples", "1000"]) == 0
    exr = tmp_path / "merged.exr"
    assert main(["merge", str(folder), "--response", str(out / "response.json"), "--out", str(exr)]) == 0
    np.testing.assert_allclose(read_exr_rgb(exr), read_exr_rgb(out / "radiance.exr"), rtol=0)  # same merge
    assert main(["merge", str(folder), "--response", str(out / "response.json"), "--out", str(exr)]) == 2
    assert "already exists" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main(["merge", str(folder), "--response", str(bad), "--out", str(tmp_path / "x.exr")]) == 2
    assert "not valid JSON" in capsys.readouterr().err


@pytest.mark.parametrize("model", ["gamma", "polynomial"])
def test_calibrate_with_a_parametric_model(bracket, tmp_path, capsys, model):
    """Parametric models have no λ: the summary, plot and JSON must say so, not crash."""
    folder, _ = bracket
    out = tmp_path / model
    assert main(["calibrate", str(folder), "--out", str(out), "--model", model, "--samples", "2000"]) == 0
    printed = capsys.readouterr().out
    assert f"model {model}," in printed and "λ" not in printed.splitlines()[0]
    doc = json.loads((out / "response.json").read_text())
    assert doc["model"] == model and doc["smoothness"] is None
    # the bracket is sRGB: a degree-4 polynomial follows it as closely as Debevec's curve (< 0.1 stops,
    # half a code of noise); a pure power law misses sRGB's linear toe, measured 0.10-0.16 stops
    bound = {"polynomial": 0.1, "gamma": 0.25}[model]
    assert max(doc["diagnostics"]["self_consistency_median_stops"].values()) < bound
