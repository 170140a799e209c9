"""The mutations of :mod:`experiments._fuzz` as a Hypothesis strategy, for ``tests/test_fuzz.py``.

``tests/test_fuzz.py`` runs a budget of examples per reader in the suite; the long run (≥ 100,000
inputs per reader, worker processes, hang and crash detection, coverage) is
``python -m experiments reliability``. Inputs that broke the contract are kept, minimised, in
``tests/data/fuzz_corpus/`` and replayed by ``test_fuzz.py`` as regression tests.
"""

from __future__ import annotations

from hypothesis import strategies as st

from experiments._fuzz import HEADER, HUGE_NUMBERS, flip, numbers, overwrite, special_float


def mutations(seed: bytes):
    """A Hypothesis strategy of damaged copies of ``seed``: the six mutations of :func:`experiments._fuzz.mutate`."""
    n = len(seed)
    position = st.integers(0, max(0, n - 1))
    truncated = position.map(lambda p: seed[:p])
    flips = st.lists(st.tuples(position, st.integers(0, 7)), min_size=1, max_size=8).map(
        lambda fl: flip(seed, [p for p, _ in fl], [b for _, b in fl]))
    header_flips = st.lists(st.tuples(st.integers(0, min(n, HEADER) - 1), st.integers(0, 7)),
                            min_size=1, max_size=8).map(
        lambda fl: flip(seed, [p for p, _ in fl], [b for _, b in fl]))
    junk = st.tuples(st.integers(0, HEADER), st.binary(min_size=1, max_size=32)).map(
        lambda t: overwrite(seed, *t))
    huge = st.sampled_from(HUGE_NUMBERS).map(lambda v: numbers(seed, v))
    special = st.tuples(st.integers(0, max(0, n)), st.integers(0, 3)).map(lambda t: special_float(seed, *t))
    return st.one_of(truncated, flips, header_flips, junk, huge, special)
