"""Mutation fuzzing of every reader (#15): the readers under test, their seed files and the mutations.

One table, :data:`READERS`, serves both the test suite (``tests/test_fuzz.py``: a few dozen
Hypothesis examples per reader on every run, and the regression corpus) and the long run of
``python -m experiments reliability`` (≥ 100,000 inputs per reader in worker processes, with hang
and crash detection and line coverage).

**The contract.** A damaged input either loads correctly (a finite result that passes the reader's
own checks) or raises :class:`irradiance.InputError` whose message names the file. Nothing else
escapes (no ``IndexError``, ``MemoryError``, ``struct.error``, no crash), no input takes more than
2 s, and no allocation exceeds what :mod:`irradiance._limits` allows (a header declaring a huge size
is refused before anything is allocated).

**Seeds** are real files from ``data/``: each reader's own sample file, and for the slow decoders a
small file cut from it (a 48 × 64 crop of the same RAW mosaic with the same DNG tags, the first
faces of the same mesh, a crop of the same JPEG with its EXIF block) so that a hundred thousand
inputs take minutes, not hours. Formats sonda only writes (PFM, float TIFF, float EXR, 16-bit PNG,
``response.json``, ``light.json``) are seeded with sonda's own output for a real probe, curve or exposure.

**Mutations** (:func:`mutate`; the first six are also a Hypothesis strategy in ``tests/fuzzing.py``):
truncation at any byte; 1–8 bit flips anywhere; 1–8 bit flips in the first 512 bytes (the header);
up to 32 random bytes written over the header; the first decimal numbers of the header replaced by
a huge one, 0, 2³² − 1 or −1; a NaN or Inf written into the payload; and for PNG, bit flips inside
one chunk with its CRC recomputed (a plain flip only ever meets the CRC check).
"""

from __future__ import annotations

import re
import struct
from pathlib import Path
from typing import Callable

import numpy as np

DATA = Path(__file__).resolve().parents[1] / "data"
#: how far into a file "the header" reaches for the header mutations
HEADER = 512
MUTATIONS = ("truncate", "flip", "header_flip", "junk", "numbers", "special")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
HUGE_NUMBERS = (b"99999999", b"0", b"4294967295", b"-1")


# --------------------------------------------------------------------------- mutations
def flip(data: bytes, positions, bits) -> bytes:
    out = bytearray(data)
    for p, b in zip(positions, bits):
        out[p % len(out)] ^= 1 << b
    return bytes(out)


def overwrite(data: bytes, at: int, junk: bytes) -> bytes:
    at = at % max(1, min(len(data), HEADER))
    return data[:at] + junk + data[at + len(junk):]


def numbers(data: bytes, value: bytes) -> bytes:
    head, body = data[:HEADER], data[HEADER:]
    return re.sub(rb"(?<![0-9.])[0-9]{1,9}(?![0-9])", value, head, count=8) + body


def special_float(data: bytes, at: int, which: int) -> bytes:
    payload = {0: struct.pack("<f", float("nan")), 1: struct.pack("<f", float("inf")),
               2: struct.pack(">f", float("nan")), 3: struct.pack("<e", float("inf")) * 2}[which]
    if len(data) <= HEADER + 4:
        at = at % max(1, len(data) - 4)
    else:
        at = HEADER + at % (len(data) - HEADER - 4)
    return data[:at] + payload + data[at + 4:]


def png_chunks(data: bytes) -> list[tuple[int, int]]:
    """``(start, length)`` of each chunk body of a PNG file (as far as the chunk table is intact)."""
    out, at = [], len(PNG_SIGNATURE)
    while at + 12 <= len(data):
        length = struct.unpack(">I", data[at:at + 4])[0]
        if at + 12 + length > len(data):
            break
        out.append((at + 8, length))
        at += 12 + length
    return out


def png_chunk_flip(data: bytes, which: int, positions, bits) -> bytes:
    """Bit flips inside one chunk's body with its CRC recomputed, so the damage reaches the decoder
    (a plain flip in a PNG only ever meets the CRC check)."""
    import zlib

    chunks = [c for c in png_chunks(data) if c[1] > 0]
    if not chunks:
        return flip(data, positions, bits)
    start, length = chunks[which % len(chunks)]
    out = bytearray(data)
    for p, b in zip(positions, bits):
        out[start + p % length] ^= 1 << b
    crc = zlib.crc32(bytes(out[start - 4:start + length]))
    out[start + length:start + length + 4] = struct.pack(">I", crc)
    return bytes(out)


