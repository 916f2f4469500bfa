"""Case designs
============

The six virtual parts as data: outline (corners, fillets, edge bulges),
holes, contour zones and dents with their known amplitudes, and the
free-state bend; sized to the paper's Table 1 (docs/synthetic.md). Three
more parts for scans made the way real parts are scanned (issue 10): a flat
panel with a large sag (``R``) and two doubly curved skins with an elastic
free state (``S1`` sphere, ``S2`` saddle).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from ..errors import InputError

CASES: tuple[str, ...] = ("A1", "A2", "A3", "B", "C", "D")

NOISE_95_MM = 0.025  # measurement noise, 25 um at 95 % (paper Section 3.2)
NOISE_SIGMA_MM = NOISE_95_MM / 1.96
CHORD_TOL_MM = 0.02  # max chord-to-arc deviation on curved contour edges
CAD_CHORD_TOL_MM = 0.005  # max distance of a curved CAD's flat facets from the nominal surface
CAD_CHORD_TOL_DOUBLY_MM = 0.010  # the same for a doubly curved CAD (5 um would need more CAD than scan vertices)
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


@dataclass
class HoleSpec:
    """A circular hole and its known centre shift."""

    zone: str
    centre: tuple[float, float]
    radius: float
    shift_um: float
    angle_deg: float  # shift direction in the (u, v) plane


@dataclass
class ZoneSpec:
    """A contour zone (a stretch of one polygon side) and its known offset."""

    zone: str
    side: int  # polygon side index
    f0: float  # start / end as fractions of the side length
    f1: float
    offset_um: float


@dataclass
class DentSpec:
    """A cos^2 dent (or pit) along the sheet normal."""

    centre: tuple[float, float]
    radius: float
    height_um: float  # signed along the sheet normal


@dataclass
class BendSpec:
    """The free-state bend: direction, support profile and sag."""

    angle_deg: float  # in-plane bending direction d
    profile: str  # "supported" | "cantilever"
    # fractions of the s-range: two simple supports, or (1.0,) = the clamp of a cantilever
    supports: tuple = (0.0, 1.0)
    sag_mm: float = 10.0


@dataclass
class Design:
    """One case's design: outline, features with their amplitudes, bend, vertex-count targets."""

    name: str
    corners: list
    fillets: dict
    bulges: dict
    holes: list
    zones: list
    dents: list
    bend: BendSpec
    n_scan: int
    n_cad: int
    radius: Optional[float] = None  # cylinder radius (curved skin), None = flat
    surface: Optional[tuple] = None  # doubly curved nominal: ("sphere" | "saddle", radius mm)
    elastic_sag_mm: float = 0.0  # doubly curved: largest normal sag of the elastic free state


# The A family: one rounded 480 x 350 mm panel, same hole and zone places.
_A_OUTLINE = ([(0, 0), (480, 0), (480, 350), (0, 350)], {0: 30.0, 1: 30.0, 2: 30.0, 3: 30.0}, {})
_A_HOLES = [("A", (110.0, 240.0), 10.0), ("B", (260.0, 120.0), 12.5), ("C", (390.0, 250.0), 8.0)]
_A_ZONES = [("A", 0, 0.25, 0.60), ("B", 1, 0.20, 0.70), ("C", 2, 0.30, 0.70), ("D", 3, 0.20, 0.60)]
# name: hole shifts (um), their directions (deg), zone offsets (um), dents, bend
_A_VARIANTS = {
    "A1": ((0, 300, 800), (0.0, 45.0, 120.0), (300, 800, 0, 1500), [((330.0, 180.0), 25.0, 400.0)],
           (0.0, "supported", (0.0, 1.0), 5.0)),
    "A2": ((300, 800, 1500), (90.0, 200.0, 330.0), (800, 0, 1500, 300), [((330.0, 180.0), 30.0, -300.0)],
           (30.0, "supported", (0.2, 0.8), 15.0)),
    "A3": ((800, 0, 300), (270.0, 10.0, 160.0), (0, 1500, 300, 800),
           [((330.0, 180.0), 25.0, 600.0), ((180.0, 90.0), 20.0, -400.0)], (100.0, "cantilever", (1.0,), 30.0)),
}
# name: (corners, fillets, bulges), holes (zone, centre, radius, shift um, direction deg),
# zones (zone, side, f0, f1, offset um), dents (centre, radius, height um), bend, cylinder radius
_OTHERS = {
    "B": (([(0, 0), (455, 0), (455, 310), (0, 395)], {1: 25.0}, {2: 36.0, 3: -26.0}),
          [("A", (100.0, 100.0), 10.0, 300, 0.0), ("B", (300.0, 210.0), 12.5, 800, 90.0),
           ("C", (200.0, 300.0), 8.0, 0, 0.0)],
          [("A", 0, 0.15, 0.45, 800), ("B", 1, 0.25, 0.75, 0), ("C", 2, 0.20, 0.50, 300), ("D", 3, 0.30, 0.70, 1500)],
          [((330.0, 90.0), 25.0, 450.0)], (60.0, "supported", (0.1, 0.9), 10.0), None),
    "C": (([(0, 0), (995, 0), (995, 712), (0, 712)], {i: 40.0 for i in range(4)}, {}),
          [("A", (200.0, 500.0), 20.0, 300, 0.0), ("B", (500.0, 250.0), 15.0, 0, 0.0),
           ("C", (800.0, 480.0), 12.5, 1500, 225.0)],
          [("A", 0, 0.20, 0.50, 800), ("B", 1, 0.30, 0.70, 0), ("C", 2, 0.15, 0.45, 1500), ("D", 3, 0.20, 0.50, 300)],
          [((650.0, 330.0), 40.0, -500.0)], (0.0, "supported", (0.0, 1.0), 12.0), 1500.0),
    "D": (([(0, 0), (1265, 0), (1265, 655), (0, 775)], {0: 50.0, 1: 50.0}, {2: 40.0}),
          [("A", (250.0, 200.0), 20.0, 300, 30.0), ("B", (650.0, 450.0), 25.0, 0, 0.0),
           ("C", (1000.0, 250.0), 15.0, 800, 160.0)],
          [("A", 0, 0.10, 0.35, 800), ("B", 1, 0.30, 0.70, 300), ("C", 2, 0.40, 0.60, 0), ("D", 3, 0.40, 0.80, 1500)],
          [((450.0, 550.0), 30.0, 400.0), ((900.0, 500.0), 25.0, -300.0)], (20.0, "supported", (0.15, 0.85), 40.0),
          None),
}


