"""Tests of the synthetic case studies (bofr_core.synthetic)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bofr_core import synthetic as S
from bofr_core.errors import InputError
from bofr_core.io import read_mesh

_CACHE: dict = {}


def case(name: str, **kw) -> S.Case:
    key = (name, tuple(sorted(kw.items())))
    if key not in _CACHE:
        _CACHE[key] = S.make_case(name, **kw)
    return _CACHE[key]


def fit_circle(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic (Kasa) circle fit of (k, 2) points: centre (2,), radius."""
    A = np.c_[2 * p[:, 0], 2 * p[:, 1], np.ones(len(p))]
    x = np.linalg.lstsq(A, (p ** 2).sum(1), rcond=None)[0]
    return x[:2], float(np.sqrt(x[2] + x[0] ** 2 + x[1] ** 2))


def dist_to_polyline(p: np.ndarray, q: np.ndarray, closed: bool = False) -> np.ndarray:
    """Distance of (k, 2) points to the polyline through (m, 2) points, shape (k,)."""
    a = q
    b = np.roll(q, -1, axis=0) if closed else q[1:]
    a = a if closed else q[:-1]
    ab = b - a
    t = np.clip(((p[:, None] - a) * ab).sum(-1) / (ab ** 2).sum(-1), 0.0, 1.0)
    return np.linalg.norm(p[:, None] - (a + t[..., None] * ab), axis=-1).min(axis=1)


# ---------------------------------------------------------------- sizes and densities
@pytest.mark.parametrize("name", S.CASES)
def test_vertex_counts_and_densities_match_paper_table1(name):
    c = case(name)
    n_scan, n_cad, d_scan, d_cad = S.PAPER_TABLE1[name]
    assert c.scan.n_vertices == c.manufactured.n_vertices == len(c.kda)
    assert abs(c.scan.n_vertices / n_scan - 1) < 0.10
    dens_scan = c.manufactured.n_vertices / (c.manufactured.area / 100.0)
    dens_cad = c.cad.n_vertices / (c.cad.area / 100.0)
    assert abs(dens_scan / d_scan - 1) < 0.10
    if c.info["flat"]:
        assert abs(c.cad.n_vertices / n_cad - 1) < 0.10
        assert abs(dens_cad / d_cad - 1) < 0.10
    else:
        # The documented departure: a curvature-aware CAD (facets within 5 um of
        # the cylinder) needs more vertices than Table 1's, still fewer than the scan.
        assert c.info["cad_max_chord_mm"] <= S.CAD_CHORD_TOL_MM
        assert n_cad < c.cad.n_vertices < c.scan.n_vertices
        assert c.info["cad_spacing_along_generators_mm"] <= S.CAD_MAX_ASPECT * c.info["cad_spacing_mm"] + 1e-9
    assert np.array_equal(c.scan.faces, c.manufactured.faces)
    # one outer contour + 3 holes, no Steiner points on the boundary
    loops = c.scan.boundary_loops
    assert len(loops) == 4 and len(c.cad.boundary_loops) == 4
    assert min(len(lp) for lp in loops) >= 16
    # well-shaped triangles (Triangle q30)
    v, f = c.scan.vertices, c.scan.faces
    e = [v[f[:, (k + 1) % 3]] - v[f[:, k]] for k in range(3)]
    cos = [-(e[k] * e[k - 1]).sum(1) / np.linalg.norm(e[k], axis=1) / np.linalg.norm(e[k - 1], axis=1)
           for k in range(3)]
    assert np.degrees(np.arccos(np.clip(np.max(cos), -1, 1))) > 29.0
    limit = 5.0 if name == "D" else 2.0
    assert c.info["build_seconds"] < limit


def _facet_samples(mesh) -> np.ndarray:
    """Points on every CAD facet: vertices, edge midpoints and a barycentric grid, shape (k, 3)."""
    t = mesh.vertices[mesh.faces]  # (m, 3, 3)
    g = np.array([(i, j, 4 - i - j) for i in range(5) for j in range(5 - i)], float) / 4.0
    return np.einsum("gk,mkd->mgd", g, t).reshape(-1, 3)


