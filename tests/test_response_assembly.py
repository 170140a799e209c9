"""The exposure-major per-code assembly (fitting._debevec.assemble_planes) and the plane passes of
fitting._sampling: exact against the generic assembly, bitwise independent of the thread count."""

from __future__ import annotations

import numpy as np
import pytest

from fitting import _debevec, _sampling


def _bracket(rng, p=3000, j=7, levels=64):
    ln_e = rng.uniform(-4, 1.5, p)
    t = np.log(2.0 ** np.arange(j) / 8)
    z = np.clip(np.round((levels - 1) * np.exp((ln_e[:, None] + t) / 2.2) + rng.normal(0, 1, (p, j))),
                0, levels - 1).astype(np.uint8)
    return z, t


def _generic(z, table, t):
    omega = table[z]
    omega = omega * ((omega > 0).sum(axis=1, keepdims=True) >= 2)
    return _debevec.assemble(z[:, :, None], None, omega, t, table.size)


@pytest.mark.parametrize("holes", [False, True], ids=["interval", "holes"])
def test_plane_assembly_equals_generic_assembly(rng, holes):
    levels = 64
    z, t = _bracket(rng, levels=levels)
    table = _debevec.hat_weight(np, np.arange(levels, dtype=float), levels) ** 2
    if holes:  # a weight table that is not one interval: runs with zero-weight exposures inside
        table[[20, 21, 40]] = 0.0
    plane = np.ascontiguousarray(z.T)
    runs = _sampling.plane_runs(plane, table)
    ((eq, (w_sum, w2_sum)),), = _debevec.assemble_planes([plane], [table], t, [runs])
    ref = _generic(z, table, t)
    scale = np.abs(ref.H).max()
    # the same sums in another order, float64: rounding level (~1e-15 relative)
    np.testing.assert_allclose(eq.H, ref.H, atol=1e-12 * scale)
    np.testing.assert_allclose(eq.h, ref.h, atol=1e-12 * np.abs(ref.h).max())
    assert eq.kappa == pytest.approx(ref.kappa, rel=1e-12)
    assert eq.count == ref.count
    W = (table[z] * ((table[z] > 0).sum(axis=1, keepdims=True) >= 2)).sum(axis=1)
    assert w_sum == pytest.approx(W.sum(), rel=1e-12) and w2_sum == pytest.approx((W * W).sum(), rel=1e-12)
    assert np.abs(eq.H @ np.ones(levels)).max() <= 1e-12 * scale  # Laplacian: H·1 = 0 exactly-ish


def test_plane_assembly_is_bitwise_independent_of_threads(rng, monkeypatch):
    levels = 64
    planes, tables, runs = [], [], []
    for ch in range(3):
        z, t = _bracket(rng, p=4000, levels=levels)
        table = _debevec.hat_weight(np, np.arange(levels, dtype=float), levels) ** 2
        table[: 3 + ch] = 0.0
        planes.append(np.ascontiguousarray(z.T))
        tables.append(table)
        runs.append(_sampling.plane_runs(planes[-1], table))
    # small work units and chunks, so that many units run concurrently and are added in order
    monkeypatch.setattr(_debevec, "UNIT_PAIRS", 5000)
    monkeypatch.setattr(_debevec, "CHUNK_PAIRS", 700)
    labels = rng.integers(0, 4, planes[0].shape[1])
    for kw in ({}, {"labels": labels, "n_labels": 4}):
        serial = _debevec.assemble_planes(planes, tables, t, runs, threads=1, **kw)
        threaded = _debevec.assemble_planes(planes, tables, t, runs, threads=4, **kw)
        for per_s, per_t in zip(serial, threaded):
            for (a, ma), (b, mb) in zip(per_s, per_t):
                assert a.H.tobytes() == b.H.tobytes() and a.h.tobytes() == b.h.tobytes()
                assert (a.kappa, a.count, ma) == (b.kappa, b.count, mb)


def test_labelled_statistics_are_the_statistics_of_each_label(rng):
    levels = 64
    z, t = _bracket(rng, levels=levels)
    table = _debevec.hat_weight(np, np.arange(levels, dtype=float), levels) ** 2
    plane = np.ascontiguousarray(z.T)
    runs = _sampling.plane_runs(plane, table)
    labels = rng.integers(0, 3, z.shape[0])
    (per_label,) = _debevec.assemble_planes([plane], [table], t, [runs], labels=labels, n_labels=3)
    ((total, _),), = _debevec.assemble_planes([plane], [table], t, [runs])
    summed = per_label[0][0] + per_label[1][0] + per_label[2][0]
    np.testing.assert_allclose(summed.H, total.H, atol=1e-12 * np.abs(total.H).max())
    for lbl, (eq, _) in enumerate(per_label):
        ref = _generic(z[labels == lbl], table, t)
        np.testing.assert_allclose(eq.H, ref.H, atol=1e-12 * np.abs(ref.H).max())
        np.testing.assert_allclose(eq.h, ref.h, atol=1e-12 * np.abs(ref.h).max())
        assert eq.kappa == pytest.approx(ref.kappa, rel=1e-12) and eq.count == ref.count


def test_plane_passes_equal_the_pixel_major_definitions(rng):
    levels = 64
    z, _ = _bracket(rng, levels=levels)
    codes = np.stack([z, np.flip(z, axis=0), (z // 2).astype(np.uint8)], axis=2)     # (P, J, C)
    planes = [np.ascontiguousarray(codes[:, :, ch].T) for ch in range(3)]
    lo, hi = _sampling.valid_range(codes, levels)
    np.testing.assert_array_equal(_sampling.planes_valid_range(planes, levels), (lo, hi))
    tables = _sampling.weight_tables(lo, hi, levels)
    for plane, table, ch in zip(planes, tables, range(3)):
        n, first, last = _sampling.plane_runs(plane, table)
        valid = table[plane] > 0
        np.testing.assert_array_equal(n, valid.sum(axis=0))
        some = n > 0
        np.testing.assert_array_equal(first[some], valid.argmax(axis=0)[some])
        np.testing.assert_array_equal(last[some], (plane.shape[0] - 1 - valid[::-1].argmax(axis=0))[some])
    valid = _sampling.valid_entries(codes, lo, hi)
    usable = np.flatnonzero(_sampling.usable_mask(valid).any(axis=1))
    for samples, seed in ((50, 0), (400, 3), ("all", 0)):
        expected = _sampling.select_pixels(codes, valid, levels, samples, seed)
        got = _sampling.select_from_planes(planes, lo, hi, usable, levels, samples, seed)
        np.testing.assert_array_equal(got, expected)  # the same pixels, pixel-major or exposure-major
