"""Ground-aware SH lighting: the environment as an object standing on the ground plane sees it.

An object on the plane y = 0 does not see the probe's lower hemisphere (the
photographed ground, often dim): where a ray from the object hits the plane it
sees the plane's outgoing radiance instead. For a diffuse plane of albedo ρ_p
lit by the environment's sky that radiance is

    L_plane(p) = ρ_p / π · E_up · S(p),      E_up = Σ_k E_k Y_k(+Y)

(E_up the SH irradiance of the up normal at the frame's SH order, the value the
plane shader uses; S(p) the plane's contact-shadow factor at the hit point p:
its baked AO, or with shadowed transfer ``ρ_p Σ_k T_k(p) L_k`` in place of the
product; S = 1 outside the bake). Darkening by S is what is physically right
for the plane's direct light: the object stands in its own shadow, and the plane
under and beside it receives less sky; it is the radiance the renderer draws for
the plane, so the object sees the plane it stands on. But the object also bounces
light into that shadow (in a path tracer both happen), so by default the shadow
is refilled by ``ρ_p (1 − A(p)) L̄`` (L̄ the object's mean exit radiance towards
the ground, "AO with bleeding", the compositor's bounce term), computed in one
fixed-point step from the shadowed ground (``RenderSettings.local_ground_bleeding``).
Against Mitsuba (experiments/results/ground_truth.md) the three choices score
unshadowed 7.3 %, shadowed 7.9 %, shadowed + refilled 7.4 % on the bunny (SH2 × AO)
and 6.0 / 6.2 / 5.8 % with shadowed transfer. One environment per object, seen
from its centre, maps the shadow with parallax (each vertex really sees the plane
from where it is): an approximation either way.

The modified environment ``L'(ω) = L_plane(hit(ω))`` where the ray from the
object's centre c along ω meets the plane square |x|, |z| ≤ h (a footprint cut,
not y < 0: beyond the plane's edge the object still sees the probe), and
``L(ω)`` elsewhere. Its SH radiance coefficients are projected from the *cut
map*, not from a product of truncated series (the hemisphere cut rings in SH):

    L'_k = L_k + Σ_{texels t of the footprint} (L_plane(hit(ω_t)) − L(ω_t)) Y_k(ω_t) Ω_t

with ``L_k`` the environment's own coefficients (projected from the full probe),
``L(ω_t)`` the environment's cube-map texels (the radiance the skybox shows)
and ``Ω_t`` their exact solid angles (:func:`irradiance.probe.solid_angle`,
mapping ``"cube"``). With an even face size the horizon y = 0 lies on texel
edges, so for a plane that fills the lower hemisphere the cut is exact; a finite
footprint's edge is resolved to a texel. The object's AO or transfer must then
be baked without the ground occluding (``AOSettings(ground=False)``): the
ground is in the lighting now, and the bake keeps only the object's
self-occlusion. Sky and plane keep the original environment.

Closed form (the tests): a uniform environment of radiance 1 over an unshadowed
plane filling the lower hemisphere gives L' = 1 above, ρ_p below:
E'(+Y) = π, E'(−Y) = π ρ_p, E'(±X) = π (1 + ρ_p)/2, at every SH order ≥ 1
(the step's odd bands l ≥ 3 are annihilated by the clamped cosine, Â_l = 0).

Public: :class:`GroundLighting`.
"""

from __future__ import annotations

import numpy as np

from irradiance import probe as probe_mappings
from irradiance._errors import check_finite

from fitting.sh import project_weighted

from .context import RenderError


class GroundLighting:
    """The lower-hemisphere texels of an environment's cube map, ready to replace by a plane.

    ``faces``: the cube map (6, S, S, 3) float32 (``Environment.cube_faces``); ``sh_radiance``: its
    radiance coefficients ((order+1)², 3) (``Environment.sh_radiance``). Precomputes the directions,
    exact solid angles and radiance of the texels with ω_y < 0 (only those can meet the plane); the sum over
    them is :func:`fitting.sh.project_weighted` (float32, jitted).
    """

    def __init__(self, faces: np.ndarray, sh_radiance: np.ndarray):
        faces = np.asarray(faces, np.float32)
        if faces.ndim != 4 or faces.shape[0] != 6 or faces.shape[1] != faces.shape[2] or faces.shape[3] < 3:
            raise RenderError(f"cube faces must be (6, S, S, 3), got {faces.shape}")
        check_finite("cube faces", faces)
        self.sh_radiance = np.asarray(sh_radiance, np.float64)
        self.order = int(round(np.sqrt(self.sh_radiance.shape[0]))) - 1
        if (self.order + 1) ** 2 != self.sh_radiance.shape[0]:
            raise RenderError(f"sh_radiance has {self.sh_radiance.shape[0]} rows; expected (order+1)²")
        s = faces.shape[1]
        dirs = probe_mappings.directions(s, s, "cube")
        omega = probe_mappings.solid_angle(s, s, "cube")
        lower = dirs[..., 1] < 0.0
        self.directions = dirs[lower]                              # (N, 3) texel centres
        self.solid_angle = omega[lower]                            # (N,) steradians
        self.radiance = faces[..., :3][lower].astype(np.float64)   # (N, 3)

    def hits(self, centre, half_size: float | None) -> tuple[np.ndarray, np.ndarray]:
        """Which lower texels, seen from ``centre``, meet the plane square |x|, |z| ≤ ``half_size``
        (None: the infinite plane), and where: ``(index (M,), points (M, 3))``."""
        c = np.asarray(centre, np.float64).reshape(3)
        if c[1] <= 0.0:
            return np.zeros(0, np.int64), np.zeros((0, 3))
        d = self.directions
        t = -c[1] / d[:, 1]  # d_y < 0, c_y > 0: t > 0
        points = c[None, :] + t[:, None] * d
        points[:, 1] = 0.0
        if half_size is None:
            inside = np.ones(d.shape[0], bool)
        else:
            inside = (np.abs(points[:, 0]) <= half_size) & (np.abs(points[:, 2]) <= half_size)
        index = np.nonzero(inside)[0]
        return index, points[index]

    def coefficients(self, centre, half_size: float | None, plane_radiance) -> np.ndarray:
        """``L'_k`` ((order+1)², 3) float64: the environment with the plane's footprint seen from ``centre``
        replaced by ``plane_radiance(points (M, 3)) -> (M, 3)`` (module docstring)."""
        index, points = self.hits(centre, half_size)
        out = self.sh_radiance.copy()
        if index.size == 0:
            return out
        plane = np.asarray(plane_radiance(points), np.float64).reshape(-1, 3)
        check_finite("plane radiance", plane)
        # Σ_t Y_k(ω_t) w_t over every lower texel (w = 0 off the footprint): one fixed shape, one compile
        weighted = np.zeros((self.directions.shape[0], 3))
        weighted[index] = (plane - self.radiance[index]) * self.solid_angle[index, None]
        out += project_weighted(self.directions, weighted, self.order)
        return out