@pytest.mark.parametrize("name", S.CASES)
def test_cad_mesh_represents_its_nominal_surface(name):
    """Every CAD facet lies within ~10 um of the analytic nominal (paper assumption 2)."""
    c = case(name)
    p = _facet_samples(c.cad)
    if c.info["flat"]:
        dev = np.abs(p[:, 2])
    else:
        R = c.info["cylinder_radius_mm"]
        v = c.cad.vertices
        xm = 0.5 * (v[:, 0].min() + v[:, 0].max())  # crest at the middle, axis along y at z = -R
        assert np.abs(np.hypot(v[:, 0] - xm, v[:, 2] + R) - R).max() < 1e-6
        dev = np.abs(np.hypot(p[:, 0] - xm, p[:, 2] + R) - R)
        assert dev.max() == pytest.approx(c.info["cad_max_chord_mm"], rel=0.05)
    assert dev.max() < 0.010
    # ... so the exact answer of a registration is on the CAD surface up to the
    # noise (normal component: on convex contour arcs a true boundary point
    # overhangs the CAD's chords in plane by up to CHORD_TOL_MM).
    from bofr_core.measure import surface_deviation

    m0, _ = c.noise_free()
    clean = c.kda == 0  # dents and offset contours are meant to be off the CAD
    assert np.abs(surface_deviation(m0.vertices[clean], c.cad).deviation).max() < 0.010


def test_a_cases_share_the_cad_and_differ_in_defects_and_sag():
    a1, a2, a3 = case("A1"), case("A2"), case("A3")
    assert np.array_equal(a1.cad.vertices, a2.cad.vertices) and np.array_equal(a1.cad.faces, a3.cad.faces)
    sags = [c.info["sag_mm"] for c in (a1, a2, a3)]
    assert len(set(np.round(sags, 3))) == 3
    amps = [tuple(d.amplitude_mm for d in c.defects) for c in (a1, a2, a3)]
    assert len(set(amps)) == 3


def test_defect_amplitudes_cover_the_paper_set_including_zeros():
    for name in S.CASES:
        c = case(name)
        kinds = [d.kind for d in c.defects]
        assert kinds.count("hole") == 3 and 3 <= kinds.count("contour") <= 4 and kinds.count("dent") >= 1
        assert len({d.id for d in c.defects}) == len(c.defects)
    a1 = case("A1")
    assert any(d.kind == "hole" and d.amplitude_mm == 0 for d in a1.defects)
    assert any(d.kind == "contour" and d.amplitude_mm == 0 for d in a1.defects)
    allamps = {round(d.amplitude_mm, 6) for n in S.CASES for d in case(n).defects if d.kind != "dent"}
    assert {0.0, 0.3, 0.8, 1.5} <= allamps


# ---------------------------------------------------------------- holes
@pytest.mark.parametrize("name", ["A1", "A2", "B", "D"])
def test_hole_centres_moved_by_the_stated_amplitude(name):
    c = case(name)
    loops = c.manufactured.boundary_loops[1:]
    cad_loops = c.cad.boundary_loops[1:]
    for d in (d for d in c.defects if d.kind == "hole"):
        p = d.params
        c0 = p["centre"][:2]
        # the manufactured hole: the boundary loop closest to the nominal centre
        lp = min(loops, key=lambda lp: np.linalg.norm(c.manufactured.vertices[lp, :2].mean(0) - c0))
        centre, radius = fit_circle(c.manufactured.vertices[lp, :2])
        shift = centre - c0
        assert abs(np.linalg.norm(shift) - d.amplitude_mm) < 0.010
        if d.amplitude_mm > 0:
            assert shift @ p["direction"][:2] == pytest.approx(d.amplitude_mm, abs=0.010)
        else:
            assert np.linalg.norm(shift) < 0.001
        assert radius == pytest.approx(p["radius"], abs=0.005)
        assert set(lp.tolist()) == set(c.defect_vertex_ids[d.id].tolist())
        assert np.allclose(c.kda[lp], d.amplitude_mm)
        # the nominal CAD hole is where the metadata says
        clp = min(cad_loops, key=lambda lp: np.linalg.norm(c.cad.vertices[lp, :2].mean(0) - c0))
        cc, cr = fit_circle(c.cad.vertices[clp, :2])
        assert np.linalg.norm(cc - c0) < 1e-6 and cr == pytest.approx(p["radius"], abs=1e-6)
        assert set(clp.tolist()) == set(p["cad_vertex_ids"].tolist())
        assert np.allclose(p["normal"], [0, 0, 1])


