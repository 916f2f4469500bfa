"""Contour zones do not depend on how the CAD mesh is tessellated.

Two things that did (issue 13, the STEP nominal against the mesh CAD):

* The edge of a chord-tessellated arc next to a corner was measured against
  its chord (the corner's curvature 0 taken as the smaller end curvature):
  a panel whose top side is an arc between two corners (radius ~836 mm, CAD
  chords 50 um inside it) and a REG exactly on the arc read +-50 um at the
  arc's ends, where the true deviation is 0.
* A user zone given as a polyline or an arc-length interval was a set of
  whole CAD segments (those whose midpoints are in it), so its samples ran
  up to half a segment past its ends, into the ramp of a contour offset:
  its minimum depended on where the CAD's vertices fell.
"""
from __future__ import annotations

import numpy as np
import pytest
import triangle

from bofr_core import contour_arcs
from bofr_core.measure import Zone, measure_contour
from bofr_core.mesh import Mesh
from bofr_core.registration import _sheet_contour

W, H, BULGE = 200.0, 120.0, 6.0
SAGITTA = 0.050  # the CAD's chords on the arc, mm


def _mesh(outline: np.ndarray, area: float) -> Mesh:
    """Triangulated polygon (k, 2), its boundary kept exactly, in z = 0."""
    n = len(outline)
    seg = np.c_[np.arange(n), (np.arange(n) + 1) % n]
    t = triangle.triangulate(dict(vertices=outline, segments=seg), f"pq30a{area}Y")
    return Mesh(np.c_[t["vertices"], np.zeros(len(t["vertices"]))], t["triangles"])


def _side(p0: tuple[float, float], p1: tuple[float, float], h: float) -> np.ndarray:
    """Points (k, 2) from ``p0`` (included) to ``p1`` (excluded), spacing <= ``h``."""
    n = max(int(np.ceil(np.hypot(p1[0] - p0[0], p1[1] - p0[1]) / h)), 1)
    f = np.arange(n)[:, None] / n
    return np.asarray(p0) + f * (np.asarray(p1) - np.asarray(p0))


def _arc_panel(sign: float, h: float, arc_spacing: float) -> tuple[Mesh, np.ndarray, float]:
    """W x H panel whose top side is an arc bulging out (``sign`` +1) or in (-1) by BULGE,
    corners at its ends; boundary spacing ``h``, ``arc_spacing`` on the arc. Returns the mesh,
    the arc's centre (2,) and radius."""
    r = (W * W / 4.0 + BULGE * BULGE) / (2.0 * BULGE)
    centre = np.array([W / 2.0, H + sign * (BULGE - r)])
    a0 = np.arctan2(H - centre[1], W - centre[0])
    a1 = np.arctan2(H - centre[1], -centre[0])
    n = int(np.ceil(r * abs(a1 - a0) / arc_spacing))
    a = np.linspace(a0, a1, n + 1)[:-1]
    arc = centre + r * np.c_[np.cos(a), np.sin(a)]  # from (W, H) to (0, H), (0, H) left out
    pts = np.vstack([_side((0, 0), (W, 0), h), _side((W, 0), (W, H), h), arc, _side((0, H), (0, 0), h)])
    return _mesh(pts, 0.433 * h * h), centre, r


def test_one_arc_rule_for_the_registrar_and_the_measurement() -> None:
    assert _sheet_contour.edge_curvature is contour_arcs.edge_curvature
    assert _sheet_contour.arc_distance is contour_arcs.arc_distance


@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["convex", "concave"])
def test_arc_next_to_a_corner_is_measured_against_the_arc(sign: float) -> None:
    r = (W * W / 4.0 + BULGE * BULGE) / (2.0 * BULGE)
    cad, centre, r = _arc_panel(sign, 15.0, np.sqrt(8.0 * r * SAGITTA))
    reg, _, _ = _arc_panel(sign, 4.0, 2.0)  # the part itself: every contour vertex on the true arc
    prof = measure_contour(reg, cad)
    # The top side, corner to corner (its vertices turn by 1.25 deg: a "line" zone by the 2 deg rule,
    # measured against its arc all the same).
    arc = next(z for z in prof.zones if abs(z.start[1] - H) < 1e-9 and abs(z.end[1] - H) < 1e-9)
    assert arc.length == pytest.approx(W, rel=0.01) and arc.n_points > 90
    x = reg.vertices[arc.scan_vertices, :2]
    truth = sign * (np.linalg.norm(x - centre, axis=1) - r)  # + outward, 0 up to round-off
    assert np.abs(truth).max() < 1e-9
    # Against the chords next to the corners: +50 um (convex) / -50 um (concave) before.
    assert max(abs(arc.min), abs(arc.max)) < 0.002
    for z in prof.zones:
        assert max(abs(z.min), abs(z.max)) < 0.002, z.name


