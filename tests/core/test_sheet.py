"""Thin-sheet registrar on a small bent panel with known truth.

The panel (240 x 160 mm, one hole) is meshed with Triangle: the scan densely
(~2 vertices / cm^2), the CAD coarsely (~0.6 / cm^2) and independently. The
manufactured part has the hole moved 0.5 mm in x and a 0.4 mm cos^2 bump, and
12.8 um of normal noise; the free-state scan is that part bent isometrically
along x (a unit-speed curve whose curvature goes from 0 at the free ends up to
~1.5e-3 / mm, like the paper-sized cases: ~9 mm of sag on this small panel)
with the bump and
noise riding along the bent normal, then rigidly placed on the CAD by the
best rigid fit to the truth (as a pre-alignment would).
"""
from __future__ import annotations

import pickle

import numpy as np
import pytest
import triangle

from bofr_core.errors import Cancelled, InputError, NotPreparedError
from bofr_core.mesh import Mesh
from bofr_core.progress import CancelToken
from bofr_core.proximity import SurfaceQuery
from bofr_core.registration.base import Parameter, Registrar
from bofr_core.registration._sheet_terms import _dihedral, _local_quadratic_smoother, _polar_2
from bofr_core.registration.sheet import BOUNDARY, STIFFNESS, SheetRegistrar

W, H = 240.0, 160.0
HOLE_C, HOLE_R = np.array([80.0, 90.0]), 10.0
SHIFT = np.array([0.5, 0.0])
BUMP_C, BUMP_R, BUMP_H = np.array([205.0, 70.0]), 25.0, 0.4
SIGMA = 0.0128


def _mesh_panel(hole_c: np.ndarray, max_area: float) -> Mesh:
    """Rectangle with one circular hole, boundary spacing ~ the interior edge length."""
    h = np.sqrt(4.0 * max_area / np.sqrt(3.0))
    per = [np.linspace(0, 1, max(int(np.ceil(L / h)), 2), endpoint=False) for L in (W, H, W, H)]
    c = np.array([[0, 0], [W, 0], [W, H], [0, H]], float)
    outer = np.vstack([c[k] + t[:, None] * (c[(k + 1) % 4] - c[k]) for k, t in enumerate(per)])
    nh = max(int(np.ceil(2 * np.pi * HOLE_R / h)), 24)
    a = np.linspace(0, 2 * np.pi, nh, endpoint=False)
    hole = hole_c + HOLE_R * np.c_[np.cos(a), np.sin(a)]
    no = len(outer)
    seg = np.vstack([np.c_[np.arange(no), (np.arange(no) + 1) % no],
                     no + np.c_[np.arange(nh), (np.arange(nh) + 1) % nh]])
    t = triangle.triangulate(dict(vertices=np.vstack([outer, hole]), segments=seg, holes=[hole_c]),
                             f"pq30a{max_area}Y")
    v = t["vertices"]
    return Mesh(np.c_[v, np.zeros(len(v))], t["triangles"])


def _bend(p: np.ndarray, sag_scale: float = 1.0) -> np.ndarray:
    """Isometric bending along x: (x, y, z) -> C(x) + y e_y + z N(x), C unit speed."""
    s = np.linspace(-5.0, W + 5.0, 20001)
    # Zero at the (moment-free) ends, like a panel sagging between two supports.
    u = np.clip(s / W, 0.0, 1.0)
    kappa = sag_scale * 1.9e-3 * np.sin(np.pi * u) * (1.0 + 0.4 * np.cos(2 * np.pi * u))
    ds = s[1] - s[0]
    theta = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    theta -= np.interp(W / 2, s, theta)
    X = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(theta[1:]) + np.cos(theta[:-1])) * ds)])
    Z = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(theta[1:]) + np.sin(theta[:-1])) * ds)])
    th = np.interp(p[:, 0], s, theta)
    x = np.interp(p[:, 0], s, X) - p[:, 2] * np.sin(th)
    z = np.interp(p[:, 0], s, Z) + p[:, 2] * np.cos(th)
    return np.c_[x, p[:, 1], z]


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """src rigidly moved onto dst (least squares)."""
    cs, cd = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    return (src - cs) @ (Vt.T @ D @ U.T).T + cd


