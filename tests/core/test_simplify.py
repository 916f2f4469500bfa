"""Simplification of over-sampled scans and carrying registrations back."""
import numpy as np
import pytest

from bofr_core.mesh import Mesh
from bofr_core.simplify import Carrier, carry_displacement, simplify
from meshes import grid


@pytest.fixture(scope="module")
def sheet() -> Mesh:
    # A gently curved, noisy 80 x 60 grid with a square hole: 4,680 triangles.
    rng = np.random.default_rng(3)
    m = grid(61, 41, sx=120.0, sy=80.0, z=lambda x, y: 2e-3 * (x - 60.0) ** 2)
    c = m.vertices[m.faces].mean(axis=1)
    keep = ~((np.abs(c[:, 0] - 60.0) < 10.0) & (np.abs(c[:, 1] - 40.0) < 10.0))
    v = m.vertices.copy()
    v[:, 2] += rng.normal(0.0, 0.005, len(v))
    used = np.unique(m.faces[keep])
    remap = -np.ones(len(v), dtype=np.int64)
    remap[used] = np.arange(len(used))
    return Mesh(v[used], remap[m.faces[keep]], "sheet")


def test_small_meshes_are_returned_unchanged(sheet):
    assert simplify(sheet, sheet.n_faces) is sheet


def test_simplify_keeps_every_boundary_vertex_and_is_deterministic(sheet):
    out = simplify(sheet, 1000)
    assert 900 <= out.n_faces <= 1000
    assert len(np.unique(out.faces)) == out.n_vertices  # no unreferenced vertices
    # Contour and hole: the same boundary vertices, at the same places.
    b_in = np.unique(sheet.boundary_edges)
    b_out = np.unique(out.boundary_edges)
    assert len(b_out) == len(b_in)
    d = np.min(np.linalg.norm(sheet.vertices[b_in][:, None, :] - out.vertices[b_out][None, :, :], axis=2), axis=1)
    assert d.max() < 1e-9
    # Interior vertices stay within the noise of the surface.
    z = 2e-3 * (out.vertices[:, 0] - 60.0) ** 2
    assert np.abs(out.vertices[:, 2] - z).max() < 0.05
    again = simplify(sheet, 1000)
    assert np.array_equal(again.vertices, out.vertices) and np.array_equal(again.faces, out.faces)


def test_carrier_is_exact_at_the_coarse_vertices_and_for_affine_fields(sheet):
    coarse = simplify(sheet, 1000)
    A = np.array([[1.0, 0.002, 0.0], [-0.002, 1.0, 0.001], [0.0, -0.001, 1.0]])
    t = np.array([0.3, -0.2, 1.5])
    moved = coarse.vertices @ A.T + t
    carry = Carrier(coarse, coarse.vertices)
    assert np.abs(carry(moved) - moved).max() < 1e-9
    # Points near the coarse surface take the displacement of their closest point, interpolated: for an
    # affine map that is exact up to (A - I) times their small offset off the surface (< 0.05 mm here).
    pts = sheet.vertices
    got = Carrier(coarse, pts)(moved)
    assert np.array_equal(got, carry_displacement(coarse, moved, pts))
    assert np.abs(got - (pts @ A.T + t)).max() < 1e-3
    assert np.abs(got - pts).max() > 1.0  # it did move them
