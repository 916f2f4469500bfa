"""Exact closest points: kernel against exact rational arithmetic, queries against brute force."""
import tracemalloc
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bofr_core.errors import InputError
from bofr_core.mesh import Mesh
from bofr_core.proximity import SurfaceQuery, _frames, _kernel, closest_point_on_triangles
from meshes import grid


# ----------------------------------------------------------------------------- references
def exact_closest(p, a, b, c):
    """Closest point of triangle abc to p and its squared distance, in exact rationals.

    Inside the projection of a non-degenerate triangle: the projection (2x2
    Gram system); otherwise the nearest of the three clamped edge projections
    (which is also the answer for segments and points).
    """
    p, a, b, c = ([Fraction(float(x)) for x in v] for v in (p, a, b, c))

    def sub(u, v):
        return [x - y for x, y in zip(u, v)]

    def dot(u, v):
        return sum(x * y for x, y in zip(u, v))

    def along(u, d, t):
        return [x + t * y for x, y in zip(u, d)]

    def segment(u, v):
        d = sub(v, u)
        dd = dot(d, d)
        if dd == 0:
            return u
        return along(u, d, min(max(dot(sub(p, u), d) / dd, Fraction(0)), Fraction(1)))

    ab, ac, ap = sub(b, a), sub(c, a), sub(p, a)
    g11, g12, g22 = dot(ab, ab), dot(ab, ac), dot(ac, ac)
    det = g11 * g22 - g12 * g12
    if det != 0:
        r1, r2 = dot(ap, ab), dot(ap, ac)
        v = (g22 * r1 - g12 * r2) / det
        w = (g11 * r2 - g12 * r1) / det
        if v >= 0 and w >= 0 and v + w <= 1:
            q = along(along(a, ab, v), ac, w)
            return q, dot(sub(p, q), sub(p, q))
    best = min((segment(a, b), segment(b, c), segment(c, a)), key=lambda q: dot(sub(p, q), sub(p, q)))
    return best, dot(sub(p, best), sub(p, best))


def brute_force(points, mesh):
    """Distance to every triangle, minimum per point (same kernel, no search)."""
    f = mesh.faces
    best = np.full(len(points), np.inf)
    for i in range(len(f)):
        abc = (np.repeat(mesh.vertices[f[i, k]][None], len(points), 0) for k in range(3))
        cp = closest_point_on_triangles(points, *abc)
        best = np.minimum(best, np.linalg.norm(cp - points, axis=1))
    return best


def soup(rng, n_small=60, n_big=4, n_sliver=8, n_degenerate=6, small=1.0, big=40.0):
    """A triangle soup of mixed sizes over a 60 x 60 mm patch: small, big, slivers, degenerate."""
    tris = []
    centres = rng.uniform([0, 0, -1], [60, 60, 1], size=(n_small, 3))
    tris += [c + rng.normal(scale=small, size=(3, 3)) for c in centres]
    centres = rng.uniform([0, 0, -1], [60, 60, 1], size=(n_big, 3))
    tris += [c + rng.normal(scale=big, size=(3, 3)) * [1, 1, 0.05] for c in centres]
    for _ in range(n_sliver):  # long and thin: third vertex a hair off the long edge
        a = rng.uniform([0, 0, -1], [60, 60, 1])
        d = rng.normal(size=3) * rng.uniform(5, 40)
        off = rng.normal(size=3) * 10.0 ** rng.uniform(-9, -3)
        tris.append(np.array([a, a + d, a + rng.uniform(0.1, 0.9) * d + off]))
    for i in range(n_degenerate):  # collinear, two coincident corners, all coincident
        a = rng.uniform([0, 0, -1], [60, 60, 1])
        d = rng.normal(size=3) * 5
        tris.append(np.array([a, a + d, a + 2.5 * d]) if i % 3 == 0 else
                    np.array([a, a, a + d]) if i % 3 == 1 else np.array([a, a, a]))
    v = np.concatenate(tris)
    return Mesh(v, np.arange(len(v)).reshape(-1, 3))


