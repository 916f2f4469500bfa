"""Defect identification on exact synthetic geometry (plates built with ``triangle``)."""
import json
import math

import numpy as np
import pytest
import triangle
from scipy import stats

from bofr_core.measure import (
    DefectReport, Zone, contour_corners, defect_regions, fit_circle_2d, generalized_esd,
    identify_defects, measure_contour, surface_deviation,
)
from bofr_core.errors import InputError
from bofr_core.mesh import Mesh

NOISE = 0.025 / 1.96  # the paper's 25 µm at 95 % -> sigma 12.8 µm


# ---------------------------------------------------------------------------- builders
def _polygon(points, start):
    """Closed segment list for consecutive vertex ids start..start+len-1."""
    k = len(points)
    return [[start + i, start + (i + 1) % k] for i in range(k)]


def _rect_outline(x0, y0, x1, y1, step):
    """Rectangle outline subdivided at about ``step`` (corners kept exactly)."""
    pts = []
    for (ax, ay), (bx, by) in [((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))]:
        n = max(1, int(math.ceil(math.hypot(bx - ax, by - ay) / step)))
        for i in range(n):
            t = i / n
            pts.append((ax + t * (bx - ax), ay + t * (by - ay)))
    return pts


def plate_2d(rect=(0.0, 0.0, 100.0, 60.0), holes=(), area=2.0, n_hole=72, step=None):
    """Triangulated plate in 2-D: vertices (n, 2), faces (m, 3) (counter-clockwise).

    ``holes``: (cx, cy, r) circles, each a regular ``n_hole``-gon. Boundary
    segments are pre-split (``step``) and kept (``Y``) so both boundary loops
    lie exactly on the wanted lines and circles.
    """
    step = math.sqrt(2.0 * area) if step is None else step
    verts = _rect_outline(*rect, step)
    segs = _polygon(verts, 0)
    hole_pts = []
    for cx, cy, r in holes:
        ang = 2 * np.pi * np.arange(n_hole) / n_hole
        circ = [(cx + r * math.cos(a), cy + r * math.sin(a)) for a in ang]
        segs += _polygon(circ, len(verts))
        verts += circ
        hole_pts.append((cx, cy))
    d = dict(vertices=np.array(verts), segments=np.array(segs))
    if hole_pts:
        d["holes"] = np.array(hole_pts)
    t = triangle.triangulate(d, f"pq30Ya{area}")
    return t["vertices"], t["triangles"].astype(np.int64)


def outline_2d(points, area):
    """Triangulated polygon (outline points in order), boundary kept exactly."""
    pts = np.asarray(points, dtype=float)
    t = triangle.triangulate(dict(vertices=pts, segments=np.array(_polygon(pts, 0))), f"pq30Ya{area}")
    return t["vertices"], t["triangles"].astype(np.int64)


def notched_outline(r_notch, n_arc, step=1.5):
    """100 x 60 rectangle with a half-disc notch of radius r_notch centred at (50, 60)."""
    def line(p0, p1):  # p0 included, p1 excluded
        n = max(1, int(math.ceil(math.dist(p0, p1) / step)))
        return [(p0[0] + (p1[0] - p0[0]) * i / n, p0[1] + (p1[1] - p0[1]) * i / n) for i in range(n)]

    pts = line((0, 0), (100, 0)) + line((100, 0), (100, 60)) + line((100, 60), (50 + r_notch, 60))
    th = np.linspace(0.0, -np.pi, n_arc + 1)[:-1]
    pts += [(50 + r_notch * math.cos(a), 60 + r_notch * math.sin(a)) for a in th]
    pts += line((50 - r_notch, 60), (0, 60)) + line((0, 60), (0, 0))
    return pts


def flat(v2, f, z=0.0, name=""):
    return Mesh(np.c_[v2, np.broadcast_to(z, len(v2))], f, name)