def test_cylinder_hole_metadata_lies_on_the_cad_surface():
    c = case("C")
    R = c.info["cylinder_radius_mm"]
    v = c.cad.vertices
    xm = 0.5 * (v[:, 0].min() + v[:, 0].max())
    axis_dist = np.hypot(v[:, 0] - xm, v[:, 2] + R)
    assert np.abs(axis_dist - R).max() < 1e-6  # the CAD vertices are on the cylinder
    vn = c.cad.vertex_normals()
    for d in (d for d in c.defects if d.kind == "hole"):
        p = d.params
        assert np.hypot(p["centre"][0] - xm, p["centre"][2] + R) == pytest.approx(R, abs=1e-6)
        assert abs(p["normal"] @ p["direction"]) < 1e-9 and np.linalg.norm(p["normal"]) == pytest.approx(1)
        ids = p["cad_vertex_ids"]
        assert np.all(vn[ids] @ p["normal"] > 0.99)
        # the manufactured hole loop is centred (in the tangent plane) on the stated true centre
        mids = c.defect_vertex_ids[d.id]
        off = c.manufactured.vertices[mids].mean(0) - p["manufactured_centre"]
        off -= (off @ p["normal"]) * p["normal"]
        assert np.linalg.norm(off) < 0.010
        moved = p["manufactured_centre"] - p["centre"]
        assert np.linalg.norm(moved) == pytest.approx(d.amplitude_mm, abs=0.005)


# ---------------------------------------------------------------- contour zones
@pytest.mark.parametrize("name", ["A1", "A3", "B"])
def test_contour_zones_offset_by_the_stated_amount(name):
    c = case(name)
    outer = c.manufactured.boundary_loops[0]
    for d in (d for d in c.defects if d.kind == "contour"):
        ids = c.defect_vertex_ids[d.id]
        assert len(ids) >= 5 and set(ids.tolist()) <= set(outer.tolist())
        p = c.manufactured.vertices[ids, :2]
        dist = dist_to_polyline(p, d.params["polyline"][:, :2])
        assert np.all(np.abs(dist - d.amplitude_mm) < 0.010)
        if d.amplitude_mm > 0:  # outward
            q = d.params["polyline"][:, :2]
            j = np.argmin(np.linalg.norm(p[:, None] - q, axis=-1), axis=1)
            side = ((p - q[j]) * d.params["offset_directions"][j, :2]).sum(1)
            assert np.all(side > 0)
        assert np.allclose(c.kda[ids], d.amplitude_mm)


@pytest.mark.parametrize("name", ["A2", "B", "D"])
def test_whole_contour_offset_equals_kda(name):
    """Every outer-contour vertex sits at its KDA from the CAD contour (0 outside zones)."""
    c = case(name)
    outer = c.manufactured.boundary_loops[0]
    cad_outer = c.cad.vertices[c.cad.boundary_loops[0], :2]
    dist = dist_to_polyline(c.manufactured.vertices[outer, :2], cad_outer, closed=True)
    # CAD arcs are chords within 0.02 mm of the true arc
    assert np.all(np.abs(dist - c.kda[outer]) < 0.025)
    assert np.sum(c.kda[outer] == 0) > 0.5 * len(outer)


