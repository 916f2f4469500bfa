"""Rigid pre-alignment on synthetic sheet parts with known ground truth.

The parts are 300 x 200 mm flat panels with circular holes, meshed with
``triangle``: the CAD coarse (~1,150 vertices), the scan denser (~4,000
vertices), the scan optionally bent (``z += sag * (1 - (2x/L)^2)`` or an exact
isometric arc) and noisy (12.8 um), then moved to a random pose. Since the scan
is built in the CAD frame before it is posed, every hole of the aligned scan
has a known target: its design centre.
"""
import json

import numpy as np
import pytest
import triangle
from scipy.spatial.transform import Rotation

from bofr_core.align import (
    AlignmentResult, align_rigid, apply_transform, coarse_hypotheses, principal_frame, rotation_angle_deg,
    surface_moments, voxel_subsample,
)
from bofr_core.align import _icp
from bofr_core.errors import Cancelled, InputError
from bofr_core.mesh import Mesh
from bofr_core.progress import CancelToken
from bofr_core.proximity import SurfaceQuery

L, W = 300.0, 200.0
ASYM_HOLES = [(-80.0, 40.0, 15.0), (60.0, -30.0, 10.0), (95.0, 55.0, 8.0)]  # no symmetry of the panel maps them
SYM_HOLES = [(-90.0, 0.0, 12.0), (90.0, 0.0, 12.0)]  # invariant under all four 180-degree flips
NOISE = 0.0128
SAG = 10.0


# ---------------------------------------------------------------------------- test parts
def panel(holes, max_area, n_seg, length=L, width=W):
    """Flat rectangle centred at 0 in z = 0 with regular-polygon holes."""
    verts = [[-length / 2, -width / 2], [length / 2, -width / 2], [length / 2, width / 2], [-length / 2, width / 2]]
    segs = [[0, 1], [1, 2], [2, 3], [3, 0]]
    for cx, cy, r in holes:
        a = 2 * np.pi * np.arange(n_seg) / n_seg
        s = len(verts)
        verts += list(np.c_[cx + r * np.cos(a), cy + r * np.sin(a)])
        segs += [[s + i, s + (i + 1) % n_seg] for i in range(n_seg)]
    geom = dict(vertices=np.array(verts), segments=np.array(segs))
    if holes:
        geom["holes"] = np.array([[cx, cy] for cx, cy, _ in holes])
    t = triangle.triangulate(geom, f"pq30a{max_area}")
    return Mesh(np.c_[t["vertices"], np.zeros(len(t["vertices"]))], t["triangles"])


def parabolic_bend(v, sag=SAG):
    out = v.copy()
    out[:, 2] += sag * (1.0 - (2.0 * v[:, 0] / L) ** 2)
    return out


def arc_bend(v, sag=SAG):
    """Exact isometric bend of the panel onto a cylinder (arc length preserved)."""
    rho = L * L / (8.0 * sag)  # radius whose arc over the length rises by ~sag
    out = v.copy()
    out[:, 0] = rho * np.sin(v[:, 0] / rho)
    out[:, 2] = v[:, 2] + rho * (np.cos(v[:, 0] / rho) - 1.0) + sag
    return out


def polyline_centre(p):
    """Centroid of a closed polyline (invariant to how its segments are subdivided)."""
    q = np.roll(p, -1, axis=0)
    seg = np.linalg.norm(q - p, axis=1)
    return (seg[:, None] * 0.5 * (p + q)).sum(axis=0) / seg.sum()


def hole_loops(mesh, holes):
    """Boundary loop of each design hole, in the order of ``holes`` (mesh in the CAD frame)."""
    centres = np.array([h[:2] for h in holes])
    out = [None] * len(holes)
    for loop in mesh.boundary_loops[1:]:
        c = polyline_centre(mesh.vertices[loop])[:2]
        k = int(np.argmin(np.linalg.norm(centres - c, axis=1)))
        assert np.linalg.norm(centres[k] - c) < 0.5
        out[k] = loop
    assert all(o is not None for o in out)
    return out


def random_pose(seed):
    rng = np.random.default_rng(1000 + seed)
    return Rotation.random(random_state=seed).as_matrix(), rng.uniform(-500.0, 500.0, 3)