def near_and_far(rng, mesh, n_near, n_far):
    """Points on/near random triangles (including exact corners), plus far points."""
    f = mesh.faces[rng.integers(0, mesh.n_faces, n_near)]
    w = rng.dirichlet([1, 1, 1], n_near)
    p = np.einsum("ik,ikj->ij", w, mesh.vertices[f]) + rng.normal(scale=0.05, size=(n_near, 3))
    p[: n_near // 10] = mesh.vertices[f[: n_near // 10, 0]]  # exactly on corners
    far = rng.uniform(-200, 260, size=(n_far, 3))
    return np.concatenate([p, far])


# ----------------------------------------------------------------------------- kernel
def test_kernel_matches_exact_rationals_on_random_slivers_and_degenerates():
    rng = np.random.default_rng(7)
    cases = []
    for i in range(240):
        a = rng.uniform(-50, 50, 3)
        kind = i % 6
        if kind == 0:  # ordinary
            b, c = a + rng.normal(size=3) * 10, a + rng.normal(size=3) * 10
        elif kind == 1:  # sliver: height 1e-12 .. 1e-3 of the length
            d = rng.normal(size=3) * 20
            b, c = a + d, a + rng.uniform(-0.2, 1.2) * d + rng.normal(size=3) * 10.0 ** rng.uniform(-11, -2)
        elif kind == 2:  # exactly collinear (c = a + 2 (b - a) is exact in binary)
            b = a + rng.normal(size=3) * 5
            c = a + 2.0 * (b - a)
        elif kind == 3:  # two coincident corners
            b, c = a.copy(), a + rng.normal(size=3) * 5
        elif kind == 4:  # a point
            b, c = a.copy(), a.copy()
        else:  # needle: one very short edge
            b, c = a + rng.normal(size=3) * 1e-7, a + rng.normal(size=3) * 30
        scale = np.linalg.norm(b - a) + np.linalg.norm(c - a) + 1.0
        for p in (a + rng.normal(size=3) * scale, (a + b + c) / 3 + rng.normal(size=3) * 1e-3,
                  b + rng.normal(size=3) * 1e-6 * scale, a + rng.normal(size=3) * 100 * scale):
            cases.append((p, a, b, c))
    p, a, b, c = (np.array(x) for x in zip(*cases))
    got = closest_point_on_triangles(p, a, b, c)
    dist = _kernel(p[:, 0], p[:, 1], p[:, 2], _frames(a, b, c))[0]  # what SurfaceQuery reports
    for i in range(len(p)):
        q, d2 = exact_closest(p[i], a[i], b[i], c[i])
        d_exact = float(d2) ** 0.5
        # A few ulps of the coordinates (measured: at most 6e-16 of this scale).
        tol = 1e-14 * (1.0 + np.abs(p[i]).max() + np.abs(a[i]).max() + d_exact)
        assert abs(dist[i] - d_exact) <= tol, i
        assert abs(np.linalg.norm(got[i] - p[i]) - d_exact) <= tol, i
        assert np.abs(got[i] - np.array([float(x) for x in q])).max() <= tol, i


def test_kernel_regions_hand_computed():
    a, b, c = (np.repeat(np.array([v]), 7, axis=0) for v in ([0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0]))
    p = np.array([[0.2, 0.2, 3.0], [-1, -1, 0], [2, -0.5, 0], [0.5, -2, 1], [1, 1, 0], [-1, 0.5, 0], [0, 3, 0]])
    expect = np.array([[0.2, 0.2, 0], [0, 0, 0], [1, 0, 0], [0.5, 0, 0], [0.5, 0.5, 0], [0, 0.5, 0], [0, 1, 0]])
    np.testing.assert_allclose(closest_point_on_triangles(p, a, b, c), expect, atol=1e-15)
    # Degenerate: a segment from (0,0,0) to (2,0,0) given as a collinear triangle, and a point.
    seg = [np.array([[0.0, 0, 0]]), np.array([[2.0, 0, 0]]), np.array([[1.0, 0, 0]])]
    np.testing.assert_allclose(closest_point_on_triangles(np.array([[3.0, 1, 0]]), *seg), [[2, 0, 0]], atol=1e-15)
    np.testing.assert_allclose(closest_point_on_triangles(np.array([[0.5, 1, 1]]), *seg), [[0.5, 0, 0]], atol=1e-15)
    pt = [np.array([[1.0, 2, 3]])] * 3
    np.testing.assert_array_equal(closest_point_on_triangles(np.array([[5.0, 5, 5]]), *pt), [[1, 2, 3]])


def test_kernel_rows_are_independent_bit_for_bit():
    rng = np.random.default_rng(3)
    p, a, b, c = (rng.normal(size=(500, 3)) * 30 for _ in range(4))
    whole = closest_point_on_triangles(p, a, b, c)
    rows = np.concatenate([closest_point_on_triangles(p[i:i + 7], a[i:i + 7], b[i:i + 7], c[i:i + 7])
                           for i in range(0, 500, 7)])
    np.testing.assert_array_equal(whole, rows)


# ----------------------------------------------------------------------------- queries
@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), n_small=st.integers(1, 120), n_big=st.integers(0, 6),
       n_sliver=st.integers(0, 10), n_degenerate=st.integers(0, 6), small=st.floats(0.05, 3.0))
