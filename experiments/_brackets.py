"""Simulated DoRF brackets shared by the response-prior experiments (fixed train/test split).

**The split.** DoRF's ``201_CRF_data.mat`` rows with an even (0-based) index
are the training curves; the odd ones are the test set. The test curves are
never used to learn the prior or to tune anything (:data:`TRAIN`, :data:`TEST`).

A bracket: a real HDR scene (``data/equirect``, box-downsampled by 4 to
256×128) photographed through one DoRF curve (the same curve in every channel)
by :func:`irradiance.camera.simulate_bracket`, ``count`` exposures ``stops``
apart centred so that the scene's median radiance lands at mid-exposure, with
Gaussian code noise, seeded. Curve error: :func:`experiments.response.curve_error`
(gauge-free ln RMS over the well-observed codes: seen ≥ 20 times, two end codes
trimmed at each end, and *resolvable*, where one code step of the true curve
spans less than :data:`RESOLVABLE_STEP`).
"""

from __future__ import annotations

import functools

import numpy as np

import irradiance
from irradiance import camera

from ._common import downsample

TRAIN = tuple(range(0, 201, 2))
TEST = tuple(range(1, 201, 2))
SCENES = ("quarry_01_1k.hdr", "pedestrian_overpass_1k.hdr", "royal_esplanade_1k.hdr")
#: Codes where one step of the true curve spans ≥ 0.2 ln are beyond what 8-bit codes resolve: even an
#: oracle that knows every pixel's exposure X, g(z) = E[ln X | Z = z], is 0.12–0.18 ln off there (the
#: steep toes of pedestal curves; tests/test_recover_response.py, RESOLVABLE_STEP). They are left out
#: of the curve error (6–15 of ~250 observed codes).
RESOLVABLE_STEP = 0.2
#: (exposures, spacing in stops)
CONFIGS = ((2, 3.0), (2, 2.0), (3, 2.0), (3, 1.0), (5, 2.0), (11, 1.0))


@functools.lru_cache(maxsize=None)
def dorf(index: int, bit_depth: int = 8) -> irradiance.Response:
    return irradiance.load_dorf(bit_depth=bit_depth)[index]


@functools.lru_cache(maxsize=None)
def scene(name: str) -> np.ndarray:
    return downsample(irradiance.read_hdr(irradiance.sample_data("equirect", name)), 4)


def bracket(scene_name: str, curve: int, count: int, stops: float, noise: float, seed: int):
    """``(stack, truth)``: one simulated bracket (module doc)."""
    radiance = scene(scene_name)
    truth = dorf(curve)
    times = camera.bracket_times(center=1.0 / float(np.median(radiance)), stops=stops, count=count)
    return camera.simulate_bracket(radiance, times, truth, code_noise=noise, seed=seed), truth


def observed_codes(stack, channel: int, truth=None, *, min_count: int = 20, trim: int = 2,
                   max_step: float = RESOLVABLE_STEP) -> np.ndarray:
    """Boolean mask of the codes that :func:`experiments.response.curve_error` scores (module doc).

    ``truth`` (the true :class:`irradiance.Response`) drops the unresolvable codes; without it,
    only the count and the trim apply.
    """
    levels = 1 << stack.bit_depth
    seen = np.bincount(stack.images[..., channel].reshape(-1), minlength=levels) >= min_count
    if truth is not None:
        seen &= np.abs(np.gradient(truth.log_exposure[:, channel])) < max_step
    seen[:trim] = False
    seen[levels - trim:] = False
    return seen