def mutate(seed: bytes, rng: np.random.Generator) -> tuple[str, bytes]:
    """One damaged copy of ``seed``: ``(mutation name, bytes)``, drawn from ``rng`` (module doc).

    A PNG seed also gets ``png_chunk`` (:func:`png_chunk_flip`) for a third of its cases.
    """
    n = len(seed)
    if seed.startswith(PNG_SIGNATURE) and rng.random() < 1 / 3:
        count = int(rng.integers(1, 9))
        return "png_chunk", png_chunk_flip(seed, int(rng.integers(1 << 16)), rng.integers(0, 1 << 30, count).tolist(),
                                           rng.integers(0, 8, count).tolist())
    kind = MUTATIONS[int(rng.integers(len(MUTATIONS)))]
    if kind == "truncate":
        return kind, seed[:int(rng.integers(n))]
    if kind in ("flip", "header_flip"):
        count = int(rng.integers(1, 9))
        span = n if kind == "flip" else min(n, HEADER)
        return kind, flip(seed, rng.integers(0, span, count).tolist(), rng.integers(0, 8, count).tolist())
    if kind == "junk":
        junk = rng.integers(0, 256, int(rng.integers(1, 33)), dtype=np.uint8).tobytes()
        return kind, overwrite(seed, int(rng.integers(0, HEADER + 1)), junk)
    if kind == "numbers":
        return kind, numbers(seed, HUGE_NUMBERS[int(rng.integers(len(HUGE_NUMBERS)))])
    return kind, special_float(seed, int(rng.integers(0, n + 1)), int(rng.integers(4)))


# --------------------------------------------------------------------------- seeds
def _real_crop(size: int = 24) -> np.ndarray:
    import irradiance

    return irradiance.read_hdr(DATA / "probes" / "pisa.hdr")[:size, :size * 2]


def _write_hdr(size: int = 24, **options) -> Callable[[Path], None]:
    """sonda's own output (PFM, float TIFF, EXR) for a crop of a real probe."""
    def make(path: Path) -> None:
        import irradiance

        irradiance.write_hdr(path, _real_crop(size), **options)
    return make


def _rgbe_crop(width: int) -> Callable[[Path], None]:
    """An RGBE crop of pisa: width ≥ 8 is written run-length encoded, narrower ones flat."""
    def make(path: Path) -> None:
        import irradiance

        irradiance.write_hdr(path, _real_crop(24)[:16, :width])
    return make


def _png16(path: Path) -> None:
    import cv2

    codes = cv2.imread(str(DATA / "memorial" / "memorial0068.png"), cv2.IMREAD_UNCHANGED)[:48, :64]
    assert cv2.imwrite(str(path), codes.astype(np.uint16) * 257)


def _png8_crop(path: Path) -> None:
    import cv2

    codes = cv2.imread(str(DATA / "memorial" / "memorial0068.png"), cv2.IMREAD_UNCHANGED)[300:348, 200:264]
    assert cv2.imwrite(str(path), codes)


def _jpeg_crop(path: Path) -> None:
    """A 64 × 48 crop of a real bracket's JPEG, re-encoded with the original EXIF block (exposure time)."""
    from PIL import Image

    with Image.open(DATA / "ldr_brackets" / "stlouis_arch" / "StLouisArchMultExpEV-4.72.jpeg") as image:
        exif = image.info["exif"]
        image.crop((400, 300, 464, 348)).save(path, "JPEG", quality=90, exif=exif)


def _dng_crop(path: Path) -> None:
    """A 48 × 64 cut of the real DNG's Bayer mosaic with the tags LibRaw needs, copied from the file."""
    import tifffile

    with tifffile.TiffFile(DATA / "raw" / "colorchart.dng") as tif:
        page = tif.pages[0]
        tags = {tag.code: tag.value for tag in page.tags.values()}
        mosaic = page.asarray()
    top, left = tags[50829][0] + 400, tags[50829][1] + 600          # inside the ActiveArea, even offsets
    crop = np.ascontiguousarray(mosaic[top:top + 48, left:left + 64])
    extratags = [(33421, "H", 2, tuple(tags[33421]), True), (33422, "B", 4, bytes(tags[33422]), True),
                 (50706, "B", 4, bytes(tags[50706]), True), (50707, "B", 4, bytes(tags[50707]), True),
                 (50708, "s", 0, str(tags[50708]), True), (50714, "H", 1, (int(np.ravel(tags[50714])[0]),), True),
                 (50717, "H", 1, (int(np.ravel(tags[50717])[0]),), True),
                 (50721, "2i", 9, tuple(tags[50721]), True), (50728, "2I", 3, tuple(tags[50728]), True)]
    tifffile.imwrite(path, crop, photometric=32803, extratags=extratags)