def test_query_matches_brute_force_on_mixed_soups(seed, n_small, n_big, n_sliver, n_degenerate, small):
    rng = np.random.default_rng(seed)
    mesh = soup(rng, n_small, n_big, n_sliver, n_degenerate, small=small)
    pts = near_and_far(rng, mesh, 150, 30)
    q = SurfaceQuery(mesh, k=int(rng.integers(1, 9)))
    got = q.closest(pts)
    np.testing.assert_allclose(got.distance, brute_force(pts, mesh), rtol=0, atol=1e-12)
    # The reported face holds the reported point, bit for bit as the kernel computes it.
    f = mesh.faces[got.faces]
    cp = closest_point_on_triangles(pts, *(mesh.vertices[f[:, k]] for k in range(3)))
    np.testing.assert_array_equal(cp, got.points)
    np.testing.assert_allclose(np.linalg.norm(got.points - pts, axis=1), got.distance, rtol=1e-12, atol=1e-12)


def test_query_matches_brute_force_on_a_graded_surface_with_far_points():
    """A smooth surface with triangles from 0.1 to 20 mm (several radius buckets) and points up to 1 m away."""
    rng = np.random.default_rng(11)
    xs = np.r_[np.linspace(0, 1, 11), np.geomspace(1.2, 100, 12)]
    x, y = np.meshgrid(xs, xs, indexing="ij")
    n = len(xs)
    v = np.c_[x.ravel(), y.ravel(), 2 * np.sin(x.ravel() / 15) * np.cos(y.ravel() / 20)]
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
            f += [[a, b, c], [a, c, d]]
    mesh = Mesh(v, np.array(f))
    q = SurfaceQuery(mesh)
    assert len(q._buckets) >= 3  # the bucketed path is what this test exercises
    pts = np.concatenate([near_and_far(rng, mesh, 300, 0), rng.uniform(-1000, 1000, size=(40, 3)),
                          rng.uniform([0, 0, -3], [100, 100, 3], size=(100, 3))])
    got = q.closest(pts)
    np.testing.assert_allclose(got.distance, brute_force(pts, mesh), rtol=0, atol=1e-12)


def test_query_on_a_grid_with_ties_and_points_on_edges_and_vertices():
    m = grid(8, 7, z=lambda x, y: 0.3 * np.sin(x) * np.cos(y))
    rng = np.random.default_rng(1)
    pts = np.concatenate([rng.uniform([-2, -2, -3], [12, 10, 3], size=(300, 3)), m.vertices,
                          0.5 * (m.vertices[m.faces[:, 0]] + m.vertices[m.faces[:, 1]])])
    got = SurfaceQuery(m, k=2).closest(pts)
    np.testing.assert_allclose(got.distance, brute_force(pts, m), atol=1e-12)
    assert np.all(got.distance[300:] <= 1e-12)


def test_single_triangle_and_all_degenerate_meshes():
    one = Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    got = SurfaceQuery(one).closest(np.array([[0.2, 0.2, 3.0], [5, 5, 5]]))
    np.testing.assert_allclose(got.distance, [3.0, np.linalg.norm([4.5, 4.5, 5])], atol=1e-12)
    np.testing.assert_array_equal(got.faces, [0, 0])
    rng = np.random.default_rng(5)
    pts = rng.uniform(-5, 5, size=(50, 3))
    a = rng.uniform(-3, 3, size=(20, 3))
    points_only = Mesh(np.repeat(a, 3, axis=0), np.arange(60).reshape(-1, 3))
    got = SurfaceQuery(points_only).closest(pts)
    np.testing.assert_allclose(got.distance, np.min(np.linalg.norm(pts[:, None] - a[None], axis=2), axis=1),
                               atol=1e-12)
    d = rng.normal(size=(20, 3))
    segments = Mesh(np.stack([a, a + d, a + 0.5 * d], axis=1).reshape(-1, 3), np.arange(60).reshape(-1, 3))
    np.testing.assert_allclose(SurfaceQuery(segments).closest(pts).distance, brute_force(pts, segments), atol=1e-12)


