"""Synthetic case studies
======================

Virtual case studies with known ground truth, shaped like the paper's A1-A3, B,
C and D (BOFR-2 paper, Sections 2.6, 3.1-3.2, Tables 1-4): a nominal CAD mesh,
a free-state SCAN of a manufactured part with known defects, and the exact
answer of a perfect registration.

How a case is built
-------------------
Everything lives on a thin sheet described in its flat parameter domain
``(u, v)`` (mm, the developed sheet) plus a normal offset ``n`` (mm).

* **Nominal CAD.** Outer contour (straight lines and circular arcs: fillets,
  convex and concave edges) and circular holes, meshed with Shewchuk's
  Triangle (``pq30a<area>Y``: min angle 30 deg, area bound, no Steiner points
  on the boundary, so every boundary vertex lies exactly on the true curve).
  Boundary spacing is the interior edge length, at least 16 segments per hole,
  and on arcs at most the spacing whose chord deviates 0.02 mm from the arc
  (straight edges grade from a finely sampled arc neighbour so that no sliver
  triangles appear: every triangle has angles >= 30 deg).
  The area bound is calibrated so the vertex counts hit the paper's Table 1
  (except the curved CAD of case C, see below).
  The sheet is embedded by an *isometric* map: the identity for flat panels,
  a cylinder of radius R by arc length for the curved skin (case C).
  A curved CAD is meshed *curvature-aware*: every flat facet lies within
  ``CAD_CHORD_TOL_MM`` (5 um) of the cylinder. A facet whose extent across
  the straight generators is ``w`` sags ``w^2 / (8 R)`` inside the cylinder,
  so that extent stays below ``sqrt(8 R * 5 um)`` (7.7 mm at R = 1500 mm);
  along the generators, which are straight, triangles are up to
  ``CAD_MAX_ASPECT`` (15) times longer. Triangle meshes the sheet in the
  scaled plane ``(u / h_across, v / h_along)`` (min angle 30 deg there), the
  boundary sampled with the same metric (and the arc rule above).
* **Manufactured part.** The same contour and holes with defects, meshed
  independently at the SCAN density:

  - *hole*: the hole centre moved in the sheet plane by ``amplitude_mm`` along
    ``direction`` (radius unchanged);
  - *contour*: a zone is a stretch ``[s_start, s_end]`` (arc length, mm) of one
    edge of the outer contour, moved along the outward in-plane contour normal
    by ``amplitude_mm``, with linear transitions of ``ramp_mm`` on both sides
    (the offset goes 0 -> amplitude over ``[s_start - ramp, s_start]`` and back
    over ``[s_end, s_end + ramp]``) so the contour stays continuous; zones never
    reach a corner;
  - *dent*: a smooth out-of-plane bump (or pit, negative height) along the
    sheet normal, ``h(r) = height * cos^2(pi r / (2 radius))`` for r < radius.

  Zero amplitudes are used on purpose (paper Section 3.2) to catch
  over-estimation.
* **Free state.** Gravity on a thin sheet on a simple support is imitated by an
  *exact isometric bending* (developable): along an in-plane direction ``d``
  the centre line gets a curvature ``kappa(s)`` proportional to the bending
  moment of a uniformly loaded beam (two simple supports, with overhangs, or a
  cantilever); ``theta = int kappa``, ``(X, Z) = int (cos theta, sin theta)``
  by cumulative Simpson on a 0.1 mm grid, evaluated with cubic Hermite
  interpolation. A sheet point ``(s, t, n)`` (``s`` along ``d``, ``t`` across)
  goes to ``X(s) d + t d_perp + Z(s) e_z + n N(s)``, ``N`` the bent normal, so
  out-of-plane defects and noise ride along the normal. The cylinder is
  unrolled and re-bent with ``kappa = -1/R + delta kappa(s)`` (it opens under
  its own weight). The bent part is placed on its supports (the two support
  lines keep their nominal mid-point and chord direction; a cantilever keeps
  its clamp). The curvature scale is solved so that the maximum deflection
  equals the case's target sag.
  The mid-surface is mapped isometrically (edge chords change by
  ``~ kappa^2 h^2 / 24 < 1e-5``); points off the mid-surface (dents, noise)
  see the offset-surface strain ``n * delta kappa`` -- unavoidable for a
  non-developable dent, at most a few 1e-4 and confined to the dents.
* **Noise.** Gaussian along the exact sheet normal, 25 um at 95 %
  (sigma = 0.025 / 1.96 mm), seeded. The same noise is in the manufactured
  positions, so ``scan`` is exactly the free-state image of ``manufactured``.
* **Scanner pose.** Optional random rigid motion (seeded) applied after the
  bending; off by default; the 4x4 is recorded.

Departure from the paper's Table 1 (case C)
-------------------------------------------
At Table 1's CAD density for C (0.15 vertices / cm^2, ~36 mm edges) an
ordinary mesh of a cylinder of radius 1500 mm has flat facets up to ~0.1 mm
inside it (measured: the noise-free truth was 183 um from such a CAD at the
95th percentile, 346 um at worst; ``case.manufactured``, with its 25 um of
noise, 187 um at the 95th percentile). That
CAD does not represent its own nominal, which the paper assumes (assumption 2)
and no metrology engineer would accept. C's CAD is therefore meshed
curvature-aware (above): 2,820 vertices, 0.40 / cm^2 instead of 0.15, facets
within 4.7 um of the cylinder (the truth's distance to it is then the noise:
p95 25 um). Its scan keeps Table 1's 3,858 vertices (0.55 / cm^2), still
denser than the CAD as the paper assumes (1.4x instead of 3.6x); making it
3.6x denser again would mean ~10,000 scan vertices. The other cases (flat)
are unchanged and keep Table 1's counts.

Ground truth
------------
Scan vertex ``i`` and manufactured vertex ``i`` are the same material point;
``case.manufactured.vertices`` is the exact answer of a perfect registration of
``case.scan`` onto ``case.cad``. ``case.kda`` is the known defect amplitude per
scan vertex: the hole shift on hole-boundary vertices, the local contour
offset on outer-contour vertices (full offset in a zone, partial in its
transitions), ``|h|`` on dent vertices, 0 elsewhere. ``case.defect_vertex_ids``
lists, per defect, the hole-boundary vertices, the contour vertices of the
zone's full-offset stretch, or the vertices inside the dent radius.
:attr:`Defect.params` carries what a detector needs to evaluate itself
(nominal hole centre, radius and normal; zone polyline and offset directions;
CAD vertex ids), all in the CAD frame, in mm.
"""
from __future__ import annotations

import io as _io
import json
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence, Union

import numpy as np
import triangle
from scipy.integrate import cumulative_simpson
from scipy.interpolate import CubicHermiteSpline

from .mesh import Mesh

CASES: tuple[str, ...] = ("A1", "A2", "A3", "B", "C", "D")

NOISE_95_MM = 0.025  # measurement noise, 25 um at 95 % (paper Section 3.2)
NOISE_SIGMA_MM = NOISE_95_MM / 1.96
CHORD_TOL_MM = 0.02  # max chord-to-arc deviation on curved contour edges
CAD_CHORD_TOL_MM = 0.005  # max distance of a curved CAD's flat facets from the nominal surface
CAD_MAX_ASPECT = 15.0  # curved CAD: spacing along the straight generators / across them, at most
RAMP_MM = 10.0  # contour-zone transition length

# Paper Table 1: (n_scan, n_cad, scan density, cad density [vertices / cm^2]).
PAPER_TABLE1: dict[str, tuple[int, int, float, float]] = {
    "A1": (4010, 1131, 2.40, 0.67),
    "A2": (4010, 1131, 2.40, 0.67),
    "A3": (4010, 1131, 2.40, 0.67),
    "B": (4019, 1130, 2.46, 0.69),
    "C": (3858, 1069, 0.55, 0.15),
    "D": (11053, 2882, 1.19, 0.31),
}

PathLike = Union[str, Path]