def test_kda_is_zero_away_from_defects_and_bounded_in_dents():
    for name in ("A3", "C", "D"):
        c = case(name)
        in_def = np.zeros(c.scan.n_vertices, bool)
        for ids in c.defect_vertex_ids.values():
            in_def[ids] = True
        boundary = np.zeros(c.scan.n_vertices, bool)
        boundary[np.concatenate(c.scan.boundary_loops)] = True
        assert np.all(c.kda[~in_def & ~boundary] == 0)
        for d in (d for d in c.defects if d.kind == "dent"):
            ids = c.defect_vertex_ids[d.id]
            assert len(ids) >= 10
            assert c.kda[ids].max() <= d.amplitude_mm + 1e-12
            assert c.kda[ids].max() > 0.6 * d.amplitude_mm
            # the bump is really in the manufactured surface, along the normal
            m0, _ = c.noise_free()
            k = ids[np.argmax(c.kda[ids])]
            if c.info["flat"]:
                assert m0.vertices[k, 2] == pytest.approx(np.sign(d.params["height_mm"]) * c.kda[k], abs=1e-9)


# ---------------------------------------------------------------- free state
@pytest.mark.parametrize("name", S.CASES)
def test_free_state_is_an_isometric_bend_with_the_stated_sag(name):
    c = case(name)
    m0, s0 = c.noise_free()
    e = c.scan.edges
    strain = np.abs(s0.edge_lengths() / m0.edge_lengths() - 1.0)
    dent = np.zeros(c.scan.n_vertices, bool)
    for d in (d for d in c.defects if d.kind == "dent"):
        dent[c.defect_vertex_ids[d.id]] = True
    in_dent = dent[e[:, 0]] | dent[e[:, 1]]
    assert strain[~in_dent].max() < 1e-4
    # off the mid-surface a bend strains by n * delta kappa (Gaussian curvature of a dent)
    hmax = max(d.amplitude_mm for d in c.defects if d.kind == "dent")
    bound = hmax * c.info["bend"]["max_delta_curvature_per_mm"]
    assert strain[in_dent].max() <= 1.05 * bound + 1e-5
    # the sag is what info says, and what the design asked for
    T = c.pose
    disp = np.linalg.norm((s0.vertices - T[:3, 3]) @ T[:3, :3] - m0.vertices, axis=1)
    assert disp.max() == pytest.approx(c.info["sag_mm"], rel=1e-9)
    assert c.info["sag_mm"] == pytest.approx(c.info["target_sag_mm"], rel=1e-3)
    assert 3.0 <= c.info["sag_mm"] <= 60.0
    # gravity: the part hangs down (-z) where it deflects most
    k = np.argmax(disp)
    assert (s0.vertices[k] - m0.vertices[k])[2] < 0
    # normals: stored exact normals agree with the meshes' own
    assert np.median(np.sum(c.scan.vertex_normals() * c.scan_normals, axis=1)) > 0.999
    assert np.median(np.sum(c.manufactured.vertex_normals() * c.manufactured_normals, axis=1)) > 0.999


def test_cylinder_opens_under_its_own_weight():
    c = case("C")
    v = c.cad.vertices
    _, s0 = c.noise_free()
    # the free skin is flatter: smaller height range than the nominal cylinder
    assert np.ptp(s0.vertices[:, 2]) < np.ptp(v[:, 2]) - 5.0
    assert c.info["bend"]["max_delta_curvature_per_mm"] < 1.0 / c.info["cylinder_radius_mm"]


def test_pose_is_a_recorded_rigid_motion():
    a, b = case("A1"), case("A1", pose=True)
    T = b.pose
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12) and np.linalg.det(T[:3, :3]) > 0
    assert not np.allclose(T, np.eye(4))
    assert np.allclose(a.scan.vertices @ T[:3, :3].T + T[:3, 3], b.scan.vertices, atol=1e-9)
    assert np.array_equal(a.manufactured.vertices, b.manufactured.vertices)
    assert np.array_equal(a.pose, np.eye(4))