# The designs behind the real-scan cases (issue 10), on the A outline: holes
# (shift um, direction deg), zones (offset um), dents, bend, surface, elastic sag mm.
_REAL = {
    "R": ((500, 0, 1000), (60.0, 0.0, 200.0), (600, 0, 1200, 300),
          [((330.0, 180.0), 25.0, 500.0), ((160.0, 110.0), 20.0, -350.0)], (0.0, "supported", (0.2, 0.8), 18.0),
          None, 0.0),
    "S1": ((800, 300, 0), (30.0, 150.0, 0.0), (300, 1500, 0, 800), [((330.0, 180.0), 25.0, 450.0)],
           (0.0, "supported", (0.0, 1.0), 0.0), ("sphere", 2500.0), 3.0),
    "S2": ((0, 1500, 300), (0.0, 250.0, 100.0), (1500, 300, 800, 0), [((330.0, 180.0), 25.0, -400.0)],
           (0.0, "supported", (0.0, 1.0), 0.0), ("saddle", 2500.0), 3.0),
}
DESIGNS: tuple[str, ...] = CASES + tuple(_REAL)
"""Every design name (the real-scan case names of :mod:`.conditions` map onto ``R``)."""


def get_design(name: str) -> Design:
    """The design ``name`` (one of :data:`DESIGNS`; InputError otherwise)."""
    if name in _REAL:
        shifts, angles, offsets, dents, bend, surface, elastic = _REAL[name]
        corners, fillets, bulges = _A_OUTLINE
        holes = [(z, c, r, a, ang) for (z, c, r), a, ang in zip(_A_HOLES, shifts, angles)]
        zones = [(z, sd, f0, f1, o) for (z, sd, f0, f1), o in zip(_A_ZONES, offsets)]
        return Design(name, list(corners), dict(fillets), dict(bulges), [HoleSpec(*h) for h in holes],
                      [ZoneSpec(*z) for z in zones], [DentSpec(*d) for d in dents], BendSpec(*bend),
                      PAPER_TABLE1["A1"][0], PAPER_TABLE1["A1"][1], surface=surface, elastic_sag_mm=elastic)
    if name in _A_VARIANTS:
        shifts, angles, offsets, dents, bend = _A_VARIANTS[name]
        outline = _A_OUTLINE
        holes = [(z, c, r, a, ang) for (z, c, r), a, ang in zip(_A_HOLES, shifts, angles)]
        zones = [(z, sd, f0, f1, o) for (z, sd, f0, f1), o in zip(_A_ZONES, offsets)]
        radius = None
    elif name in _OTHERS:
        outline, holes, zones, dents, bend, radius = _OTHERS[name]
    else:
        raise InputError(f"unknown design {name!r}; choose one of {', '.join(DESIGNS)}")
    corners, fillets, bulges = outline
    n_scan, n_cad = PAPER_TABLE1[name][:2]
    return Design(name, list(corners), dict(fillets), dict(bulges), [HoleSpec(*h) for h in holes],
                  [ZoneSpec(*z) for z in zones], [DentSpec(*d) for d in dents], BendSpec(*bend), n_scan, n_cad,
                  radius=radius)