# ====================================================================== API types
@dataclass
class Defect:
    """One known defect of a synthetic manufactured part.

    Attributes
    ----------
    id : str
        Unique id within the case, e.g. ``"hole-A"``, ``"contour-B"``, ``"dent-1"``.
    kind : str
        ``"hole"`` (centre localisation), ``"contour"`` (contour profile offset)
        or ``"dent"`` (out-of-plane bump / pit).
    zone : str
        Zone name (``"A"``, ``"B"`` ...), as in the paper's tables.
    amplitude_mm : float
        Known amplitude, mm (hole shift, contour offset, |dent height|), >= 0.
    params : dict
        Geometry in the CAD frame (mm); numpy arrays in memory, lists in
        truth.json. Hole: ``centre`` (3,), ``centre_uv`` (2,), ``radius``,
        ``normal`` (3,), ``direction`` (3,) and ``direction_uv`` (2,) of the
        shift, ``manufactured_centre`` (3,), ``cad_vertex_ids``. Contour:
        ``edge`` (index of the contour edge), ``edge_kind``, ``s_start``,
        ``s_end``, ``ramp_mm``, ``polyline`` (k, 3) nominal contour points of
        the full-offset stretch (<= 1 mm apart) on the CAD surface,
        ``polyline_uv`` (k, 2), ``offset_directions`` (k, 3) outward in-plane
        normals, ``direction`` (3,) their mean, ``axis`` (``"x"``, ``"y"`` or
        ``"n"`` for oblique/curved), ``cad_vertex_ids``. Dent: ``centre`` (3,),
        ``centre_uv`` (2,), ``normal`` (3,), ``radius``, ``height_mm``
        (signed, along the normal), ``profile`` = ``"cos2"``.
    """

    id: str
    kind: str
    zone: str
    amplitude_mm: float
    params: dict


@dataclass(eq=False)
class Case:
    """A synthetic case study with its ground truth (all in mm).

    Attributes
    ----------
    name : str
        Case name (``"A1"`` ... ``"D"``; ``"<name>-sub"`` for an over-sampled scan).
    cad : Mesh
        Nominal CAD mesh.
    scan : Mesh
        Free-state SCAN: the manufactured part bent, noisy, optionally posed.
    manufactured : Mesh
        True positions of the scan vertices in the CAD frame (same faces as
        ``scan``; includes the same normal noise).
    defects : list of Defect
    kda : ndarray, shape (n_scan,)
        Known defect amplitude per scan vertex, mm.
    defect_vertex_ids : dict of str to ndarray
        Defect id -> scan vertex indices of that defect.
    pose : ndarray, shape (4, 4)
        Scanner pose applied after bending (identity by default).
    noise_sigma_mm : float
        Standard deviation of the normal noise, mm.
    info : dict
        Sag (``sag_mm``, max deflection of the noise-free part), sizes, areas,
        densities, seed, bend parameters, paper targets, strain check.
    noise : ndarray, shape (n_scan,)
        The signed normal noise added to each vertex, mm.
    manufactured_normals : ndarray, shape (n_scan, 3)
        Exact sheet normals at the manufactured vertices (CAD frame).
    scan_normals : ndarray, shape (n_scan, 3)
        Exact sheet normals at the scan vertices (scan frame, pose applied).
    """

    name: str
    cad: Mesh
    scan: Mesh
    manufactured: Mesh
    defects: list
    kda: np.ndarray
    defect_vertex_ids: dict
    pose: np.ndarray
    noise_sigma_mm: float
    info: dict
    noise: np.ndarray = field(default_factory=lambda: np.zeros(0))
    manufactured_normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    scan_normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    _state: Any = field(default=None, repr=False)

    def noise_free(self) -> tuple[Mesh, Mesh]:
        """The manufactured and scan meshes with the normal noise removed.

        Returns
        -------
        manufactured, scan : Mesh
            Same faces; vertices (n, 3) minus ``noise * normals``.
        """
        m = self.manufactured.copy(self.manufactured.vertices - self.noise[:, None] * self.manufactured_normals)
        s = self.scan.copy(self.scan.vertices - self.noise[:, None] * self.scan_normals)
        return m, s

    def defect(self, defect_id: str) -> Defect:
        """The defect with the given id (KeyError if absent)."""
        for d in self.defects:
            if d.id == defect_id:
                return d
        raise KeyError(defect_id)


# ====================================================================== contour geometry
class _Line:
    kind = "line"

    def __init__(self, p0: Sequence[float], p1: Sequence[float]) -> None:
        self.p0 = np.asarray(p0, float)
        self.p1 = np.asarray(p1, float)
        self.length = float(np.linalg.norm(self.p1 - self.p0))
        self._t = (self.p1 - self.p0) / self.length

    def point(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, float)
        return self.p0 + (s / self.length)[:, None] * (self.p1 - self.p0)

    def tangent(self, s: np.ndarray) -> np.ndarray:
        return np.broadcast_to(self._t, (len(np.atleast_1d(s)), 2)).copy()

    def spacing(self, h: float) -> float:
        return h


class _Arc:
    kind = "arc"

    def __init__(self, centre: Sequence[float], radius: float, a0: float, sweep: float) -> None:
        self.centre = np.asarray(centre, float)
        self.radius = float(radius)
        self.a0 = float(a0)
        self.sweep = float(sweep)  # signed: > 0 counter-clockwise (convex for a CCW contour)
        self.length = self.radius * abs(self.sweep)

    def _angle(self, s: np.ndarray) -> np.ndarray:
        return self.a0 + np.sign(self.sweep) * np.asarray(s, float) / self.radius

    def point(self, s: np.ndarray) -> np.ndarray:
        a = self._angle(s)
        return self.centre + self.radius * np.c_[np.cos(a), np.sin(a)]

    def tangent(self, s: np.ndarray) -> np.ndarray:
        a = self._angle(s)
        return np.sign(self.sweep) * np.c_[-np.sin(a), np.cos(a)]

    def spacing(self, h: float) -> float:
        # chord deviation r (1 - cos(dphi / 2)) ~ L^2 / (8 r) <= CHORD_TOL_MM
        return min(h, float(np.sqrt(8.0 * self.radius * CHORD_TOL_MM)))


def _normal_out(seg: Union[_Line, _Arc], s: np.ndarray) -> np.ndarray:
    """Outward in-plane normal of a counter-clockwise contour, shape (k, 2)."""
    t = seg.tangent(s)
    return np.c_[t[:, 1], -t[:, 0]]


def _arc_bulge(p0: np.ndarray, p1: np.ndarray, sagitta: float) -> _Arc:
    """Arc from p0 to p1 bulging outward (sagitta > 0) or inward (< 0) of a CCW contour."""
    chord = p1 - p0
    c = float(np.linalg.norm(chord))
    b = abs(sagitta)
    r = (c * c / 4.0 + b * b) / (2.0 * b)
    n_out = np.array([chord[1], -chord[0]]) / c
    mid = 0.5 * (p0 + p1)
    centre = mid - np.sign(sagitta) * (r - b) * n_out
    half = np.arctan2(c / 2.0, r - b)
    a0 = float(np.arctan2(*(p0 - centre)[::-1]))
    return _Arc(centre, r, a0, np.sign(sagitta) * 2.0 * half)


def _outline(corners: Sequence[Sequence[float]], fillets: Optional[dict] = None,
             bulges: Optional[dict] = None) -> tuple[list, list[int]]:
    """Closed CCW contour from polygon corners, corner fillets and edge bulges.

    Parameters
    ----------
    corners : sequence of (2,)
        Polygon corners, counter-clockwise, convex where filleted.
    fillets : dict int -> float
        Corner index -> fillet radius (both adjacent sides must be straight).
    bulges : dict int -> float
        Side index (corner i -> i+1) -> sagitta of a circular arc, mm
        (> 0 outward, < 0 inward).

    Returns
    -------
    segments : list of _Line / _Arc
        Contour pieces in order.
    side_seg : list of int
        Segment index of each polygon side.
    """
    P = np.asarray(corners, float)
    k = len(P)
    fillets = fillets or {}
    bulges = bulges or {}
    cut: dict[int, tuple[np.ndarray, np.ndarray, _Arc]] = {}
    for i, rho in fillets.items():
        if bulges.get((i - 1) % k, 0.0) or bulges.get(i, 0.0):
            raise ValueError(f"fillet at corner {i} needs straight neighbours")
        a = P[i] - P[i - 1]
        a /= np.linalg.norm(a)
        b = P[(i + 1) % k] - P[i]
        b /= np.linalg.norm(b)
        delta = float(np.arctan2(a[0] * b[1] - a[1] * b[0], a @ b))  # left turn > 0
        if delta <= 0:
            raise ValueError(f"fillet at corner {i}: corner is not convex")
        d = rho * np.tan(delta / 2.0)
        t1, t2 = P[i] - a * d, P[i] + b * d
        centre = t1 + rho * np.array([-a[1], a[0]])
        a0 = float(np.arctan2(*(t1 - centre)[::-1]))
        cut[i] = (t1, t2, _Arc(centre, rho, a0, delta))
    segs: list = []
    side_seg: list[int] = []
    for i in range(k):
        j = (i + 1) % k
        p0 = cut[i][1] if i in cut else P[i]
        p1 = cut[j][0] if j in cut else P[j]
        side_seg.append(len(segs))
        segs.append(_arc_bulge(p0, p1, bulges[i]) if bulges.get(i, 0.0) else _Line(p0, p1))
        if j in cut:
            segs.append(cut[j][2])
    return segs, side_seg