# ---------------------------------------------------------------- noise
def test_noise_is_gaussian_along_the_normals():
    c = case("A1")
    assert c.noise_sigma_mm == pytest.approx(0.025 / 1.96)
    assert np.std(c.noise) == pytest.approx(c.noise_sigma_mm, rel=0.06)
    assert abs(np.mean(c.noise)) < 4 * c.noise_sigma_mm / np.sqrt(len(c.noise))
    assert np.quantile(np.abs(c.noise), 0.95) == pytest.approx(0.025, rel=0.08)
    # flat nominal: away from dents the manufactured z IS the noise
    no_dent = np.ones(c.scan.n_vertices, bool)
    for d in (d for d in c.defects if d.kind == "dent"):
        no_dent[c.defect_vertex_ids[d.id]] = False
    assert np.std(c.manufactured.vertices[no_dent, 2]) == pytest.approx(c.noise_sigma_mm, rel=0.06)
    # on the bent scan the noise is along the (mesh) normals of the noise-free scan
    _, s0 = c.noise_free()
    delta = c.scan.vertices - s0.vertices
    vn = s0.vertex_normals()
    along = np.sum(delta * vn, axis=1)
    tangential = np.linalg.norm(delta - along[:, None] * vn, axis=1)
    assert np.std(along) == pytest.approx(c.noise_sigma_mm, rel=0.06)
    assert np.median(tangential / np.maximum(np.abs(along), 1e-12)) < 0.01


# ---------------------------------------------------------------- determinism
def test_same_seed_is_bit_identical_other_seed_changes_only_the_noise():
    a, b = S.make_case("A2", seed=3), S.make_case("A2", seed=3)
    for x, y in [(a.scan.vertices, b.scan.vertices), (a.scan.faces, b.scan.faces), (a.cad.vertices, b.cad.vertices),
                 (a.manufactured.vertices, b.manufactured.vertices), (a.kda, b.kda), (a.noise, b.noise)]:
        assert np.array_equal(x, y)
    c = S.make_case("A2", seed=4)
    assert np.array_equal(a.scan.faces, c.scan.faces)
    assert np.array_equal(a.manufactured.vertices[:, :2], c.manufactured.vertices[:, :2])
    assert not np.array_equal(a.noise, c.noise)
    assert np.array_equal(a.kda, c.kda)


def test_unknown_case_name_raises():
    with pytest.raises(InputError, match="unknown case 'Z9'; choose one of A1, A2"):
        S.make_case("Z9")


def test_subdivided_needs_a_made_case():
    c = case("A1")
    bare = S.Case(c.name, c.cad, c.scan, c.manufactured, c.defects, c.kda, c.defect_vertex_ids, c.pose,
                  c.noise_sigma_mm, c.info)
    with pytest.raises(InputError, match="make_case"):
        S.subdivided(bare)


# ---------------------------------------------------------------- files
def test_write_case_round_trip(tmp_path):
    c = case("B")
    paths = S.write_case(c, tmp_path / "B")
    assert {"cad", "scan", "manufactured", "truth"} <= set(paths)
    for key in ("cad", "scan", "manufactured"):
        head = paths[key].read_bytes()[:400]
        assert b"units mm" in head
    truth = json.loads(paths["truth"].read_text())
    assert truth["units"] == "mm" and truth["name"] == "B"
    assert np.array_equal(truth["kda"], c.kda)
    assert np.array_equal(truth["pose"], c.pose)
    assert set(truth["defect_vertex_ids"]) == set(c.defect_vertex_ids)
    for k, v in c.defect_vertex_ids.items():
        assert np.array_equal(truth["defect_vertex_ids"][k], v)
    with np.load(paths["arrays"]) as z:
        assert np.array_equal(z["noise"], c.noise)
    d0 = next(d for d in truth["defects"] if d["kind"] == "hole")
    assert {"centre", "radius", "normal", "direction"} <= set(d0["params"])
    z0 = next(d for d in truth["defects"] if d["kind"] == "contour")
    assert np.asarray(z0["params"]["polyline"]).shape[1] == 3
    scan, _ = read_mesh(paths["scan"])
    assert np.array_equal(scan.vertices, c.scan.vertices) and np.array_equal(scan.faces, c.scan.faces)
    assert "kda" not in scan.point_data  # a scan must not carry its own ground truth
    man, _ = read_mesh(paths["manufactured"])
    assert np.array_equal(man.vertices, c.manufactured.vertices)
    assert np.array_equal(man.point_data["kda"], c.kda)
    zones = json.loads(paths["zones"].read_text())
    assert zones["units"] == "mm"
    assert len(zones["zones"]) == sum(d.kind == "contour" for d in c.defects)


