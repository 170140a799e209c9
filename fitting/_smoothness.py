"""Debevec λ from the bracket's exposure spacing: ``smoothness="auto"``.

**Why not from the data misfit.** With exposures equally spaced by a ratio
``k`` any perturbation ``g → g + p(g)`` with ``p`` periodic of period ``ln k``
leaves every pairwise difference ``g(Z_ik) − g(Z_ij) = ln(Δt_k/Δt_j)`` — so
every residual, held out or not — unchanged (the ambiguity of Grossberg &
Nayar 2003, "What can be known about the radiometric response from images?",
ECCV, §4). Only the smoothness term pins this mode. Measured on simulated
DoRF brackets (5 exposures 2 stops apart, half a code of noise): the error
of the λ = 0.001 solve is a smooth ±0.18 ln oscillation of period ≈ 100 codes,
yet it fits *held-out* pixels better than the true curve does (systematic
effects — quantisation, noise clipped at the end codes, code-dependent
weights of noisy codes — are absorbed by the free mode). Held-out
self-consistency, code-space cross-exposure prediction and the marginal
likelihood all fell monotonically towards λ = 0.001 there while the true
error rose from 0.02 to 0.13 ln.

**The rule.** The penalty ``λ Σ w² (Δ²g)²`` of a periodic mode of period
``ln k`` in ``g`` scales as ``λ / (ln k)⁴`` (fourth power of its frequency),
so λ must grow at least as ``s⁴`` with the spacing ``s = ln k / ln 2`` in
stops to hold that mode equally; measured, ``s⁴`` alone under-corrects (the
systematic push on the mode grows with the spacing too: fewer exposures per
pixel), and ``s⁶`` matches the optimum at 1 and 2 stops::

    λ_auto = λ₁ · s^6,   λ₁ = REFERENCE_SMOOTHNESS = 0.03 (the fixed default, right at 1 stop)

with ``s`` the median spacing of neighbouring exposures. Measured (ln RMS
error over well-observed codes; fixed λ on a half-decade grid 1e-3..1e2):
test-suite set-up (royal_esplanade ::4, 8 exposures 1 stop apart): λ_auto =
0.03, unchanged, every DoRF case of tests/test_recover_response.py as before
(λ = 0.1 would put royal_esplanade / DoRF 160 at 0.027, over the 0.02
target); experiment brackets (5 exposures 2 stops apart, quarry /
pedestrian_overpass, DoRF 20 / 140): λ_auto = 1.92 gives 0.024 / 0.025, the
best grid λ (3.16) 0.021 / 0.029, λ = 0.03 0.098 / 0.112. Over 8 brackets of
1–3 stops (scripted in the report of this change) the median ratio to the best
grid λ is 1.3. Known gap: the best λ also depends on the curve and scene
(pedestrian_overpass, 1 stop ×5, DoRF 20: best λ ≈ 3 gives 0.003, λ_auto =
0.03 gives 0.040; 3 stops ×4: 2×), which the data misfit cannot reveal.
"""

from __future__ import annotations

import math

import numpy as np

from irradiance import InputError

#: λ₁: the normalised λ for brackets one stop apart (module doc).
REFERENCE_SMOOTHNESS = 0.03
#: Power of the spacing in stops (module doc: ≥ 4 from the penalty's scaling, 6 measured).
SPACING_EXPONENT = 6
#: Bounds of λ_auto (the range :mod:`fitting._debevec` keeps well conditioned).
SMOOTHNESS_RANGE = (1e-3, 1e2)


def spacing_stops(log_times) -> float:
    """Median spacing of neighbouring exposures in stops, ``median(Δ ln t)/ln 2`` (sorted)."""
    t = np.sort(np.asarray(log_times, dtype=np.float64).reshape(-1))
    if t.size < 2 or not np.all(np.isfinite(t)):
        raise InputError("smoothness='auto' needs at least 2 finite exposure times")
    steps = np.diff(t)
    steps = steps[steps > 1e-9]
    if steps.size == 0:
        raise InputError("smoothness='auto': every exposure time is the same; give a bracket")
    return float(np.median(steps) / math.log(2.0))


def auto_smoothness(log_times) -> float:
    """``λ_auto = λ₁ · s^6`` clipped to :data:`SMOOTHNESS_RANGE` (module doc); ``log_times`` = ln Δt."""
    lam = REFERENCE_SMOOTHNESS * spacing_stops(log_times) ** SPACING_EXPONENT
    return float(min(max(lam, SMOOTHNESS_RANGE[0]), SMOOTHNESS_RANGE[1]))