# ====================================================================== design
@dataclass
class _HoleSpec:
    zone: str
    centre: tuple[float, float]
    radius: float
    shift_um: float
    angle_deg: float  # shift direction in the (u, v) plane


@dataclass
class _ZoneSpec:
    zone: str
    side: int  # polygon side index
    f0: float  # start / end as fractions of the side length
    f1: float
    offset_um: float


@dataclass
class _DentSpec:
    centre: tuple[float, float]
    radius: float
    height_um: float  # signed along the sheet normal


@dataclass
class _BendSpec:
    angle_deg: float  # in-plane bending direction d
    profile: str  # "supported" | "cantilever"
    # fractions of the s-range: two simple supports, or (1.0,) = the clamp of a cantilever
    supports: tuple = (0.0, 1.0)
    sag_mm: float = 10.0


@dataclass
class _Design:
    name: str
    corners: list
    fillets: dict
    bulges: dict
    holes: list
    zones: list
    dents: list
    bend: _BendSpec
    n_scan: int
    n_cad: int
    radius: Optional[float] = None  # cylinder radius (curved skin), None = flat


def _design(name: str) -> _Design:
    """The six case designs (dimensions chosen to match the paper's Table 1)."""
    if name in ("A1", "A2", "A3"):
        corners = [(0, 0), (480, 0), (480, 350), (0, 350)]
        fil = {0: 30.0, 1: 30.0, 2: 30.0, 3: 30.0}
        hc = [("A", (110.0, 240.0), 10.0), ("B", (260.0, 120.0), 12.5), ("C", (390.0, 250.0), 8.0)]
        zs = [("A", 0, 0.25, 0.60), ("B", 1, 0.20, 0.70), ("C", 2, 0.30, 0.70), ("D", 3, 0.20, 0.60)]
        amp = {"A1": ((0, 300, 800), (0.0, 45.0, 120.0), (300, 800, 0, 1500)),
               "A2": ((300, 800, 1500), (90.0, 200.0, 330.0), (800, 0, 1500, 300)),
               "A3": ((800, 0, 300), (270.0, 10.0, 160.0), (0, 1500, 300, 800))}[name]
        dents = {"A1": [_DentSpec((330.0, 180.0), 25.0, 400.0)],
                 "A2": [_DentSpec((330.0, 180.0), 30.0, -300.0)],
                 "A3": [_DentSpec((330.0, 180.0), 25.0, 600.0), _DentSpec((180.0, 90.0), 20.0, -400.0)]}[name]
        bend = {"A1": _BendSpec(0.0, "supported", (0.0, 1.0), 5.0),
                "A2": _BendSpec(30.0, "supported", (0.2, 0.8), 15.0),
                "A3": _BendSpec(100.0, "cantilever", (1.0,), 30.0)}[name]
        holes = [_HoleSpec(z, c, r, a, ang) for (z, c, r), a, ang in zip(hc, amp[0], amp[1])]
        zones = [_ZoneSpec(z, sd, f0, f1, o) for (z, sd, f0, f1), o in zip(zs, amp[2])]
        return _Design(name, corners, fil, {}, holes, zones, dents, bend, 4010, 1131)
    if name == "B":
        corners = [(0, 0), (455, 0), (455, 310), (0, 395)]
        holes = [_HoleSpec("A", (100.0, 100.0), 10.0, 300, 0.0),
                 _HoleSpec("B", (300.0, 210.0), 12.5, 800, 90.0),
                 _HoleSpec("C", (200.0, 300.0), 8.0, 0, 0.0)]
        zones = [_ZoneSpec("A", 0, 0.15, 0.45, 800), _ZoneSpec("B", 1, 0.25, 0.75, 0),
                 _ZoneSpec("C", 2, 0.20, 0.50, 300), _ZoneSpec("D", 3, 0.30, 0.70, 1500)]
        return _Design(name, corners, {1: 25.0}, {2: 36.0, 3: -26.0}, holes, zones,
                       [_DentSpec((330.0, 90.0), 25.0, 450.0)],
                       _BendSpec(60.0, "supported", (0.1, 0.9), 10.0), 4019, 1130)
    if name == "C":
        corners = [(0, 0), (995, 0), (995, 712), (0, 712)]
        holes = [_HoleSpec("A", (200.0, 500.0), 20.0, 300, 0.0),
                 _HoleSpec("B", (500.0, 250.0), 15.0, 0, 0.0),
                 _HoleSpec("C", (800.0, 480.0), 12.5, 1500, 225.0)]
        zones = [_ZoneSpec("A", 0, 0.20, 0.50, 800), _ZoneSpec("B", 1, 0.30, 0.70, 0),
                 _ZoneSpec("C", 2, 0.15, 0.45, 1500), _ZoneSpec("D", 3, 0.20, 0.50, 300)]
        return _Design(name, corners, {i: 40.0 for i in range(4)}, {}, holes, zones,
                       [_DentSpec((650.0, 330.0), 40.0, -500.0)],
                       _BendSpec(0.0, "supported", (0.0, 1.0), 12.0), 3858, 1069, radius=1500.0)
    if name == "D":
        corners = [(0, 0), (1265, 0), (1265, 655), (0, 775)]
        holes = [_HoleSpec("A", (250.0, 200.0), 20.0, 300, 30.0),
                 _HoleSpec("B", (650.0, 450.0), 25.0, 0, 0.0),
                 _HoleSpec("C", (1000.0, 250.0), 15.0, 800, 160.0)]
        zones = [_ZoneSpec("A", 0, 0.10, 0.35, 800), _ZoneSpec("B", 1, 0.30, 0.70, 300),
                 _ZoneSpec("C", 2, 0.40, 0.60, 0), _ZoneSpec("D", 3, 0.40, 0.80, 1500)]
        return _Design(name, corners, {0: 50.0, 1: 50.0}, {2: 40.0}, holes, zones,
                       [_DentSpec((450.0, 550.0), 30.0, 400.0), _DentSpec((900.0, 500.0), 25.0, -300.0)],
                       _BendSpec(20.0, "supported", (0.15, 0.85), 40.0), 11053, 2882)
    raise ValueError(f"unknown case {name!r}; choose one of {', '.join(CASES)}")


# ====================================================================== sheet sampling
@dataclass
class _Boundary:
    """Boundary samples of the sheet in (u, v) with their curve parameters."""

    points: np.ndarray  # (b, 2)
    loop: np.ndarray  # (b,) 0 = outer contour, k = hole k-1
    seg: np.ndarray  # (b,) contour segment index (-1 on holes)
    s: np.ndarray  # (b,) arc length on the segment, or angle on a hole
    loops: list  # (start, count) per loop