def cylinder(v2, f, radius, offset=0.0, name=""):
    """Wrap (s, y) onto a cylinder of axis y: s is the arc length on ``radius``.

    Points land at radius ``radius + offset`` (a normal offset of the sheet);
    face normals point outward (+z at s = 0).
    """
    th = v2[:, 0] / radius
    r = radius + offset
    return Mesh(np.c_[r * np.sin(th), v2[:, 1], r * np.cos(th)], f, name)


# ---------------------------------------------------------------------------- ESD
def esd_reference(x, alpha=0.05, r=None):
    """Textbook generalised ESD: recompute mean and sd at every step, O(n k)."""
    x = np.asarray(x, dtype=float)
    n = len(x)
    r = int(0.1 * n) if r is None else r
    alive = np.ones(n, dtype=bool)
    removed, big_r, lam = [], [], []
    for i in range(1, r + 1):
        xa = x[alive]
        mu, sd = xa.mean(), xa.std(ddof=1)
        dev = np.where(alive, np.abs(x - mu), -1.0)
        j = int(np.argmax(dev))
        big_r.append(dev[j] / sd)
        p = 1 - alpha / (2 * (n - i + 1))
        t = stats.t.ppf(p, n - i - 1)
        lam.append((n - i) * t / np.sqrt((n - i - 1 + t**2) * (n - i + 1)))
        removed.append(j)
        alive[j] = False
    k = max([i + 1 for i in range(r) if big_r[i] > lam[i]], default=0)
    return np.array(removed[:k], dtype=int)


@pytest.mark.parametrize("seed", range(6))
def test_esd_matches_reference(seed):
    rng = np.random.default_rng(seed)
    n = 400
    x = rng.normal(0.0, 1.0, n)
    k = rng.integers(0, 25)
    idx = rng.choice(n, size=k, replace=False)
    x[idx] += rng.choice([-1, 1], k) * rng.uniform(2.5, 8.0, k)  # some borderline, some gross
    got = generalized_esd(x, alpha=0.05, max_outliers=40)
    ref = esd_reference(x, 0.05, 40)
    assert len(got) == len(ref)
    assert set(got.tolist()) == set(ref.tolist())
    np.testing.assert_array_equal(got, ref)  # same removal order too


def test_esd_pure_noise_and_gross_outliers():
    rng = np.random.default_rng(11)
    x = rng.normal(0.0, NOISE, 5000)
    assert len(generalized_esd(x)) <= 2  # alpha = 0.05: any flag at all in ~5 % of samples
    x[[10, 20, 30]] = [1.0, -0.7, 0.4]
    got = generalized_esd(x)
    assert set(got.tolist()) >= {10, 20, 30}
    assert got[0] == 10  # most extreme first
    assert len(generalized_esd(np.ones(100))) == 0  # zero variance: nothing is extreme
    assert len(generalized_esd(x[:3])) == 0  # too few samples for the test
    with pytest.raises(InputError, match="1 of 5001 samples"):  # an InputError is also a ValueError
        generalized_esd(np.r_[x, np.nan])


def test_bump_is_one_region_and_noise_is_not():
    v2c, fc = plate_2d(area=25.0)
    cad = flat(v2c, fc, name="cad")
    v2, f = plate_2d(area=1.0)
    rng = np.random.default_rng(3)
    r2 = (v2[:, 0] - 40.0) ** 2 + (v2[:, 1] - 25.0) ** 2
    bump = 0.5 * np.exp(-r2 / (2 * 4.0**2))
    z = bump + rng.normal(0.0, NOISE, len(v2))
    reg = Mesh(np.c_[v2, z], f, "reg")
    rep = identify_defects(reg, cad)
    n = reg.n_vertices
    np.testing.assert_allclose(rep.deviation, z, atol=1e-9)  # flat CAD: deviation is the height
    assert not rep.off_edge.any()
    in_bump = bump > 0.1
    assert in_bump.sum() > 50
    assert rep.outlier[in_bump].mean() >= 0.95
    false_pos = rep.outlier & (bump < 0.01)
    assert false_pos.sum() < 0.01 * n
    assert len(rep.regions) == 1
    reg0 = rep.regions[0]
    assert reg0.peak_deviation == pytest.approx(0.5, abs=0.05)
    assert np.linalg.norm(reg0.location[:2] - [40.0, 25.0]) < 2.0
    assert np.linalg.norm(reg0.centroid[:2] - [40.0, 25.0]) < 1.0
    assert 0.1 < reg0.mean_deviation < reg0.peak_deviation
    assert np.all(rep.region_id[reg0.vertices] == 0)
    assert np.all(rep.region_id[~rep.outlier] == -1)
    assert reg0.area == pytest.approx(reg.vertex_areas()[reg0.vertices].sum())
    # Pure noise: (almost) nothing flagged, no region.
    reg_noise = Mesh(np.c_[v2, rng.normal(0.0, NOISE, len(v2))], f)
    rep2 = identify_defects(reg_noise, cad)
    assert rep2.outlier.sum() <= 3
    assert rep2.regions == []