class Part:
    """A CAD, a scan in the CAD frame (bent, noisy) and the scan's hole loops."""

    def __init__(self, holes, bend=parabolic_bend, scan_area=13, cad_area=50):
        self.holes = holes
        self.cad = panel(holes, cad_area, 24)
        self.scan0 = panel(holes, scan_area, 48)
        v = self.scan0.vertices if bend is None else bend(self.scan0.vertices)
        self.v = v + np.random.default_rng(7).normal(0.0, NOISE, v.shape)
        self.loops = hole_loops(self.scan0, holes)
        self.cad_query = SurfaceQuery(self.cad)

    def posed(self, R, t):
        return Mesh(self.v @ R.T + t, self.scan0.faces, name="scan")

    def hole_errors(self, res, scan):
        """Per hole: in-plane (xy) and 3-D distance of the aligned hole centre to its design centre."""
        va = res.apply(scan.vertices)
        xy, d3 = [], []
        for (cx, cy, _), loop in zip(self.holes, self.loops):
            c = polyline_centre(va[loop])
            xy.append(np.hypot(c[0] - cx, c[1] - cy))
            d3.append(np.linalg.norm(c - [cx, cy, 0.0]))
        return np.array(xy), np.array(d3)


@pytest.fixture(scope="module")
def asym():
    return Part(ASYM_HOLES)


@pytest.fixture(scope="module")
def asym_flat():
    return Part(ASYM_HOLES, bend=None)


@pytest.fixture(scope="module")
def sym():
    return Part(SYM_HOLES)


@pytest.fixture(scope="module")
def asym_result(asym):
    R, t = random_pose(3)
    scan = asym.posed(R, t)
    return scan, R, t, align_rigid(scan, asym.cad, cad_query=asym.cad_query)


# ---------------------------------------------------------------------------- building blocks
def test_meshes_have_the_sizes_the_brief_names(asym):
    assert 1000 <= asym.cad.n_vertices <= 1300
    assert 3700 <= asym.scan0.n_vertices <= 4300


def test_principal_frame_is_area_weighted_not_vertex_weighted():
    # Same rectangle, one half meshed 20x denser: vertex statistics shift
    # towards the dense half, surface statistics must not.
    even = panel([], 40, 24)
    dense_half = triangle.triangulate(
        dict(vertices=np.array([[-150, -100], [0, -100], [150, -100], [150, 100], [0, 100], [-150, 100.0]]),
             segments=np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5], [5, 0], [1, 4]]),
             regions=np.array([[-75, 0, 1, 2.0], [75, 0, 2, 40.0]])),
        "pq30aA",
    )
    uneven = Mesh(np.c_[dense_half["vertices"], np.zeros(len(dense_half["vertices"]))], dense_half["triangles"])
    assert abs(uneven.vertices[:, 0].mean()) > 30.0  # the vertex centroid is biased by ~1/3 of the half-length
    for m in (even, uneven):
        area, c, cov = surface_moments(m)
        assert area == pytest.approx(L * W, rel=1e-12)
        np.testing.assert_allclose(c, 0.0, atol=1e-9)
        # Exact second moments of a uniform rectangle: L^2/12, W^2/12, 0.
        np.testing.assert_allclose(np.diag(cov), [L * L / 12, W * W / 12, 0.0], rtol=1e-9, atol=1e-9)
        _, vals, axes = principal_frame(m)
        np.testing.assert_allclose(np.abs(axes[:, 0]), [1, 0, 0], atol=1e-9)
        assert vals[0] > vals[1] > vals[2]


def test_coarse_hypotheses_are_proper_rotations_and_permute_only_close_axes():
    rect = principal_frame(panel([], 200, 24))
    square = principal_frame(panel([], 200, 24, length=200.0, width=200.0))
    for frame, n_expected in ((rect, 4), (square, 8)):
        hyps = coarse_hypotheses(frame, frame)
        assert len(hyps) == n_expected
        rots = [h["R"] for h in hyps]
        for R in rots:
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
            assert np.linalg.det(R) == pytest.approx(1.0)
        # All distinct, and the identity is among them.
        for i in range(len(rots)):
            for j in range(i):
                assert rotation_angle_deg(rots[i], rots[j]) > 45.0
        assert min(rotation_angle_deg(np.eye(3), R) for R in rots) < 1e-6