def _circle_centre(pts: np.ndarray) -> np.ndarray:
    A = np.c_[2 * pts[:, 0], 2 * pts[:, 1], np.ones(len(pts))]
    return np.linalg.lstsq(A, (pts[:, :2] ** 2).sum(1), rcond=None)[0][:2]


class Panel:
    def __init__(self, sag_scale: float = 1.0) -> None:
        self.cad = _mesh_panel(HOLE_C, 100.0)
        man = _mesh_panel(HOLE_C + SHIFT, 22.0)
        v = man.vertices.copy()
        r = np.linalg.norm(v[:, :2] - BUMP_C, axis=1)
        v[:, 2] = np.where(r < BUMP_R, BUMP_H * np.cos(np.pi * r / (2 * BUMP_R)) ** 2, 0.0)
        v[:, 2] += np.random.default_rng(0).normal(0.0, SIGMA, len(v))
        self.truth = v
        bent = _bend(v, sag_scale)
        self.scan = Mesh(_kabsch(bent, v), man.faces, "scan")
        self.cq = SurfaceQuery(self.cad)
        loops = self.scan.boundary_loops
        self.hole = loops[1]
        self.bump = np.where(r < 0.5 * BUMP_R)[0]
        self.peak = int(np.argmin(r))
        self.away = (r > 1.5 * BUMP_R) & (np.linalg.norm(v[:, :2] - HOLE_C, axis=1) > HOLE_R + 8)


@pytest.fixture(scope="module")
def panel() -> Panel:
    return Panel()


@pytest.fixture(scope="module")
def registrar(panel: Panel) -> SheetRegistrar:
    reg = SheetRegistrar()
    reg.prepare(panel.scan, panel.cad, panel.cq)
    return reg


DEFAULT = {"stiffness": STIFFNESS.initial, "boundary": BOUNDARY.initial}


@pytest.fixture(scope="module")
def cold(registrar: SheetRegistrar):
    return registrar.register(DEFAULT)


def test_protocol_and_parameters() -> None:
    reg = SheetRegistrar()
    assert isinstance(reg, Registrar)
    assert reg.name == "sheet"
    assert [p.name for p in reg.parameters] == ["stiffness", "boundary"]
    for p in reg.parameters:
        assert isinstance(p, Parameter) and p.log and p.lower < p.initial < p.upper
    # A bad parameter definition is an input error (also a ValueError).
    for bad in (dict(lower=2.0, upper=1.0, initial=1.5), dict(lower=0.0, upper=1.0, initial=0.5),
                dict(lower=1.0, upper=2.0, initial=3.0)):
        with pytest.raises(InputError, match="parameter x"):
            Parameter("x", log=True, **bad)


def test_polar_and_dihedral_helpers() -> None:
    rng = np.random.default_rng(3)
    F = rng.normal(size=(50, 3, 2))
    R, S = _polar_2(F)
    np.testing.assert_allclose(np.einsum("mij,mjk->mik", R, S), F, atol=1e-12)
    np.testing.assert_allclose(np.einsum("mji,mjk->mik", R, R), np.broadcast_to(np.eye(2), (50, 2, 2)), atol=1e-12)
    assert np.all(np.linalg.eigvalsh(S) > 0)
    x = rng.normal(size=(4, 3))
    flaps = np.array([[0, 1, 2, 3]])
    th, g = _dihedral(x, flaps)
    fd = np.zeros(12)
    for k in range(12):
        xp, xm = x.copy().ravel(), x.copy().ravel()
        xp[k] += 1e-6
        xm[k] -= 1e-6
        fd[k] = (_dihedral(xp.reshape(4, 3), flaps)[0] - _dihedral(xm.reshape(4, 3), flaps)[0])[0] / 2e-6
    np.testing.assert_allclose(g[0], fd, atol=1e-7)