class _Sheet:
    """Contour, holes and defects of one sheet (nominal or manufactured) in (u, v)."""

    def __init__(self, design: _Design, manufactured: bool) -> None:
        self.design = design
        self.manufactured = manufactured
        self.segs, self.side_seg = _outline(design.corners, design.fillets, design.bulges)
        self.zones = []  # (zone spec, seg index, a, b)
        for z in design.zones:
            k = self.side_seg[z.side]
            L = self.segs[k].length
            a, b = z.f0 * L, z.f1 * L
            if a - RAMP_MM < 0 or b + RAMP_MM > L:
                raise ValueError(f"{design.name}: zone {z.zone} with its ramps leaves its edge")
            self.zones.append((z, k, a, b))
        self.hole_centres = []
        for h in design.holes:
            c = np.asarray(h.centre, float)
            if manufactured:
                ang = np.deg2rad(h.angle_deg)
                c = c + 1e-3 * h.shift_um * np.array([np.cos(ang), np.sin(ang)])
            self.hole_centres.append(c)

    def offset(self, k: int, s: np.ndarray) -> np.ndarray:
        """Signed contour offset (mm) at arc length s of segment k, shape (len(s),)."""
        s = np.asarray(s, float)
        out = np.zeros(len(s))
        if not self.manufactured:
            return out
        for z, kk, a, b in self.zones:
            if kk == k:
                w = np.clip(np.minimum((s - (a - RAMP_MM)) / RAMP_MM, ((b + RAMP_MM) - s) / RAMP_MM), 0.0, 1.0)
                out += 1e-3 * z.offset_um * w
        return out

    def contour_point(self, k: int, s: np.ndarray) -> np.ndarray:
        """Contour point (defects applied if manufactured), shape (len(s), 2)."""
        seg = self.segs[k]
        return seg.point(s) + self.offset(k, s)[:, None] * _normal_out(seg, s)

    def hole_point(self, j: int, ang: np.ndarray) -> np.ndarray:
        r = self.design.holes[j].radius
        return self.hole_centres[j] + r * np.c_[np.cos(ang), np.sin(ang)]

    def boundary(self, h: float) -> _Boundary:
        """Sample the contour and holes with spacing about h (mm)."""
        pts, loop, seg, s, loops = [], [], [], [], []
        start = 0
        nseg = len(self.segs)
        rho = [sg.length / max(1, int(np.ceil(sg.length / sg.spacing(h) - 1e-9))) for sg in self.segs]
        for k, sg in enumerate(self.segs):
            if sg.kind == "arc":
                n = int(round(sg.length / rho[k]))
                sk = sg.length * np.arange(n) / n
            else:  # graded from finely sampled neighbouring arcs (Triangle may not split them: 'Y')
                sk = _graded(sg.length, h, min(h, rho[k - 1]), min(h, rho[(k + 1) % nseg]))
            n = len(sk)
            pts.append(self.contour_point(k, sk))
            loop.append(np.zeros(n, int))
            seg.append(np.full(n, k))
            s.append(sk)
        cnt = sum(len(p) for p in pts)
        loops.append((0, cnt))
        start = cnt
        for j, hs in enumerate(self.design.holes):
            m = max(16, int(np.ceil(2 * np.pi * hs.radius / h - 1e-9)))
            ang = 2 * np.pi * np.arange(m) / m
            pts.append(self.hole_point(j, ang))
            loop.append(np.full(m, j + 1))
            seg.append(np.full(m, -1))
            s.append(ang)
            loops.append((start, m))
            start += m
        return _Boundary(np.vstack(pts), np.concatenate(loop), np.concatenate(seg), np.concatenate(s), loops)

    def dent_height(self, uv: np.ndarray) -> np.ndarray:
        """Out-of-plane defect height along the sheet normal (mm), shape (n,)."""
        out = np.zeros(len(uv))
        if not self.manufactured:
            return out
        for d in self.design.dents:
            r = np.linalg.norm(uv - np.asarray(d.centre), axis=1)
            inside = r < d.radius
            out[inside] += 1e-3 * d.height_um * np.cos(0.5 * np.pi * r[inside] / d.radius) ** 2
        return out

    def area(self) -> float:
        """Exact area of the developed sheet, mm^2 (Green's theorem on a fine sampling)."""
        b = self.boundary(0.05)
        p = b.points[: b.loops[0][1]]
        a = 0.5 * float(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))
        return a - sum(np.pi * h.radius ** 2 for h in self.design.holes)


def _graded(length: float, h: float, h0: float, h1: float, growth: float = 0.25) -> np.ndarray:
    """Sample positions in [0, length) whose spacing grows from h0 / h1 at the ends to h.

    The spacing function is min(h, h0 + growth * s, h1 + growth * (length - s))
    (a geometric progression of ratio ~1 + growth); positions are equally spaced
    in int ds / spacing.
    """
    x = np.linspace(0.0, length, 4001)
    sig = np.minimum(h, np.minimum(h0 + growth * x, h1 + growth * (length - x)))
    w = np.concatenate([[0.0], np.cumsum(0.5 * (1 / sig[1:] + 1 / sig[:-1]) * np.diff(x))])
    n = max(1, int(round(w[-1])))
    return np.interp(w[-1] * np.arange(n) / n, w, x)


def _triangulate(sheet: _Sheet, h: float) -> tuple[np.ndarray, np.ndarray, _Boundary]:
    """Triangle mesh of a sheet with boundary spacing h and matching area bound."""
    b = sheet.boundary(h)
    segs = []
    for start, cnt in b.loops:
        i = start + np.arange(cnt)
        segs.append(np.c_[i, start + (np.arange(cnt) + 1) % cnt])
    # Triangle's mean triangle area comes out at ~0.63 of the bound: 1.55 makes
    # the interior edges about as long as the boundary spacing.
    amax = 1.55 * np.sqrt(3.0) / 4.0 * h * h
    res = triangle.triangulate(dict(vertices=b.points, segments=np.vstack(segs),
                                    holes=np.asarray(sheet.hole_centres)), f"pq30a{amax:.10g}YQ")
    uv, tri = res["vertices"], res["triangles"].astype(np.int64)
    if len(uv) < len(b.points) or np.abs(uv[: len(b.points)] - b.points).max() > 1e-9:
        raise RuntimeError("Triangle did not keep the boundary vertices in order")
    e1, e2 = uv[tri[:, 1]] - uv[tri[:, 0]], uv[tri[:, 2]] - uv[tri[:, 0]]
    flip = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0  # make every triangle CCW (normal +n)
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return uv, tri, b


def _mesh_sheet(sheet: _Sheet, n_target: int) -> tuple[np.ndarray, np.ndarray, _Boundary, float]:
    """Triangulate with the spacing calibrated to give about n_target vertices."""
    area = sheet.area()
    h = np.sqrt(2.0 * area / (np.sqrt(3.0) * n_target))
    best = None
    for _ in range(8):
        uv, tri, b = _triangulate(sheet, h)
        err = len(uv) / n_target - 1.0
        if best is None or abs(err) < abs(best[0]):
            best = (err, uv, tri, b, h)
        if abs(err) < 0.004:
            break
        h *= np.sqrt(len(uv) / n_target)
    _, uv, tri, b, h = best
    return uv, tri, b, h