def test_voxel_subsample_is_even_and_keeps_the_area():
    m = panel([], 5, 24)
    w = m.vertex_areas()
    idx, ws = voxel_subsample(m.vertices, w, 400)
    assert 0.85 * 400 <= len(idx) <= 1.15 * 400
    assert len(np.unique(idx)) == len(idx)
    assert ws.sum() == pytest.approx(w.sum(), rel=1e-12)
    # Even: every point of the panel is near a sample point.
    from scipy.spatial import cKDTree
    gap = cKDTree(m.vertices[idx]).query(m.vertices)[0].max()
    assert gap < 2.0 * np.sqrt(L * W / 400)


# ---------------------------------------------------------------------------- accuracy
@pytest.mark.parametrize("seed", range(12))
def test_bent_scan_is_recovered_from_random_poses(asym, seed):
    R, t = random_pose(seed)
    if seed == 0:  # make sure a near-180-degree case is among them
        R = Rotation.from_rotvec(np.deg2rad(179.0) * np.array([1.0, 2.0, 0.5]) / np.linalg.norm([1, 2, 0.5])).as_matrix()
    scan = asym.posed(R, t)
    res = align_rigid(scan, asym.cad, cad_query=asym.cad_query)
    xy, _ = asym.hole_errors(res, scan)
    assert xy.max() < 1.0, xy
    # The rotation undoes the pose up to the small tilt a bent scan may take.
    assert rotation_angle_deg(res.rotation @ R, np.eye(3)) < 0.5
    assert not res.ambiguous
    assert res.median_mm < SAG


def test_unbent_scan_is_recovered_exactly(asym_flat):
    for seed in (20, 21, 22):
        R, t = random_pose(seed)
        scan = asym_flat.posed(R, t)
        res = align_rigid(scan, asym_flat.cad, cad_query=asym_flat.cad_query)
        _, d3 = asym_flat.hole_errors(res, scan)
        assert d3.max() < 0.05, d3
        assert res.rms_mm < 3 * NOISE
        assert rotation_angle_deg(res.rotation @ R, np.eye(3)) < 0.02


def test_isometrically_bent_scan_is_recovered():
    part = Part(ASYM_HOLES, bend=arc_bend)
    R, t = random_pose(30)
    scan = part.posed(R, t)
    res = align_rigid(scan, part.cad, cad_query=part.cad_query)
    xy, _ = part.hole_errors(res, scan)
    assert xy.max() < 1.0, xy
    assert not res.ambiguous


def test_partial_scan_is_recovered(asym):
    # An occluded corner patch (no scan data) shifts the scan's centroid and
    # axes by millimetres: the ICP has to slide the part in plane on its
    # contour and holes to recover the pose.
    c = asym.v[asym.scan0.faces].mean(axis=1)
    keep = ~((c[:, 0] < -90.0) & (c[:, 1] < -50.0))
    R, t = random_pose(50)
    full = asym.posed(R, t)
    scan = Mesh(full.vertices, full.faces[keep])  # unused vertices are harmless (zero area)
    cs = principal_frame(scan)[0]
    assert np.linalg.norm(cs - full.vertices.mean(axis=0)) > 2.0
    res = align_rigid(scan, asym.cad, cad_query=asym.cad_query)
    xy, _ = asym.hole_errors(res, full)
    assert xy.max() < 1.0, xy
    assert rotation_angle_deg(res.rotation @ R, np.eye(3)) < 0.5


@pytest.mark.parametrize("axis", ["x", "y"])
def test_upside_down_scan_is_recovered(asym, axis):
    flip = Rotation.from_euler(axis, 180, degrees=True).as_matrix()
    R = Rotation.from_euler("z", 17, degrees=True).as_matrix() @ flip
    t = np.array([250.0, -120.0, 640.0])
    scan = asym.posed(R, t)
    res = align_rigid(scan, asym.cad, cad_query=asym.cad_query)
    xy, _ = asym.hole_errors(res, scan)
    assert xy.max() < 1.0, xy
    assert not res.ambiguous
    # The other flips were tried and are clearly worse.
    assert res.score_ratio > 1.2


