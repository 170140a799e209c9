"""Light-probe mappings: pixels ⇄ world directions, exact pixel solid angles, resampling.

World frame (DESIGN.md): right-handed, +Y up, the camera looks down −Z.
Every mapping below is a function from continuous pixel coordinates to unit
directions. **Continuous pixel coordinates** are ``(row, col)`` floats: pixel
``(i, j)`` covers ``[i, i+1) × [j, j+1)`` and its centre is ``(i+0.5, j+0.5)``;
row 0 is the first (top) row of the array.

Mappings (``mapping=``)
-----------------------
``"equirect"``  (lat-long, the Mitsuba 3 envmap convention; ``W == 2 H``)
    ``u = col/W, v = row/H, φ = 2πu, θ = πv``,
    ``d = (sin θ sin φ, cos θ, −sin θ cos φ)``. Row 0 is +Y, the centre column
    looks to +Z, the left/right edges to −Z. Pixel solid angle (exact):
    ``Ω = Δφ (cos θ0 − cos θ1)``.

``"angular"``  (Debevec's angular map, square)
    Normalised image coordinates ``a = 2 col/W − 1`` (right), ``b = 1 − 2 row/H`` (up),
    ``ρ = √(a²+b²)``, ``ψ = atan2(b, a)``; the angle from the centre direction is
    ``θ = π ρ`` and ``d = (sin θ cos ψ, sin θ sin ψ, cos θ)``. The centre looks
    to **+Z**, right to +X, up to +Y; the rim ``ρ = 1`` is −Z.

``"mirrorball"``  (photograph of a mirrored sphere cropped to its silhouette, square)
    Orthographic (``distance=None``): the camera looks down −Z at the ball, the
    surface normal under ``(a, b)`` is ``n = (a, b, √(1−ρ²))`` and the reflected
    direction ``d = v − 2 (v·n) n`` with ``v = (0, 0, −1)``:
    ``d = (2 a n_z, 2 b n_z, 2 n_z² − 1)``, i.e. ``θ = 2 asin ρ``. From a pinhole
    on the axis at ``distance = D`` ball radii, the image is cropped to the
    silhouette, ``ρ = tan α / tan α_max`` with ``sin α_max = 1/D`` (α: the ray's
    angle from the axis), and ``d`` is the ray reflected at its first hit on the
    sphere; directions inside the cone of half-angle ``α_max`` around −Z (hidden
    behind the ball) are not seen, so the pixels cover ``2π (1 + cos α_max)``.

    Why the centre looks to +Z: the camera looks down −Z at the ball, so the
    ball's centre reflects straight back towards the camera, i.e. +Z; the image's
    right reflects +X and its top +Y. Debevec's probe pages write the same
    picture in a frame where the centre is "forward" (0, 0, −1); that frame is
    ours turned 180° about +Y. Ours puts the probe's centre in the centre column
    of a Mitsuba lat-long (which looks to +Z), as HDRShop's panorama conversion does.

``"cross_vertical"`` (3 × 4 cells of ``S = W/3``) and ``"cross_horizontal"`` (4 × 3, ``S = W/4``)
    The cube unfolded as seen from inside, upright and not mirrored, centred on
    +Z (consistent with the two maps above): middle row ``+X, +Z, −X`` (and
    ``−Z`` at its right end in the horizontal cross), ``+Y`` above ``+Z``, ``−Y``
    below it, and in the vertical cross ``−Z`` below ``−Y``, upside down (its top
    edge touches −Y's bottom edge). Inside a cell with face-local ``a ∈ [−1, 1]``
    to the right and ``b ∈ [−1, 1]`` downwards, ``d ∝ F + a U + b V`` with
    (F, U, V) from :data:`CROSS_FACES`. Empty cells are invalid.

``"cube"``  (six faces ``(6, S, S, C)``, the OpenGL cube map)
    Face order +X, −X, +Y, −Y, +Z, −Z and the GL spec's major-axis table
    (OpenGL 4.6 core, Table 8.19): for the face of major axis ``ma``,
    ``s = (sc/|ma| + 1)/2``, ``t = (tc/|ma| + 1)/2`` with
    ``+X: sc=−z, tc=−y; −X: sc=+z, tc=−y; +Y: sc=+x, tc=+z; −Y: sc=+x, tc=−z;
    +Z: sc=+x, tc=−y; −Z: sc=−x, tc=−y``.
    **Storage: column j has s = (j+0.5)/S and row i has t = (i+0.5)/S**: row 0
    (the first row in memory) is t ≈ 0, so the array uploads to
    ``glTexImage2D``/moderngl as is, without a flip (GL's first row in memory is
    t = 0). Viewed as an ordinary top-row-first image each face is upright
    (+Y at the top of the side faces) but mirrored left-right, as GL cube maps are.

The sample ``data/probes/beach_probe.hdr`` (640 × 640) is an **angular map**, centre +Z. How
that was decided, from the image (a tone-mapped preview looked at, and measured):
the disc fills the square exactly (radius 320 px, the 4 edge midpoints touch it),
as HDRShop writes angular maps; the photographer stands undistorted in the centre
while the outer ring (ρ > 0.9) is smeared tangentially into streaks converging on
a pinched notch at the top of the rim — the rim circle is the single direction
−Z, which an angular map stretches around the whole circumference. A mirror-ball
photograph does the opposite: it compresses the back directions into a thin,
sharp, detailed rim. Measured: the mean horizontal log-gradient per pixel is
0.015–0.025 for 0.3 < ρ < 0.9 and rises to 0.08 in the outer ring, where an
angular map resampled from a ball photo holds the fewest source pixels per output
pixel (smearing plus resampling ripple); Debevec's probe gallery distributes
these probes as angular maps. Its caption (bottom right) lies wholly outside the
disc (its pixels have ρ ≥ 1.012), so :func:`valid_mask` drops it.

Solid angles are exact up to float64 rounding: the lat-long and cube formulas are
closed form (cube texel: ``A(x, y) = atan2(x y, √(x²+y²+1))`` at the corners);
for the two disc maps the solid angle of a pixel is the boundary integral
``Ω = ∮ G(ρ) dψ`` with ``G = 1 − cos θ(ρ)`` (Stokes on ``dΩ = dG ∧ dψ``),
integrated along each pixel edge by Gauss–Legendre split where the edge crosses
the rim, so neighbouring pixels share their edge integrals and the total is
``2π G(1)`` (4π) to rounding.

Public functions
----------------
:func:`directions`, :func:`pixels`, :func:`solid_angle`, :func:`valid_mask`,
:func:`resample`, :func:`cube_faces`, :func:`check_image`.

References: P. Debevec, "Rendering synthetic objects into real scenes", SIGGRAPH
1998, and the light-probe pages www.debevec.org/Probes (angular map); W. Jakob
et al., Mitsuba 3 ``envmap`` (lat-long); OpenGL 4.6 core spec §8.13 (cube maps).
"""