def test_answers_depend_only_on_the_point():
    rng = np.random.default_rng(2)
    mesh = soup(rng, 200, 5, 10, 4)
    pts = near_and_far(rng, mesh, 20000, 500)  # several blocks
    q = SurfaceQuery(mesh)
    full = q.closest(pts)
    again = SurfaceQuery(mesh).closest(pts)
    for x, y in ((full.distance, again.distance), (full.points, again.points), (full.faces, again.faces)):
        np.testing.assert_array_equal(x, y)
    perm = rng.permutation(len(pts))
    shuffled = q.closest(pts[perm])
    np.testing.assert_array_equal(shuffled.distance, full.distance[perm])
    np.testing.assert_array_equal(shuffled.points, full.points[perm])
    part = q.closest(pts[:37])
    np.testing.assert_array_equal(part.points, full.points[:37])
    np.testing.assert_array_equal(part.faces, full.faces[:37])


def test_first_pass_k_changes_speed_only():
    rng = np.random.default_rng(4)
    mesh = soup(rng, 150, 3, 5, 2)
    pts = near_and_far(rng, mesh, 400, 100)
    pts[:100] += rng.normal(scale=5.0, size=(100, 3))  # millimetres off, as a sagging scan
    ref = SurfaceQuery(mesh).closest(pts).distance
    for k in (1, 16, 10_000):
        q = SurfaceQuery(mesh)
        q.k = min(k, mesh.n_faces)  # bofr_core.align raises k on a shallow copy
        np.testing.assert_allclose(q.closest(pts).distance, ref, atol=1e-12)


def test_signed_distance_sign_and_vertices_override():
    m = grid(6, 5)  # z = 0, normals +z
    q = SurfaceQuery(m)
    s, cp = q.signed_distance(np.array([[3.0, 3.0, 0.5], [3.0, 3.0, -0.25]]))
    np.testing.assert_allclose(s, [0.5, -0.25], atol=1e-12)
    lifted = SurfaceQuery(m, vertices=m.vertices + [0, 0, 2.0])
    np.testing.assert_allclose(lifted.closest(np.array([[3.0, 3.0, 0.5]])).distance, [1.5], atol=1e-12)
    np.testing.assert_allclose(lifted.face_normals, m.face_normals())


def test_empty_query_and_invalid_input():
    q = SurfaceQuery(grid())
    got = q.closest(np.zeros((0, 3)))
    assert got.distance.shape == (0,) and got.points.shape == (0, 3) and got.faces.shape == (0,)
    with pytest.raises(InputError, match="points must be finite"):
        q.closest(np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(InputError, match="mesh empty has no triangles"):
        SurfaceQuery(Mesh(np.zeros((3, 3)), np.zeros((0, 3), dtype=np.int64), "empty"))
    bad = grid()
    bad.vertices[0, 0] = np.inf
    with pytest.raises(InputError, match="non-finite vertex coordinates"):
        SurfaceQuery(bad)


def test_large_query_memory_stays_bounded():
    """60k points: the old all-at-once candidate matrices needed ~0.5 GB; blocks keep it small."""
    rng = np.random.default_rng(9)
    m = grid(30, 30, 100.0, 100.0, z=lambda x, y: np.sin(x / 10) * np.cos(y / 7))
    q = SurfaceQuery(m)
    pts = np.c_[rng.uniform(0, 100, size=(60000, 2)), rng.normal(scale=0.05, size=60000)]
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    tracemalloc.reset_peak()
    got = q.closest(pts)
    peak = tracemalloc.get_traced_memory()[1] - base
    tracemalloc.stop()
    out = got.distance.nbytes + got.points.nbytes + got.faces.nbytes
    assert peak - out < 60e6, peak
    sample = rng.choice(len(pts), 500, replace=False)
    np.testing.assert_allclose(got.distance[sample], brute_force(pts[sample], m), atol=1e-12)