# ====================================================================== embeddings
class _Embedding:
    """Isometric map of the developed sheet (u, v, n) into 3D.

    A bend along the in-plane direction ``d`` (angle ``phi``): s = uv . d,
    t = uv . d_perp; point = X(s) d + t d_perp + Z(s) e_z + n N(s) with
    N = -sin(theta) d + cos(theta) e_z. No curve means the identity (flat).
    """

    def __init__(self, phi_deg: float = 0.0, s: Optional[np.ndarray] = None, theta: Optional[np.ndarray] = None,
                 X: Optional[np.ndarray] = None, Z: Optional[np.ndarray] = None,
                 kappa: Optional[np.ndarray] = None) -> None:
        a = np.deg2rad(phi_deg)
        self.d2 = np.array([np.cos(a), np.sin(a)])
        self.p2 = np.array([-np.sin(a), np.cos(a)])
        self.d3 = np.array([self.d2[0], self.d2[1], 0.0])
        self.p3 = np.array([self.p2[0], self.p2[1], 0.0])
        self.flat = s is None
        if not self.flat:
            self.s, self.theta, self.X, self.Z, self.kappa = s, theta, X, Z, kappa
            self._X = CubicHermiteSpline(s, X, np.cos(theta))
            self._Z = CubicHermiteSpline(s, Z, np.sin(theta))
            self._T = CubicHermiteSpline(s, theta, kappa)

    def curve(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """X, Z and theta at s, each shape (k,)."""
        s = np.asarray(s, float)
        if self.flat:
            return s.copy(), np.zeros_like(s), np.zeros_like(s)
        if s.min() < self.s[0] or s.max() > self.s[-1]:
            raise ValueError("point outside the bending grid")
        return self._X(s), self._Z(s), self._T(s)

    def map(self, uv: np.ndarray, n: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray]:
        """3D points and unit normals of sheet points, shapes (k, 3) and (k, 3)."""
        uv = np.asarray(uv, float)
        n = np.zeros(len(uv)) if n is None else np.asarray(n, float)
        if self.flat:
            pts = np.c_[uv, n]
            nrm = np.tile([0.0, 0.0, 1.0], (len(uv), 1))
            return pts, nrm
        s, t = uv @ self.d2, uv @ self.p2
        X, Z, th = self.curve(s)
        nrm = -np.sin(th)[:, None] * self.d3 + np.cos(th)[:, None] * np.array([0.0, 0.0, 1.0])
        pts = X[:, None] * self.d3 + t[:, None] * self.p3 + Z[:, None] * np.array([0.0, 0.0, 1.0])
        return pts + n[:, None] * nrm, nrm

    def push(self, uv: np.ndarray, w: np.ndarray) -> np.ndarray:
        """3D tangent vectors of in-plane directions w (k, 2) at uv (k, 2), shape (k, 3)."""
        uv = np.atleast_2d(np.asarray(uv, float))
        w = np.atleast_2d(np.asarray(w, float))
        if self.flat:
            return np.c_[w, np.zeros(len(w))]
        _, _, th = self.curve(uv @ self.d2)
        ts = np.cos(th)[:, None] * self.d3 + np.sin(th)[:, None] * np.array([0.0, 0.0, 1.0])
        return (w @ self.d2)[:, None] * ts + (w @ self.p2)[:, None] * self.p3


def _integrate_curve(s: np.ndarray, kappa: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """theta = int kappa, X = s0 + int cos(theta), Z = int sin(theta) (cumulative Simpson)."""
    theta = cumulative_simpson(kappa, x=s, initial=0.0)
    X = s[0] + cumulative_simpson(np.cos(theta), x=s, initial=0.0)
    Z = cumulative_simpson(np.sin(theta), x=s, initial=0.0)
    return theta, X, Z


def _rigid2(theta, X, Z, alpha, tx, tz):
    c, s_ = np.cos(alpha), np.sin(alpha)
    return theta + alpha, c * X - s_ * Z + tx, s_ * X + c * Z + tz


def _moment(s: np.ndarray, lo: float, hi: float, bend: _BendSpec) -> np.ndarray:
    """Bending moment of a uniformly loaded beam on [lo, hi] (sagging > 0), shape (k,)."""
    sc = np.clip(s, lo, hi)
    if bend.profile == "cantilever":  # clamp at hi, free end at lo
        return -0.5 * (sc - lo) ** 2
    a = lo + bend.supports[0] * (hi - lo)
    b = lo + bend.supports[1] * (hi - lo)
    rb = 0.5 * ((hi - a) ** 2 - (lo - a) ** 2) / (b - a)
    ra = (hi - lo) - rb
    return ra * np.maximum(sc - a, 0.0) + rb * np.maximum(sc - b, 0.0) - 0.5 * (sc - lo) ** 2


class _Bender:
    """Builds nominal and free-state embeddings of one design."""

    def __init__(self, design: _Design, uv_extent: np.ndarray) -> None:
        self.design = design
        self.phi = design.bend.angle_deg if design.radius is None else 0.0
        d2 = np.array([np.cos(np.deg2rad(self.phi)), np.sin(np.deg2rad(self.phi))])
        sv = uv_extent @ d2
        self.lo, self.hi = float(sv.min()), float(sv.max())
        n = int(np.ceil((self.hi - self.lo + 20.0) / 0.1)) // 2 * 2 + 1
        self.s = np.linspace(self.lo - 10.0, self.hi + 10.0, n)
        self.kappa0 = 0.0 if design.radius is None else -1.0 / design.radius
        self.m = _moment(self.s, self.lo, self.hi, design.bend)
        self.nominal = self._nominal()

    def _nominal(self) -> _Embedding:
        if self.design.radius is None:
            return _Embedding(0.0)
        kappa = np.full_like(self.s, self.kappa0)
        th, X, Z = _integrate_curve(self.s, kappa)
        # crest of the cylinder at the middle of the part, horizontal there
        mid = 0.5 * (self.lo + self.hi)
        e = _Embedding(self.phi, self.s, th, X, Z, kappa)
        Xm, Zm, Tm = e.curve(np.array([mid]))
        c, s_ = np.cos(-Tm[0]), np.sin(-Tm[0])
        th, X, Z = _rigid2(th, X, Z, -Tm[0], mid - (c * Xm[0] - s_ * Zm[0]), -(s_ * Xm[0] + c * Zm[0]))
        return _Embedding(self.phi, self.s, th, X, Z, kappa)

    def _nominal_curve(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.design.radius is None:
            s = np.asarray(s, float)
            return s.copy(), np.zeros_like(s), np.zeros_like(s)
        return self.nominal.curve(s)

    def free(self, scale: float) -> _Embedding:
        """Free-state embedding for curvature kappa0 + scale * M(s), placed on its supports."""
        kappa = self.kappa0 + scale * self.m
        th, X, Z = _integrate_curve(self.s, kappa)
        raw = _Embedding(self.phi, self.s, th, X, Z, kappa)
        bend = self.design.bend
        if bend.profile == "cantilever":
            sc = np.array([self.hi])
            Xf, Zf, Tf = raw.curve(sc)
            Xn, Zn, Tn = self._nominal_curve(sc)
            alpha = Tn[0] - Tf[0]
            c, s_ = np.cos(alpha), np.sin(alpha)
            tx = Xn[0] - (c * Xf[0] - s_ * Zf[0])
            tz = Zn[0] - (s_ * Xf[0] + c * Zf[0])
        else:
            sab = self.lo + np.asarray(bend.supports) * (self.hi - self.lo)
            Xf, Zf, _ = raw.curve(sab)
            Xn, Zn, _ = self._nominal_curve(sab)
            alpha = np.arctan2(Zn[1] - Zn[0], Xn[1] - Xn[0]) - np.arctan2(Zf[1] - Zf[0], Xf[1] - Xf[0])
            c, s_ = np.cos(alpha), np.sin(alpha)
            mxf, mzf = 0.5 * (Xf[0] + Xf[1]), 0.5 * (Zf[0] + Zf[1])
            tx = 0.5 * (Xn[0] + Xn[1]) - (c * mxf - s_ * mzf)
            tz = 0.5 * (Zn[0] + Zn[1]) - (s_ * mxf + c * mzf)
        th, X, Z = _rigid2(th, X, Z, alpha, tx, tz)
        return _Embedding(self.phi, self.s, th, X, Z, kappa)

    def solve(self, uv: np.ndarray, n: np.ndarray, target: float) -> tuple[_Embedding, float, float]:
        """Curvature scale whose max deflection over the points equals target (mm)."""
        p0, _ = self.nominal.map(uv, n)
        mref = float(np.abs(self.m).max())
        scale = target / (0.1 * mref * (self.hi - self.lo) ** 2)  # small-deflection guess
        for _ in range(30):
            emb = self.free(scale)
            sag = float(np.linalg.norm(emb.map(uv, n)[0] - p0, axis=1).max())
            if abs(sag / target - 1.0) < 1e-9:
                break
            scale *= target / sag
        return emb, scale, sag


# ====================================================================== assembly
@dataclass
class _State:
    """What a case needs to be regenerated or over-sampled (kept on the Case)."""

    design: _Design
    nominal_sheet: _Sheet
    man_sheet: _Sheet
    bender: _Bender
    free: _Embedding
    uv: np.ndarray  # (n, 2) manufactured sheet coordinates of the scan vertices
    faces: np.ndarray
    loop: np.ndarray  # (n,) -1 interior, 0 contour, k hole k-1
    seg: np.ndarray
    s: np.ndarray
    cad_boundary: _Boundary
    scale: float


def _rng(seed: int, name: str, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(name.encode()), stream]))


def _random_pose(rng: np.random.Generator, centre: np.ndarray) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = centre - R @ centre + rng.uniform(-200.0, 200.0, 3)
    return T


def _metric_boundary(sheet: _Sheet, d2: np.ndarray, hd: float, hp: float) -> _Boundary:
    """Boundary samples for an anisotropic mesh: spacing ``hd`` along ``d2``, ``hp`` across.

    A boundary piece with unit tangent ``tau`` gets the spacing
    ``1 / sqrt((tau.d / hd)^2 + (tau.p / hp)^2)`` (unit length in the scaled
    plane ``(uv.d / hd, uv.p / hp)``), at most the in-plane chord spacing on
    arcs (as :meth:`_Sheet.boundary`), and straight pieces grade from their
    neighbours' end spacings (growth 0.25 per mm) so that no sliver appears in
    the scaled plane. Holes get at least 16 points, placed at equal steps of
    that spacing in angle.
    """
    p2 = np.array([-d2[1], d2[0]])

    def dens(tau: np.ndarray) -> np.ndarray:  # points per mm along the tangents (k, 2)
        return np.sqrt((tau @ d2 / hd) ** 2 + (tau @ p2 / hp) ** 2)

    def place(x: np.ndarray, spacing: np.ndarray, n_min: int = 1) -> np.ndarray:
        w = np.concatenate([[0.0], np.cumsum(0.5 * (1 / spacing[1:] + 1 / spacing[:-1]) * np.diff(x))])
        n = max(n_min, int(round(w[-1])))
        return np.interp(w[-1] * np.arange(n) / n, w, x)

    segs = sheet.segs
    nseg = len(segs)
    grids, sp = [], []
    for sg in segs:  # spacing (mm) on a fine grid of each piece, before grading
        x = np.linspace(0.0, sg.length, 4001)
        q = 1.0 / dens(sg.tangent(x))
        if sg.kind == "arc":
            q = np.minimum(q, sg.spacing(np.inf))
        grids.append(x)
        sp.append(q)
    pts, loop, seg, s, loops = [], [], [], [], []
    for k, sg in enumerate(segs):
        x, q = grids[k], sp[k]
        if sg.kind == "line":
            q = np.minimum(q, np.minimum(sp[k - 1][-1] + 0.25 * x, sp[(k + 1) % nseg][0] + 0.25 * (sg.length - x)))
        sk = place(x, q)
        pts.append(sheet.contour_point(k, sk))
        loop.append(np.zeros(len(sk), int))
        seg.append(np.full(len(sk), k))
        s.append(sk)
    start = sum(len(a) for a in pts)
    loops.append((0, start))
    for j, hs in enumerate(sheet.design.holes):
        ang = np.linspace(0.0, 2 * np.pi, 4001)
        q = 1.0 / (hs.radius * dens(np.c_[-np.sin(ang), np.cos(ang)]))  # spacing in radians
        a = place(ang, q, 16)
        pts.append(sheet.hole_point(j, a))
        loop.append(np.full(len(a), j + 1))
        seg.append(np.full(len(a), -1))
        s.append(a)
        loops.append((start, len(a)))
        start += len(a)
    return _Boundary(np.vstack(pts), np.concatenate(loop), np.concatenate(seg), np.concatenate(s), loops)


def _triangulate_metric(sheet: _Sheet, d2: np.ndarray, hd: float, hp: float) -> tuple[np.ndarray, np.ndarray, _Boundary]:
    """Triangle mesh with spacing ``hd`` along ``d2`` and ``hp`` across (quality mesh of the scaled plane)."""
    b = _metric_boundary(sheet, d2, hd, hp)
    p2 = np.array([-d2[1], d2[0]])
    M = np.array([d2 / hd, p2 / hp])  # uv -> scaled plane, positive determinant: orientation kept
    segs = []
    for start, cnt in b.loops:
        i = start + np.arange(cnt)
        segs.append(np.c_[i, start + (np.arange(cnt) + 1) % cnt])
    amax = 1.55 * np.sqrt(3.0) / 4.0  # unit spacing in the scaled plane (see _triangulate)
    res = triangle.triangulate(dict(vertices=b.points @ M.T, segments=np.vstack(segs),
                                    holes=np.asarray(sheet.hole_centres) @ M.T), f"pq30a{amax:.10g}YQ")
    uv = np.linalg.solve(M, res["vertices"].T).T
    tri = res["triangles"].astype(np.int64)
    nb = len(b.points)
    if len(uv) < nb or np.abs(uv[:nb] - b.points).max() > 1e-6:
        raise RuntimeError("Triangle did not keep the boundary vertices in order")
    uv[:nb] = b.points  # exactly on the true curves
    e1, e2 = uv[tri[:, 1]] - uv[tri[:, 0]], uv[tri[:, 2]] - uv[tri[:, 0]]
    flip = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return uv, tri, b


def _mesh_curved_cad(sheet: _Sheet, n_target: int, d2: np.ndarray, radius: float
                     ) -> tuple[np.ndarray, np.ndarray, _Boundary, tuple[float, float]]:
    """CAD mesh of a sheet curved along ``d2`` (radius ``radius``), facets within CAD_CHORD_TOL_MM.

    A flat facet whose extent along the curved direction is ``w`` lies at most
    ``w^2 / (8 R)`` inside the cylinder (linear interpolation of ``u^2 / 2R``
    errs by the barycentric variance of ``u`` over ``2R``), so every
    triangle's extent along ``d2`` is kept below ``w_max = sqrt(8 R
    CAD_CHORD_TOL_MM)``. Along the straight generators the spacing is the one
    that gives about ``n_target`` vertices, at most CAD_MAX_ASPECT times the
    spacing across them (long slivers make every closest-point query slower);
    when that cap binds, the count ends above ``n_target``.

    Returns
    -------
    uv, triangles, boundary
        As :func:`_mesh_sheet`.
    spacings : (float, float)
        Spacing across and along the generators, mm.
    """
    w_max = float(np.sqrt(8.0 * radius * CAD_CHORD_TOL_MM))
    area = sheet.area()
    hd = w_max / 1.6  # Triangle's triangles reach ~1.5 spacings along any direction
    count_scale = 1.0
    best = None
    for _ in range(16):
        hp = min(max(hd, count_scale * area / (np.sqrt(3.0) / 2.0 * hd * n_target)), CAD_MAX_ASPECT * hd)
        uv, tri, b = _triangulate_metric(sheet, d2, hd, hp)
        w = float(np.ptp((uv @ d2)[tri], axis=1).max())
        err = len(uv) / n_target - 1.0
        if w <= w_max and (best is None or abs(err) < abs(best[0])):
            best = (err, uv, tri, b, (hd, hp))
        if w <= w_max and abs(err) < 0.01:
            break
        count_scale *= len(uv) / n_target
        hd *= min(1.03, 0.99 * w_max / w)  # widest facets just within the tolerance
    if best is None:
        raise RuntimeError("no CAD mesh within the chord tolerance")
    _, uv, tri, b, h = best
    return uv, tri, b, h


def _cad_mesh(design: _Design, sheet: _Sheet, bender: _Bender) -> tuple[Mesh, _Boundary, dict]:
    """Nominal CAD mesh, its boundary samples and how it was meshed (for ``info``)."""
    if design.radius is None:
        uv, tri, b, h = _mesh_sheet(sheet, design.n_cad)
        how = dict(cad_spacing_mm=h)
    else:
        d2 = np.array([np.cos(np.deg2rad(bender.phi)), np.sin(np.deg2rad(bender.phi))])
        uv, tri, b, (hd, hp) = _mesh_curved_cad(sheet, design.n_cad, d2, design.radius)
        w = float(np.ptp((uv @ d2)[tri], axis=1).max())
        how = dict(cad_spacing_mm=hd, cad_spacing_along_generators_mm=hp, cad_chord_tol_mm=CAD_CHORD_TOL_MM,
                   cad_max_chord_mm=w * w / (8.0 * design.radius))
    v, _ = bender.nominal.map(uv)
    return Mesh(v, tri, f"{design.name}_cad"), b, how


def _defects(st: _State) -> list[Defect]:
    """Defect list with the evaluation metadata (CAD frame)."""
    d, nom, emb = st.design, st.nominal_sheet, st.bender.nominal
    out: list[Defect] = []
    cb = st.cad_boundary
    for j, hs in enumerate(d.holes):
        c_uv = np.asarray(hs.centre, float)
        ang = np.deg2rad(hs.angle_deg)
        w = np.array([np.cos(ang), np.sin(ang)])
        c3, n3 = emb.map(c_uv[None])
        mc3, _ = emb.map(st.man_sheet.hole_centres[j][None])
        start, cnt = cb.loops[j + 1]
        out.append(Defect(f"hole-{hs.zone}", "hole", hs.zone, 1e-3 * hs.shift_um, dict(
            centre=c3[0], centre_uv=c_uv, radius=hs.radius, normal=n3[0], direction=emb.push(c_uv, w)[0],
            direction_uv=w, shift_mm=1e-3 * hs.shift_um, manufactured_centre=mc3[0],
            cad_vertex_ids=np.arange(start, start + cnt))))
    for z, k, a, b in nom.zones:
        seg = nom.segs[k]
        m = max(2, int(np.ceil((b - a) / 1.0)) + 1)
        sk = np.linspace(a, b, m)
        puv = seg.point(sk)
        p3, _ = emb.map(puv)
        dirs = emb.push(puv, _normal_out(seg, sk))
        mean = dirs.mean(axis=0)
        mean /= np.linalg.norm(mean)
        axis = "n"
        if seg.kind == "line" and d.radius is None:
            axis = "x" if abs(mean[0]) > 1 - 1e-9 else ("y" if abs(mean[1]) > 1 - 1e-9 else "n")
        sel = np.flatnonzero((cb.seg == k) & (cb.s >= a - 1e-9) & (cb.s <= b + 1e-9))
        out.append(Defect(f"contour-{z.zone}", "contour", z.zone, 1e-3 * abs(z.offset_um), dict(
            edge=k, edge_kind=seg.kind, side=z.side, s_start=a, s_end=b, ramp_mm=RAMP_MM,
            offset_mm=1e-3 * z.offset_um, polyline=p3, polyline_uv=puv, offset_directions=dirs,
            direction=mean, axis=axis, cad_vertex_ids=sel)))
    for i, dn in enumerate(d.dents):
        c_uv = np.asarray(dn.centre, float)
        c3, n3 = emb.map(c_uv[None])
        out.append(Defect(f"dent-{i + 1}", "dent", f"dent-{i + 1}", 1e-3 * abs(dn.height_um), dict(
            centre=c3[0], centre_uv=c_uv, normal=n3[0], radius=dn.radius, height_mm=1e-3 * dn.height_um,
            profile="cos2")))
    return out


def _truth_arrays(st: _State, defects: list[Defect]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Per-vertex KDA and defect vertex ids from the sheet tags."""
    n = len(st.uv)
    kda = np.zeros(n)
    ids: dict[str, np.ndarray] = {}
    d = st.design
    on_contour = st.loop == 0
    for k in np.unique(st.seg[on_contour]):
        sel = np.flatnonzero(on_contour & (st.seg == k))
        kda[sel] = np.maximum(kda[sel], np.abs(st.man_sheet.offset(int(k), st.s[sel])))
    hdent = np.abs(st.man_sheet.dent_height(st.uv))
    kda = np.maximum(kda, hdent)
    for df in defects:
        if df.kind == "hole":
            j = [h.zone for h in d.holes].index(df.zone)
            sel = np.flatnonzero(st.loop == j + 1)
            kda[sel] = np.maximum(kda[sel], df.amplitude_mm)
        elif df.kind == "contour":
            p = df.params
            sel = np.flatnonzero(on_contour & (st.seg == p["edge"]) & (st.s >= p["s_start"] - 1e-9)
                                 & (st.s <= p["s_end"] + 1e-9))
        else:
            sel = np.flatnonzero(np.linalg.norm(st.uv - df.params["centre_uv"], axis=1) < df.params["radius"])
        ids[df.id] = sel.astype(np.int64)
    seen = np.concatenate(list(ids.values()))
    if len(seen) != len(np.unique(seen)):
        raise ValueError(f"{d.name}: defect regions overlap")
    return kda, ids


def _edges(faces: np.ndarray, n: int) -> np.ndarray:
    """Unique sorted edges, shape (e, 2), same order as :attr:`Mesh.edges` (integer keys: fast)."""
    he = np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.unique(np.minimum(he[:, 0], he[:, 1]) * n + np.maximum(he[:, 0], he[:, 1]))
    return np.c_[key // n, key % n]


def _assemble(st: _State, cad: Mesh, name: str, seed: int, pose: Optional[np.ndarray],
              info: dict) -> Case:
    """Positions, noise, pose and truth for the sheet points of st."""
    n = len(st.uv)
    noise = _rng(seed, name, 0).normal(0.0, NOISE_SIGMA_MM, n)
    hn = st.man_sheet.dent_height(st.uv)
    man, man_n = st.bender.nominal.map(st.uv, hn + noise)
    scan, scan_n = st.free.map(st.uv, hn + noise)
    T = np.eye(4) if pose is None else pose
    scan = scan @ T[:3, :3].T + T[:3, 3]
    scan_n = scan_n @ T[:3, :3].T
    defects = _defects(st)
    kda, ids = _truth_arrays(st, defects)
    manufactured = Mesh(man, st.faces, f"{name}_manufactured")
    case = Case(name, cad, Mesh(scan, st.faces.copy(), f"{name}_scan"), manufactured, defects, kda, ids, T,
                NOISE_SIGMA_MM, info, noise, man_n, scan_n, st)
    # measured from the final arrays: what the tests and reports rely on
    m0, s0 = case.noise_free()
    s0v = (s0.vertices - T[:3, 3]) @ T[:3, :3]
    info["sag_mm"] = float(np.linalg.norm(s0v - m0.vertices, axis=1).max())
    e = _edges(st.faces, n)
    l0 = np.linalg.norm(m0.vertices[e[:, 1]] - m0.vertices[e[:, 0]], axis=1)
    l1 = np.linalg.norm(s0.vertices[e[:, 1]] - s0.vertices[e[:, 0]], axis=1)
    strain = np.abs(l1 / l0 - 1.0)
    dent_v = np.zeros(n, bool)
    for df in defects:
        if df.kind == "dent":
            dent_v[ids[df.id]] = True
    in_dent = dent_v[e[:, 0]] | dent_v[e[:, 1]]
    info["max_edge_strain"] = float(strain.max())
    info["max_edge_strain_outside_dents"] = float(strain[~in_dent].max())
    info["n_scan"] = n
    info["n_cad"] = cad.n_vertices
    info["scan_area_mm2"] = manufactured.area
    info["cad_area_mm2"] = cad.area
    info["scan_density_per_cm2"] = n / (manufactured.area / 100.0)
    info["cad_density_per_cm2"] = cad.n_vertices / (cad.area / 100.0)
    return case


def make_case(name: str, seed: int = 0, pose: bool = False) -> Case:
    """Build one synthetic case study.

    Parameters
    ----------
    name : str
        One of :data:`CASES`: ``"A1"``, ``"A2"``, ``"A3"`` (same flat rounded
        480 x 350 mm panel, different defects and sag), ``"B"`` (outline with
        convex and concave arcs), ``"C"`` (cylindrical skin, R = 1500 mm,
        995 x 712 mm developed; curvature-aware CAD, denser than Table 1's,
        see the module docstring), ``"D"`` (large flat panel, 1265 x ~800 mm).
    seed : int
        Seed of the measurement noise (and of the pose). Same seed, same
        bit-identical case.
    pose : bool
        Apply a random rigid scanner pose (rotation + up to 200 mm translation
        per axis) to the scan; recorded in ``case.pose``.

    Returns
    -------
    Case
        Meshes in mm; see :class:`Case` for the truth fields.
    """
    t0 = time.perf_counter()
    design = _design(name)
    nominal = _Sheet(design, manufactured=False)
    man = _Sheet(design, manufactured=True)
    ext = nominal.boundary(1.0).points
    bender = _Bender(design, ext)
    cad, cad_b, cad_how = _cad_mesh(design, nominal, bender)
    uv, tri, b, h_scan = _mesh_sheet(man, design.n_scan)
    nb = len(b.points)
    loop = np.full(len(uv), -1)
    loop[:nb] = b.loop
    segi = np.full(len(uv), -1)
    segi[:nb] = b.seg
    s = np.zeros(len(uv))
    s[:nb] = b.s
    free, scale, _ = bender.solve(uv, man.dent_height(uv), design.bend.sag_mm)
    st = _State(design, nominal, man, bender, free, uv, tri, loop, segi, s, cad_b, scale)
    T = None
    if pose:
        T = _random_pose(_rng(seed, name, 1), free.map(uv)[0].mean(axis=0))
    bb = ext.max(0) - ext.min(0)
    info: dict = dict(
        name=name, seed=int(seed), units="mm", flat=design.radius is None,
        cylinder_radius_mm=design.radius, size_uv_mm=[float(bb[0]), float(bb[1])],
        sheet_area_mm2=nominal.area(), target_sag_mm=design.bend.sag_mm,
        bend=dict(direction_deg=bender.phi, profile=design.bend.profile,
                  supports=list(design.bend.supports), curvature_scale=scale,
                  max_delta_curvature_per_mm=float(np.abs(scale * bender.m).max())),
        scan_spacing_mm=h_scan, **cad_how, noise_95_mm=NOISE_95_MM,
        paper=dict(zip(("n_scan", "n_cad", "scan_density_per_cm2", "cad_density_per_cm2"), PAPER_TABLE1[name])),
        pose_applied=bool(pose))
    case = _assemble(st, cad, name, seed, T, info)
    info["build_seconds"] = time.perf_counter() - t0
    return case


# ====================================================================== over-sampling
def _subdivide_once(st: _State) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One midpoint subdivision in (u, v); boundary midpoints go onto the true curves."""
    uv, f, loop, seg, s = st.uv, st.faces, st.loop, st.seg, st.s
    n = len(uv)
    he = np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.minimum(he[:, 0], he[:, 1]) * n + np.maximum(he[:, 0], he[:, 1])
    ukey, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    a, b = ukey // n, ukey % n
    mid = 0.5 * (uv[a] + uv[b])
    mloop = np.full(len(ukey), -1)
    mseg = np.full(len(ukey), -1)
    ms = np.zeros(len(ukey))
    bnd = np.flatnonzero(cnt == 1)
    man = st.man_sheet
    for e in bnd:
        i, j = int(a[e]), int(b[e])
        if loop[i] != loop[j] or loop[i] < 0:
            raise RuntimeError("boundary edge joins two loops")
        if loop[i] > 0:  # hole: mid angle, on the circle
            d = (s[j] - s[i] + np.pi) % (2 * np.pi) - np.pi
            ang = s[i] + 0.5 * d
            mid[e] = man.hole_point(int(loop[i]) - 1, np.array([ang]))[0]
            mloop[e], ms[e] = loop[i], ang
            continue
        ki, si, kj, sj = int(seg[i]), s[i], int(seg[j]), s[j]
        nseg = len(man.segs)
        if ki != kj:  # one end is a segment start = the previous segment's end
            if kj == (ki + 1) % nseg and sj == 0.0:
                kj, sj = ki, man.segs[ki].length
            elif ki == (kj + 1) % nseg and si == 0.0:
                ki, si = kj, man.segs[kj].length
            else:
                raise RuntimeError("boundary edge skips a contour segment")
        sm = 0.5 * (si + sj)
        mid[e] = man.contour_point(ki, np.array([sm]))[0]
        mloop[e], mseg[e], ms[e] = 0, ki, sm
    m = inv.reshape(3, -1).T + n  # new vertex of edges (01, 12, 20) of each face
    f0, f1, f2 = f[:, 0], f[:, 1], f[:, 2]
    e01, e12, e20 = m[:, 0], m[:, 1], m[:, 2]
    nf = np.vstack([np.c_[f0, e01, e20], np.c_[e01, f1, e12], np.c_[e20, e12, f2], np.c_[e01, e12, e20]])
    return (np.vstack([uv, mid]), nf, np.r_[loop, mloop], np.r_[seg, mseg], np.r_[s, ms])


def subdivided(case: Case, n_vertices: int = 200_000, seed: int = 1) -> Case:
    """An over-sampled SCAN of the same part (for benchmarks).

    The manufactured mesh is midpoint-subdivided in the sheet domain (new
    boundary vertices are put on the true hole circles and contour curves,
    dents evaluated exactly), then bent with the case's free state, given
    fresh noise (``seed``) and the case's pose. The number of subdivision
    levels is the one whose vertex count is closest to ``n_vertices`` (in
    log ratio); the first ``case.scan.n_vertices`` vertices are the original
    ones at the same sheet positions.

    Parameters
    ----------
    case : Case
        A case from :func:`make_case`.
    n_vertices : int
        Wanted vertex count (about 4x per level, so only roughly met).
    seed : int
        Seed of the fresh noise.

    Returns
    -------
    Case
        Named ``"<name>-sub"``, same CAD and defects, new scan / manufactured
        / kda / defect_vertex_ids.
    """
    st = case._state
    if st is None:
        raise ValueError("subdivided() needs a case built by make_case()")
    V, E, F = len(st.uv), len(_edges(st.faces, len(st.uv))), len(st.faces)
    levels, best = 0, abs(np.log(V / n_vertices))
    for lev in range(1, 6):
        V, E, F = V + E, 2 * E + 3 * F, 4 * F
        if abs(np.log(V / n_vertices)) < best:
            levels, best = lev, abs(np.log(V / n_vertices))
    cur = st
    for _ in range(levels):
        uv, f, loop, seg, s = _subdivide_once(cur)
        cur = _State(st.design, st.nominal_sheet, st.man_sheet, st.bender, st.free, uv, f, loop, seg, s,
                     st.cad_boundary, st.scale)
    info = {k: v for k, v in case.info.items()}
    info.update(name=f"{case.name}-sub", seed=int(seed), subdivision_levels=levels, parent=case.name)
    t0 = time.perf_counter()
    out = _assemble(cur, case.cad, f"{case.name}-sub", seed, case.pose.copy(), info)
    info["build_seconds"] = time.perf_counter() - t0
    return out


# ====================================================================== files
def write_case(case: Case, directory: PathLike) -> dict[str, Path]:
    """Write a case beside its truth.

    Files: ``cad.ply``, ``scan.ply`` and ``manufactured.ply`` (binary PLY,
    float64, header comment ``units mm``; scan and manufactured carry the
    per-vertex ``kda``), ``truth.json`` (``"units": "mm"``, defects with their
    params, kda and defect vertex ids as lists, pose, info) and ``truth.npz``
    (kda, noise, normals, defect ids as arrays).

    Parameters
    ----------
    case : Case
    directory : str or Path
        Created if missing.

    Returns
    -------
    dict of str to Path
        ``"cad"``, ``"scan"``, ``"manufactured"``, ``"truth"``, ``"arrays"``.
    """
    from .files import atomic_write_bytes, atomic_write_text, to_json
    from .io import write_mesh

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    paths = {k: d / f"{k}.ply" for k in ("cad", "scan", "manufactured")}
    paths["truth"] = d / "truth.json"
    paths["arrays"] = d / "truth.npz"
    paths["zones"] = d / "zones.json"
    note = f"BOFR synthetic case {case.name} (seed {case.info.get('seed')})"
    write_mesh(paths["cad"], case.cad, {}, comment=f"{note}: nominal CAD")
    # The scan carries no ground truth: it must look like a scanner's output.
    write_mesh(paths["scan"], case.scan, {}, comment=f"{note}: free-state scan")
    write_mesh(paths["manufactured"], case.manufactured, {"kda": case.kda},
               comment=f"{note}: true registration of the scan vertices (CAD frame)")
    truth = dict(
        format="bofr-synthetic-truth", version=1, units="mm", name=case.name,
        files={k: p.name for k, p in paths.items() if k != "truth"},
        pose=case.pose, noise_sigma_mm=case.noise_sigma_mm, info=case.info,
        defects=[dict(id=df.id, kind=df.kind, zone=df.zone, amplitude_mm=df.amplitude_mm, params=df.params)
                 for df in case.defects],
        kda=case.kda, defect_vertex_ids=case.defect_vertex_ids)
    atomic_write_text(paths["truth"], to_json(truth))
    atomic_write_text(paths["zones"], to_json(contour_zones(case), indent=None))
    buf = _io.BytesIO()
    np.savez_compressed(buf, kda=case.kda, noise=case.noise, manufactured_normals=case.manufactured_normals,
                        scan_normals=case.scan_normals, pose=case.pose,
                        **{f"ids/{k}": v for k, v in case.defect_vertex_ids.items()})
    atomic_write_bytes(paths["arrays"], buf.getvalue())
    return paths


def contour_zones(case: "Case") -> dict:
    """The case's named contour zones, as ``bofr inspect --zones`` reads them.

    One zone per contour defect (zero amplitudes included), on the CAD's
    nominal contour polyline of the fully offset stretch. Units mm.
    """
    zones = [
        {"name": d.zone if d.zone.startswith("contour") else f"contour-{d.zone}",
         "polyline": np.asarray(d.params["polyline"], dtype=np.float64).tolist()}
        for d in case.defects if d.kind == "contour"
    ]
    return {"units": "mm", "zones": zones}


def load_truth(directory: PathLike) -> dict:
    """Read ``truth.json`` (and ``truth.npz`` if present) written by :func:`write_case`.

    Returns
    -------
    dict
        The JSON content with ``kda`` (n,), ``pose`` (4, 4) and
        ``defect_vertex_ids`` values as numpy arrays; the npz arrays
        (``noise``, ``manufactured_normals``, ``scan_normals``) added.
    """
    d = Path(directory)
    truth = json.loads((d / "truth.json").read_text(encoding="utf-8"))
    truth["kda"] = np.asarray(truth["kda"], dtype=np.float64)
    truth["pose"] = np.asarray(truth["pose"], dtype=np.float64)
    truth["defect_vertex_ids"] = {k: np.asarray(v, dtype=np.int64) for k, v in truth["defect_vertex_ids"].items()}
    npz = d / truth.get("files", {}).get("arrays", "truth.npz")
    if npz.is_file():
        with np.load(npz) as z:
            for k in ("noise", "manufactured_normals", "scan_normals"):
                if k in z:
                    truth[k] = z[k]
    return truth