from __future__ import annotations

import functools
import math
from typing import Sequence

import numpy as np

from ._errors import InputError, check_finite

__all__ = [
    "MAPPINGS",
    "GL_CUBE_FACES",
    "CROSS_FACES",
    "directions",
    "pixels",
    "solid_angle",
    "valid_mask",
    "resample",
    "cube_faces",
    "check_image",
]

MAPPINGS = ("equirect", "angular", "mirrorball", "cross_vertical", "cross_horizontal", "cube")

_X, _Y, _Z = np.eye(3)

# GL cube faces as d ∝ F + a U + b V, a = 2s − 1 (column), b = 2t − 1 (row):
# read straight off the spec table (sc → U, tc → V).
GL_CUBE_FACES = {
    "+X": (_X, -_Z, -_Y),
    "-X": (-_X, _Z, -_Y),
    "+Y": (_Y, _X, _Z),
    "-Y": (-_Y, _X, -_Z),
    "+Z": (_Z, _X, -_Y),
    "-Z": (-_Z, -_X, -_Y),
}
GL_FACE_ORDER = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")

# Cross cells: face -> (F, U, V), a to the right, b downwards in the cell; the
# view from inside facing F with up +Y has right = F × Y.
CROSS_FACES = {
    "+X": (_X, _Z, -_Y),
    "+Z": (_Z, -_X, -_Y),
    "-X": (-_X, -_Z, -_Y),
    "-Z": (-_Z, _X, -_Y),  # horizontal cross: a side face like the others
    "+Y": (_Y, -_X, _Z),
    "-Y": (-_Y, -_X, -_Z),
    "-Z_vertical": (-_Z, -_X, _Y),  # vertical cross: below −Y, upside down
}

# (cells_rows, cells_cols, [(cell_row, cell_col, F, U, V), ...])
_LAYOUTS = {
    "cube": (6, 1, [(k, 0, *GL_CUBE_FACES[f]) for k, f in enumerate(GL_FACE_ORDER)]),
    "cross_vertical": (4, 3, [
        (1, 0, *CROSS_FACES["+X"]), (1, 1, *CROSS_FACES["+Z"]), (1, 2, *CROSS_FACES["-X"]),
        (0, 1, *CROSS_FACES["+Y"]), (2, 1, *CROSS_FACES["-Y"]), (3, 1, *CROSS_FACES["-Z_vertical"]),
    ]),
    "cross_horizontal": (3, 4, [
        (1, 0, *CROSS_FACES["+X"]), (1, 1, *CROSS_FACES["+Z"]), (1, 2, *CROSS_FACES["-X"]),
        (1, 3, *CROSS_FACES["-Z"]), (0, 1, *CROSS_FACES["+Y"]), (2, 1, *CROSS_FACES["-Y"]),
    ]),
}

_GAUSS_NODES, _GAUSS_WEIGHTS = np.polynomial.legendre.leggauss(8)


# --------------------------------------------------------------------------- checks
def _check_mapping(mapping: str) -> str:
    if mapping not in MAPPINGS:
        raise InputError(f"unknown mapping {mapping!r}; use one of {', '.join(MAPPINGS)}")
    return mapping


def _check_distance(distance) -> float | None:
    if distance is None or (np.isscalar(distance) and math.isinf(float(distance))):
        return None
    distance = float(distance)
    if not distance > 1.0 or not math.isfinite(distance):
        raise InputError(
            f"mirror-ball distance={distance!r} must be > 1 (camera-to-centre distance in "
            "ball radii) or None for an orthographic view"
        )
    return distance


def _check_shape(height: int, width: int, mapping: str) -> None:
    if int(height) != height or int(width) != width or height < 1 or width < 1:
        raise InputError(f"image size {height}x{width} must be positive integers")
    ok = {
        "equirect": (width == 2 * height, "width = 2 × height"),
        "angular": (width == height, "a square image"),
        "mirrorball": (width == height, "a square image"),
        "cross_vertical": (width % 3 == 0 and 4 * width == 3 * height, "width:height = 3:4 with width a multiple of 3"),
        "cross_horizontal": (width % 4 == 0 and 3 * width == 4 * height, "width:height = 4:3 with width a multiple of 4"),
        "cube": (width == height, "square faces (6, S, S, C)"),
    }[mapping]
    if not ok[0]:
        raise InputError(
            f"a {height}x{width} (height x width) image does not fit mapping {mapping!r}, which "
            f"needs {ok[1]}; check --mapping or crop/resize the probe"
        )


def check_image(image, mapping: str) -> tuple[int, int]:
    """Validate a probe image for ``mapping``; return its ``(height, width)`` (face size for cube).

    Raises :class:`InputError` for a wrong rank, a shape the mapping cannot hold
    (e.g. a lat-long that is not 2:1) or non-finite pixels.
    """
    _check_mapping(mapping)
    image = np.asarray(image)
    if mapping == "cube":
        if image.ndim != 4 or image.shape[0] != 6:
            raise InputError(f"cube image has shape {image.shape}; expected six faces (6, S, S, C)")
        h, w = image.shape[1:3]
    else:
        if image.ndim != 3:
            raise InputError(f"probe image has shape {image.shape}; expected (H, W, C)")
        h, w = image.shape[:2]
    _check_shape(h, w, mapping)
    check_finite("probe image", image)
    return int(h), int(w)


def _plane_shape(height: int, width: int, mapping: str) -> tuple[int, int]:
    """The 2-D pixel plane a mapping lives on (the cube's faces stacked vertically)."""
    return (6 * height, width) if mapping == "cube" else (height, width)