def test_regions_grouping_and_min_size():
    v2, f = plate_2d(rect=(0, 0, 20, 10), area=1.0)
    m = flat(v2, f)
    dev = np.zeros(m.n_vertices)
    a = np.nonzero(np.hypot(v2[:, 0] - 5, v2[:, 1] - 5) < 2.0)[0]
    b = np.nonzero(np.hypot(v2[:, 0] - 15, v2[:, 1] - 5) < 2.0)[0]
    lone = int(np.argmin(np.hypot(v2[:, 0] - 10, v2[:, 1] - 5)))
    dev[a], dev[b], dev[lone] = 0.3, -0.6, 1.0
    flagged = dev != 0
    regions, rid = defect_regions(m, flagged, dev, min_size=3, vertex_strain=np.abs(dev))
    assert [r.size for r in regions] == [len(b), len(a)]  # ordered by |peak|; the lone vertex dropped
    assert regions[0].peak_deviation == -0.6 and regions[1].peak_deviation == 0.3
    assert rid[lone] == -1 and np.all(rid[b] == 0) and np.all(rid[a] == 1)
    assert regions[0].max_strain == pytest.approx(0.6)
    assert regions[1].radius < 2.0


# ---------------------------------------------------------------------------- surface deviation
@pytest.mark.parametrize("offset", [0.3, -0.3])
def test_cylinder_normal_offset(offset):
    """A sheet offset along the normal of a curved CAD: deviation = offset (sign = side)."""
    radius = 100.0
    v2c, fc = plate_2d(rect=(-30, 0, 30, 40), area=0.5)
    cad = cylinder(v2c, fc, radius)
    v2, f = plate_2d(rect=(-30, 0, 30, 40), area=1.0)
    reg = cylinder(v2, f, radius, offset)
    sd = surface_deviation(reg.vertices, cad)
    # The only error is the CAD's facet sagitta: edges <= 1.5 mm on R 100 -> <= 3 µm.
    np.testing.assert_allclose(sd.deviation, offset, atol=0.003)
    assert np.all(np.sign(sd.deviation) == np.sign(offset))
    assert not sd.off_edge.any()  # tilted along the boundary, not overhanging it


def test_off_edge_overhang_uses_normal_component():
    v2c, fc = plate_2d(area=10.0)
    cad = flat(v2c, fc)
    v2, f = plate_2d(rect=(0, 0, 101.5, 60), area=2.0)  # 1.5 mm overhang at x = 100
    reg = flat(v2, f, z=0.2)
    sd = surface_deviation(reg.vertices, cad)
    over = v2[:, 0] > 100.0 + 0.02  # overhangs below 10 % of the normal offset do not count
    assert over.sum() > 10
    band = (v2[:, 0] > 100.0) & ~over
    np.testing.assert_array_equal(sd.off_edge[~band], over[~band])
    np.testing.assert_allclose(sd.deviation[sd.off_edge], 0.2, atol=1e-12)  # not hypot(0.2, overhang)
    np.testing.assert_allclose(sd.deviation, 0.2, atol=1e-4)
    assert sd.distance[over].max() > 1.0


