"""Per-pixel uncertainty of a merged radiance map from the response's posterior: :func:`radiance_uncertainty`.

The merge (Debevec & Malik 1997, Eq. 6) is ``ln E_i = Σ_j w_ij (g(Z_ij) − ln Δt_j) / W_i``
with hat weights ``w`` over the merge's code range. Two sources of error::

    σ²(ln E_i) = (Σ_j w_ij σ_g(Z_ij) / W_i)²  +  s² Σ_j w_ij² / W_i²

- the curve: ``σ_g(z)`` is the posterior standard deviation of the recovered
  curve (``diagnostics["posterior"]["sigma_g"]``). The first term is the
  variance of the weighted mean when the curve's errors at the pixel's codes
  are fully correlated — an upper bound in general (σ of a sum ≤ the sum of
  σ), and close for a smooth posterior over the few codes one pixel spans;
- the pixel's own noise: ``s`` is the weighted RMS residual of the solve per
  equation (``diagnostics["residuals"][channel]["weighted_rms_ln"]``), each
  exposure taken as independent.

Pixels with no usable exposure (saturated or black in all) get ``+inf``: their
value is a bound, not an estimate.
"""

from __future__ import annotations

import numpy as np

from irradiance import InputError

__all__ = ["radiance_uncertainty"]


def radiance_uncertainty(stack, response, *, min_code: int | None = None,
                         max_code: int | None = None) -> np.ndarray:
    """``(H, W, C)`` float32 σ(ln E) of the merge of ``stack`` with ``response`` (module doc).

    ``min_code``/``max_code``: the merge's code range (default
    ``diagnostics["merge_code_range"]``, else 1 … levels − 2).
    """
    from ._debevec import hat_weight

    post = response.diagnostics.get("posterior") if isinstance(response.diagnostics, dict) else None
    if not post or "sigma_g" not in post:
        raise InputError("this response carries no posterior σ_g (diagnostics['posterior']); recover it "
                         "with fitting.recover_response(model='debevec') to get its uncertainty")
    if stack.linear:
        raise InputError("radiance_uncertainty needs a code-value bracket; a RAW stack has no response curve")
    levels = response.levels
    rng = response.diagnostics.get("merge_code_range") or [1, levels - 2]
    lo = int(rng[0] if min_code is None else min_code)
    hi = int(rng[1] if max_code is None else max_code)
    codes = np.arange(levels)
    w_table = np.where((codes >= lo) & (codes <= hi), hat_weight(np, codes.astype(np.float64), levels), 0.0)
    n, h, w, c = stack.images.shape
    out = np.empty((h, w, c), np.float32)
    residuals = response.diagnostics.get("residuals", {})
    for ch, name in enumerate(response.channels[:c] if response.channel_count >= c else response.channels * c):
        sigma = np.asarray(post["sigma_g"][name], np.float64)
        s = float(residuals.get(name, {}).get("weighted_rms_ln", 0.0) or 0.0)
        z = stack.images[..., ch].reshape(n, -1).astype(np.intp)
        wz = w_table[z]
        W = wz.sum(axis=0)
        curve = (wz * sigma[z]).sum(axis=0)
        noise = (wz * wz).sum(axis=0)
        with np.errstate(divide="ignore", invalid="ignore"):
            var = (curve / W) ** 2 + s * s * noise / (W * W)
        out[..., ch] = np.where(W > 0, np.sqrt(var), np.inf).reshape(h, w)
    return out