# --------------------------------------------------------------------------- radial maps
def _mirror_theta_of_rho(rho: np.ndarray, distance: float | None) -> np.ndarray:
    """Angle from +Z of the reflected direction at normalised radius ``rho ∈ [0, 1]``."""
    rho = np.clip(rho, 0.0, 1.0)
    if distance is None:
        return 2.0 * np.arcsin(rho)
    tan_max = 1.0 / math.sqrt(distance**2 - 1.0)
    alpha = np.arctan(rho * tan_max)
    sa, ca = np.sin(alpha), np.cos(alpha)
    t = distance * ca - np.sqrt(np.maximum(1.0 - (distance * sa) ** 2, 0.0))
    nx, nz = t * sa, distance - t * ca  # hit point = outward normal (unit sphere)
    rx, rz = sa, -ca
    dot = rx * nx + rz * nz
    return np.arctan2(rx - 2 * dot * nx, rz - 2 * dot * nz)


def _theta_of_rho(rho: np.ndarray, mapping: str, distance: float | None) -> np.ndarray:
    if mapping == "angular":
        return np.pi * np.clip(rho, 0.0, 1.0)
    return _mirror_theta_of_rho(rho, distance)


def _rho_of_theta(theta: np.ndarray, mapping: str, distance: float | None) -> np.ndarray:
    if mapping == "angular":
        return theta / np.pi
    if distance is None:
        return np.sin(theta / 2.0)
    # θ(ρ) is increasing on [0, 1]; invert by bisection (60 halvings: float64 exact).
    theta = np.minimum(theta, _mirror_theta_of_rho(np.ones(1), distance)[0])
    lo, hi = np.zeros_like(theta), np.ones_like(theta)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = _mirror_theta_of_rho(mid, distance) < theta
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def _g_over_rho2(rho: np.ndarray, mapping: str, distance: float | None) -> np.ndarray:
    """``G(ρ)/ρ² = 2 sin²(θ(ρ)/2)/ρ²`` (finite at ρ = 0), constant G beyond the rim."""
    rho = np.maximum(rho, 1e-12)
    if mapping == "mirrorball" and distance is None:
        return np.where(rho <= 1.0, 2.0, 2.0 / rho**2)
    theta = _theta_of_rho(rho, mapping, distance)
    return 2.0 * (np.sin(theta / 2.0) / rho) ** 2


def _line_integrals(const: np.ndarray, lo: np.ndarray, hi: np.ndarray, mapping, distance):
    """``∫_lo^hi G(ρ)/ρ² dt`` along ``(t, const)``, split where the line crosses ρ = 1."""
    s = np.sqrt(np.maximum(1.0 - const**2, 0.0))
    breaks = [lo, np.clip(-s, lo, hi), np.clip(s, lo, hi), hi]
    total = np.zeros(np.broadcast(const, lo, hi).shape)
    for a0, a1 in zip(breaks[:-1], breaks[1:]):
        half = 0.5 * (a1 - a0)
        mid = 0.5 * (a1 + a0)
        for node, weight in zip(_GAUSS_NODES, _GAUSS_WEIGHTS):
            t = mid + half * node
            total = total + weight * half * _g_over_rho2(np.hypot(t, const), mapping, distance)
    return total


def _radial_solid_angle(row_edges, col_edges, height, width, mapping, distance):
    a = 2.0 * np.asarray(col_edges, float) / width - 1.0  # (C+1,)
    b = 1.0 - 2.0 * np.asarray(row_edges, float) / height  # (R+1,) decreasing
    # Horizontal edges: row edge k, column segment j; vertical edges: col edge j, row segment k.
    h_int = _line_integrals(b[:, None], a[None, :-1], a[None, 1:], mapping, distance)  # (R+1, C)
    v_int = _line_integrals(a[None, :], b[1:, None], b[:-1, None], mapping, distance)  # (R, C+1)
    # Ω = ∮ G/ρ² (a db − b da) counter-clockwise = b1 H(b1) − b0 H(b0) + a1 V(a1) − a0 V(a0).
    omega = (
        b[:-1, None] * h_int[:-1] - b[1:, None] * h_int[1:]
        + a[None, 1:] * v_int[:, 1:] - a[None, :-1] * v_int[:, :-1]
    )
    # A cell wholly outside the disc has Ω = 0 exactly (its integral is rounding noise).
    near_a = np.where((a[:-1] < 0) & (a[1:] > 0), 0.0, np.minimum(np.abs(a[:-1]), np.abs(a[1:])))
    near_b = np.where((b[1:] < 0) & (b[:-1] > 0), 0.0, np.minimum(np.abs(b[:-1]), np.abs(b[1:])))
    outside = np.hypot(near_b[:, None], near_a[None, :]) >= 1.0
    return np.where(outside, 0.0, np.maximum(omega, 0.0))


# --------------------------------------------------------------------------- cube-like maps
def _layout_tables(mapping):
    n_rows, n_cols, cells = _LAYOUTS[mapping]
    face_of_cell = -np.ones((n_rows, n_cols), int)
    frames = np.zeros((len(cells), 3, 3))
    origin = np.zeros((len(cells), 2), int)
    for k, (cr, cc, f, u, v) in enumerate(cells):
        face_of_cell[cr, cc] = k
        frames[k] = (f, u, v)
        origin[k] = (cr, cc)
    return n_rows, n_cols, face_of_cell, frames, origin


def _cube_cell_size(height, width, mapping):
    n_rows, n_cols = _LAYOUTS[mapping][:2]
    return _plane_shape(height, width, mapping)[0] // n_rows


def _texel_area(x, y):
    return np.arctan2(x * y, np.sqrt(x * x + y * y + 1.0))


def _cube_solid_angle(row_edges, col_edges, plane_h, plane_w, mapping):
    n_rows, n_cols, face_of_cell, _, _ = _layout_tables(mapping)
    size = plane_h // n_rows
    r0, r1 = np.asarray(row_edges[:-1], float), np.asarray(row_edges[1:], float)
    c0, c1 = np.asarray(col_edges[:-1], float), np.asarray(col_edges[1:], float)
    cr = np.floor(0.5 * (r0 + r1) / size).astype(int)
    cc = np.floor(0.5 * (c0 + c1) / size).astype(int)
    b0, b1 = 2 * (r0 - cr * size) / size - 1, 2 * (r1 - cr * size) / size - 1
    a0, a1 = 2 * (c0 - cc * size) / size - 1, 2 * (c1 - cc * size) / size - 1
    A0, A1, B0, B1 = a0[None], a1[None], b0[:, None], b1[:, None]
    omega = _texel_area(A1, B1) - _texel_area(A0, B1) - _texel_area(A1, B0) + _texel_area(A0, B0)
    occupied = face_of_cell[np.clip(cr, 0, n_rows - 1)][:, np.clip(cc, 0, n_cols - 1)] >= 0
    return np.where(occupied, np.abs(omega), 0.0)