# ---------------------------------------------------------------------------- holes
def _hole_plates(shift, holes=((30.0, 30.0, 5.0), (70.0, 30.0, 4.0)), cad_extra=()):
    v2c, fc = plate_2d(holes=tuple(holes) + tuple(cad_extra), area=4.0)
    cad = flat(v2c, fc, name="cad")
    moved = [(holes[0][0] + shift[0], holes[0][1] + shift[1], holes[0][2])] + list(holes[1:])
    v2, f = plate_2d(holes=moved, area=1.5, n_hole=90)
    return cad, flat(v2, f, name="reg")


def test_hole_shift_known_direction():
    ang = math.radians(30.0)
    shift = 0.3 * np.array([math.cos(ang), math.sin(ang)])
    cad, reg = _hole_plates(shift, cad_extra=[(50.0, 15.0, 3.0)])  # a CAD hole the part lacks
    rep = identify_defects(reg, cad)
    by_c = {tuple(np.round(h.nominal_center[:2], 3)): h for h in rep.holes}
    assert set(by_c) == {(30.0, 30.0), (70.0, 30.0), (50.0, 15.0)}
    h = by_c[(30.0, 30.0)]
    assert h.nominal_radius == pytest.approx(5.0, abs=1e-9)
    assert h.radius == pytest.approx(5.0, abs=1e-6)
    assert h.deviation == pytest.approx(0.300, abs=0.005)
    np.testing.assert_allclose(h.deviation_vector, [shift[0], shift[1], 0.0], atol=0.005)
    np.testing.assert_allclose(h.measured_center, [30 + shift[0], 30 + shift[1], 0.0], atol=0.005)
    assert h.passed and not h.missing  # 2 * 0.3 <= 1.0
    h0 = by_c[(70.0, 30.0)]
    assert h0.deviation < 0.005 and h0.passed
    assert h0.radius == pytest.approx(4.0, abs=1e-6)
    hm = by_c[(50.0, 15.0)]
    assert hm.missing and not hm.passed and hm.measured_center is None
    d = rep.to_dict()
    json.dumps(d)
    h_json = next(x for x in d["holes"] if x["nominal_center"][0] == pytest.approx(30.0))
    assert set(h_json) >= {"nominal_center", "measured_center", "radius", "nominal_radius",
                           "deviation", "deviation_vector", "pass"}
    assert h_json["deviation"] == pytest.approx(h.deviation)
    # ISO position: the tolerance is the zone diameter.
    rep_tight = identify_defects(reg, cad, position_tolerance=0.5)
    assert not next(x for x in rep_tight.holes if x.nominal_center[0] == pytest.approx(30.0)).passed


def jitter(mesh, seed, sigma=NOISE):
    """The mesh with isotropic Gaussian scanner noise on every vertex (3-D)."""
    rng = np.random.default_rng(seed)
    return Mesh(mesh.vertices + rng.normal(0.0, sigma, mesh.vertices.shape), mesh.faces, mesh.name)


def test_hole_shift_with_scanner_noise():
    shift = np.array([0.0, -0.3])
    cad, reg = _hole_plates(shift)
    rep = identify_defects(jitter(reg, 7), cad)
    h = next(x for x in rep.holes if x.nominal_center[0] == pytest.approx(30.0))
    assert h.deviation == pytest.approx(0.300, abs=0.005)
    np.testing.assert_allclose(h.deviation_vector, [0.0, -0.3, 0.0], atol=0.005)
    assert h.radius == pytest.approx(5.0, abs=0.005)
    assert h.fit_rms == pytest.approx(NOISE, rel=0.3)  # radial residual = in-plane noise
    h0 = next(x for x in rep.holes if x.nominal_center[0] == pytest.approx(70.0))
    assert h0.deviation < 0.005