def test_local_quadratic_smoother() -> None:
    """Quadratic fields are reproduced exactly, up to the free edges; noise is averaged away."""
    rng = np.random.default_rng(5)
    m = _mesh_panel(HOLE_C, 30.0)
    p = m.vertices
    k = _local_quadratic_smoother(p, np.tile([0.0, 0.0, 1.0], (len(p), 1)), 40.0)
    assert k.shape == (len(p), len(p))
    x, y = p[:, 0], p[:, 1]
    q = 0.3 - 0.01 * x + 0.02 * y + 1e-4 * x * x - 2e-4 * x * y + 5e-5 * y * y
    np.testing.assert_allclose(k @ q, q, rtol=0.0, atol=1e-7)
    noise = rng.normal(0.0, 1.0, len(p))
    assert np.std(k @ noise) < 0.4
    # a bump narrower than the window is mostly not "smooth"
    bump = np.where(np.hypot(x - 150, y - 80) < 12, np.cos(np.pi * np.hypot(x - 150, y - 80) / 24) ** 2, 0.0)
    assert (k @ bump).max() < 0.5


def test_smoother_pattern_and_blocks() -> None:
    """Every pair within the radius (exact ties on a grid included), the same values whatever the blocks."""
    from scipy.spatial import cKDTree

    g = np.stack(np.meshgrid(np.arange(30.0), np.arange(20.0)), -1).reshape(-1, 2) * 3.0
    p = np.c_[g, 1e-3 * (g[:, 0] - 40.0) ** 2]  # a gentle bend: tangent planes differ
    nrm = np.c_[-2e-3 * (g[:, 0] - 40.0), np.zeros(len(g)), np.ones(len(g))]
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    tree = cKDTree(p)
    ref = tree.sparse_distance_matrix(tree, 9.0, output_type="coo_matrix").tocsr()
    ref.sort_indices()
    k = _local_quadratic_smoother(p, nrm, 9.0)
    assert np.array_equal(k.indptr, ref.indptr) and np.array_equal(k.indices, ref.indices)
    for chunk in (1 << 20, 97):
        assert k.data.tobytes() == _local_quadratic_smoother(p, nrm, 9.0, chunk=chunk).data.tobytes()


def test_energy_dot_is_independent_of_blas_threads() -> None:
    """The energies' dot products do not use (threaded) BLAS: the same bits under any thread limit."""
    from threadpoolctl import threadpool_limits

    from bofr_core.registration._sheet_terms import _dot

    rng = np.random.default_rng(3)
    a, b = rng.normal(size=30_000), rng.normal(size=30_000)  # OpenBLAS threads np.dot over 10,000
    free = _dot(a, b)
    with threadpool_limits(1):
        one = _dot(a, b)
    assert free == one and isinstance(free, float)
    assert abs(free - float(np.dot(a, b))) < 1e-10 * np.sqrt(len(a))


