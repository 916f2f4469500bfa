"""The thin-sheet registrar's contour on a mesh CAD's coarse chords.

A flat 200 x 120 mm panel whose top side is a long arc (radius ~836 mm, 6 mm
of bulge). The CAD mesh samples that arc every ~18 mm, chords 50 um inside
it at their middles (a CAD system's export at a 50 um chord tolerance); the
scan is the part itself, meshed densely (its own chords ~1.3 um inside),
already in place. Registered with the sheet registrar, its contour must stay
on the true arc, not move onto the CAD's chords.
"""
from __future__ import annotations

import numpy as np
import pytest
import triangle

from bofr_core.mesh import Mesh
from bofr_core.proximity import SurfaceQuery
from bofr_core.registration._sheet_contour import SheetContour, arc_distance, edge_curvature
from bofr_core.registration.sheet import BOUNDARY, STIFFNESS, SheetRegistrar

W, H, BULGE = 200.0, 120.0, 6.0
R = (W * W / 4.0 + BULGE * BULGE) / (2.0 * BULGE)  # ~836 mm
CENTRE = np.array([W / 2.0, H + BULGE - R])
SAGITTA = 0.050  # the CAD's chords, mm


def _arc(spacing: float) -> np.ndarray:
    """Points (k, 2) on the top arc from (W, H) to (0, H), the ends left out, spacing <= ``spacing``."""
    a0 = np.arctan2(H - CENTRE[1], W - CENTRE[0])
    a1 = np.pi - a0
    n = int(np.ceil(R * (a1 - a0) / spacing))
    a = np.linspace(a0, a1, n + 1)[1:-1]
    return CENTRE + R * np.c_[np.cos(a), np.sin(a)]


def _panel(h: float, arc_spacing: float) -> Mesh:
    """The panel meshed with boundary spacing ``h`` (``arc_spacing`` on the arc)."""
    side = [np.linspace(0, 1, max(int(np.ceil(L / h)), 2), endpoint=False) for L in (W, H)]
    bottom = np.c_[W * side[0], np.zeros_like(side[0])]
    right = np.c_[np.full_like(side[1], W), H * side[1]]
    left = np.c_[np.zeros_like(side[1]), H * (1.0 - side[1])]  # from (0, H) down
    pts = np.vstack([bottom, right, [[W, H]], _arc(arc_spacing), left])
    n = len(pts)
    seg = np.c_[np.arange(n), (np.arange(n) + 1) % n]
    t = triangle.triangulate(dict(vertices=pts, segments=seg), f"pq30a{0.433 * h * h}Y")
    v = t["vertices"]
    return Mesh(np.c_[v, np.zeros(len(v))], t["triangles"])


def _arc_deviation(p: np.ndarray) -> np.ndarray:
    """Signed in-plane distance (k,) of points (k, 3) to the true arc, mm (+ outward)."""
    return np.linalg.norm(p[:, :2] - CENTRE, axis=1) - R


@pytest.fixture(scope="module")
def panel() -> tuple[Mesh, Mesh]:
    cad = _panel(15.0, np.sqrt(8.0 * R * SAGITTA))  # chords with a 50 um sagitta on the arc
    scan = _panel(4.0, 4.0)
    return cad, scan


def test_cad_chords_are_coarse(panel: tuple[Mesh, Mesh]) -> None:
    cad, _ = panel
    v = cad.vertices[np.concatenate(cad.boundary_loops)]
    on_arc = v[v[:, 1] > H + 1e-6]
    assert np.abs(_arc_deviation(on_arc)).max() < 1e-9  # the CAD's vertices are on the arc ...
    seg, _, _ = cad.boundary_half_edges
    mid = 0.5 * (cad.vertices[seg[:, 0]] + cad.vertices[seg[:, 1]])
    top_mid = mid[mid[:, 1] > H + 0.5]
    assert np.abs(_arc_deviation(top_mid)).max() > 0.045  # ... its chords ~50 um inside it


def test_edge_curvature_and_arc_distance(panel: tuple[Mesh, Mesh]) -> None:
    """Every CAD edge on the arc gets the arc's curvature, the straight ones 0; the arc distance
    is the distance to the true circle, and the chord's distance on a line."""
    cad, _ = panel
    seg, face, _ = cad.boundary_half_edges
    c = SheetContour.of(cad.vertices, cad.face_normals(), seg, face)
    on_arc = np.all(cad.vertices[seg][:, :, 1] > H - 1e-9, axis=1)
    np.testing.assert_allclose(c.k[on_arc], 1.0 / R, rtol=1e-6)
    assert np.all(c.k[~on_arc] == 0.0)
    ang = np.linspace(np.radians(84), np.radians(96), 301)
    for off in (-0.2, 0.0, 0.1):
        x = np.c_[CENTRE + (R + off) * np.c_[np.cos(ang), np.sin(ang)], np.full(len(ang), 0.3)]
        d, m, _ = c.distance(x)
        np.testing.assert_allclose(d, off, atol=1e-9)
        radial = (x[:, :2] - CENTRE) / np.linalg.norm(x[:, :2] - CENTRE, axis=1)[:, None]
        np.testing.assert_allclose(m[:, :2], radial, atol=1e-9)
    # A straight edge: the chord's own distance.
    x = np.array([[50.0, -0.07, 0.0], [120.0, 0.02, 0.0]])
    d, _, _ = c.distance(x)
    np.testing.assert_allclose(d, [0.07, -0.02], atol=1e-12)
    # The pieces alone: curvature 0 is the chord's distance; curvature from the two neighbours.
    d0, m0, _ = arc_distance(x, np.zeros((2, 3)), np.tile([1.0, 0, 0], (2, 1)), np.tile([0, -1.0, 0], (2, 1)),
                             np.full(2, 5.0), np.zeros(2))
    np.testing.assert_allclose(d0, [0.07, -0.02], atol=1e-15)
    sq = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    ring = np.c_[np.arange(4), (np.arange(4) + 1) % 4]
    m_sq = np.cross(sq[ring[:, 1]] - sq[ring[:, 0]], [0, 0, 1.0])
    assert np.all(edge_curvature(sq[ring[:, 0]], sq[ring[:, 1]], m_sq, ring) == 0.0)  # corners: lines


def test_contour_stays_on_the_true_arc(panel: tuple[Mesh, Mesh]) -> None:
    """Registered onto the coarse CAD, the scan's arc stays on the true arc and the straight
    bottom side in place (measured: to 1e-10 mm; when the boundary term pulled onto the chords
    the whole panel slid 16 um, the arc inside the true one by 16 um all along it)."""
    cad, scan = panel
    reg = SheetRegistrar()
    reg.prepare(scan, cad, SurfaceQuery(cad))
    out = reg.register({"stiffness": STIFFNESS.initial, "boundary": BOUNDARY.initial})
    loop = scan.boundary_loops[0]
    x = out.vertices[loop]
    top = scan.vertices[loop, 1] > H + 0.5
    dev = _arc_deviation(x[top])
    assert np.abs(dev).max() < 0.003
    bottom = scan.vertices[loop, 1] < 1e-9
    assert np.abs(x[bottom, 1]).max() < 0.003