def _cube_dirs(rows, cols, plane_h, plane_w, mapping):
    n_rows, n_cols, face_of_cell, frames, _ = _layout_tables(mapping)
    size = plane_h // n_rows
    cr = np.clip(np.floor(rows / size).astype(int), 0, n_rows - 1)
    cc = np.clip(np.floor(cols / size).astype(int), 0, n_cols - 1)
    face = face_of_cell[cr, cc]
    b = 2 * (rows - cr * size) / size - 1
    a = 2 * (cols - cc * size) / size - 1
    fr = frames[np.maximum(face, 0)]
    d = fr[..., 0, :] + a[..., None] * fr[..., 1, :] + b[..., None] * fr[..., 2, :]
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    return np.where((face >= 0)[..., None], d, 0.0)


def _cube_coords(d, plane_h, plane_w, mapping):
    """Direction → (plane row, plane col, face index)."""
    n_rows, _, _, frames, origin = _layout_tables(mapping)
    size = plane_h // n_rows
    proj = d @ frames[:, 0, :].T  # (..., faces)
    face = np.argmax(proj, axis=-1)
    fr = frames[face]
    ma = np.maximum(np.take_along_axis(proj, face[..., None], -1)[..., 0], 1e-300)
    a = np.einsum("...i,...i->...", d, fr[..., 1, :]) / ma
    b = np.einsum("...i,...i->...", d, fr[..., 2, :]) / ma
    rows = origin[face, 0] * size + (np.clip(b, -1, 1) + 1) * size / 2
    cols = origin[face, 1] * size + (np.clip(a, -1, 1) + 1) * size / 2
    return rows, cols, face


# --------------------------------------------------------------------------- generic plane API
def _dirs_at(rows, cols, plane_h, plane_w, mapping, distance):
    """Unit directions at continuous plane coordinates (arrays of any shape)."""
    rows, cols = np.asarray(rows, float), np.asarray(cols, float)
    if mapping == "equirect":
        phi = 2 * np.pi * cols / plane_w
        theta = np.pi * rows / plane_h
        st = np.sin(theta)
        return np.stack([st * np.sin(phi), np.cos(theta), -st * np.cos(phi)], -1)
    if mapping in ("angular", "mirrorball"):
        a = 2 * cols / plane_w - 1
        b = 1 - 2 * rows / plane_h
        rho = np.hypot(a, b)
        theta = _theta_of_rho(rho, mapping, distance)
        safe = np.where(rho > 0, rho, 1.0)
        ca, sb = np.where(rho > 0, a / safe, 1.0), np.where(rho > 0, b / safe, 0.0)
        st = np.sin(theta)
        return np.stack([st * ca, st * sb, np.cos(theta)], -1)
    return _cube_dirs(rows, cols, plane_h, plane_w, mapping)


def _coords_of(d, plane_h, plane_w, mapping, distance):
    """Directions (..., 3) → continuous plane (rows, cols) (and face index for cube maps)."""
    d = np.asarray(d, float)
    d = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-300)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    if mapping == "equirect":
        phi = np.mod(np.arctan2(x, -z), 2 * np.pi)
        theta = np.arccos(np.clip(y, -1, 1))
        return theta / np.pi * plane_h, phi / (2 * np.pi) * plane_w, None
    if mapping in ("angular", "mirrorball"):
        theta = np.arctan2(np.hypot(x, y), z)
        rho = _rho_of_theta(theta, mapping, distance)
        psi = np.arctan2(y, x)
        a, b = rho * np.cos(psi), rho * np.sin(psi)
        return (1 - b) * plane_h / 2, (a + 1) * plane_w / 2, None
    return _cube_coords(d, plane_h, plane_w, mapping)


def _solid_angle_edges(row_edges, col_edges, plane_h, plane_w, mapping, distance):
    row_edges, col_edges = np.asarray(row_edges, float), np.asarray(col_edges, float)
    if mapping == "equirect":
        theta = np.pi * row_edges / plane_h
        dphi = 2 * np.pi * np.diff(col_edges) / plane_w
        return (np.cos(theta[:-1]) - np.cos(theta[1:]))[:, None] * dphi[None, :]
    if mapping in ("angular", "mirrorball"):
        return _radial_solid_angle(row_edges, col_edges, plane_h, plane_w, mapping, distance)
    return _cube_solid_angle(row_edges, col_edges, plane_h, plane_w, mapping)


def _to_public(array: np.ndarray, height: int, mapping: str) -> np.ndarray:
    if mapping == "cube":
        return array.reshape(6, height, *array.shape[1:])
    return array


def directions(height: int, width: int, mapping: str = "equirect", *, distance=None) -> np.ndarray:
    """Unit world directions at pixel centres, float64 ``(H, W, 3)`` (``(6, S, S, 3)`` for cube).

    ``height, width``: the probe's size (the face size ``S, S`` for ``"cube"``).
    ``distance``: mirror ball only, camera distance in ball radii (None: orthographic).
    Pixels outside :func:`valid_mask` get the rim direction (disc maps) or the
    zero vector (empty cross cells). Formulas: the module docstring.
    """
    _check_mapping(mapping)
    _check_shape(height, width, mapping)
    distance = _check_distance(distance) if mapping == "mirrorball" else None
    return _directions_table(int(height), int(width), mapping, distance).copy()


@functools.lru_cache(maxsize=8)
def _directions_table(height: int, width: int, mapping: str, distance) -> np.ndarray:
    """:func:`directions`, cached per shape (a batch fits many probes of one size); read-only."""
    ph, pw = _plane_shape(height, width, mapping)
    rows, cols = np.meshgrid(np.arange(ph) + 0.5, np.arange(pw) + 0.5, indexing="ij")
    table = _to_public(_dirs_at(rows, cols, ph, pw, mapping, distance), height, mapping)
    table.setflags(write=False)
    return table