def _obj_part(path: Path, faces: int = 60) -> None:
    text = (DATA / "meshes" / "teapot.obj").read_text().splitlines()
    vertices = [l for l in text if l.startswith("v ")]
    face_lines = [l for l in text if l.startswith("f ")][:faces]
    used = sorted({int(tok.split("/")[0]) for l in face_lines for tok in l.split()[1:]})
    new = {old: i + 1 for i, old in enumerate(used)}
    out = [vertices[i - 1] for i in used]
    out += ["f " + " ".join(str(new[int(tok.split('/')[0])]) for tok in l.split()[1:]) for l in face_lines]
    path.write_text("# the first faces of data/meshes/teapot.obj\n" + "\n".join(out) + "\n")


def _ply_part(path: Path, faces: int = 60) -> None:
    text = (DATA / "meshes" / "bun_zipper_res2.ply").read_text().splitlines()
    end = text.index("end_header")
    header, body = text[:end + 1], text[end + 1:]
    n_vertices = int(next(l for l in header if l.startswith("element vertex")).split()[2])
    vertices, face_lines = body[:n_vertices], body[n_vertices:n_vertices + faces]
    used = sorted({int(v) for l in face_lines for v in l.split()[1:]})
    new = {old: i for i, old in enumerate(used)}
    header = [f"element vertex {len(used)}" if l.startswith("element vertex") else
              f"element face {len(face_lines)}" if l.startswith("element face") else l for l in header]
    out = header + [vertices[i] for i in used] + \
        [" ".join([l.split()[0], *(str(new[int(v)]) for v in l.split()[1:])]) for l in face_lines]
    path.write_text("\n".join(out) + "\n")


def _response_json(path: Path) -> None:
    import irradiance

    irradiance.load_dorf()[7].save(path)


def _light_json(path: Path) -> None:
    """What ``python -m fitting light`` writes for a real probe (order and lights chosen by the fit)."""
    import json

    import irradiance
    from fitting._cli_light import fit_probe

    probe = DATA / "probes" / "grace.hdr"
    options = {"mask_rect": None, "order": "auto", "tolerance": 0.01, "window": "none", "lights": "auto",
               "max_order": 16, "distance": None}
    document, _, _ = fit_probe(probe, irradiance.read_hdr(probe), "equirect", options)
    path.write_text(json.dumps(document, indent=2) + "\n")


def _light_json_family(path: Path) -> None:
    """The same with ``--family auto``: a spherical-Gaussian model block to damage."""
    import json

    import irradiance
    from fitting._cli_light import fit_probe

    probe = DATA / "probes" / "grace.hdr"
    options = {"mask_rect": None, "order": "auto", "tolerance": 0.01, "window": "none", "lights": 0,
               "max_order": 16, "distance": None, "family": "auto"}
    image = irradiance.read_hdr(probe)[::4, ::4].copy()
    document, _, _ = fit_probe(probe, image, "equirect", options)
    path.write_text(json.dumps(document, indent=2) + "\n")


def _bundled_prior() -> Path:
    import fitting

    return Path(fitting._prior.BUNDLED)


# --------------------------------------------------------------------------- readers
def _check_image(a) -> None:
    a = np.asarray(a)
    assert a.ndim == 3 and np.all(np.isfinite(a)), "not a finite (H, W, C) image"


def read_hdr(p: Path) -> None:
    import irradiance

    _check_image(irradiance.read_hdr(p))


def load_one(p: Path) -> None:
    import irradiance

    stack = irradiance.load_stack([p], times=[1.0])
    assert stack.images.shape[0] == 1 and np.all(np.isfinite(stack.images))


def response(p: Path) -> None:
    import irradiance

    r = irradiance.Response.load(p)
    assert np.all(np.isfinite(r.log_exposure))


def times(p: Path) -> None:
    import irradiance

    values = irradiance.loading.read_times_file(p)
    assert all(np.isfinite(v) and v > 0 for v in values)


def mesh(p: Path) -> None:
    from render.mesh import load_mesh

    m = load_mesh(p)
    assert np.all(np.isfinite(m.positions)) and np.all(np.isfinite(m.normals)) and len(m.faces) > 0


def lighting(p: Path) -> None:
    import fitting

    fit = fitting.load_lighting(p)
    assert np.all(np.isfinite(fit.irradiance_at(fitting.normal_grid(8, 4))))