def test_hole_zero_shift():
    cad, reg = _hole_plates((0.0, 0.0))
    rep = identify_defects(reg, cad)
    assert len(rep.holes) == 2
    for h in rep.holes:
        assert h.deviation < 0.005 and h.passed


def test_hole_on_cylinder_tangent_plane():
    """Hole shifted 0.3 mm along the arc of a curved sheet: 0.3 mm in the tangent plane."""
    radius = 80.0
    v2c, fc = plate_2d(rect=(-40, 0, 40, 50), holes=[(10.0, 25.0, 5.0)], area=3.0)
    cad = cylinder(v2c, fc, radius)
    v2, f = plate_2d(rect=(-40, 0, 40, 50), holes=[(10.3, 25.0, 5.0)], area=1.5, n_hole=90)
    reg = cylinder(v2, f, radius)
    (h,) = identify_defects(reg, cad).holes
    th = 10.0 / radius
    np.testing.assert_allclose(h.normal, [math.sin(th), 0, math.cos(th)], atol=1e-3)
    assert h.deviation == pytest.approx(0.300, abs=0.005)
    assert abs(np.dot(h.deviation_vector, h.normal)) < 1e-12
    tangent = np.array([math.cos(th), 0.0, -math.sin(th)])
    assert np.dot(h.deviation_vector, tangent) == pytest.approx(0.300, abs=0.005)


def test_circle_fit_exact_and_arc():
    ang = np.linspace(0.2, 1.4, 15)  # a short arc: Kasa alone is biased here
    xy = np.c_[3 + 7 * np.cos(ang), -2 + 7 * np.sin(ang)]
    c, r, rms = fit_circle_2d(xy)
    np.testing.assert_allclose(c, [3, -2], atol=1e-9)
    assert r == pytest.approx(7.0, abs=1e-9) and rms < 1e-9
    with pytest.raises(InputError, match="at least 3 points"):
        fit_circle_2d(xy[:2])


# ---------------------------------------------------------------------------- contour
def _zone_on(rep_or_zones, x=None, y=None):
    zs = rep_or_zones.contours if isinstance(rep_or_zones, DefectReport) else rep_or_zones
    out = []
    for z in zs:
        if z.kind != "auto":
            continue
        if x is not None and abs(z.start[0] - x) < 1e-9 and abs(z.end[0] - x) < 1e-9:
            out.append(z)
        if y is not None and abs(z.start[1] - y) < 1e-9 and abs(z.end[1] - y) < 1e-9:
            out.append(z)
    assert len(out) == 1
    return out[0]


@pytest.mark.parametrize("rect, edge, expect", [
    ((0, 0, 100.8, 60), dict(x=100.0), 0.8),   # right edge outward: material added, +
    ((0, 0, 99.2, 60), dict(x=100.0), -0.8),   # right edge inward: material missing, -
    ((-0.8, 0, 100, 60), dict(x=0.0), 0.8),    # left edge outward: + whatever the direction
])
def test_contour_edge_offset(rect, edge, expect):
    v2c, fc = plate_2d(holes=[(50.0, 30.0, 6.0)], area=4.0)
    cad = flat(v2c, fc)
    v2, f = plate_2d(rect=rect, holes=[(50.0, 30.0, 6.0)], area=1.5)
    rep = identify_defects(flat(v2, f), cad)
    autos = [z for z in rep.contours if z.kind == "auto"]
    assert [z.name for z in autos] == ["E1", "E2", "E3", "E4"]
    z = _zone_on(rep, **edge)
    assert z.median == pytest.approx(expect, abs=0.01)
    assert z.length == pytest.approx(60.0)
    assert z.n_points >= 30
    assert not z.passed  # 0.8 > tol / 2
    for other in autos:
        if other is z:
            continue
        assert abs(other.median) < 0.01
        assert max(abs(other.min), abs(other.max)) < 0.01  # corner overhang counted on the moved edge
        assert other.passed
    assert len(rep.contour_deviation) == len(rep.contour_vertices) > 100
    assert rep.holes[0].deviation < 0.005  # the hole did not move
    d = rep.to_dict()
    json.dumps(d)
    zj = next(x for x in d["contours"] if x["name"] == z.name)
    assert set(zj) >= {"name", "n_points", "median", "mean", "min", "max", "pass"}
    assert zj["median"] == pytest.approx(expect, abs=0.01) and zj["pass"] is False