def pixels(dirs, height: int, width: int, mapping: str = "equirect", *, distance=None) -> np.ndarray:
    """Inverse of :func:`directions`: directions ``(..., 3)`` → continuous pixel coordinates.

    Returns float64 ``(..., 2)`` = ``(row, col)`` with pixel ``(i, j)`` covering
    ``[i, i+1) × [j, j+1)``; for ``"cube"`` ``(..., 3)`` = ``(face, row, col)``
    (face as a float index into +X, −X, +Y, −Y, +Z, −Z). Directions need not be
    normalised. For a finite-distance mirror ball, directions in the hidden cone
    map to the rim.
    """
    _check_mapping(mapping)
    _check_shape(height, width, mapping)
    distance = _check_distance(distance) if mapping == "mirrorball" else None
    dirs = np.asarray(dirs, float)
    if dirs.shape[-1:] != (3,):
        raise InputError(f"directions have shape {dirs.shape}; expected (..., 3)")
    check_finite("directions", dirs)
    ph, pw = _plane_shape(height, width, mapping)
    rows, cols, face = _coords_of(dirs, ph, pw, mapping, distance)
    if mapping == "cube":
        return np.stack([face.astype(float), rows - face * height, cols], -1)
    return np.stack([rows, cols], -1)


def solid_angle(height: int, width: int, mapping: str = "equirect", *, distance=None) -> np.ndarray:
    """Exact solid angle of every pixel in steradians, float64 ``(H, W)`` (``(6, S, S)`` for cube).

    Zero outside the covered region (outside a disc, empty cross cells); a disc
    pixel cut by the rim gets the part inside. Sums to 4π (a finite-distance
    mirror ball: ``2π (1 + cos α_max)``) to float64 rounding.
    """
    _check_mapping(mapping)
    _check_shape(height, width, mapping)
    distance = _check_distance(distance) if mapping == "mirrorball" else None
    return _solid_angle_table(int(height), int(width), mapping, distance).copy()


