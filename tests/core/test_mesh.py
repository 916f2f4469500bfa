"""Mesh topology tables (half-edges, boundary) and the shared small geometry."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from bofr_core.errors import InputError
from bofr_core.geometry import (
    closest_on_segment, closest_on_segments, loop_centroid, loop_perimeter, nearest_segment, plane_frame, unit,
)
from bofr_core.mesh import Mesh
from meshes import grid


def _grid_with_hole():
    """A 6 x 6 grid (counter-clockwise faces) with the two faces of its centre cell removed."""
    m = grid(6, 6, 10.0, 10.0)
    keep = np.ones(m.n_faces, dtype=bool)
    keep[[2 * (2 * 5 + 2), 2 * (2 * 5 + 2) + 1]] = False  # cell (2, 2)
    return Mesh(m.vertices, m.faces[keep])


# ---------------------------------------------------------------------------- mesh
def test_half_edges_are_face_edges_in_slot_order():
    m = grid(3, 3)
    he = m.half_edges
    assert he.shape == (3 * m.n_faces, 2) and not he.flags.writeable
    for s in range(3):
        np.testing.assert_array_equal(he[s * m.n_faces:(s + 1) * m.n_faces],
                                      m.faces[:, [s, (s + 1) % 3]])


def test_boundary_half_edges_outer_contour_and_hole():
    m = _grid_with_hole()
    bhe = m.boundary_half_edges
    # 20 outer edges of the 5 x 5 cells and the 4 of the removed cell.
    assert len(bhe.edges) == 24 == len(m.boundary_edges)
    assert {tuple(e) for e in np.sort(bhe.edges, axis=1).tolist()} == {tuple(e) for e in m.boundary_edges.tolist()}
    np.testing.assert_array_equal(bhe.edges, m.faces[bhe.faces[:, None], (bhe.slots[:, None] + [0, 1]) % 3])
    assert not any(a.flags.writeable for a in bhe)
    # Counter-clockwise faces lie on the left of their boundary half-edges: the
    # outer loop runs counter-clockwise (positive area), the hole clockwise.
    v = m.vertices
    areas = []
    for lp in m.boundary_loops:
        p = v[lp]
        areas.append(0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))
    assert areas[0] == pytest.approx(100.0) and areas[1] == pytest.approx(-4.0)
    np.testing.assert_array_equal(m.boundary_vertices, np.unique(m.boundary_edges))
    assert len(m.boundary_vertices) == 20 + 4


def test_closed_mesh_has_no_boundary():
    tet = Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]),
               np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]]))
    assert tet.boundary_half_edges.edges.shape == (0, 2) and tet.boundary_vertices.size == 0
    assert tet.boundary_loops == []


def test_copy_checks_vertex_shape():
    m = grid(3, 3)
    with pytest.raises(InputError, match="expected"):
        m.copy(np.zeros((2, 3)))


# ---------------------------------------------------------------------------- geometry
def _brute(p, a, b):
    """Closest point of every segment to every point, the nearest kept (reference)."""
    ab = b - a
    t = np.clip(np.einsum("qsj,sj->qs", p[:, None] - a, ab) / np.maximum((ab * ab).sum(1), 1e-300), 0, 1)
    cp = a + ab * t[..., None]
    d = np.linalg.norm(cp - p[:, None], axis=2)
    j = np.argmin(d, axis=1)
    return d[np.arange(len(p)), j], j, t[np.arange(len(p)), j]


def test_closest_on_segment_hand_values():
    a = np.array([[0.0, 0, 0], [0, 0, 0], [1, 1, 1]])
    b = np.array([[2.0, 0, 0], [2, 0, 0], [1, 1, 1]])  # the last has zero length
    p = np.array([[1.0, 5, 0], [-3, 1, 0], [4, 4, 4]])
    cp, t = closest_on_segment(p, a, b)
    np.testing.assert_array_equal(t, [0.5, 0.0, 0.0])
    np.testing.assert_array_equal(cp, [[1, 0, 0], [0, 0, 0], [1, 1, 1]])


@pytest.mark.parametrize("seed", [0, 1])
def test_nearest_segment_and_kd_pruned_agree_with_brute_force(seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(300, 3)) * 20
    b = a + rng.normal(size=(300, 3)) * rng.uniform(0.1, 6, (300, 1))
    p = rng.normal(size=(400, 3)) * 25
    d_ref, j_ref, t_ref = _brute(p, a, b)
    j, t = nearest_segment(p, a, b)
    np.testing.assert_array_equal(j, j_ref)
    np.testing.assert_allclose(t, t_ref, rtol=0, atol=1e-12)
    d, cp, s = closest_on_segments(p, a, b, k=2)  # k = 2: most points need the k-growth proof
    np.testing.assert_allclose(d, d_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(cp - p, axis=1), d, rtol=0, atol=1e-12)
    tree = cKDTree(0.5 * (a + b))
    half = float(0.5 * np.linalg.norm(b - a, axis=1).max())
    for x, y in zip(closest_on_segments(p, a, b, tree, half), (d, cp, s)):
        np.testing.assert_array_equal(x, y)


def test_plane_frame_and_loops():
    rng = np.random.default_rng(2)
    n_true = unit(np.array([0.3, -0.2, 1.0]))
    e1 = unit(np.cross(n_true, [1.0, 0.0, 0.0]))
    e2 = np.cross(n_true, e1)
    c = rng.normal(size=(50, 2)) * 10
    o, u, v, n = plane_frame(c[:, :1] * e1 + c[:, 1:] * e2 + [5.0, 6.0, 7.0], ref_normal=-n_true)
    np.testing.assert_allclose(n, -n_true, atol=1e-12)
    np.testing.assert_allclose(o, c.mean(axis=0) @ np.array([e1, e2]) + [5.0, 6.0, 7.0], atol=1e-12)
    np.testing.assert_allclose(np.array([u, v, n]) @ np.array([u, v, n]).T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(np.cross(u, v), n, atol=1e-12)
    sq = np.array([[0.0, 0, 0], [4, 0, 0], [4, 2, 0], [0, 2, 0]])
    assert loop_perimeter(sq, np.arange(4)) == 12.0
    # Uneven sampling does not move the length-weighted centroid.
    dense = np.r_[sq[:1], np.c_[np.linspace(0.1, 3.9, 30), np.zeros(30), np.zeros(30)], sq[1:]]
    np.testing.assert_allclose(loop_centroid(dense, np.arange(len(dense))), [2.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(unit(np.zeros((2, 3))), np.zeros((2, 3)))