def test_contour_edge_offset_with_scanner_noise():
    v2c, fc = plate_2d(area=4.0)
    cad = flat(v2c, fc)
    v2, f = plate_2d(rect=(0, 0, 100, 60.8), area=1.5)  # top edge (y = 60) outward
    rep = identify_defects(jitter(flat(v2, f), 8), cad)
    top = _zone_on(rep, y=60.0)
    assert top.median == pytest.approx(0.8, abs=0.01)
    assert top.max - top.min > 0.02  # the noise is there...
    for z in rep.contours:
        if z is not top:
            assert abs(z.median) < 0.01  # ...and the median sees through it
            assert z.passed


def test_contour_user_zones():
    v2c, fc = plate_2d(area=4.0)
    cad = flat(v2c, fc)
    v2, f = plate_2d(rect=(0, 0, 100.8, 60), area=1.5)
    reg = flat(v2, f)
    right_ids = np.nonzero(np.abs(cad.vertices[:, 0] - 100.0) < 1e-9)[0]
    zones = [
        Zone("right-poly", polyline=np.array([[100.0, 0, 0], [100.0, 60.0, 0]]), width=0.5),
        Zone("right-arc", arc_interval=(100.0, 160.0)),  # contour starts at (0, 0), counter-clockwise
        ("right-ids", right_ids),
        {"name": "bottom-arc", "arc": (0.0, 100.0)},
        Zone("wrap", arc_interval=(300.0, 20.0)),  # across the start: left edge end + bottom start
    ]
    prof = measure_contour(reg, cad, zones=zones)
    auto_right = _zone_on(prof.zones, x=100.0)
    user = {z.name: z for z in prof.zones if z.kind == "user"}
    for name in ("right-poly", "right-arc", "right-ids"):
        np.testing.assert_array_equal(np.sort(user[name].segments), np.sort(auto_right.segments))
        assert user[name].median == pytest.approx(0.8, abs=0.01)
        assert user[name].n_points == auto_right.n_points
    assert abs(user["bottom-arc"].median) < 0.01
    assert user["wrap"].length == pytest.approx(40.0, abs=2.5)
    assert user["wrap"].start[0] == pytest.approx(0.0) and user["wrap"].end[1] == pytest.approx(0.0)
    np.testing.assert_allclose(cad.vertices[prof.cad_contour[0]], [0, 0, 0])
    with pytest.raises(InputError):
        measure_contour(reg, cad, zones=[Zone("nowhere", polyline=np.array([[500.0, 500, 0]]))])
    with pytest.raises(InputError):
        measure_contour(reg, cad, zones=[("bad", "text")])


@pytest.mark.parametrize("arc_correction, atol", [(True, 0.002), (False, 0.05)])
def test_contour_circular_outline(arc_correction, atol):
    """Disc of radius 30 (60 chords, sagitta 41 µm) grown by 0.3 mm."""
    ang = 2 * np.pi * np.arange(60) / 60
    cad = flat(*outline_2d(np.c_[30 * np.cos(ang), 30 * np.sin(ang)], 4.0))
    ang2 = 2 * np.pi * (np.arange(97) + 0.5) / 97
    reg = flat(*outline_2d(np.c_[30.3 * np.cos(ang2), 30.3 * np.sin(ang2)], 2.0))
    prof = measure_contour(reg, cad, arc_correction=arc_correction)
    (z,) = prof.zones
    assert z.name == "contour"  # no corners
    np.testing.assert_allclose(prof.deviation, 0.3, atol=atol)
    if not arc_correction:  # the chords of the CAD mesh sit inside the arc
        assert prof.deviation.max() > 0.33


