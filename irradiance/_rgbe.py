"""Radiance RGBE pixels and scanlines (Ward 1991), vectorised with NumPy.

Private helpers shared by :mod:`irradiance.hdrio` (``.hdr`` files) and
:mod:`irradiance.encodings` (RGBE textures).

Pixel mapping
-------------
A pixel is three 8-bit mantissas and a shared exponent byte ``E``
(Ward, "Real Pixels", Graphics Gems II, 1991):

* encode: ``v = max(r, g, b)``; ``v = f · 2^e`` with ``f ∈ [0.5, 1)`` (``frexp``);
  ``m_c = floor(c · 2^(8-e))``, ``E = e + 128``; ``v < 1e-32`` gives ``(0, 0, 0, 0)``.
  This is Ward's ``float2rgbe`` (truncation), exactly as Bruce Walter's ``rgbe.c``
  and OpenCV's writer compute it: our bytes equal OpenCV's bytes.
* decode: ``c = m_c · 2^(E-136)`` (``E = 0`` gives 0). This is OpenCV's and
  Walter's mapping; it was checked bit-exactly against ``cv2.imread`` on the
  Poly Haven files (every decoded value times ``2^(136-E)`` is an integer, so
  OpenCV does *not* add Radiance's ``+0.5`` mid-point). Radiance's own
  ``colr_color`` decodes ``(m + 0.5) · 2^(E-136)``, which halves the bias; we
  follow OpenCV so that files decode identically in both.

With truncation and no mid-point, the largest channel of a pixel is decoded
low by less than one mantissa step: relative error in ``[0, 2^-7)`` (< 0.79 %);
smaller channels have an absolute error below ``2^-7 · max(r, g, b)``.

Scanlines
---------
New-style run-length encoding: each scanline starts with ``2 2 W>>8 W&255``,
then the four byte planes (R, G, B, E) each as runs: a count byte ``n > 128``
repeats the next byte ``n - 128`` times, ``n ≤ 128`` copies ``n`` literal bytes.
Flat (uncompressed) files store 4 bytes a pixel; old-style RLE marks a repeat of
the previous pixel with ``(1, 1, 1, n)``, consecutive markers shifting ``n`` by 8
more bits each.
"""

from __future__ import annotations

import numpy as np

#: Below this largest-channel value a pixel is stored as zero (Walter's rgbe.c, OpenCV).
RGBE_ZERO_THRESHOLD = 1e-32
#: Exclusive upper bound of an encodable channel: the exponent byte e + 128 must stay ≤ 255.
RGBE_MAX_EXCLUSIVE = float(2.0**127)

_SCALE_LUT = np.ldexp(np.float32(1.0), np.arange(256) - 136).astype(np.float32)
_SCALE_LUT[0] = 0.0
_MIN_RUN = 4  # shorter repeats are cheaper as literals (same choice as Walter's rgbe.c)
_MAX_REPEAT = 127
_MAX_LITERAL = 128


class ScanlineError(Exception):
    """Corrupt or truncated pixel data; hdrio turns it into an InputError naming the file."""