def plane_radiance_function(albedo, sky_irradiance, *, ao=None, ao_offset=(0.0, 0.0), prt_radiance=None,
                            occluder_radiance=None, sun_irradiance=None, sun_visibility=None):
    """``points (M, 3) -> (M, 3)``: the plane's outgoing radiance as ``shaders/plane.glsl`` draws it
    (image-based part only): ``ρ/π · max(E_up, 0)`` times the bake's plane AO at the point (bilinear,
    clamped to the edge, 1 outside the baked square), or with ``prt_radiance`` (9, 3) the shadowed
    transfer ``ρ · max(Σ_k T_k(p) L_k, 0)`` inside the bake. ``ao``: an :class:`render.ao.AOBake` or None.
    ``occluder_radiance`` L̄ (3,): the mean exit radiance of the object that casts the contact shadow; the
    part 1 − A(p) of the plane's hemisphere it hides then sends ``ρ (1 − A) L̄`` ("AO with bleeding": the
    occluder's bounce refills its shadow, the same term as the compositor's bounce).
    ``sun_irradiance`` (3,) ``E_sun max(l_y, 0)``, the sun's irradiance of the plane when the renderer draws
    it as a light (:mod:`render.sun`; ``sky_irradiance`` is then the remainder's), adds ``ρ/π E_sun l_y V(p)``
    with ``sun_visibility(points) -> (M,)`` its soft shadow (None: unshadowed)."""
    rho = np.broadcast_to(np.asarray(albedo, np.float64), (3,))
    unshadowed = rho / np.pi * np.maximum(np.asarray(sky_irradiance, np.float64), 0.0)

    def radiance(points):
        points = np.asarray(points, np.float64)
        out = sky_radiance(points)
        if sun_irradiance is not None and points.shape[0]:
            sun = rho / np.pi * np.maximum(np.asarray(sun_irradiance, np.float64), 0.0)
            vis = np.ones(points.shape[0]) if sun_visibility is None else np.asarray(sun_visibility(points), np.float64)
            out += vis.reshape(-1, 1) * sun[None, :]
        return out

    def sky_radiance(points):
        out = np.broadcast_to(unshadowed, (points.shape[0], 3)).copy()
        if ao is None or points.shape[0] == 0:
            return out
        r = ao.plane_ao.shape[0]
        e = float(ao.plane_extent)
        u = ((points[:, 0] - ao_offset[0]) / e) * 0.5 + 0.5
        v = ((points[:, 2] - ao_offset[1]) / e) * 0.5 + 0.5
        inside = (u >= 0) & (u <= 1) & (v >= 0) & (v <= 1)
        if not np.any(inside):
            return out
        col, row = u[inside] * r - 0.5, v[inside] * r - 0.5
        factor = _bilinear(ao.plane_ao[..., None], row, col)[:, 0]
        if prt_radiance is None:
            out[inside] = unshadowed[None, :] * factor[:, None]
        else:
            transfer = _bilinear(ao.plane_transfer, row, col)  # (M, 9)
            shaded = transfer @ np.asarray(prt_radiance, np.float64)[:9]
            out[inside] = rho[None, :] * np.maximum(shaded, 0.0)
        if occluder_radiance is not None:
            bleed = rho * np.maximum(np.asarray(occluder_radiance, np.float64), 0.0)
            out[inside] += (1.0 - factor)[:, None] * bleed[None, :]
        return out

    return radiance


def _bilinear(texture: np.ndarray, row: np.ndarray, col: np.ndarray) -> np.ndarray:
    """GL LINEAR with CLAMP_TO_EDGE on an (R, R, C) texture at continuous texel coordinates (centre = i)."""
    r = texture.shape[0]
    row = np.clip(row, 0.0, r - 1.0)
    col = np.clip(col, 0.0, r - 1.0)
    r0 = np.minimum(np.floor(row).astype(np.int64), r - 2) if r > 1 else np.zeros(row.shape, np.int64)
    c0 = np.minimum(np.floor(col).astype(np.int64), r - 2) if r > 1 else np.zeros(col.shape, np.int64)
    r1, c1 = np.minimum(r0 + 1, r - 1), np.minimum(c0 + 1, r - 1)
    fr, fc = (row - r0)[:, None], (col - c0)[:, None]
    t = np.asarray(texture, np.float64)
    return ((1 - fr) * ((1 - fc) * t[r0, c0] + fc * t[r0, c1]) + fr * ((1 - fc) * t[r1, c0] + fc * t[r1, c1]))