def test_vertex_order_is_superlu_minimum_degree(registrar: SheetRegistrar) -> None:
    """The order from the incomplete factorisation is the complete one's (SuperLU orders first)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla

    from bofr_core.registration._sheet_model import _vertex_order

    model = registrar._model
    mesh, flaps, n = model.scan, model.flaps, model.scan.n_vertices
    kl = sp.coo_matrix((np.ones(2 * len(flaps)), (np.r_[flaps[:, 2], flaps[:, 3]], np.r_[flaps[:, 3], flaps[:, 2]])),
                       shape=(n, n))
    A = (mesh.adjacency + kl + sp.identity(n, format="csr")).tocsc()
    A.data[:] = 1.0
    A = A + sp.identity(n, format="csc") * 8.0
    lu = sla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
    order = _vertex_order(mesh, flaps)
    assert np.array_equal(order, np.asarray(lu.perm_c, dtype=np.int64).argsort())
    assert not np.array_equal(order, np.arange(n))


def test_factor_with_a_work_array(panel: Panel, registrar: SheetRegistrar) -> None:
    """factor() assembles in the caller's work array the matrix it assembles alone, bit for bit."""
    model = registrar._model
    st = model.state(panel.scan.vertices.copy(), None, None)
    fx = registrar._fixed(st, STIFFNESS.initial, BOUNDARY.initial)
    g = model.gradient(st, fx)
    work = np.full(len(model.pat_inv), np.nan)
    a = model.step(model.factor(st, fx, 0.1), g)
    b = model.step(model.factor(st, fx, 0.1, work), g)
    assert a.tobytes() == b.tobytes()
    assert np.all(np.isfinite(work))


def test_stays_at_rest_at_the_truth(panel: Panel, registrar: SheetRegistrar) -> None:
    out = registrar.register(DEFAULT, initial=panel.truth)
    move = out.vertices - panel.truth
    inplane = np.linalg.norm(move[:, :2], axis=1)
    # The truth is (up to noise) a stationary point: nothing slides in the plane.
    assert np.sqrt(np.mean(inplane**2)) < 0.020
    assert inplane.max() < 0.060
    assert out.converged


def test_converges_from_the_bent_state(panel: Panel, cold) -> None:
    d0 = panel.cq.closest(panel.scan.vertices).distance
    assert np.percentile(d0, 95) > 3.0  # it really starts bent (mm)
    d = panel.cq.closest(cold.vertices).distance
    assert cold.converged
    assert np.percentile(d, 95) < 0.1
    assert np.percentile(d[panel.away], 95) < 0.040  # fitted to the noise away from the defects
    err = np.linalg.norm(cold.vertices - panel.truth, axis=1)
    assert np.percentile(err[panel.away], 95) < 0.015  # measured ~7 um (23 um with a rest-shape bending target)
    # The free edges too: the smooth bend costs no bending there either (measured ~11 um, 34 um before).
    edge = np.zeros(len(err), bool)
    edge[np.concatenate(panel.scan.boundary_loops)] = True
    off = panel.cq.signed_distance(cold.vertices)[0] - panel.truth[:, 2]
    assert np.percentile(np.abs(off[edge & panel.away]), 95) < 0.020
    info = cold.info
    assert info["iterations"] == cold.iterations and info["surface_distance_mm"]["p95"] < 0.1
    assert set(info["energy"]) >= {"total", "membrane", "surface", "boundary"}


def test_keeps_the_shifted_hole(panel: Panel, cold) -> None:
    got = _circle_centre(cold.vertices[panel.hole])
    true = _circle_centre(panel.truth[panel.hole])
    assert np.linalg.norm(true - (HOLE_C + SHIFT)) < 0.01  # the fit itself is exact here
    # measured shift within 100 um of the planted 0.5 mm (measured ~15 um)
    assert np.linalg.norm((got - HOLE_C) - SHIFT) < 0.100


def test_keeps_the_bump(panel: Panel, cold) -> None:
    h_peak = panel.cq.signed_distance(cold.vertices[[panel.peak]])[0][0]
    true_peak = panel.truth[panel.peak, 2]
    # Bent at ~1e-3 / mm, the bump's own metric changes by ~4e-4 (it rides the
    # bent normal), which the membrane resists by flattening it a little: at
    # the default stiffness it keeps ~86 % of the bump here (~75 % at the top
    # of the stiffness range; 68 % when each vertex's own residual set its
    # robust weight). Ask for 75 %.
    assert h_peak > 0.75 * true_peak
    h = panel.cq.signed_distance(cold.vertices[panel.bump])[0]
    assert np.max(np.abs(h - panel.truth[panel.bump, 2])) < 0.100


