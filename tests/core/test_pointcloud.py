"""Point clouds: reading text and faceless PLY scans, and meshing them with every point a vertex."""
from __future__ import annotations

import numpy as np
import pytest

from bofr_core.errors import InputError
from bofr_core.io._points import is_point_cloud, read_point_ply, read_point_text, read_points, write_points
from bofr_core.mesh import Mesh
from bofr_core.pointcloud import MIN_POINTS, conformal_map, mesh_points
from bofr_core.synthetic import make_case

_CACHE: dict = {}


def case(name: str):
    if name not in _CACHE:
        _CACHE[name] = make_case(name)
    return _CACHE[name]


def faces_set(f: np.ndarray) -> set:
    return {tuple(sorted(t)) for t in f.tolist()}


# ---------------------------------------------------------------- reading
def test_text_points_with_comments_header_separators_and_normals(tmp_path):
    p = tmp_path / "scan.xyz"
    p.write_text("// exported by a scanner\nX Y Z NX NY NZ\n"
                 "1.5, 2, 3, 0, 0, 1\n# a comment between points\n\n"
                 "4;5;6;0;1;0\n7\t8\t9\t1\t0\t0\n")
    pts, nrm = read_point_text(p)
    assert np.array_equal(pts, [[1.5, 2, 3], [4, 5, 6], [7, 8, 9]])
    assert np.array_equal(nrm, [[0, 0, 1], [0, 1, 0], [1, 0, 0]])


def test_pts_count_line_and_intensity_columns_are_not_normals(tmp_path):
    p = tmp_path / "scan.pts"
    p.write_text("3\n0 0 0 120 10 20 30\n1 0 0 118 10 20 30\n0 1 0 119 10 20 30\n")
    pts, nrm = read_point_text(p)
    assert pts.shape == (3, 3) and nrm is None


@pytest.mark.parametrize("body, match", [
    ("1 2 3\n4 5\n", r"line 2: '4 5' is not a point"),
    ("1 2 3\nhello world again\n", "line 2"),
    ("# nothing but comments\n", "no points found"),
    ("1 2 nan\n", "NaN, infinite or absurd"),
])
def test_bad_text_points_name_the_line_and_the_fix(tmp_path, body, match):
    p = tmp_path / "bad.txt"
    p.write_text(body)
    with pytest.raises(InputError, match=match):
        read_point_text(p)


def test_write_and_read_back_exactly_as_ply_and_text(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(200, 3)) * 100.0
    nrm = rng.normal(size=(200, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    for name in ("c.ply", "c.xyz", "c.asc"):
        write_points(tmp_path / name, pts, nrm, comment="test")
        back, bn, _ = read_points(tmp_path / name)
        assert np.array_equal(back, pts)
        assert np.allclose(bn, nrm, atol=1e-15)
        assert is_point_cloud(tmp_path / name)
    assert b"element face" not in (tmp_path / "c.ply").read_bytes()[:500]
    with pytest.raises(InputError, match="not a point-cloud format"):
        read_points(tmp_path / "c.stl")


def test_a_ply_with_faces_is_a_mesh_not_a_point_cloud(tmp_path):
    from bofr_core.io import write_mesh

    write_mesh(tmp_path / "m.ply", case("A1").cad)
    assert not is_point_cloud(tmp_path / "m.ply")
    with pytest.raises(InputError, match="it is a mesh"):
        read_point_ply(tmp_path / "m.ply")


# ---------------------------------------------------------------- meshing
def test_conformal_map_of_a_bent_sheet_is_its_development():
    c = case("A1")
    uv = conformal_map(c.scan)
    m = c.manufactured.vertices[:, :2]  # the flat truth: the free state is an isometric bend of it
    # the map is the development up to a similarity: compare edge lengths up to one scale
    e = c.scan.edges
    la = np.linalg.norm(uv[e[:, 0]] - uv[e[:, 1]], axis=1)
    lb = np.linalg.norm(m[e[:, 0]] - m[e[:, 1]], axis=1)
    ratio = la / lb
    assert np.std(ratio) / np.mean(ratio) < 2e-3


@pytest.mark.parametrize("name", ["A1", "B", "C"])
def test_points_of_a_mesh_scan_give_back_its_triangles(name):
    c = case(name)
    m = mesh_points(c.scan.vertices)
    assert m.vertices is not c.scan.vertices and np.array_equal(m.vertices, c.scan.vertices)
    assert faces_set(m.faces) == faces_set(c.scan.faces)  # holes, contour and interior recovered


def test_occluded_uneven_scan_keeps_its_holes_and_contour():
    c = case("R1")
    m = mesh_points(c.scan.vertices)
    common = faces_set(m.faces) & faces_set(c.scan.faces)
    assert len(common) > 0.99 * c.scan.n_faces
    for d in c.defects:  # every hole loop is a boundary loop of the new mesh
        if d.kind == "hole":
            ids = set(c.defect_vertex_ids[d.id].tolist())
            assert any(set(lp.tolist()) == ids for lp in m.boundary_loops)
    assert set(c.defect_vertex_ids["contour-A"].tolist()) <= set(m.boundary_vertices.tolist())


def test_support_bars_under_the_part_stay_separate_pieces():
    from bofr_core.isolate import vertex_pieces

    c = case("R2")
    m = mesh_points(c.scan.vertices)
    labels, k = vertex_pieces(m)
    assert k == 3
    clutter = c.clutter_mask()
    for i in range(k):  # no piece mixes part and bars
        assert clutter[labels == i].all() or not clutter[labels == i].any()


def test_too_few_points_is_an_input_error():
    with pytest.raises(InputError, match=f"at least {MIN_POINTS}"):
        mesh_points(np.random.default_rng(1).normal(size=(MIN_POINTS - 1, 3)))


def test_load_scan_reads_a_point_cloud_and_keeps_the_input_order(tmp_path):
    from bofr_core.scan_part import load_scan

    c = case("A1")
    write_points(tmp_path / "scan.xyz", c.scan.vertices)
    mesh, info = load_scan(tmp_path / "scan.xyz")
    assert info.validation["point_cloud"] and info.n_vertices == c.scan.n_vertices
    assert np.array_equal(mesh.vertices, c.scan.vertices)
    assert isinstance(mesh, Mesh) and mesh.n_faces == c.scan.n_faces