def test_contour_concave_arc_sign():
    """A half-disc notch (concave edge) of radius 15 shrunk to 14.7: material added, +0.3."""
    cad = flat(*outline_2d(notched_outline(15.0, 40), 4.0))
    reg = flat(*outline_2d(notched_outline(14.7, 57, step=1.1), 1.5))
    rep = identify_defects(reg, cad)
    notch = [z for z in rep.contours if np.allclose(z.start[:2], [65, 60]) and np.allclose(z.end[:2], [35, 60])]
    assert len(notch) == 1
    assert notch[0].length == pytest.approx(np.pi * 15, rel=0.002)
    assert notch[0].median == pytest.approx(0.300, abs=0.002)
    assert notch[0].min > 0.285 and notch[0].max < 0.305  # chords only where the arc meets a corner
    for z in rep.contours:
        if z is not notch[0]:
            assert abs(z.median) < 1e-9


def test_contour_on_curved_sheet_signs():
    """Straight edge of a cylindrical sheet moved outward; curved edges untouched."""
    radius = 60.0
    v2c, fc = plate_2d(rect=(-30, 0, 30, 40), area=3.0)
    cad = cylinder(v2c, fc, radius)
    v2, f = plate_2d(rect=(-30, 0, 30, 40.5), area=1.5)  # y = 40 edge (straight, along the arc) +0.5
    reg = cylinder(v2, f, radius)
    rep = identify_defects(reg, cad)
    assert len([z for z in rep.contours if z.kind == "auto"]) == 4  # the arcs turn < 30 deg per vertex
    top = _zone_on(rep, y=40.0)
    assert top.median == pytest.approx(0.5, abs=0.01)
    for z in rep.contours:
        if z is not top:
            assert abs(z.median) < 0.01


def test_corner_detection():
    sq = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [2, 1, 0], [2, 2, 0], [0, 2, 0]], float)
    np.testing.assert_array_equal(contour_corners(sq), [0, 2, 4, 5])
    ang = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    assert len(contour_corners(np.c_[np.cos(ang), np.sin(ang), 0 * ang])) == 0


# ---------------------------------------------------------------------------- report
def test_report_summary_and_json():
    v2c, fc = plate_2d(holes=[(30.0, 30.0, 5.0)], area=6.0)
    cad = flat(v2c, fc)
    v2, f = plate_2d(rect=(0, 0, 100.7, 60), holes=[(30.2, 30.0, 5.0)], area=2.0)
    rng = np.random.default_rng(5)
    r2 = (v2[:, 0] - 70.0) ** 2 + (v2[:, 1] - 30.0) ** 2
    z = -0.4 * np.exp(-r2 / 18.0) + rng.normal(0, NOISE, len(v2))
    reg = Mesh(np.c_[v2, z], f)
    strain_v = np.full(reg.n_vertices, 1e-3)
    seen = []
    rep = identify_defects(reg, cad, vertex_strain=strain_v, progress=seen.append)
    assert seen[-1].fraction == 1.0
    d = json.loads(json.dumps(rep.to_dict()))
    assert set(d) >= {"holes", "contours", "defect_regions", "surface"}
    assert d["defect_regions"][0]["peak_deviation"] == pytest.approx(-0.4, abs=0.05)
    assert set(d["defect_regions"][0]) >= {"id", "size", "area", "peak_deviation", "mean_deviation", "location"}
    assert d["defect_regions"][0]["max_strain"] == pytest.approx(1e-3)
    assert d["holes"][0]["deviation"] == pytest.approx(0.2, abs=0.005)
    text = rep.summary()
    assert "H1" in text and "E1" in text and "R0" in text and "FAIL" in text and "PASS" in text
    assert "0.200 mm" in text and "+0.700 mm" in text
    with pytest.raises(InputError):
        identify_defects(reg, cad, vertex_strain=np.zeros(3))
    # Deterministic: same inputs -> identical outputs.
    rep2 = identify_defects(reg, cad, vertex_strain=strain_v)
    assert rep2.to_dict() == rep.to_dict()
    np.testing.assert_array_equal(rep2.outlier, rep.outlier)