OFFSET, A, B, RAMP = 0.5, 30.0, 70.0, 10.0  # REG's bottom edge 0.5 mm out from x = 30 to 70, ramps of 10 mm


def _offset(x: np.ndarray) -> np.ndarray:
    return OFFSET * np.clip(np.minimum((x - (A - RAMP)) / RAMP, ((B + RAMP) - x) / RAMP), 0.0, 1.0)


def _plate(h_bottom: float, x0: float) -> Mesh:
    """100 x 60 CAD plate; its bottom edge has vertices every ``h_bottom`` from ``x0``."""
    xs = np.r_[0.0, np.arange(x0, 100.0 - 1e-6, h_bottom)]
    bottom = np.c_[xs, np.zeros_like(xs)]
    pts = np.vstack([bottom, _side((100, 0), (100, 60), 5.0), _side((100, 60), (0, 60), 5.0),
                     _side((0, 60), (0, 0), 5.0)])
    return _mesh(pts, 6.0)


@pytest.mark.parametrize("zone", [
    Zone("offset", polyline=np.c_[np.linspace(A, B, 41), np.zeros(41), np.zeros(41)]),
    Zone("offset", arc_interval=(A, B)),  # the contour starts at (0, 0) and runs along the bottom first
], ids=["polyline", "arc_interval"])
def test_user_zone_is_its_stretch_on_any_tessellation(zone: Zone) -> None:
    xs = np.arange(0.0, 100.0, 1.0) + 0.5  # REG samples every 1 mm, none at the zone's ends
    bottom = np.c_[xs, -_offset(xs)]
    reg = _mesh(np.vstack([[[0.0, 0.0]], bottom, [[100.0, 0.0]], _side((100, 0), (100, 60), 1.0)[1:],
                           _side((100, 60), (0, 60), 1.0), _side((0, 60), (0, 0), 1.0)[1:]]), 1.0)
    found = []
    for h, x0 in ((7.0, 3.0), (12.0, 8.0), (5.0, 5.0)):  # zone ends mid-segment, and on vertices
        z = next(z for z in measure_contour(reg, _plate(h, x0), zones=[zone]).zones if z.kind == "user")
        found.append((z.n_points, z.min, z.max, z.median, z.length))
        # Only the fully offset stretch. Before: 42 samples, min 0.375 mm (a ramp's samples in) on the
        # 7 mm segments; 36 samples, 36 mm long (the ends left out) on the 12 mm ones.
        assert z.n_points == 40
        assert z.min == pytest.approx(OFFSET, abs=1e-9) and z.max == pytest.approx(OFFSET, abs=1e-9)
        assert z.length == pytest.approx(B - A, abs=1e-9) and z.status == "measured"
        np.testing.assert_allclose(z.start, [A, 0, 0], atol=1e-9)
        np.testing.assert_allclose(z.end, [B, 0, 0], atol=1e-9)
    assert len(set(found)) == 1


def test_poor_registration_does_not_turn_the_parts_edge_into_a_cut() -> None:
    """A registration that pulls the part's own bottom edge 8 mm off the CAD's (a poor CPD member)
    left every zone there "not measured", as if the edge were an occlusion's rim; with the scan as
    aligned before registration (on the CAD's edge) it is the part's edge and is measured."""
    cad = _plate(5.0, 5.0)
    aligned = _mesh(np.vstack([_side((0, 0), (100, 0), 1.0), _side((100, 0), (100, 60), 1.0),
                               _side((100, 60), (0, 60), 1.0), _side((0, 60), (0, 0), 1.0)]), 1.0)
    v = aligned.vertices.copy()
    v[:, 1] -= 8.0 * np.clip(1.0 - v[:, 1] / 20.0, 0.0, 1.0)  # the bottom 8 mm out, the top in place
    reg = aligned.copy(vertices=v)
    zone = Zone("bottom", arc_interval=(20.0, 80.0))
    alone = next(z for z in measure_contour(reg, cad, zones=[zone]).zones if z.kind == "user")
    assert alone.status == "not measured"  # the old behaviour, still what REG alone says
    z = next(z for z in measure_contour(reg, cad, zones=[zone], aligned_vertices=aligned.vertices).zones
             if z.kind == "user")
    assert z.status != "not measured" and z.n_points > 50
    assert z.median == pytest.approx(8.0, abs=0.05)  # what the registration did, measured, not hidden