def test_deterministic(panel: Panel, registrar: SheetRegistrar, cold) -> None:
    again = registrar.register(DEFAULT)
    assert np.array_equal(again.vertices, cold.vertices)
    assert again.iterations == cold.iterations
    # A fresh registrar (no cached state) gives the same bits too.
    other = SheetRegistrar()
    other.prepare(panel.scan, panel.cad, panel.cq)
    assert np.array_equal(other.register(DEFAULT).vertices, cold.vertices)


def test_warm_start_is_quick(panel: Panel, registrar: SheetRegistrar, cold) -> None:
    out = registrar.register(DEFAULT, initial=cold.vertices)
    assert out.iterations <= 2
    assert np.abs(out.vertices - cold.vertices).max() < 0.005
    near = registrar.register({"stiffness": 3 * STIFFNESS.initial, "boundary": 0.5}, initial=cold.vertices)
    assert near.converged and near.iterations < cold.iterations


def test_cancellation_within_one_iteration(registrar: SheetRegistrar) -> None:
    token = CancelToken()
    events = []

    def progress(ev):
        events.append(ev)
        assert ev.stage == "sheet"
        token.cancel()

    with pytest.raises(Cancelled):
        registrar.register(DEFAULT, progress=progress, cancel=token)
    assert len(events) == 1
    pre = CancelToken()
    pre.cancel()
    with pytest.raises(Cancelled):
        registrar.register(DEFAULT, cancel=pre)


@pytest.mark.parametrize("bad", [
    {"stiffness": 0.0, "boundary": 1.0},
    {"stiffness": -1.0, "boundary": 1.0},
    {"stiffness": float("nan"), "boundary": 1.0},
    {"stiffness": 1e7, "boundary": float("inf")},
    {"stiffness": 1e7, "boundary": 0.0},
    {"stiffness": 1e7},
    {"stiffness": "stiff", "boundary": 1.0},
])
def test_bad_parameters(registrar: SheetRegistrar, bad) -> None:
    with pytest.raises(InputError):
        registrar.register(bad)


def test_bad_initial_and_unprepared(registrar: SheetRegistrar, panel: Panel) -> None:
    with pytest.raises(InputError):
        registrar.register(DEFAULT, initial=np.zeros((3, 3)))
    bad = panel.truth.copy()
    bad[0, 0] = np.nan
    with pytest.raises(InputError):
        registrar.register(DEFAULT, initial=bad)
    with pytest.raises(NotPreparedError, match="prepare"):
        SheetRegistrar().register(DEFAULT)
    with pytest.raises(RuntimeError):      # NotPreparedError is also a RuntimeError
        SheetRegistrar().bending_length_mm


def test_result_does_not_depend_on_earlier_registrations(panel: Panel, registrar: SheetRegistrar, cold) -> None:
    """Register A, then B (cold and warm) on one registrar == B on a fresh one, bit for bit."""
    b_params = {"stiffness": 3 * STIFFNESS.initial, "boundary": 0.3}
    a = registrar.register(DEFAULT)                       # A (again: the module's registrar has run others)
    b_after = registrar.register(b_params)
    warm_after = registrar.register(b_params, initial=a.vertices)
    fresh = SheetRegistrar()
    fresh.prepare(panel.scan, panel.cad, panel.cq)
    b_fresh = fresh.register(b_params)
    assert not np.array_equal(b_fresh.vertices, a.vertices)   # B really is another registration
    assert np.array_equal(b_after.vertices, b_fresh.vertices)
    assert b_after.iterations == b_fresh.iterations and b_after.info["energy"] == b_fresh.info["energy"]
    fresh = SheetRegistrar()
    fresh.prepare(panel.scan, panel.cad, panel.cq)
    assert np.array_equal(warm_after.vertices, fresh.register(b_params, initial=cold.vertices).vertices)