# ---------------------------------------------------------------- over-sampling
def test_subdivided_scan_samples_the_same_part():
    c = case("A1")
    sub = S.subdivided(c, n_vertices=16_000, seed=5)
    assert sub.info["subdivision_levels"] == 1
    n0 = c.scan.n_vertices
    assert 3.5 * n0 < sub.scan.n_vertices < 4.5 * n0
    assert sub.cad is c.cad
    assert np.array_equal(sub.manufactured.vertices[:n0, :2], c.manufactured.vertices[:, :2])
    assert not np.array_equal(sub.noise[:n0], c.noise)
    for d in (d for d in sub.defects if d.kind == "hole"):
        ids = sub.defect_vertex_ids[d.id]
        assert len(ids) == 2 * len(c.defect_vertex_ids[d.id])
        centre, radius = fit_circle(sub.manufactured.vertices[ids, :2])
        assert radius == pytest.approx(d.params["radius"], abs=1e-6)
        assert np.linalg.norm(centre - d.params["centre"][:2]) == pytest.approx(d.amplitude_mm, abs=1e-6)
    m0, s0 = sub.noise_free()
    strain = np.abs(s0.edge_lengths() / m0.edge_lengths() - 1.0)
    assert np.quantile(strain, 0.99) < 1e-4
    assert sub.info["sag_mm"] == pytest.approx(c.info["sag_mm"], rel=1e-3)
    assert np.std(sub.noise) == pytest.approx(sub.noise_sigma_mm, rel=0.05)


# ---------------------------------------------------------------- scans as real parts are scanned (issue 10)
def test_clean_conditions_build_the_paper_cases_unchanged():
    a, b = case("A1"), S.make_case("A1", conditions=S.ScanConditions())
    assert np.array_equal(a.scan.vertices, b.scan.vertices) and np.array_equal(a.scan.faces, b.scan.faces)
    assert "scan_conditions" not in a.info and not a.clutter_vertex_ids