# ---------------------------------------------------------------------------- ambiguity
def test_symmetric_part_is_reported_ambiguous(sym):
    R, t = random_pose(40)
    scan = sym.posed(R, t)
    res = align_rigid(scan, sym.cad, cad_query=sym.cad_query)
    assert res.ambiguous
    assert res.runner_up_score is not None
    assert res.score_ratio == pytest.approx(1.0, abs=0.02)
    assert res.runner_up_angle_deg == pytest.approx(180.0, abs=1.0)
    # Whichever of the equivalent poses was chosen, the holes sit on holes.
    va = res.apply(scan.vertices)
    centres = np.array([polyline_centre(va[loop]) for loop in sym.loops])[:, :2]
    design = np.array([h[:2] for h in SYM_HOLES])
    for c in centres:
        assert np.min(np.linalg.norm(design - c, axis=1)) < 1.0


def test_asymmetric_part_is_not_ambiguous(asym_result):
    _, _, _, res = asym_result
    assert not res.ambiguous
    assert res.runner_up_score is not None and res.runner_up_angle_deg is not None
    assert res.score_ratio > 1.2
    assert res.runner_up_angle_deg > 90.0
    assert len(res.hypotheses) == 4
    assert sum(h["chosen"] for h in res.hypotheses) == 1


def test_margin_controls_the_ambiguity_flag(asym):
    R, t = random_pose(3)
    scan = asym.posed(R, t)
    res = align_rigid(scan, asym.cad, cad_query=asym.cad_query, ambiguity_margin=5.0)
    assert res.ambiguous  # a huge margin makes the clearly worse flip "equally good"


# ---------------------------------------------------------------------------- result object
def test_transform_is_proper_rigid_and_apply_matches(asym_result, asym):
    scan, _, _, res = asym_result
    _cad_arrays = (asym.cad.vertices, asym.cad.faces)
    T = res.transform
    assert T.shape == (4, 4)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    Rm = T[:3, :3]
    np.testing.assert_allclose(Rm.T @ Rm, np.eye(3), atol=1e-12)
    assert np.linalg.det(Rm) == pytest.approx(1.0, abs=1e-12)
    p = scan.vertices[:50]
    expect = p @ Rm.T + T[:3, 3]
    np.testing.assert_allclose(res.apply(p), expect, atol=1e-12)
    np.testing.assert_allclose(apply_transform(T, p), expect, atol=1e-12)
    np.testing.assert_allclose(res.apply(p[0]).ravel(), expect[0], atol=1e-12)
    # The reported distances are those of the aligned scan vertices to the CAD.
    cad = Mesh(*_cad_arrays)
    d = SurfaceQuery(cad).closest(res.apply(scan.vertices)).distance
    w = scan.vertex_areas()
    assert res.rms_mm == pytest.approx(np.sqrt((w * d * d).sum() / w.sum()), abs=1e-3)
    assert 0 < res.median_mm <= res.rms_mm


def test_to_dict_is_json_ready(asym_result):
    _, _, _, res = asym_result
    d = json.loads(json.dumps(res.to_dict()))
    np.testing.assert_array_equal(np.array(d["transform"]), res.transform)
    assert d["ambiguous"] is False
    assert d["score"] == res.score and d["runner_up_score"] == res.runner_up_score
    assert (d["method"], d["spec"], d["datums"], d["residuals"], d["best_fit_transform"]) == (
        "best-fit", "best-fit", [], {}, None)
    assert AlignmentResult.from_dict(d).to_dict() == d
    assert AlignmentResult.identity().to_dict()["method"] == "none"
    assert len(d["hypotheses"]) == len(res.hypotheses)
    for h in d["hypotheses"]:
        for key in ("initial_scan_to_cad", "final_score", "iterations", "transform", "chosen"):
            assert key in h
        assert h["iterations"] >= 1
    assert isinstance(res, AlignmentResult)


def test_deterministic(asym):
    R, t = random_pose(5)
    scan = asym.posed(R, t)
    a = align_rigid(scan, asym.cad)
    _icp._MEMO.clear()  # computed again, not served from the refinements kept
    b = align_rigid(scan, asym.cad, cad_query=SurfaceQuery(asym.cad))
    assert a.transform.tobytes() == b.transform.tobytes()
    assert a.score == b.score and a.runner_up_score == b.runner_up_score
    assert json.dumps(a.to_dict()) == json.dumps(b.to_dict())