def test_field_carries_the_registration(panel: Panel, cold) -> None:
    rest = panel.scan.vertices
    f = panel.scan.faces
    disp = cold.field(rest)
    np.testing.assert_allclose(rest + disp, cold.vertices, atol=1e-9)
    # On-surface points interpolate barycentrically ...
    cen = rest[f].mean(axis=1)
    np.testing.assert_allclose(cen + cold.field(cen), cold.vertices[f].mean(axis=1), atol=1e-9)
    # ... and points off the surface keep their offset, turned with their triangle.
    n_rest = panel.scan.face_normals()
    off = cen + 0.05 * n_rest
    moved = off + cold.field(off)
    n_reg = panel.scan.face_normals(cold.vertices)
    np.testing.assert_allclose(moved - cold.vertices[f].mean(axis=1), 0.05 * n_reg, atol=2e-4)
    # It crosses process boundaries (the search pickles it back from its workers), query rebuilt there.
    again = pickle.loads(pickle.dumps(cold.field))
    assert again.rest.__dict__["_query"] is None
    assert np.array_equal(again(off), cold.field(off))


def _sphere_patch(radius: float, scale: float) -> Mesh:
    """A 60 x 60 mm cap of a sphere (radius ``radius``) through the origin, scaled by ``scale`` about its centre."""
    g = np.linspace(-30.0, 30.0, 21)
    u, v = np.meshgrid(g, g)
    uv = np.c_[u.ravel(), v.ravel()]
    faces = triangle.triangulate(dict(vertices=uv))["triangles"]
    z = radius - np.sqrt(radius ** 2 - (uv ** 2).sum(axis=1))
    centre = np.array([0.0, 0.0, radius])
    p = np.c_[uv, z]
    return Mesh(centre + scale * (p - centre), faces)


