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
    # REG covers only half the CAD: CAD vertices at x=10 are 5 mm from REG.
    cad = grid(3, 3, 10, 10)
    reg = grid(3, 3, 5, 10)
    h = hausdorff(reg, cad)
    assert h.forward == pytest.approx(0.0, abs=1e-12)
    assert h.backward == pytest.approx(5.0)
    assert h.value == pytest.approx(5.0)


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
    assert set(c.scalars()) == {"hausdorff", "strain", "stretch", "qos", "fit"}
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