def test_contour_breaks_split_lines_and_fillets():
    from bofr_core.measure import contour_breaks

    # A 100 x 60 rectangle with 10 mm fillets, walked counter-clockwise.
    pts = []
    r = 10.0
    corners = [(100 - r, r, -90), (100 - r, 60 - r, 0), (r, 60 - r, 90), (r, r, 180)]
    for cx, cy, a0 in corners:
        for t in np.linspace(a0, a0 + 90, 7):
            pts.append((cx + r * np.cos(np.radians(t)), cy + r * np.sin(np.radians(t)), 0.0))
        # straight run to the next fillet
    pts = np.array(pts)
    dense = []
    for i in range(len(pts)):
        a, b = pts[i], pts[(i + 1) % len(pts)]
        n = max(1, int(np.linalg.norm(b - a) // 5))
        dense += [a + (b - a) * k / n for k in range(n)]
    breaks, curved = contour_breaks(np.array(dense))
    assert len(breaks) == 8
    kinds = [bool(curved[b]) for b in breaks]
    assert kinds.count(True) == 4 and kinds.count(False) == 4
    assert all(kinds[i] != kinds[(i + 1) % 8] for i in range(8))


# ---------------------------------------------------------------------------- occlusions in the contour
def test_contour_zone_cut_by_an_occlusion_is_partly_measured_not_a_defect():
    """A half-disc (r 12 mm) missing from the scan on the bottom edge: its rim is
    not a contour deviation; a zone inside it is "not measured"."""
    from bofr_core.isolate import submesh

    cad = flat(*plate_2d(area=4.0))
    v2, f = plate_2d(rect=(0, 0, 100.6, 60), area=1.5)  # the right edge 0.6 mm out: a real defect
    full = flat(v2, f)
    reg = submesh(full, np.linalg.norm(v2 - [50.0, 0.0], axis=1) >= 12.0)
    zones = [Zone("under", arc_interval=(42.0, 58.0)), Zone("beside", arc_interval=(5.0, 30.0))]
    rep = identify_defects(reg, cad, zones=zones)
    bottom, right = _zone_on(rep, y=0.0), _zone_on(rep, x=100.0)
    assert bottom.status == "partly measured" and bottom.passed
    assert 0.6 < bottom.measured_length / bottom.length < 0.8  # 24 mm missing, give or take a REG edge each side
    assert max(abs(bottom.min), abs(bottom.max)) < 0.01  # before: min -12 mm, FAIL
    assert right.status == "measured" and right.measured_length == pytest.approx(right.length)
    assert right.median == pytest.approx(0.6, abs=0.01) and not right.passed  # the defect is still one
    user = {z.name: z for z in rep.contours if z.kind == "user"}
    assert user["under"].status == "not measured" and not user["under"].passed and user["under"].n_points == 0
    assert user["beside"].status == "measured" and user["beside"].passed
    rim = ~rep.contour_measured
    assert rim.sum() > 10
    np.testing.assert_array_less(12.0 - 1e-6, np.linalg.norm(reg.vertices[rep.contour_vertices[rim], :2]
                                                              - [50.0, 0.0], axis=1))
    assert np.linalg.norm(reg.vertices[rep.contour_vertices[rim], :2] - [50.0, 0.0], axis=1).max() < 14.0
    text = rep.summary()
    assert "under (user, " in text and "NOT MEASURED" in text and "% measured" in text
    d = {z["name"]: z for z in rep.to_dict()["contours"]}
    assert d["under"]["status"] == "not measured" and d["under"]["pass"] is False
    # The whole scan: every zone measured along its whole length, as before.
    clean = identify_defects(full, cad, zones=zones)
    assert clean.contour_measured is None
    assert all(z.status == "measured" and z.measured_length == pytest.approx(z.length) for z in clean.contours)
