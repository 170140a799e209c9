"""Mutation fuzzing of every reader (#15): real files from ``data/``, damaged by Hypothesis.

The contract each reader is held to: a damaged input either loads correctly (a finite result) or
raises :class:`irradiance.InputError` whose message names the file; nothing else escapes (no
``IndexError``, ``MemoryError``, ``struct.error``, no crash), and no input takes more than the
Hypothesis deadline (2 s). Allocation is bounded by :mod:`irradiance._limits`: a header that
declares a huge size is refused before anything is allocated.

Mutations (:func:`mutations`), each from a real seed file:

- truncation at any byte;
- 1–8 bit flips anywhere, or concentrated in the first 512 bytes (the header);
- a run of random bytes written over the header;
- every decimal number in the text header replaced by a huge one (``99999999``) or by 0;
- a 4-byte NaN or Inf written into the payload.

``tests/test_fuzz.py`` runs a budget of examples per reader in the suite; a longer run:
``SONDA_FUZZ_EXAMPLES=2000 .venv/bin/python -m pytest tests/test_fuzz.py -p no:cacheprovider``.
Inputs that broke the contract are kept, minimised, in ``tests/data/fuzz_corpus/`` and replayed by
``test_fuzz.py`` as regression tests.
"""

from __future__ import annotations

import re
import struct
from pathlib import Path

from hypothesis import strategies as st

HEADER = 512


def _flip(data: bytes, positions: list[int], bits: list[int]) -> bytes:
    out = bytearray(data)
    for p, b in zip(positions, bits):
        out[p % len(out)] ^= 1 << b
    return bytes(out)


def _overwrite(data: bytes, at: int, junk: bytes) -> bytes:
    at = at % max(1, min(len(data), HEADER))
    return data[:at] + junk + data[at + len(junk):]


def _numbers(data: bytes, value: bytes) -> bytes:
    head, body = data[:HEADER], data[HEADER:]
    return re.sub(rb"(?<![0-9.])[0-9]{1,9}(?![0-9])", value, head, count=8) + body


def _special_float(data: bytes, at: int, which: int) -> bytes:
    payload = {0: struct.pack("<f", float("nan")), 1: struct.pack("<f", float("inf")),
               2: struct.pack(">f", float("nan")), 3: struct.pack("<e", float("inf")) * 2}[which]
    if len(data) <= HEADER + 4:
        at = at % max(1, len(data) - 4)
    else:
        at = HEADER + at % (len(data) - HEADER - 4)
    return data[:at] + payload + data[at + 4:]


def mutations(seed: bytes):
    """A Hypothesis strategy of damaged copies of ``seed`` (module doc)."""
    n = len(seed)
    position = st.integers(0, max(0, n - 1))
    truncated = position.map(lambda p: seed[:p])
    flips = st.lists(st.tuples(position, st.integers(0, 7)), min_size=1, max_size=8).map(
        lambda fl: _flip(seed, [p for p, _ in fl], [b for _, b in fl]))
    header_flips = st.lists(st.tuples(st.integers(0, min(n, HEADER) - 1), st.integers(0, 7)),
                            min_size=1, max_size=8).map(
        lambda fl: _flip(seed, [p for p, _ in fl], [b for _, b in fl]))
    junk = st.tuples(st.integers(0, HEADER), st.binary(min_size=1, max_size=32)).map(
        lambda t: _overwrite(seed, *t))
    numbers = st.sampled_from([b"99999999", b"0", b"4294967295", b"-1"]).map(lambda v: _numbers(seed, v))
    special = st.tuples(st.integers(0, max(0, n)), st.integers(0, 3)).map(lambda t: _special_float(seed, *t))
    return st.one_of(truncated, flips, header_flips, junk, numbers, special)


def seed_bytes(path: Path) -> bytes:
    return Path(path).read_bytes()
