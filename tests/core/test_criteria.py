"""Criteria against hand-computed values and known properties."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bofr_core.criteria import (
    evaluate, hausdorff, per_vertex_strain, per_vertex_stretch, qos, robust_fit, strain, stretch,
)
from bofr_core.mesh import Mesh
from bofr_core.proximity import SurfaceQuery, closest_point_on_triangles
from meshes import grid


def unit_triangle():
    return Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))


def test_point_triangle_regions_hand_computed():
    t = unit_triangle()
    a, b, c = (np.repeat(t.vertices[i : i + 1], 6, axis=0) for i in range(3))
    p = np.array([[0.2, 0.2, 3.0], [-1, -1, 0], [2, -0.5, 0], [0.5, -2, 1], [1, 1, 0], [-1, 0.5, 0]])
    expect = np.array([[0.2, 0.2, 0], [0, 0, 0], [1, 0, 0], [0.5, 0, 0], [0.5, 0.5, 0], [0, 0.5, 0]])
    np.testing.assert_allclose(closest_point_on_triangles(p, a, b, c), expect, atol=1e-12)


def test_surface_query_matches_brute_force():
    rng = np.random.default_rng(1)
    m = grid(8, 7, z=lambda x, y: 0.3 * np.sin(x) * np.cos(y))
    pts = rng.uniform([-2, -2, -3], [12, 10, 3], size=(300, 3))
    got = SurfaceQuery(m, k=2).closest(pts)
    f = m.faces
    n = len(f)
    brute = np.full(len(pts), np.inf)
    for i in range(n):
        cp = closest_point_on_triangles(pts, *(np.repeat(m.vertices[f[i, k]][None], len(pts), 0) for k in range(3)))
        brute = np.minimum(brute, np.linalg.norm(cp - pts, axis=1))
    np.testing.assert_allclose(got.distance, brute, atol=1e-12)


def test_hausdorff_self_is_zero_and_is_vertex_to_triangle():
    m = grid()
    assert hausdorff(m, m).value == pytest.approx(0.0, abs=1e-12)
    # A vertex lifted above the middle of the CAD is at its height from the CAD
    # *triangles*, even though the nearest CAD vertex is much farther.
    cad = Mesh(np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [10, 10, 0]]), np.array([[0, 1, 2], [1, 3, 2]]))
    reg = grid(5, 5, 10, 10)
    v = reg.vertices.copy()
    v[12, 2] = 0.7  # the centre vertex (5, 5)
    h = hausdorff(reg, cad, reg_vertices=v)
    assert h.forward == pytest.approx(0.7)
    assert h.reg_to_cad[12] == pytest.approx(0.7)
    assert h.backward == pytest.approx(0.0, abs=1e-12)
    assert h.value == pytest.approx(0.7)


def test_hausdorff_backward_direction_counts():
    # REG 2 mm short of the CAD's right edge (material missing along the
    # part's own edge): CAD vertices at x=10 are 2 mm from REG, and count.
    cad = grid(3, 3, 10, 10)
    reg = grid(3, 3, 8, 10)
    h = hausdorff(reg, cad)
    assert h.forward == pytest.approx(0.0, abs=1e-12)
    assert h.backward == pytest.approx(2.0)
    assert h.value == pytest.approx(2.0)
    assert h.coverage == 1.0 and h.covered is None


def test_hausdorff_leaves_out_the_cad_beyond_a_cut_in_the_scan():
    # REG ends 6 mm short, beyond the band of the part's own edge: an
    # occlusion or an exclusion, not a contour defect. x=5 and x=10 are not covered.
    cad = grid(3, 3, 10, 10)
    h = hausdorff(grid(3, 3, 4, 10), cad)
    assert h.backward == pytest.approx(0.0, abs=1e-12) and h.value == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_array_equal(h.covered, cad.vertices[:, 0] == 0.0)
    area = cad.vertex_areas()
    assert h.coverage == pytest.approx(area[cad.vertices[:, 0] == 0.0].sum() / area.sum())  # 0.25
    old = hausdorff(grid(3, 3, 4, 10), cad, covered_only=False)
    assert old.backward == pytest.approx(6.0) and old.coverage == 1.0


def _cut(mesh, inside):
    """``mesh`` without the vertices ``inside`` (bool, (n,)) and the faces touching them."""
    from bofr_core.isolate import submesh

    return submesh(mesh, ~inside)


def _dented_plate():
    """A 100 x 100 mm CAD and its scan with a 0.3 mm dent around (26, 70), registered exactly elsewhere."""
    cad = grid(51, 51, 100.0, 100.0)
    v = cad.vertices.copy()
    r = np.linalg.norm(v[:, :2] - [26.0, 70.0], axis=1)
    v[:, 2] += 0.3 * np.clip(1.0 - r / 8.0, 0.0, None)
    return cad, Mesh(v, cad.faces)


@pytest.mark.parametrize("centre, radius", [((60.0, 45.0), 15.0), ((50.0, 0.0), 12.0)])
def test_a_scan_with_a_hole_cut_out_gives_the_hausdorff_of_the_rest(centre, radius):
    # An occluded patch inside the part, and one cutting its outer edge.
    cad, scan = _dented_plate()
    reg = _cut(scan, np.linalg.norm(scan.vertices[:, :2] - centre, axis=1) < radius)
    h = hausdorff(reg, cad)
    assert h.value == pytest.approx(0.3, abs=1e-9)  # the dent, not the hole
    assert hausdorff(reg, cad, covered_only=False).value > 0.5 * radius  # the paper's Eq. 2 measured the hole
    hole = np.pi * radius**2 * (1.0 if centre[1] > 0 else 0.5) / 100.0**2
    assert h.coverage == pytest.approx(1.0 - hole, abs=0.02)
    c = evaluate(reg, reg.vertices, cad)
    assert c.hausdorff == h.value and c.coverage == h.coverage
    assert c.fit == robust_fit(h.reg_to_cad, h.cad_to_reg[h.covered])
    assert c.scalars()["coverage"] == h.coverage


def test_full_coverage_gives_the_old_value_exactly():
    # Noise, a dent and the right edge 1 mm short (a contour defect): every
    # boundary edge is the part's own, every CAD vertex covered.
    cad, scan = _dented_plate()
    rng = np.random.default_rng(3)
    v = scan.vertices.copy()
    v[:, 2] += rng.normal(0.0, 0.01, len(v))
    v[:, 0] *= 0.99
    reg = Mesh(v, scan.faces)
    new, old = hausdorff(reg, cad), hausdorff(reg, cad, covered_only=False)
    assert new.coverage == 1.0 and new.covered is None
    assert (new.value, new.forward, new.backward) == (old.value, old.forward, old.backward)
    assert new.backward == pytest.approx(1.0, abs=0.05)
    np.testing.assert_array_equal(new.cad_to_reg, old.cad_to_reg)
    c = evaluate(reg, reg.vertices, cad)
    assert c.fit == robust_fit(old.reg_to_cad, old.cad_to_reg) and c.coverage == 1.0


def test_rigid_motion_has_zero_strain_and_stretch():
    m = grid(z=lambda x, y: 0.1 * x * y)
    r = Rotation.from_euler("xyz", [30, -50, 110], degrees=True).as_matrix()
    moved = m.vertices @ r.T + [5.0, -3.0, 40.0]
    assert strain(m, m.vertices, moved) == pytest.approx(0.0, abs=1e-12)
    assert stretch(m, m.vertices, moved) == pytest.approx(0.0, abs=1e-12)


def test_uniform_scale_gives_strain_one_percent_everywhere():
    m = grid()
    moved = m.vertices * 1.01
    np.testing.assert_allclose(per_vertex_strain(m, m.vertices, moved), 0.01, rtol=1e-9)
    n = m.n_vertices
    assert strain(m, m.vertices, moved) == pytest.approx(0.01 * np.sqrt(n / (n - 1)), rel=1e-9)


def test_strain_and_stretch_hand_computed_on_one_triangle():
    t = unit_triangle()
    moved = t.vertices.copy()
    moved[1, 0] = 1.5  # edge 0-1 from 1 to 1.5; edge 1-2 from sqrt2 to sqrt(1.5^2+1)
    e12 = np.sqrt(1.5**2 + 1)
    s = per_vertex_strain(t, t.vertices, moved)
    np.testing.assert_allclose(s, [0.5, 0.5, (e12 - np.sqrt(2)) / np.sqrt(2)])
    st = per_vertex_stretch(t, t.vertices, moved)
    np.testing.assert_allclose(st, [0.5 / 2, (0.5 + e12 - np.sqrt(2)) / 2, (e12 - np.sqrt(2)) / 2])
    assert strain(t, t.vertices, moved) == pytest.approx(np.sqrt(np.sum(s**2) / 2))


def test_qos_counts_vertices_beyond_noise():
    d = np.array([0.0, 0.01, 0.024, 0.026, 0.5])
    assert qos(d) == pytest.approx(40.0)
    assert qos(d, threshold=1.0) == pytest.approx(0.0)


def test_evaluate_bundles_every_criterion():
    cad = grid()
    v = cad.vertices.copy()
    v[:, 2] += 0.1
    c = evaluate(cad, v, cad)
    assert c.hausdorff == pytest.approx(0.1)
    assert c.qos == pytest.approx(100.0)
    assert c.strain == pytest.approx(0.0, abs=1e-12)
    assert c.reg_to_cad.shape == (cad.n_vertices,)
    assert set(c.scalars()) == {"hausdorff", "strain", "stretch", "qos", "fit", "coverage"}
    assert c.fit == pytest.approx(0.1)  # every two-way distance is 0.1: no outlier, RMS 0.1


def test_robust_fit_leaves_out_the_defects_and_hausdorff_does_not():
    rng = np.random.default_rng(0)
    cad = grid(41, 41)
    v = cad.vertices.copy()
    v[:, 2] += rng.normal(0.0, 0.01, len(v))  # noise, sigma 10 um
    dent = np.linalg.norm(cad.vertices[:, :2] - cad.vertices[:, :2].mean(axis=0), axis=1) < 0.12 * np.ptp(
        cad.vertices[:, 0])
    v[dent, 2] += 0.4  # a 0.4 mm dent on ~4 % of the vertices
    c = evaluate(cad, v, cad)
    assert c.hausdorff > 0.4
    # Without the dent the RMS of |N(0, 0.01)| is 0.01; the dent would make it ~0.08.
    assert 0.008 < c.fit < 0.012
    rms_all = float(np.sqrt(np.mean(np.r_[c.reg_to_cad, hausdorff(cad, cad, reg_vertices=v).cad_to_reg] ** 2)))
    assert rms_all > 5 * c.fit
    assert robust_fit(np.zeros(0), np.zeros(0)) != robust_fit(np.zeros(0), np.zeros(0))  # NaN when empty


def test_a_poor_registration_does_not_turn_the_parts_own_edge_into_a_cut():
    # In the search, a poor evaluation may pull the part's edge 8 mm in (beyond
    # the band): the scan as aligned shows it along the CAD's edge, so the CAD
    # stays covered and the value is Eq. 2's, as before coverage.
    from bofr_core.measure.coverage import scan_edges

    cad, scan = _dented_plate()
    v = scan.vertices.copy()
    v[:, 0] *= 0.92
    assert not scan_edges(scan, cad, vertices=v).part.all()  # the registered positions alone: a cut
    c = evaluate(scan, v, cad)
    old = hausdorff(scan, cad, reg_vertices=v, covered_only=False)
    assert c.coverage == 1.0 and c.cad_covered is None
    assert c.hausdorff == old.value == pytest.approx(8.0)
    # The same registered scan measured on its own (no rest shape): the edge is a cut.
    assert hausdorff(Mesh(v, scan.faces), cad).coverage < 1.0