def test_real_cases_share_one_part_and_clutter_is_exact():
    r1 = case("R1")
    for name, kinds in (("R2", {"bars"}), ("R3", {"table", "touching"})):
        c = case(name)
        assert set(c.clutter_vertex_ids) == kinds
        m = c.clutter_mask()
        keep = np.flatnonzero(~m)
        assert np.array_equal(c.scan.vertices[keep], r1.scan.vertices)  # same part, same noise, same order
        new = np.full(c.scan.n_vertices, -1)
        new[keep] = np.arange(len(keep))
        assert np.array_equal(new[c.scan.faces[(~m[c.scan.faces]).all(axis=1)]], r1.scan.faces)
        for k, ids in c.defect_vertex_ids.items():
            assert np.array_equal(new[ids], r1.defect_vertex_ids[k]) and not m[ids].any()
        assert np.all(c.kda[m] == 0) and 0 < m[: len(m) // 2].sum() < m.sum()  # interleaved, not appended


def test_support_bars_are_separate_pieces_ten_millimetres_below_the_part():
    from scipy.spatial import cKDTree

    from bofr_core.isolate import vertex_pieces

    c = case("R2")
    bars = c.clutter_vertex_ids["bars"]
    part = np.flatnonzero(~c.clutter_mask())
    assert 0.07 < len(bars) / len(part) < 0.11  # "about 9 %"
    d, _ = cKDTree(c.scan.vertices[part]).query(c.scan.vertices[bars])
    assert d.min() > 9.5
    labels, k = vertex_pieces(c.scan)
    assert k == 3 and set(labels[bars]) == {1, 2}


def test_touching_tab_is_joined_to_the_outer_edge_and_beyond_it():
    c = case("R3")
    tab = c.clutter_vertex_ids["touching"]
    on_tab = np.isin(c.scan.faces, tab)
    joint = c.scan.faces[on_tab.any(axis=1) & ~on_tab.all(axis=1)]
    part_side = np.setdiff1d(joint.ravel(), tab)
    assert len(part_side) >= 5 and not c.clutter_mask()[part_side].any()
    man = c.manufactured.vertices
    assert man[tab, 1].max() < 0.0 or man[tab, 0].min() > 480.0 or man[tab, 1].min() > 350.0 or man[tab, 0].max() < 0


def test_occlusions_cut_the_edge_and_keep_clear_of_the_defects():
    c = case("R1")
    patches = c.info["occlusions"]
    assert len(patches) == 4 and sum(p["cuts_edge"] for p in patches) == 2
    assert all(p["removed_vertices"] > 0 for p in patches)
    for d in c.defects:  # hole loops whole, zones and dents untouched
        if d.kind == "hole":
            assert len(c.defect_vertex_ids[d.id]) >= 16
    counts = np.bincount(c.scan.boundary_edges.ravel(), minlength=c.scan.n_vertices)
    assert set(np.unique(counts)) <= {0, 2}  # a manifold sheet: no bow ties
    assert len(c.scan.boundary_loops) == 3 + 1 + 2  # holes, contour, the two inner patches
    with pytest.raises(InputError, match="clean scans only"):
        S.subdivided(c)


def test_uneven_density_doubles_one_half():
    c = case("R1")
    u = c.manufactured.vertices[:, 0]
    assert 1.7 < (u < 240).sum() / (u >= 240).sum() < 2.3


@pytest.mark.parametrize("name", ["S1", "S2"])
def test_doubly_curved_skin_with_an_elastic_free_state(name):
    c = case(name)
    assert c.info["cad_max_chord_mm"] <= 0.010 and c.cad.n_vertices < c.scan.n_vertices
    fs = c.info["free_state"]
    assert c.info["sag_mm"] == pytest.approx(3.0, abs=1e-9)
    assert 3e-4 < fs["membrane_strain_rms"] < 1e-3 and fs["membrane_strain_max"] == pytest.approx(3.0 / 2500, rel=0.05)
    emb = c._state.bender.nominal
    m0, _ = c.noise_free()
    uv = c._state.uv
    pts, _ = emb.map(uv, c._state.man_sheet.dent_height(uv))
    assert np.abs(m0.vertices - pts).max() < 1e-9  # the truth lies on the nominal surface (+ dents)
    for d in (d for d in c.defects if d.kind == "hole" and d.amplitude_mm > 0):
        shift = d.params["manufactured_centre"] - d.params["centre"]
        n = d.params["normal"]
        assert d.amplitude_mm == pytest.approx(np.linalg.norm(shift - (shift @ n) * n), abs=1e-12)


def test_point_cloud_output_and_clutter_truth_on_disk(tmp_path):
    from bofr_core.io._points import is_point_cloud, read_points

    c = S.make_case("A1", conditions=S.ScanConditions(clutter=("bars",), points="xyz"))
    paths = S.write_case(c, tmp_path)
    assert paths["scan"].name == "scan.xyz" and is_point_cloud(paths["scan"])
    pts, _, _ = read_points(paths["scan"])
    assert np.array_equal(pts, c.scan.vertices)
    truth = json.loads(paths["truth"].read_text())
    assert np.array_equal(truth["clutter_vertex_ids"]["bars"], c.clutter_vertex_ids["bars"])
    assert truth["info"]["scan_conditions"]["points"] == "xyz"


def test_synth_cli_options(tmp_path):
    from bofr_core.cli import main

    assert main(["synth", "R4", "-o", str(tmp_path / "r4"), "--quiet"]) == 0
    assert (tmp_path / "r4" / "scan.ply").read_bytes().count(b"element face") == 0
    assert main(["synth", "A1", "-o", str(tmp_path / "a"), "--occlusions", "2", "--uneven", "--quiet"]) == 0
    truth = json.loads((tmp_path / "a" / "truth.json").read_text())
    assert truth["info"]["scan_conditions"] == {"clutter": [], "occlusions": 2, "uneven": True, "points": None}
    assert main(["synth", "A1", "-o", str(tmp_path / "b"), "--clutter", "bars,magnets"]) == 2