def test_gaussian_curvatures_are_the_one_sample_fits() -> None:
    """The batched frames and quartic columns give every sample the bits of its own fit."""
    from scipy.spatial import cKDTree

    from bofr_core.registration._sheet_rest import _gaussian_curvatures

    cad = _sphere_patch(400.0, 1.0)
    v = cad.vertices.copy()
    v[:, 2] += 2e-3 * np.sin(v[:, 0] / 7.0)  # not a sphere: the curvatures differ from sample to sample
    cad = Mesh(v @ np.array([[0.8, 0.0, 0.6], [0.0, 1.0, 0.0], [-0.6, 0.0, 0.8]]).T, cad.faces)
    nrm, h, tree = cad.vertex_normals(), float(np.median(cad.edge_lengths())), cKDTree(cad.vertices)
    ref = []
    for i in np.unique(np.linspace(0, len(v) - 1, 60).astype(np.int64)):
        idx = tree.query_ball_point(cad.vertices[i], 6.0 * h)
        if len(idx) < 20:
            continue
        d, nz = cad.vertices[np.sort(idx)] - cad.vertices[i], nrm[i]
        a = np.cross(nz, [1.0, 0.0, 0.0] if abs(nz[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        x, y, z = d @ a, d @ np.cross(nz, a), d @ nz
        c = np.linalg.lstsq(np.stack([x ** p * y ** q for p in range(5) for q in range(5 - p)], 1), z, rcond=None)[0]
        ref.append(2.0 * c[9] * (2.0 * c[2]) - c[6] * c[6])
    ks = _gaussian_curvatures(cad, 60)
    assert len(ks) == len(ref) > 20 and len(set(ks)) > 20
    assert np.array(ks).tobytes() == np.array(ref).tobytes()


@pytest.mark.parametrize("rest_metric, worst_um", [("scan", (20.0, 60.0)), ("cad", (0.0, 5.0)), ("smooth", (0.0, 5.0))])
def test_cad_rest_metric_removes_a_uniform_membrane_strain(rest_metric: str, worst_um: tuple) -> None:
    # The free state is the nominal cap (R 200 mm) grown by a uniform strain of 1e-3 about the
    # sphere's centre (0.2 mm along its normals, 30 um at the corners): with the scan as rest shape
    # the registration keeps the strain (the weak contour pull cannot undo it); measured on the
    # CAD through the closest points, the rest metric is the nominal one and the strain is undone;
    # released as a low-order strain field ("smooth"), the contour pull undoes it too.
    cad = _sphere_patch(200.0, 1.0)
    scan = _sphere_patch(200.0, 1.0 + 1e-3)
    reg = SheetRegistrar(rest_metric=rest_metric)
    reg.prepare(scan, cad, SurfaceQuery(cad))
    out = reg.register({"stiffness": 1e4, "boundary": 1.0})
    err = 1e3 * np.linalg.norm(out.vertices - cad.vertices, axis=1).max()
    assert worst_um[0] <= err <= worst_um[1], err


@pytest.mark.parametrize("bad", [dict(rest_metric="nominal"), dict(strain_release=0.0), dict(strain_release=1.5),
                                 dict(rest_weight=1.5)])
def test_bad_rest_metric_options(bad: dict) -> None:
    with pytest.raises(InputError, match="sheet registrar"):
        SheetRegistrar(**bad)


# ---------------------------------------------------------------- elastic free states (rest_metric="auto")
CAP_R = 200.0


def _cap_grid(k: int) -> tuple[np.ndarray, np.ndarray]:
    g = np.linspace(-30.0, 30.0, k)
    u, v = np.meshgrid(g, g)
    uv = np.c_[u.ravel(), v.ravel()]
    return uv, triangle.triangulate(dict(vertices=uv))["triangles"]


def _on_cap(uv: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Points of the sphere cap (radius CAP_R, tangent to z = 0 at the origin) moved ``offset`` along its normal."""
    centre = np.array([0.0, 0.0, CAP_R])
    p = np.c_[uv, CAP_R - np.sqrt(CAP_R ** 2 - (uv ** 2).sum(axis=1))]
    return p + offset[:, None] * (p - centre) / CAP_R


class ElasticCap:
    """A 60 x 60 mm cap of a sphere (R 200 mm) whose free state is an elastic normal sag.

    CAD: a 31 x 31 grid on the sphere; manufactured part: a 21 x 21 grid with
    a 0.3 mm cos^2 bump (radius 10 mm) along the normal; free state: that part
    moved along the normals by ``-0.3 sin sin`` (zero on the contour, membrane
    strain up to 1.5e-3), rigidly best-fitted to the truth as a pre-alignment
    would (so it sits ~0.1 mm off its true position along the normal).
    """

    def __init__(self) -> None:
        uvc, fc = _cap_grid(31)
        self.cad = Mesh(_on_cap(uvc, np.zeros(len(uvc))), fc)
        uv, f = _cap_grid(21)
        sag = -0.3 * np.sin(np.pi * (uv[:, 0] + 30.0) / 60.0) * np.sin(np.pi * (uv[:, 1] + 30.0) / 60.0)
        r = np.linalg.norm(uv - [8.0, -5.0], axis=1)
        bump = np.where(r < 10.0, 0.3 * np.cos(np.pi * r / 20.0) ** 2, 0.0)
        self.truth = _on_cap(uv, bump)
        self.scan = Mesh(_kabsch(_on_cap(uv, bump + sag), self.truth), f)
        self.peak = int(np.argmin(r))
        self.cq = SurfaceQuery(self.cad)

    def register(self, **kw) -> tuple[np.ndarray, dict, float, float]:
        """Registered vertices, the rest-metric info, worst vertex error (um) and the bump's height (um)."""
        reg = SheetRegistrar(**kw)
        reg.prepare(self.scan, self.cad, self.cq)
        out = reg.register(DEFAULT)
        err = 1e3 * np.linalg.norm(out.vertices - self.truth, axis=1).max()
        top = out.vertices[[self.peak]]
        height = 1e3 * np.linalg.norm(top - self.cq.closest(top).points, axis=1)[0]
        return out.vertices, out.info["rest_metric"], float(err), float(height)


@pytest.fixture(scope="module")
def cap() -> ElasticCap:
    return ElasticCap()


def test_auto_rest_metric_undoes_an_elastic_sag_and_keeps_the_bump(cap: ElasticCap) -> None:
    # The scan's metric keeps the sag's membrane strain (worst vertex ~116 um off) and the stiff
    # membrane reshapes the bump (~176 of 300 um left); the nominal metric of the normal sag,
    # smooth and gauged on the contour, undoes the strain and leaves the bump alone (measured
    # 15 um and 278 um; ideal, with the truth's metric: 15 um and 281 um).
    _, info_scan, err_scan, h_scan = cap.register(rest_metric="scan")
    x, info, err, h = cap.register()
    assert info_scan == {"kind": "scan"}
    assert info["kind"] == "auto" and info["weight"] == 1.0 and info["curvedness"] > 0.3
    assert err_scan > 60.0 and h_scan < 230.0
    assert err < 25.0, err
    assert abs(h - 300.0) < 35.0, h
    again, _, _, _ = cap.register()  # deterministic: a fresh registrar gives the same bits
    assert np.array_equal(again, x)


def test_strain_reference_is_the_nominal_rest_shape(cap: ElasticCap, registrar: SheetRegistrar) -> None:
    # What the search measures strain against (search/_nomad.py): the scan moved back by its smooth
    # sag, whose edge lengths are the truth's (median per-vertex strain to the truth 4e-5; 5e-4 from
    # the scan's own lengths, the sag's strain).
    from bofr_core.criteria import per_vertex_strain

    reg = SheetRegistrar()
    reg.prepare(cap.scan, cap.cad, cap.cq)
    ref = reg.strain_reference
    assert ref is not None and ref.shape == cap.scan.vertices.shape
    own = np.median(per_vertex_strain(cap.scan, cap.scan.vertices, cap.truth))
    assert np.median(per_vertex_strain(cap.scan, ref, cap.truth)) < 0.15 * own
    assert registrar.strain_reference is None  # flat nominal: the scan itself
    assert SheetRegistrar(rest_metric="cad").strain_reference is None


def test_auto_rest_metric_weight_follows_the_nominal(cap: ElasticCap) -> None:
    # The gauge moved the scan back by about the mean sag (-0.3 * (2/pi)^2 ~ -0.12 mm) along the normal.
    _, info, _, _ = cap.register(rest_weight=0.5)
    assert info["weight"] == 0.5 and 0.08 < abs(info["gauge_mm"]) < 0.14
    _, info, err, _ = cap.register(rest_weight=0.0)
    _, _, err_scan, _ = cap.register(rest_metric="scan")
    assert info["weight"] == 0.0 and err == err_scan


def test_auto_rest_metric_is_the_scan_metric_on_a_developable_nominal(panel: Panel, cold) -> None:
    # Flat and cylindrical nominals: the free state is an isometric bending, the scan's metric is kept bit for bit.
    from bofr_core.registration._sheet_rest import CURVED_LOW, curvedness

    assert cold.info["rest_metric"]["weight"] == 0.0
    reg = SheetRegistrar(rest_metric="scan")
    reg.prepare(panel.scan, panel.cad, panel.cq)
    assert np.array_equal(reg.register(DEFAULT).vertices, cold.vertices)
    uv, f = _cap_grid(21)
    t = uv[:, 0] / 150.0  # a cylinder R 150 mm, axis along y
    cylinder = Mesh(np.c_[150.0 * np.sin(t), uv[:, 1], 150.0 * (1.0 - np.cos(t))], f)
    assert curvedness(panel.cad) == 0.0
    assert curvedness(cylinder) < 0.1 * CURVED_LOW
    assert curvedness(Mesh(_on_cap(uv, np.zeros(len(uv))), f)) == pytest.approx(85.0 / CAP_R, rel=0.05)