# ---------------------------------------------------------------------------- progress, cancel, errors
def test_progress_events(asym_result, asym):
    scan, _, _, _ = asym_result
    events = []
    align_rigid(scan, asym.cad, cad_query=asym.cad_query, progress=events.append)
    assert events and all(e.stage == "align" for e in events)
    done = [e.done for e in events]
    assert done == sorted(done)
    assert events[-1].fraction == 1.0


def test_cancel_before_start_raises(asym_result, asym):
    scan, _, _, _ = asym_result
    tok = CancelToken()
    tok.cancel()
    with pytest.raises(Cancelled):
        align_rigid(scan, asym.cad, cancel=tok)


class _CancellingQuery(SurfaceQuery):
    """Cancels the token during the first closest-point query, i.e. in the first ICP iteration."""

    def __init__(self, mesh, token):
        super().__init__(mesh, k=16)
        self.token = token
        self.calls = 0

    def closest(self, points):
        self.calls += 1
        if self.calls == 1:
            self.token.cancel()
        return super().closest(points)


def test_cancel_is_checked_between_icp_iterations(asym_result, asym):
    scan, _, _, _ = asym_result
    tok = CancelToken()
    q = _CancellingQuery(asym.cad, tok)
    with pytest.raises(Cancelled):
        align_rigid(scan, asym.cad, cad_query=q, cancel=tok)
    assert q.calls == 1  # stopped before the second iteration


def test_cancel_from_progress_callback(asym_result, asym):
    scan, _, _, _ = asym_result
    tok = CancelToken()
    seen = []

    def cb(ev):
        seen.append(ev)
        if len(seen) == 2:  # after the first hypothesis
            tok.cancel()

    with pytest.raises(Cancelled):
        align_rigid(scan, asym.cad, cad_query=asym.cad_query, progress=cb, cancel=tok)
    assert len(seen) == 2


def test_bad_input_raises_input_error(asym):
    empty = Mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    with pytest.raises(InputError):
        align_rigid(empty, asym.cad)
    bad = Mesh(asym.scan0.vertices.copy(), asym.scan0.faces)
    bad.vertices[0, 0] = np.nan
    with pytest.raises(InputError):
        align_rigid(bad, asym.cad)
    flat_line = Mesh(np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]), np.array([[0, 1, 2]]))
    with pytest.raises(InputError):
        align_rigid(flat_line, asym.cad)


class _CountingQuery(SurfaceQuery):
    """Counts its closest-point queries."""

    def __init__(self, mesh):
        super().__init__(mesh, k=16)
        self.calls = 0

    def closest(self, points):
        self.calls += 1
        return super().closest(points)


def test_icp_refinements_are_kept_bit_for_bit(asym_result, asym):
    """A repeated uncapped ICP (the tie-break's runner-up refinement) returns a copy of the answer."""
    scan, _, _, res = asym_result
    P, w = scan.vertices, scan.vertex_areas()
    R0, t0 = res.rotation, res.transform[:3, 3]
    args = (100, 1e-5 * asym.cad.size, 1.0, None)
    _icp._MEMO.clear()
    q = _CountingQuery(asym.cad)
    a = _icp.icp(P, w, R0, t0, q, *args)
    n = q.calls
    assert n >= 1
    a[0][0, 0] = a[4][0] = np.nan  # the caller's copy: the kept answer is not touched
    b = _icp.icp(P, w, R0, t0, q, *args)
    assert q.calls == n  # kept: no query
    _icp._MEMO.clear()
    c = _icp.icp(P, w, R0, t0, q, *args)
    assert q.calls == 2 * n
    for x, y in zip(b, c):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes()
    # other weights, or a capped (hypothesis) call: computed, not kept
    _icp.icp(P, w * (1.0 + 1e-12), R0, t0, q, *args)
    assert q.calls == 3 * n
    _icp.icp(P, w, R0, t0, q, *args[:3], None, 1.0)
    k = q.calls - 3 * n
    assert k >= 1
    _icp.icp(P, w, R0, t0, q, *args[:3], None, 1.0)
    assert q.calls == 3 * n + 2 * k
    # a kept answer still honours a cancelled token
    tok = CancelToken()
    tok.cancel()
    with pytest.raises(Cancelled):
        _icp.icp(P, w, R0, t0, q, *args[:3], tok)
