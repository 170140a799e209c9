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
``ln k`` in ``g`` scales as ``λ / (ln k)⁴`` (fourth power of its frequency).
To suppress the unidentified mode equally at every spacing, λ grows with the
fourth power of the spacing in stops ``s = ln k / ln 2``::

    λ_auto = λ₁ · s⁴,     λ₁ = REFERENCE_SMOOTHNESS (the λ that suits 1-stop brackets)

with ``s`` the median spacing of neighbouring exposures. Measured (ln RMS
error over well-observed codes, ``tests/test_selection.py``; fixed λ on a
half-decade grid 1e-3..1e2): test-suite set-up (royal_esplanade ::4, 8
exposures 1 stop apart, DoRF 80 / 0, quarry DoRF 80): λ_auto = 0.1 is the
best grid λ (0.0101 / 0.0107 / 0.0155; λ = 0.03: 0.0107 / 0.0114 / 0.0170);
experiment brackets (5 exposures 2 stops apart, quarry / pedestrian_overpass,
DoRF 20 / 140): λ_auto = 1.6 gives 0.0255 / 0.0254, the best grid λ (3.16)
0.021 / 0.029, λ = 0.03 0.098 / 0.112. Known gap: the best λ also depends on
the curve and scene (pedestrian_overpass, 1 stop ×5, DoRF 20: best λ ≈ 3,
0.003, where λ_auto = 0.1 gives 0.022), which the data cannot reveal.
"""

from __future__ import annotations

import math

import numpy as np

from irradiance import InputError

#: λ₁: the normalised λ for brackets one stop apart (module doc).
REFERENCE_SMOOTHNESS = 0.1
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
    """``λ_auto = λ₁ · s⁴`` clipped to :data:`SMOOTHNESS_RANGE` (module doc); ``log_times`` = ln Δt."""
    lam = REFERENCE_SMOOTHNESS * spacing_stops(log_times) ** 4
    return float(min(max(lam, SMOOTHNESS_RANGE[0]), SMOOTHNESS_RANGE[1]))