def prior(p: Path) -> None:
    import fitting

    assert np.all(np.isfinite(fitting.ResponsePrior.load(p).mean))


def lighting_prior(p: Path) -> None:
    import fitting

    prior = fitting.LightingPrior.load(p)
    assert np.all(np.isfinite(prior.mean)) and np.all(np.isfinite(prior.precision))


def _bundled_lighting_prior() -> Path:
    import fitting

    return Path(fitting._lighting_prior.BUNDLED)


class Reader:
    """A reader under test: its seeds (real files, or ``(name, make)`` derived from real files)."""

    def __init__(self, suffix: str, call: Callable[[Path], None], real=None, small=(), sources=()):
        self.suffix, self.call, self.real, self.small, self.sources = suffix, call, real, tuple(small), sources

    def seeds(self, work: Path) -> list[Path]:
        """The seed files, the real sample first: derived seeds are made in ``work`` once."""
        out = []
        if self.real is not None:
            out.append(Path(self.real() if callable(self.real) else self.real))
        for name, make in self.small:
            path = work / name
            if not path.exists():
                make(path)
            out.append(path)
        return out


IRR = "irradiance/"
#: name → the reader, its seeds and the source files whose line coverage the reliability run reports
READERS: dict[str, Reader] = {
    "rgbe": Reader(".hdr", read_hdr, DATA / "probes" / "pisa.hdr",
                   [("rgbe_rle.hdr", _rgbe_crop(48)), ("rgbe_flat.hdr", _rgbe_crop(6))],
                   (IRR + "_rgbe.py", IRR + "hdrio.py")),
    "exr_half": Reader(".exr", read_hdr, DATA / "exr" / "Single_Channel.exr",
                       [("half.exr", _write_hdr(size=12))], (IRR + "hdrio.py",)),
    "exr_float": Reader(".exr", read_hdr, None, [("float.exr", _write_hdr(pixel_type="float"))],
                        (IRR + "hdrio.py",)),
    "pfm": Reader(".pfm", read_hdr, None, [("seed.pfm", _write_hdr())], (IRR + "hdrio.py",)),
    "tiff_float": Reader(".tif", read_hdr, None, [("seed.tif", _write_hdr())], (IRR + "hdrio.py",)),
    "png8": Reader(".png", load_one, DATA / "memorial" / "memorial0068.png", [("crop8.png", _png8_crop)],
                   (IRR + "loading.py",)),
    "png16": Reader(".png", load_one, None, [("seed16.png", _png16)], (IRR + "loading.py",)),
    "jpeg_exif": Reader(".jpeg", load_one, DATA / "ldr_brackets" / "stlouis_arch" / "StLouisArchMultExpEV-4.72.jpeg",
                        [("crop.jpeg", _jpeg_crop)], (IRR + "loading.py",)),
    "dng": Reader(".dng", load_one, DATA / "raw" / "colorchart.dng", [("crop.dng", _dng_crop)],
                  (IRR + "loading.py",)),
    "response_json": Reader(".json", response, None, [("response.json", _response_json)], (IRR + "response.py",)),
    "lighting_json": Reader(".json", lighting, None, [("light.json", _light_json), ("light_family.json", _light_json_family)],
                             ("fitting/lighting.py", "fitting/lighting_models.py")),
    "times_csv": Reader(".csv", times, DATA / "memorial" / "exposures.csv", (), (IRR + "loading.py",)),
    "times_txt": Reader(".txt", times, DATA / "memorial" / "shutter_times.txt", (), (IRR + "loading.py",)),
    "obj": Reader(".obj", mesh, DATA / "meshes" / "teapot.obj", [("part.obj", _obj_part)], ("render/mesh.py",)),
    "ply": Reader(".ply", mesh, DATA / "meshes" / "bun_zipper_res2.ply", [("part.ply", _ply_part)],
                  ("render/mesh.py",)),
    # a glTF with its buffer and a PNG texture as data URIs: the materials path (PBR factors, textures)
    "gltf": Reader(".gltf", mesh, DATA / "meshes" / "gltf" / "BoxTextured.gltf", (),
                   ("render/mesh.py", "render/material.py")),
    "prior_npz": Reader(".npz", prior, _bundled_prior, (), ("fitting/_prior.py",)),
    "lighting_prior_npz": Reader(".npz", lighting_prior, _bundled_lighting_prior, (),
                                 ("fitting/_lighting_prior.py", "fitting/_model_file.py")),
}