@functools.lru_cache(maxsize=16)
def _solid_angle_table(height: int, width: int, mapping: str, distance) -> np.ndarray:
    """:func:`solid_angle`, cached (the disc maps' edge integrals take ~0.3 s at 640²); read-only."""
    ph, pw = _plane_shape(height, width, mapping)
    if mapping in ("angular", "mirrorball") and ph % 2 == 0 and pw % 2 == 0:
        # The disc maps are symmetric about both image axes: one quadrant's edge integrals, mirrored
        # (a quarter of the work: 0.25 s instead of 1.0 s at 640²)
        quadrant = _solid_angle_edges(np.arange(ph // 2 + 1.0), np.arange(pw // 2 + 1.0), ph, pw, mapping, distance)
        top = np.concatenate([quadrant, quadrant[:, ::-1]], axis=1)
        omega = np.concatenate([top, top[::-1]], axis=0)
    else:
        omega = _solid_angle_edges(np.arange(ph + 1.0), np.arange(pw + 1.0), ph, pw, mapping, distance)
    omega = _to_public(omega, height, mapping)
    omega.setflags(write=False)
    return omega


def valid_mask(height: int, width: int, mapping: str = "equirect", *, distance=None,
               mask_rect: Sequence[int] | None = None, mask=None) -> np.ndarray:
    """Boolean ``(H, W)`` mask of pixels that see the environment (``(6, S, S)`` for cube).

    A pixel is valid where its solid angle is positive (inside the disc of an
    angular map or mirror ball, in an occupied cross cell). ``mask_rect =
    (row0, row1, col0, col1)`` excludes a rectangle, half-open like a slice
    (e.g. a caption burnt into the probe); ``mask`` (bool, True = usable) is
    combined with it. For ``data/probes/beach_probe.hdr`` the caption lies wholly
    outside the disc (its pixels have ρ ≥ 1.012), so the disc mask already drops it.
    """
    valid = solid_angle(height, width, mapping, distance=distance) > 0
    if mask_rect is not None:
        if len(mask_rect) != 4:
            raise InputError(f"mask_rect={mask_rect!r} must be (row0, row1, col0, col1)")
        r0, r1, c0, c1 = (int(v) for v in mask_rect)
        plane = valid.reshape(_plane_shape(height, width, mapping))
        plane[r0:r1, c0:c1] = False
        valid = plane.reshape(valid.shape)
    if mask is not None:
        mask = np.asarray(mask, bool)
        if mask.shape != valid.shape:
            raise InputError(f"mask has shape {mask.shape}; expected {valid.shape} for this probe")
        valid = valid & mask
    return valid


# --------------------------------------------------------------------------- resampling
def _bilinear_taps(weight, rows, cols, plane_h, plane_w, mapping, face):
    """The four bilinear taps of each sample: flat source indices (M, 4) and weights (M, 4).

    Lat-long wraps in longitude and clamps at the poles; the disc maps clamp to
    the image; cube-like maps clamp to the sample's own face, so no tap mixes
    two faces. Invalid source pixels (``weight`` 0) get tap weight 0 and the
    others are renormalised; a sample with no valid tap has all weights 0.
    """
    y = rows - 0.5
    x = cols - 0.5
    y0 = np.floor(y).astype(np.int64)
    x0 = np.floor(x).astype(np.int64)
    fy, fx = y - y0, x - x0
    if mapping in ("equirect", "angular", "mirrorball"):
        rlo, rhi = 0, plane_h - 1
        clo, chi = 0, plane_w - 1
    else:
        size = plane_h // _LAYOUTS[mapping][0]
        origin = _layout_tables(mapping)[4]
        rlo = origin[face, 0] * size
        clo = origin[face, 1] * size
        rhi, chi = rlo + size - 1, clo + size - 1
    idx, taps = [], []
    for dy, wy in ((0, 1 - fy), (1, fy)):
        r = np.clip(y0 + dy, rlo, rhi)
        for dx, wx in ((0, 1 - fx), (1, fx)):
            c = np.mod(x0 + dx, plane_w) if mapping == "equirect" else np.clip(x0 + dx, clo, chi)
            flat = r * plane_w + c
            idx.append(flat)
            taps.append(wy * wx * weight.ravel()[flat])
    idx, taps = np.stack(idx, -1), np.stack(taps, -1)
    total = taps.sum(-1, keepdims=True)
    return idx, taps / np.where(total > 0, total, 1.0)


def _radial_jacobian(rows, cols, plane_h, plane_w, mapping, distance):
    """dΩ per unit pixel area of a disc map, ``sin θ θ'(ρ)/ρ · (2/W)(2/H)``; 0 outside the disc."""
    a = 2 * cols / plane_w - 1
    b = 1 - 2 * rows / plane_h
    rho = np.hypot(a, b)
    step = 1e-6
    lo, hi = np.maximum(rho - step, 0.0), np.minimum(rho + step, 1.0)
    dtheta = (_theta_of_rho(hi, mapping, distance) - _theta_of_rho(lo, mapping, distance)) / np.maximum(hi - lo, 1e-300)
    jac = np.sin(_theta_of_rho(rho, mapping, distance)) * dtheta / np.maximum(rho, 1e-12)
    jac = np.where(rho < 1e-6, dtheta**2, jac)  # sin θ/ρ → θ'(0) at the centre
    return np.where(rho <= 1.0, jac, 0.0) * (4.0 / (plane_w * plane_h))


def _auto_supersample(src_omega_valid, dst_omega_valid) -> int:
    """Sub-samples per destination pixel axis: about two per source pixel under the
    largest destination pixel (at most 16); 1 (plain bilinear) when upsampling."""
    ratio = math.sqrt(float(np.max(dst_omega_valid)) / float(np.median(src_omega_valid)))
    return int(min(max(math.ceil(2.0 * ratio), 1), 16)) if ratio > 1.0 else 1


def resample(image, src_mapping: str, dst_mapping: str, dst_shape, *, src_distance=None,
             dst_distance=None, src_mask=None, supersample: int | None = None) -> np.ndarray:
    """Resample a probe from one mapping to another, float32.

    ``dst_shape``: ``(H, W)`` of the destination (``(S, S)`` or ``S`` for ``"cube"``,
    which returns ``(6, S, S, C)``). ``src_mask``: optional bool mask of usable
    source pixels (combined with the source's :func:`valid_mask`); destination
    pixels that see no usable source pixel are 0.

    Upsampling (``s = 1``): plain bilinear interpolation at the pixel centres.
    Downsampling (``s > 1``): each destination pixel p is the solid-angle
    weighted mean over an ``s × s`` grid of its sub-pixels k,
    ``L_p = Σ_k Ω_k L̃(ω_k) / Σ_k Ω_k`` (a box filter by solid angle), with
    ``L̃`` the bilinear interpolant of the source. Sampled at a finite rate, a
    source pixel i is counted with the measure ``R_i = Σ_k Ω_p(k)/W_p(k) · Ω_k
    t_ki`` (``t_ki``: its bilinear tap weight) rather than its true solid angle
    ``Ω_i``, which for a sun a few pixels wide can be off by percents. So the
    source is split into a smooth part ``min(L, median₅ₓ₅ L)``, filtered as is,
    and a peaky excess (sun, lamps) that a first pass rescales by ``Ω_i / R_i``
    (clipped to [1/4, 4]; what is left over is splatted into the destination
    pixel holding the source pixel's centre). The excess keeps its power
    ``Σ L Ω`` to rounding, the smooth part to its sampling (≲ 1e-4 in the
    tests). ``supersample`` overrides ``s``.
    """
    _check_mapping(src_mapping)
    _check_mapping(dst_mapping)
    image = np.asarray(image)
    sh, sw = check_image(image, src_mapping)
    src_distance = _check_distance(src_distance) if src_mapping == "mirrorball" else None
    dst_distance = _check_distance(dst_distance) if dst_mapping == "mirrorball" else None
    if np.isscalar(dst_shape):
        dst_shape = (int(dst_shape), int(dst_shape))
    dst_shape = tuple(int(v) for v in dst_shape)
    if dst_mapping == "cube" and len(dst_shape) == 3:
        dst_shape = dst_shape[1:]
    if len(dst_shape) != 2:
        raise InputError(f"dst_shape={dst_shape!r} must be (height, width)")
    dh, dw = dst_shape
    _check_shape(dh, dw, dst_mapping)

    channels = image.shape[-1]
    sph, spw = _plane_shape(sh, sw, src_mapping)
    src_flat = image.reshape(sph * spw, channels).astype(np.float64)
    src_valid = valid_mask(sh, sw, src_mapping, distance=src_distance, mask=src_mask).reshape(sph, spw)
    if not np.any(src_valid):
        raise InputError("the source probe has no valid pixel (check its mask)")
    src_weight = src_valid.astype(np.float64)
    src_omega = solid_angle(sh, sw, src_mapping, distance=src_distance).reshape(sph, spw)
    dph, dpw = _plane_shape(dh, dw, dst_mapping)
    dst_omega = solid_angle(dh, dw, dst_mapping, distance=dst_distance).reshape(dph, dpw)
    s = supersample if supersample is not None else _auto_supersample(
        src_omega[src_valid], dst_omega[dst_omega > 0])
    if int(s) != s or s < 1:
        raise InputError(f"supersample={s!r} must be a positive integer")
    s = int(s)

    rows_per_block = max(1, int(1_000_000 // max(dpw * s * s, 1)))
    sub = (np.arange(s) + 0.5) / s
    blocks = []
    for r0 in range(0, dph, rows_per_block):
        r1 = min(dph, r0 + rows_per_block)
        rr, cc = np.meshgrid((np.arange(r0, r1)[:, None] + sub).ravel(),
                             (np.arange(dpw)[:, None] + sub).ravel(), indexing="ij")
        d = _dirs_at(rr, cc, dph, dpw, dst_mapping, dst_distance)
        if s == 1:
            omega_sub = np.ones(rr.shape)
        elif dst_mapping in ("angular", "mirrorball"):
            omega_sub = _radial_jacobian(rr, cc, dph, dpw, dst_mapping, dst_distance) / s**2
        else:
            row_edges = np.append((np.arange(r0, r1)[:, None] + np.arange(s) / s).ravel(), r1)
            col_edges = np.append((np.arange(dpw)[:, None] + np.arange(s) / s).ravel(), dpw)
            omega_sub = _solid_angle_edges(row_edges, col_edges, dph, dpw, dst_mapping, dst_distance)
        srow, scol, sface = _coords_of(d.reshape(-1, 3), sph, spw, src_mapping, src_distance)
        idx, taps = _bilinear_taps(src_weight, srow, scol, sph, spw, src_mapping, sface)
        found = taps.sum(-1) > 0
        w = (omega_sub.ravel() * found).reshape(r1 - r0, s, dpw, s)
        den = w.sum(axis=(1, 3))
        blocks.append((r0, r1, idx, taps, w, den))

    # Split the source into a smooth part (a 5×5 median caps it) and a peaky
    # excess (a sun, a lamp). The smooth part is box-filtered as sampled; the
    # excess is rescaled by Ω_i/R_i so that its power is kept exactly.
    smooth = src_flat
    excess = np.zeros_like(src_flat)
    scale = np.ones(sph * spw)
    if s > 1:
        from scipy.ndimage import median_filter

        plane = src_flat.reshape(sph, spw, channels)
        median = np.stack([median_filter(plane[..., c], size=5, mode="nearest") for c in range(channels)], -1)
        smooth = np.minimum(src_flat, median.reshape(-1, channels))
        excess = src_flat - smooth
        received = np.zeros(sph * spw)
        for r0, r1, idx, taps, w, den in blocks:
            share = dst_omega[r0:r1] / np.where(den > 0, den, np.inf)  # Ω_p / W_p
            wk = (w * share[:, None, :, None]).ravel()
            received += np.bincount(idx.ravel(), weights=(taps * wk[:, None]).ravel(), minlength=sph * spw)
        ok = src_valid.ravel() & (received > 0)
        scale[ok] = np.clip(src_omega.ravel()[ok] / received[ok], 0.25, 4.0)
        scale[~ok] = 0.0
        # What the gather still misses of the excess (a source pixel smaller than
        # the sub-sample spacing, or a clipped factor) is splatted into the
        # destination pixel that contains the source pixel's centre.
        residual = (src_omega.ravel() - scale * received) * src_valid.ravel()
    src_scaled = smooth + excess * scale[:, None]

    out = np.zeros((dph, dpw, channels))
    for r0, r1, idx, taps, w, den in blocks:
        values = np.einsum("mk,mkc->mc", taps, src_scaled[idx])
        v = values.reshape(r1 - r0, s, dpw, s, channels)
        out[r0:r1] = np.einsum("aibj,aibjc->abc", w, v) / np.where(den > 0, den, 1.0)[..., None]
    if s > 1:
        todo = np.nonzero((np.abs(residual) > 1e-12 * src_omega.max()) & np.any(excess > 0, -1))[0]
        if todo.size:
            centre_dirs = _dirs_at(todo // spw + 0.5, todo % spw + 0.5, sph, spw, src_mapping, src_distance)
            drow, dcol, _ = _coords_of(centre_dirs, dph, dpw, dst_mapping, dst_distance)
            flat = (np.clip(np.floor(drow), 0, dph - 1) * dpw + np.clip(np.floor(dcol), 0, dpw - 1)).astype(np.int64)
            power = np.zeros((dph * dpw, channels))
            np.add.at(power, flat, excess[todo] * residual[todo, None])
            omega_flat = dst_omega.ravel()
            out += (power / np.where(omega_flat > 0, omega_flat, np.inf)[:, None]).reshape(out.shape)
    out[dst_omega <= 0] = 0.0
    out = out.astype(np.float32)
    if dst_mapping == "cube":
        return out.reshape(6, dh, dw, channels)
    return out


# --------------------------------------------------------------------------- fast lat-long → cube
def _latlong_reduction(height: int, size: int) -> int:
    """Largest f dividing ``height`` with ``height/f ≥ 2 size``: the reduced lat-long's
    equator pixel (π/H' rad) is then no wider than the mean cube texel (π/(2S) rad)."""
    best = 1
    for f in range(1, height + 1):
        if height % f == 0 and height // f >= 2 * size:
            best = f
    return best


def _row_merge(height: int, width: int) -> np.ndarray:
    """Columns merged per row of a lat-long: the largest power of two ``m`` dividing
    ``width`` with ``m sin θ ≤ 1``, so merged pixels are at most about square in angle
    (near the poles a row's 2π/W-wide pixels shrink by sin θ to slivers)."""
    theta = np.pi * (np.arange(height) + 0.5) / height
    merge = np.ones(height, np.int64)
    for _ in range(int(math.log2(width)) + 1):
        grow = (width % (2 * merge) == 0) & (2 * merge * np.sin(theta) <= 1.0)
        if not np.any(grow):
            break
        merge = np.where(grow, 2 * merge, merge)
    return merge


_SINKHORN_STEPS = 20
_SINKHORN_TOLERANCE = 2e-3


@functools.lru_cache(maxsize=4)
def _latlong_cube_plan(height: int, width: int, size: int, s: int = 2):
    """The transport plan from a ``height × width`` lat-long to six ``size²`` GL faces.

    The source pixels are the lat-long's rows with ``m_r`` columns merged
    (:func:`_row_merge`): row ``r`` holds ``n_r = width / m_r`` pixels of solid
    angle ``Ω_j = (cos θ0 − cos θ1) 2π / n_r``. Returns ``(gather, scatter, u, v,
    omega_dst, merge)``: CSR matrices with ``K = gather + scatter`` (destination texels ×
    merged source pixels) and the Sinkhorn scalings such that ``P = diag(u) K diag(v)``
    has row sums ``Ω_p`` (exact: the texel solid angles) and column sums ``Ω_j``
    (to 1e-5 relative). ``gather``: each texel's 2 × 2 sub-texels, weighted by their
    exact solid angles, times their bilinear taps in the merged source (interpolated
    along each row in its own pixel count, wrapping in longitude, clamped at the
    poles); ``scatter``: every source pixel's centre into the texel that holds it
    with weight ``1e-3 Ω_j``, so that no source pixel is left without a destination.
    Geometry only, so cached.
    """
    from scipy import sparse

    n_dst = 6 * size * size
    merge = _row_merge(height, width)
    n_cols = width // merge
    offset = np.concatenate([[0], np.cumsum(n_cols)])
    n_src = int(offset[-1])
    theta_edges = np.pi * np.arange(height + 1) / height
    omega_src = np.repeat((np.cos(theta_edges[:-1]) - np.cos(theta_edges[1:])) * 2 * np.pi / n_cols, n_cols)
    # Sub-texel centres and exact solid angles of one face (identical on all six).
    edges = np.arange(s * size + 1) / (s * size) * 2.0 - 1.0
    area = _texel_area(edges[None, :], edges[:, None])
    omega_sub = area[1:, 1:] - area[1:, :-1] - area[:-1, 1:] + area[:-1, :-1]  # rows b, cols a
    centres_ab = 0.5 * (edges[:-1] + edges[1:])
    b, a = np.meshgrid(centres_ab, centres_ab, indexing="ij")

    # Order the sub-texels texel by texel (texel row, texel col, sub row, sub col), so the
    # entries of each destination row are contiguous and the CSR needs no sort.
    def by_texel(x):
        return x.reshape(size, s, size, s).transpose(0, 2, 1, 3).reshape(-1)

    a, b, omega_sub = by_texel(a), by_texel(b), by_texel(omega_sub)
    data, indices = [], []
    for face in GL_FACE_ORDER:
        f, u_axis, v_axis = GL_CUBE_FACES[face]
        d = f[None, :] + a[:, None] * u_axis[None, :] + b[:, None] * v_axis[None, :]
        rows, cols, _ = _coords_of(d, height, width, "equirect", None)
        y = rows - 0.5
        y0 = np.floor(y).astype(np.int64)
        fy = y - y0
        u_frac = cols / width  # φ / 2π
        idx, taps = [], []
        for dy, wy in ((0, 1 - fy), (1, fy)):
            r = np.clip(y0 + dy, 0, height - 1)
            x = u_frac * n_cols[r] - 0.5
            x0 = np.floor(x).astype(np.int64)
            fx = x - x0
            for dx, wx in ((0, 1 - fx), (1, fx)):
                idx.append(offset[r] + np.mod(x0 + dx, n_cols[r]))
                taps.append(wy * wx)
        data.append((np.stack(taps, -1) * omega_sub[:, None]).ravel())
        indices.append(np.stack(idx, -1).astype(np.int32).ravel())
    per_row = s * s * 4
    gather = sparse.csr_matrix((np.concatenate(data), np.concatenate(indices),
                                np.arange(0, n_dst * per_row + 1, per_row)), shape=(n_dst, n_src))
    row_of = np.repeat(np.arange(height), n_cols)
    col_of = np.arange(n_src) - offset[row_of]
    centre_dirs = _dirs_at(row_of + 0.5, (col_of + 0.5) * merge[row_of], height, width, "equirect", None)
    drow, dcol, _ = _cube_coords(centre_dirs, 6 * size, size, "cube")
    texel = (np.clip(np.floor(drow), 0, 6 * size - 1) * size + np.clip(np.floor(dcol), 0, size - 1)).astype(np.int32)
    scatter = sparse.csr_matrix((1e-3 * omega_src, (texel, np.arange(n_src))), shape=(n_dst, n_src))
    omega_dst = _cube_solid_angle(np.arange(6 * size + 1.0), np.arange(size + 1.0), 6 * size, size, "cube").ravel()
    gather_t, scatter_t = gather.T, scatter.T  # CSC views: no copy
    v = np.ones(n_src)
    for _ in range(_SINKHORN_STEPS):
        u = omega_dst / (gather @ v + scatter @ v)
        col = gather_t @ u + scatter_t @ u
        if np.max(np.abs(v * col / omega_src - 1.0)) < _SINKHORN_TOLERANCE:
            break
        v = omega_src / col
    u = omega_dst / (gather @ v + scatter @ v)  # rows exact: a constant stays constant
    return gather, scatter, u, v, omega_dst, merge


def _latlong_to_cube(image: np.ndarray, size: int) -> np.ndarray:
    """Lat-long → GL cube faces: an exact area-weighted (box) reduction of the lat-long,
    by ``f`` in both axes to ``H' ≥ 2S`` rows (:func:`_latlong_reduction`) and then by
    ``m_r`` columns per row towards the poles (:func:`_row_merge`); block means weighted
    by pixel solid angle, so ``Σ L Ω`` is unchanged. Then the balanced transport plan
    ``P`` of :func:`_latlong_cube_plan`: ``L_p = Σ_j P_pj L'_j / Ω_p``. Rows of ``P`` sum
    to ``Ω_p`` (a constant probe stays constant), columns to ``Ω_j`` (power kept to ≈1e-5)."""
    height, width, channels = image.shape
    f = _latlong_reduction(height, size)
    h, w = height // f, width // f
    src = np.asarray(image, np.float64)
    if f > 1:
        theta = np.pi * np.arange(height + 1) / height
        omega_row = np.cos(theta[:-1]) - np.cos(theta[1:])  # Δφ is the same in every column
        weighted = (src * omega_row[:, None, None]).reshape(h, f, w, f, channels).sum(axis=(1, 3))
        src = weighted / (f * omega_row.reshape(h, f).sum(1))[:, None, None]
    gather, scatter, u, v, omega_dst, merge = _latlong_cube_plan(h, w, size)
    # Within a row every pixel has the same solid angle: merging is a plain mean.
    pieces = [src[r].reshape(w // m, m, channels).mean(1) for r, m in enumerate(merge)]
    flat = np.concatenate(pieces, 0) * v[:, None]
    out = (gather @ flat + scatter @ flat) * (u / omega_dst)[:, None]
    return out.astype(np.float32).reshape(6, size, size, channels)


def cube_faces(image, mapping: str = "equirect", size: int = 256, *, distance=None, mask=None) -> np.ndarray:
    """The six OpenGL cube-map faces of a probe, float32 ``(6, S, S, C)``.

    Face order +X, −X, +Y, −Y, +Z, −Z; row i of a face is ``t = (i+0.5)/S`` and
    column j is ``s = (j+0.5)/S`` of the GL major-axis table (module docstring),
    so the faces upload to a GL cube map as they are. Area-weighted when
    downsampling (see :func:`resample`).

    A lat-long without a mask takes a fast path (:func:`_latlong_to_cube`: an exact
    solid-angle box reduction, then a cached, Sinkhorn-balanced sparse transport
    plan): a constant stays constant to rounding and every source pixel keeps its
    power ``L Ω`` to 0.5 % (a whole probe's ``Σ L Ω`` to ~1e-4), at about 0.1–0.5 s
    for a 1k lat-long instead of seconds. Other mappings use :func:`resample`.
    """
    if int(size) != size or size < 1:
        raise InputError(f"cube face size={size!r} must be a positive integer")
    if mapping == "equirect" and mask is None:
        image = np.asarray(image)
        check_image(image, "equirect")
        return _latlong_to_cube(image, int(size))
    return resample(image, mapping, "cube", (int(size), int(size)), src_distance=distance, src_mask=mask)
