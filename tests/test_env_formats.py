"""The environment stored in GPU texture formats (render.environment.ENV_FORMATS), decoded in the shaders.

Each format is held to its own precision against RGBA32F on a smooth probe (within RGBM's range):
the skybox and a mirror sphere (which reflects every direction, face edges included), both through the
decoding shaders; the encoded ones filter after decoding and seamlessly across cube faces.
"""

from __future__ import annotations

import numpy as np
import pytest

from _gl import gl_context, gl_module_context  # noqa: F401  (fixtures)
from irradiance import InputError
from render import Environment, Material, OrbitCamera, Renderer, RenderSettings, sphere_mesh
from render.environment import ENV_FORMATS

pytestmark = pytest.mark.gl

CAMERA = OrbitCamera(azimuth=30.0, elevation=10.0, distance=2.2, fov=50.0, target=(0.0, 0.5, 0.0))
# stops (|log2 ratio|) of the channels at least a quarter of their pixel's largest; from each format's
# worst relative error (irradiance.encodings), doubled for a channel 4x below the maximum, plus filtering
BOUND = {"rgba16f": 0.003, "r11g11b10f": 0.05, "rgbe8": 0.04, "rgbm8": 0.03, "logluv": 0.08}


def _probe():
    """Smooth, coloured, 0.2 .. 8: a gradient from a dark ground to a bright sky with a warm lobe."""
    h, w = 48, 96
    theta = (np.arange(h) + 0.5) / h * np.pi
    phi = (np.arange(w) + 0.5) / w * 2 * np.pi
    up = np.cos(theta)[:, None]
    lobe = np.exp(4 * (np.sin(theta)[:, None] * np.cos(phi)[None, :] - 1))
    base = 0.2 + 2.0 * np.maximum(up, 0) + 0 * phi[None, :]
    return np.stack([base + 6 * lobe, base + 3 * lobe, 1.3 * base + lobe], -1).astype(np.float32)


@pytest.fixture(scope="module")
def frames(gl_module_context):
    out = {}
    for fmt in ENV_FORMATS:
        with Environment.from_probe(gl_module_context, _probe(), cube_size=32, env_format=fmt, sun=False) as env:
            with Renderer(gl_module_context, env, timer=None) as r:
                r.add_object(sphere_mesh(0.5), Material((1.0, 1.0, 1.0), 1.0, 0.0))  # a perfect mirror
                mirror = r.render_hdr(CAMERA, (96, 72), RenderSettings(ao=False))
            with Renderer(gl_module_context, env, timer=None) as r:
                r.add_object(sphere_mesh(0.5), Material((0.9, 0.7, 0.5), 0.04, 0.5, metallic=1.0))
                rough = r.render_hdr(CAMERA, (96, 72), RenderSettings(ao=False))
            out[fmt] = (mirror, rough, env.memory_bytes())
    return out


@pytest.mark.parametrize("fmt", [f for f in ENV_FORMATS if f != "rgba32f"])
def test_format_within_its_precision_of_float32(frames, fmt):
    for k, what in enumerate(("mirror sphere and sky", "rough metal sphere and sky")):
        ref, got = frames["rgba32f"][k][..., :3], frames[fmt][k][..., :3]
        big = ref >= 0.25 * ref.max(axis=-1, keepdims=True)
        stops = np.abs(np.log2(got[big] / ref[big]))
        assert stops.max() <= BOUND[fmt], f"{fmt}, {what}: {stops.max():.4f} stops"
        assert np.all(np.isfinite(got))


def test_memory_per_format(frames):
    # sky level 0 + 6 specular levels of 32, 16, .. 1 texels a side, 6 faces
    texels = 6 * (32 ** 2 + sum((32 >> l) ** 2 for l in range(6)))
    for fmt, per_texel in ENV_FORMATS.items():
        assert frames[fmt][2] == texels * per_texel


def test_unknown_format_is_refused(gl_context):
    with pytest.raises(InputError, match=r"--env-format 'bc6h'.*rgbe8"):
        Environment.from_probe(gl_context, _probe(), cube_size=16, env_format="bc6h")


def test_still_with_an_encoded_environment(tmp_path, capsys):
    from render.cli import main
    from irradiance import write_hdr
    from test_render_cli import _exr

    probe = tmp_path / "p.pfm"
    write_hdr(probe, _probe())
    args = ["still", "--probe", str(probe), "--material", "mirror", "--no-plane", "--ao", "0", "--size", "48x36",
            "--cube-size", "32", "--out", str(tmp_path / "a.png")]
    assert main(args + ["--env-format", "rgba32f", "--hdr-out", str(tmp_path / "f.exr")]) == 0, capsys.readouterr().err
    assert main(args + ["--env-format", "logluv", "--force", "--hdr-out", str(tmp_path / "l.exr")]) == 0
    ref, got = _exr(tmp_path / "f.exr"), _exr(tmp_path / "l.exr")
    big = ref >= 0.25 * ref.max(axis=-1, keepdims=True)
    assert np.abs(np.log2(got[big] / ref[big])).max() <= BOUND["logluv"]
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:  # argparse's own refusal: exit status 2, the choices listed
        main(args + ["--env-format", "dxt1", "--force"])
    assert exc.value.code == 2
    assert "invalid choice: 'dxt1'" in capsys.readouterr().err