# --------------------------------------------------------------------- pixels
def float_to_rgbe(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) float, finite, ≥ 0, < 2^127 → (..., 4) uint8 (Ward's float2rgbe).

    The caller validates; this function only computes. ``frexp`` is read off the
    float32 bits: for a normal ``v``, ``e = biased exponent - 126``; subnormal
    ``v`` are below the 1e-32 threshold anyway.
    """
    rgb = np.ascontiguousarray(rgb, dtype=np.float32)
    v = np.maximum(np.maximum(rgb[..., 0], rgb[..., 1]), rgb[..., 2])  # ≫ faster than max(axis=-1)
    nonzero = v >= RGBE_ZERO_THRESHOLD
    e = ((v.view(np.uint32) >> 23) & 0xFF).astype(np.int32) - 126
    e = np.where(nonzero, e, 0)
    # 2^(8-e) built from its bits (biased exponent 135 - e ∈ [8, 240]). c · 2^(8-e)
    # is exact in float32 and < 256, so the truncating cast equals the C cast
    # (unsigned char)(c * f) of Ward's code bit for bit.
    scale = ((135 - e).astype(np.uint32) << 23).view(np.float32)
    out = np.empty(rgb.shape[:-1] + (4,), dtype=np.uint8)
    out[..., :3] = (rgb * np.where(nonzero, scale, np.float32(0.0))[..., None]).astype(np.uint8)
    out[..., 3] = np.where(nonzero, e + 128, 0).astype(np.uint8)
    return out


def rgbe_to_float(rgbe: np.ndarray) -> np.ndarray:
    """(..., 4) uint8 → (..., 3) float32: ``m · 2^(E-136)``, ``E = 0`` → 0 (OpenCV's mapping)."""
    rgbe = np.asarray(rgbe, dtype=np.uint8)
    # 2^(E-136) as float32 is exact down to E = 1 (2^-135 is a float32 subnormal), and
    # m · 2^(E-136) with m ≤ 255 is exact too, so this equals OpenCV's float product.
    return rgbe[..., :3] * _SCALE_LUT[rgbe[..., 3]][..., None]


# ----------------------------------------------------------------- decoding
def decode_image(buf: np.ndarray, start: int, n_scanlines: int, length: int) -> np.ndarray:
    """Decode the pixel block of a Radiance file → (n_scanlines, length, 3) float32.

    Same values as ``rgbe_to_float(decode_pixels(...))``; on the common
    new-style RLE path it converts straight from the decoded byte planes
    (no byte transpose, contiguous multiplies: ~3x faster than the generic path).
    """
    rle_possible = 8 <= length <= 0x7FFF
    if rle_possible and buf.size >= start + 4 and _is_rle_header(buf, start, length, strict=False):
        planes = _decode_new_rle_planes(buf, start, n_scanlines, length)
        if planes is not None:
            scale = _SCALE_LUT[planes[:, 3, :]]
            image = np.empty((n_scanlines, length, 3), np.float32)
            for c in range(3):
                np.multiply(planes[:, c, :], scale, out=image[:, :, c])
            return image
        return rgbe_to_float(_decode_sequential(buf, start, n_scanlines, length))
    return rgbe_to_float(_decode_flat_or_old(buf, start, n_scanlines, length))


def decode_pixels(buf: np.ndarray, start: int, n_scanlines: int, length: int) -> np.ndarray:
    """Decode the pixel block of a Radiance file → (n_scanlines, length, 4) uint8.

    ``buf`` is the whole file as uint8, ``start`` the offset of the first scanline.
    """
    rle_possible = 8 <= length <= 0x7FFF
    if rle_possible and buf.size >= start + 4 and _is_rle_header(buf, start, length, strict=False):
        fast = _decode_new_rle_fast(buf, start, n_scanlines, length)
        if fast is not None:
            return fast
        return _decode_sequential(buf, start, n_scanlines, length)
    return _decode_flat_or_old(buf, start, n_scanlines, length)


def is_new_rle(buf: np.ndarray, start: int) -> bool:
    """Whether the pixel block at ``start`` begins with a new-style RLE scanline header (2, 2, hi, lo)."""
    return _is_rle_header(buf, start, 0, strict=False)


def _is_rle_header(buf: np.ndarray, pos: int, length: int, *, strict: bool) -> bool:
    if pos + 4 > buf.size:
        return False
    b0, b1, b2 = int(buf[pos]), int(buf[pos + 1]), int(buf[pos + 2])
    if not (b0 == 2 and b1 == 2 and not (b2 & 0x80)):
        return False
    if strict and ((b2 << 8) | int(buf[pos + 3])) != length:
        return False
    return True


def _decode_new_rle_fast(buf: np.ndarray, start: int, n_scanlines: int, length: int):
    """Like :func:`_decode_new_rle_planes`, as (n_scanlines, length, 4) pixels."""
    planes = _decode_new_rle_planes(buf, start, n_scanlines, length)
    return None if planes is None else np.ascontiguousarray(planes.transpose(0, 2, 1))


def _decode_new_rle_planes(buf: np.ndarray, start: int, n_scanlines: int, length: int):
    """All scanlines parsed in lock step → (n_scanlines, 4, length) byte planes, or None
    if the quick assumptions do not hold.

    Scanline starts are found as the byte pattern ``2 2 hi lo``; every candidate
    (the true starts plus the odd coincidence inside pixel data) is parsed at
    once, one run header per step, so the Python loop runs over the longest
    scanline's run count (≈ 500 for a 1024-wide photo) instead of over every run
    in the file (≈ 150 000). The true scanlines are the chain that begins at
    ``start`` where each parse ends exactly on the next start; each candidate's
    parse is deterministic, so the chain reproduces a sequential parse. Anything
    unexpected returns None and the sequential decoder (which reports a precise
    error) takes over.
    """
    n = buf.size
    hi, lo = length >> 8, length & 0xFF
    total = 4 * length
    body = buf[start:]
    if body.size < 4:
        return None
    is_start = (body[:-3] == 2) & (body[1:-2] == 2) & (body[2:-1] == hi) & (body[3:] == lo)
    cand = np.flatnonzero(is_start) + start
    if cand.size < n_scanlines or cand[0] != start or cand.size > 4 * n_scanlines + 64:
        return None
    # Every byte read as a run header: pixels it covers and bytes to the next header.
    # A count byte of 0 is invalid: it covers "too many" pixels so its parse fails.
    # Position n (one zero byte of padding) absorbs parses that run off the data.
    codes = np.arange(256)
    run_lut = np.where(codes > 128, codes - 128, np.where(codes == 0, total + 1, codes)).astype(np.int32)
    index_type = np.int32 if n < 2**31 - 1024 else np.int64  # halves the step tables
    adv_lut = np.where(codes > 128, 2, 1 + codes).astype(index_type)
    padded = np.append(buf, np.uint8(0))
    pos = np.minimum(cand + 4, n).astype(index_type)
    # Step every parse one header at a time; only every 32 steps add up the
    # pixels covered so far to see whether all candidates are done (fewer array
    # operations a step). Parses that are done keep walking harmlessly: counts only grow.
    positions = [pos]
    count = np.zeros(cand.size, np.int64)
    summed = 0
    while True:
        for _ in range(32):
            pos = np.minimum(pos + adv_lut[padded[pos]], n)
            positions.append(pos)
        block = np.stack(positions[summed:-1])
        count = count + run_lut[padded[block]].sum(axis=0, dtype=np.int64)
        summed = len(positions) - 1
        if count.min() >= total:
            break
    pos_table = np.stack(positions)  # (steps + 1, candidates): header position before each step
    count_table = np.zeros(pos_table.shape, np.int64)  # pixels decoded before each step
    np.cumsum(run_lut[padded[pos_table[:-1]]], axis=0, out=count_table[1:])
    k_end = (count_table < total).sum(axis=0)  # steps each candidate takes to fill its scanline
    cols = np.arange(cand.size)
    finished = count_table[k_end, cols] == total
    end_pos = pos_table[k_end, cols]
    nxt_idx = np.minimum(np.searchsorted(cand, end_pos), cand.size - 1)
    nxt_idx = np.where(cand[nxt_idx] == end_pos, nxt_idx, -1).tolist()
    finished_l = finished.tolist()
    chain = [0]
    for _ in range(n_scanlines - 1):
        k = chain[-1]
        if not finished_l[k] or nxt_idx[k] < 0:
            return None
        chain.append(nxt_idx[k])
    if not finished_l[chain[-1]]:
        return None
    chain = np.asarray(chain)
    table = pos_table[:, chain].T  # (scanlines, steps + 1)
    heads = table[np.arange(table.shape[1]) < k_end[chain][:, None]]  # run headers, file order
    h = buf[heads]
    run = run_lut[h]
    within = count_table[:, chain].T[np.arange(table.shape[1]) < k_end[chain][:, None]]
    if np.any((within % length) + run > length):  # a run crosses from one plane into the next
        return None
    # Output bytes that come from literals, in order, are the file's literal
    # payload bytes, in order; the other output bytes are the repeats' values.
    rep = h > 128
    if int(heads[-1]) + (2 if rep[-1] else 1 + int(run[-1])) > n:  # the last run is cut short
        return None
    out_literal = np.repeat(~rep, run)
    if out_literal.size != n_scanlines * total:
        return None
    # The file from `start`, as segments: [scanline header (first run of a line
    # only) + run header] then [payload: `run` literal bytes, or 1 value byte].
    n_runs = heads.size
    seg_literal = np.zeros(2 * n_runs, bool)
    seg_literal[1::2] = ~rep
    seg_len = np.ones(2 * n_runs, np.int64)
    seg_len[1::2] = np.where(rep, 1, run)
    line_first_run = np.cumsum(k_end[chain]) - k_end[chain]
    seg_len[2 * line_first_run] += 4
    file_literal = np.repeat(seg_literal, seg_len)
    planes = np.empty(n_scanlines * total, np.uint8)
    planes[out_literal] = buf[start : start + file_literal.size][file_literal]
    planes[~out_literal] = np.repeat(buf[heads[rep] + 1], run[rep])
    return planes.reshape(n_scanlines, 4, length)


def _decode_sequential(buf: np.ndarray, start: int, n_scanlines: int, length: int) -> np.ndarray:
    """Scanline by scanline, as Radiance's freadcolrs: each may be new-RLE, flat or old-RLE."""
    data = buf.tobytes()
    n = len(data)
    out = np.empty((n_scanlines, length, 4), np.uint8)
    pos = start
    for y in range(n_scanlines):
        if pos + 4 > n:
            raise ScanlineError(f"data ends at scanline {y} of {n_scanlines}")
        if data[pos] == 2 and data[pos + 1] == 2 and not (data[pos + 2] & 0x80):
            width = (data[pos + 2] << 8) | data[pos + 3]
            if width != length:
                raise ScanlineError(
                    f"scanline {y} declares width {width}, the resolution line says {length}"
                )
            pos += 4
            for c in range(4):
                plane = bytearray()
                while len(plane) < length:
                    if pos >= n:
                        raise ScanlineError(f"data ends inside scanline {y} of {n_scanlines}")
                    k = data[pos]
                    if k > 128:
                        k -= 128
                        if pos + 1 >= n:
                            raise ScanlineError(f"data ends inside scanline {y} of {n_scanlines}")
                        plane += bytes((data[pos + 1],)) * k
                        pos += 2
                    else:
                        if k == 0 or pos + 1 + k > n:
                            raise ScanlineError(
                                f"bad run (count {k}) or end of data in scanline {y}"
                            )
                        plane += data[pos + 1 : pos + 1 + k]
                        pos += 1 + k
                    if len(plane) > length:
                        raise ScanlineError(f"run overflows scanline {y} (plane {c})")
                out[y, :, c] = np.frombuffer(bytes(plane), np.uint8)
        else:
            pos = _old_scanline(data, pos, out[y], y)
    return out


def _old_scanline(data: bytes, pos: int, row: np.ndarray, y: int) -> int:
    length = row.shape[0]
    x = 0
    shift = 0
    n = len(data)
    while x < length:
        if pos + 4 > n:
            raise ScanlineError(f"data ends inside scanline {y}")
        px = data[pos : pos + 4]
        pos += 4
        if px[0] == 1 and px[1] == 1 and px[2] == 1:
            if x == 0:
                raise ScanlineError(f"repeat marker with no previous pixel in scanline {y}")
            k = px[3] << shift
            if x + k > length:
                raise ScanlineError(f"repeat overflows scanline {y}")
            row[x : x + k] = row[x - 1]
            x += k
            shift += 8
        else:
            row[x] = np.frombuffer(px, np.uint8)
            x += 1
            shift = 0
    return pos


def _decode_flat_or_old(buf: np.ndarray, start: int, n_scanlines: int, length: int) -> np.ndarray:
    """Flat pixels when the file holds them all (OpenCV's rule), else old-style RLE."""
    need = n_scanlines * length
    body = buf[start:]
    if body.size >= 4 * need:
        return body[: 4 * need].reshape(n_scanlines, length, 4).copy()
    px = body[: body.size // 4 * 4].reshape(-1, 4)
    marker = (px[:, 0] == 1) & (px[:, 1] == 1) & (px[:, 2] == 1)
    if not marker.any():
        raise ScanlineError(
            f"flat pixel data holds {px.shape[0]} of {need} pixels (file truncated)"
        )
    idx = np.arange(px.shape[0])
    last_normal = np.maximum.accumulate(np.where(marker, -1, idx))
    if (last_normal[marker] < 0).any():
        raise ScanlineError("old-style repeat marker with no previous pixel")
    order = idx - last_normal - 1  # 0 for the first marker after a pixel, 1 for the next, …
    if (order[marker] > 3).any():
        raise ScanlineError("more than four consecutive old-style repeat markers")
    weights = px[marker, 3].astype(np.int64) << (8 * order[marker])
    extra = np.bincount(last_normal[marker], weights=weights, minlength=px.shape[0])
    normal = ~marker
    counts = 1 + extra[normal].astype(np.int64)
    if counts.sum() < need:
        raise ScanlineError(f"run-length data gives {counts.sum()} of {need} pixels (truncated)")
    pixels = np.repeat(px[normal], counts, axis=0)[:need]
    return pixels.reshape(n_scanlines, length, 4)


# ----------------------------------------------------------------- encoding
def encode_pixels(rgbe: np.ndarray) -> bytes:
    """(H, W, 4) uint8 → new-style RLE scanlines (flat when W < 8 or W > 32767)."""
    height, width, _ = rgbe.shape
    if not 8 <= width <= 0x7FFF:
        return np.ascontiguousarray(rgbe).tobytes()
    rows = np.ascontiguousarray(rgbe.transpose(0, 2, 1)).reshape(-1)  # (H·4·W): planes
    n = rows.size
    new_run = np.ones(n, bool)
    np.not_equal(rows[1:], rows[:-1], out=new_run[1:])
    new_run.reshape(-1, width)[:, 0] = True  # runs never cross a plane
    run_start = np.flatnonzero(new_run)
    run_len = np.diff(run_start, append=n)
    long_run = run_len >= _MIN_RUN
    plane_of = run_start // width
    # Segments: each long run alone; consecutive short runs of one plane merged as literals.
    new_seg = np.ones(run_start.size, bool)
    new_seg[1:] = long_run[1:] | long_run[:-1] | (plane_of[1:] != plane_of[:-1])
    seg_first = np.flatnonzero(new_seg)
    seg_start = run_start[seg_first]
    seg_len = np.diff(seg_start, append=n)
    seg_repeat = long_run[seg_first]
    # Chunks: repeats of at most 127, literals of at most 128.
    cap = np.where(seg_repeat, _MAX_REPEAT, _MAX_LITERAL)
    n_chunks = -(-seg_len // cap)
    seg_of = np.repeat(np.arange(seg_start.size), n_chunks)
    k = np.arange(seg_of.size) - np.repeat(np.cumsum(n_chunks) - n_chunks, n_chunks)
    ch_start = seg_start[seg_of] + k * cap[seg_of]
    ch_len = np.minimum(cap[seg_of], seg_start[seg_of] + seg_len[seg_of] - ch_start)
    ch_repeat = seg_repeat[seg_of]
    ch_size = np.where(ch_repeat, 2, 1 + ch_len)
    scanline = ch_start // (4 * width)
    ch_off = np.cumsum(ch_size) - ch_size + 4 * (scanline + 1)
    total = int(ch_size.sum()) + 4 * height
    out = np.empty(total, np.uint8)
    first_chunk = np.searchsorted(scanline, np.arange(height))  # chunks are in file order
    line_starts = ch_off[first_chunk] - 4
    out[line_starts] = 2
    out[line_starts + 1] = 2
    out[line_starts + 2] = width >> 8
    out[line_starts + 3] = width & 0xFF
    out[ch_off] = np.where(ch_repeat, 128 + ch_len, ch_len).astype(np.uint8)
    out[ch_off[ch_repeat] + 1] = rows[ch_start[ch_repeat]]
    # Literal payloads, in order, are the input bytes of the literal chunks, in order.
    source_literal = np.repeat(~ch_repeat, ch_len)
    out_seg_literal = np.zeros(2 * ch_len.size, bool)
    out_seg_literal[1::2] = ~ch_repeat
    out_seg_len = np.ones(2 * ch_len.size, np.int64)
    out_seg_len[1::2] = np.where(ch_repeat, 1, ch_len)
    out_seg_len[2 * first_chunk] += 4  # the scanline header before a line's first chunk
    out[np.repeat(out_seg_literal, out_seg_len)] = rows[source_literal]
    return out.tobytes()
