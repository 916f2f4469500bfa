"""Tests of bofr_core.io: every format, vertex-order preservation, repairs,
bad inputs, bit-exact round trips, atomic writes, and legacy VTK/VTP files read
exactly as VTK's own readers read them.

(Over 500 lines: one short test per format and rule; hostile input and the
fuzz corpus are in test_io_fuzz.py.)"""
from __future__ import annotations

import json
import os
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from bofr_core.errors import InputError
from bofr_core.files import atomic_write_bytes, atomic_write_text
from bofr_core.io import (ValidationReport, read_mesh,
                          write_mesh)
from bofr_core.mesh import Mesh

# A 10 mm square made of two triangles plus a quad next to it, with the vertex
# order deliberately shuffled so that any reordering reader is caught.
SQ = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0], [20, 0, 1], [20, 10, 1]], float)
SQ_TRIS = np.array([[0, 1, 2], [0, 2, 3]])
SQ_QUAD = [1, 4, 5, 2]
PERM = np.array([4, 2, 0, 5, 1, 3])  # file vertex i is SQ[PERM[i]]
INV = np.argsort(PERM)  # SQ vertex j is file vertex INV[j]
V = SQ[PERM]
TRIS = INV[SQ_TRIS]
QUAD = INV[SQ_QUAD]
FAN = np.array([[QUAD[0], QUAD[1], QUAD[2]], [QUAD[0], QUAD[2], QUAD[3]]])


def grid_mesh(nx=4, ny=3, h=10.0) -> Mesh:
    x, y = np.meshgrid(np.arange(nx) * h, np.arange(ny) * h, indexing="ij")
    v = np.column_stack([x.ravel(), y.ravel(), 0.1 * x.ravel() * y.ravel() / h])
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return Mesh(v, np.vstack([np.column_stack([a, b, c]), np.column_stack([a, c, d])]), "grid")


def write(tmp_path, name, content) -> str:
    p = tmp_path / name
    (p.write_bytes if isinstance(content, bytes) else p.write_text)(content)
    return str(p)


def off_text(v=V, faces=(*TRIS.tolist(), QUAD.tolist())) -> str:
    lines = ["OFF", "# shuffled on purpose", f"{len(v)} {len(faces)} 0"]
    lines += [" ".join(repr(float(c)) for c in row) for row in v]
    lines += [" ".join(map(str, [len(f), *f])) for f in faces]
    return "\n".join(lines) + "\n"


def ply_binary(v, faces, bo="<", vtype="f", extra=None) -> bytes:
    """A binary PLY written with struct: vertices x y z [+ extra scalar 'q'], int lists."""
    fmt = {"<": "binary_little_endian", ">": "binary_big_endian"}[bo]
    head = ["ply", f"format {fmt} 1.0", f"element vertex {len(v)}"]
    head += [f"property {'float' if vtype == 'f' else 'double'} {c}" for c in "xyz"]
    if extra is not None:
        head.append("property float q")
    head += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    out = ("\n".join(head) + "\n").encode()
    for i, row in enumerate(v):
        out += struct.pack(f"{bo}3{vtype}", *row)
        if extra is not None:
            out += struct.pack(f"{bo}f", extra[i])
    for f in faces:
        out += struct.pack(f"{bo}B{len(f)}i", len(f), *f)
    return out


def stl_binary(tris_xyz: np.ndarray, header=b"binary test") -> bytes:
    out = header.ljust(80, b" ") + struct.pack("<I", len(tris_xyz))
    for t in tris_xyz:
        out += struct.pack("<12fH", 0, 0, 0, *np.asarray(t, np.float32).ravel(), 0)
    return out


def check_shuffled(mesh, rep, n_fan=1):
    """The file vertices come back exactly, in file order, with the quad fanned."""
    assert np.array_equal(mesh.vertices, V)
    assert np.array_equal(mesh.faces, np.vstack([TRIS, FAN]))
    assert rep.polygons_triangulated == n_fan
    assert any("fan-triangulated" in w for w in rep.warnings)


# ================================================================ formats
def test_off_keeps_order_and_fans_quads(tmp_path):
    mesh, rep = read_mesh(write(tmp_path, "part.off", off_text()))
    check_shuffled(mesh, rep)
    assert mesh.name == "part" and rep.format == "off"
    assert (rep.n_vertices, rep.n_faces) == (6, 4)
    assert rep.bbox_diagonal_mm == pytest.approx(np.linalg.norm([20, 10, 1]))


def test_off_counts_on_header_line_and_colours(tmp_path):
    text = "COFF 3 1 0\n0 0 0 1 0 0 1\n10 0 0 1 0 0 1\n0 10 0 1 0 0 1\n3 0 1 2 255 0 0\n"
    mesh, rep = read_mesh(write(tmp_path, "c.OFF", text))
    assert mesh.n_faces == 1 and np.array_equal(mesh.vertices[1], [10, 0, 0])


def test_obj_keeps_order_slashes_negative_indices(tmp_path):
    lines = ["# obj", "o part"] + [f"v {x!r} {y!r} {z!r}" for x, y, z in V.tolist()]
    lines += ["vt 0 0", "vn 0 0 1", "s off", "l 1 2"]
    lines += [f"f {a + 1}/1/1 {b + 1}//1 {c + 1}" for a, b, c in TRIS.tolist()]
    lines.append("f " + " ".join(str(i - len(V)) for i in QUAD))  # negative (relative) indices
    mesh, rep = read_mesh(write(tmp_path, "part.obj", "\n".join(lines)))
    check_shuffled(mesh, rep)
    assert rep.ignored_cells == 1 and any("ignored" in w for w in rep.warnings)


def test_ply_ascii_keeps_order_and_reads_properties(tmp_path):
    head = ["ply", "format ascii 1.0", "comment hi", f"element vertex {len(V)}",
            "property double x", "property double y", "property double z", "property float quality",
            f"element face {len(TRIS) + 1}", "property list uchar int vertex_indices", "end_header"]
    body = [f"{x!r} {y!r} {z!r} {i}" for i, (x, y, z) in enumerate(V.tolist())]
    body += ["3 " + " ".join(map(str, f)) for f in TRIS] + ["4 " + " ".join(map(str, QUAD))]
    mesh, rep = read_mesh(write(tmp_path, "a.ply", "\n".join(head + body) + "\n"))
    check_shuffled(mesh, rep)
    assert rep.format == "ply-ascii"
    assert np.array_equal(mesh.point_data["quality"], np.arange(6.0))


@pytest.mark.parametrize("bo,fmt", [("<", "ply-binary-le"), (">", "ply-binary-be")])
def test_ply_binary_endianness_mixed_polygons(tmp_path, bo, fmt):
    faces = [*TRIS.tolist(), QUAD.tolist()]  # mixed sizes: variable-length list path
    mesh, rep = read_mesh(write(tmp_path, "b.ply", ply_binary(V, faces, bo, "d", extra=np.arange(6))))
    check_shuffled(mesh, rep)
    assert rep.format == fmt and np.array_equal(mesh.point_data["q"], np.arange(6.0))


def test_ply_binary_float32_triangles_fast_path(tmp_path):
    m = grid_mesh()
    v32 = m.vertices.astype(np.float32)
    mesh, rep = read_mesh(write(tmp_path, "g.ply", ply_binary(v32, m.faces.tolist())))
    assert np.array_equal(mesh.vertices, v32.astype(np.float64))
    assert np.array_equal(mesh.faces, m.faces) and rep.warnings == []


def test_stl_ascii_merges_in_first_occurrence_order(tmp_path):
    facets = [SQ[[2, 0, 1]], SQ[[0, 2, 3]]]
    text = "solid sq\n" + "".join(
        "facet normal 0 0 1\n outer loop\n" + "".join(f"  vertex {x} {y} {z}\n" for x, y, z in f)
        + " endloop\nendfacet\n" for f in facets) + "endsolid sq\n"
    mesh, rep = read_mesh(write(tmp_path, "sq.stl", text))
    assert rep.format == "stl-ascii"
    assert np.array_equal(mesh.vertices, SQ[[2, 0, 1, 3]])
    assert np.array_equal(mesh.faces, [[0, 1, 2], [1, 0, 3]])
    assert rep.unreferenced_vertices == 0 and rep.warnings == []


def test_stl_binary_merges_even_with_solid_header(tmp_path):
    m = grid_mesh()
    data = stl_binary(m.vertices[m.faces], header=b"solid but binary")
    mesh, rep = read_mesh(write(tmp_path, "g.STL", data))
    assert rep.format == "stl-binary" and mesh.n_vertices == m.n_vertices
    # merged vertices in first-occurrence order, faces reproduce the soup exactly
    assert np.array_equal(mesh.vertices[mesh.faces], m.vertices[m.faces])
    first = dict.fromkeys(m.faces.ravel().tolist())
    assert np.array_equal(mesh.vertices, m.vertices[list(first)])


@pytest.mark.parametrize("ext,binary", [(".vtk", True), (".vtk", False), (".vtp", True)])
def test_vtk_vtp_keep_order_and_point_data(tmp_path, ext, binary):
    pv = pytest.importorskip("pyvista")
    faces = np.r_[3, TRIS[0], 3, TRIS[1], 4, QUAD]
    poly = pv.PolyData(V, faces=faces, lines=np.r_[2, 0, 1])
    poly.point_data["h"] = np.arange(6.0)
    poly.point_data["d"] = V * 2
    p = tmp_path / f"s{ext}"
    poly.save(p, binary=binary)
    mesh, rep = read_mesh(p)
    check_shuffled(mesh, rep)
    assert rep.ignored_cells == 1
    assert np.array_equal(mesh.point_data["h"], np.arange(6.0))
    assert np.array_equal(mesh.point_data["d"], V * 2)


def test_vtk_unstructured_grid_surface(tmp_path):
    pv = pytest.importorskip("pyvista")
    cells = np.r_[3, TRIS[0], 3, TRIS[1], 4, QUAD]
    grid = pv.UnstructuredGrid(cells, np.array([5, 5, 9], np.uint8), V)
    grid.save(tmp_path / "u.vtk")
    mesh, rep = read_mesh(tmp_path / "u.vtk")
    check_shuffled(mesh, rep)


def test_vtk_triangle_strips(tmp_path):
    pv = pytest.importorskip("pyvista")
    v = np.array([[0, 0, 0], [0, 10, 0], [10, 0, 0], [10, 10, 0], [20, 0, 0]], float)
    pv.PolyData(v, strips=np.r_[5, 0, 1, 2, 3, 4]).save(tmp_path / "strip.vtp")
    mesh, rep = read_mesh(tmp_path / "strip.vtp")
    # odd triangles of a strip are flipped so that all normals agree
    assert np.array_equal(mesh.faces, [[0, 1, 2], [2, 1, 3], [2, 3, 4]])
    assert np.all(mesh.face_normals()[:, 2] == mesh.face_normals()[0, 2])


def test_ascii_fast_and_general_paths_agree(tmp_path):
    m = Mesh(grid_mesh().vertices * np.e, grid_mesh().faces, "g")
    write_mesh(tmp_path / "fast.off", m)
    text = (tmp_path / "fast.off").read_text().split("\n")
    text.insert(5, "# a comment in the body forces the line-by-line parser")
    slow, _ = read_mesh(write(tmp_path, "slow.off", "\n".join(text)))
    fast, _ = read_mesh(tmp_path / "fast.off")
    assert fast.vertices.tobytes() == slow.vertices.tobytes() == m.vertices.tobytes()
    assert np.array_equal(fast.faces, slow.faces) and np.array_equal(fast.faces, m.faces)
    head = ["ply", "format ascii 1.0", f"element vertex {m.n_vertices}"]
    head += [f"property double {c}" for c in "xyz"]
    head += [f"element face {m.n_faces}", "property list uchar int vertex_indices", "end_header"]
    body = [f"{x!r} {y!r} {z!r}" for x, y, z in m.vertices.tolist()]
    body += [f"3 {a} {b} {c}" for a, b, c in m.faces.tolist()]
    ply, rep = read_mesh(write(tmp_path, "t.ply", "\n".join(head + body)))
    assert ply.vertices.tobytes() == m.vertices.tobytes() and np.array_equal(ply.faces, m.faces)
    assert rep.format == "ply-ascii"


# ================================================================ writing
def test_ply_round_trip_bit_exact_with_point_data(tmp_path):
    m = grid_mesh()
    rng = np.random.default_rng(0)
    v = m.vertices + rng.normal(scale=1e-3, size=m.vertices.shape)
    v[0, 0] = -0.0
    m = Mesh(v, m.faces, "g")
    pd = {"dist": rng.normal(size=m.n_vertices), "disp": rng.normal(size=(m.n_vertices, 3))}
    p = tmp_path / "out.ply"
    write_mesh(p, m, pd, comment="scan registered\nlambda=2")
    header = p.read_bytes().split(b"end_header")[0].decode()
    assert "comment units mm\ncomment scan registered\ncomment lambda=2\n" in header
    assert "format binary_little_endian 1.0" in header and "property double disp_x" in header
    assert "property list uchar int vertex_indices" in header
    back, rep = read_mesh(p)
    assert back.vertices.tobytes() == m.vertices.tobytes()  # bit-exact, -0.0 kept
    assert np.array_equal(back.faces, m.faces)
    assert set(back.point_data) == {"dist", "disp"}
    assert back.point_data["disp"].shape == (m.n_vertices, 3)
    for k in pd:
        assert back.point_data[k].tobytes() == pd[k].tobytes()


def test_write_mesh_uses_mesh_point_data_by_default(tmp_path):
    m = grid_mesh()
    m.point_data["t"] = np.arange(m.n_vertices, dtype=float)
    write_mesh(tmp_path / "a.ply", m)
    write_mesh(tmp_path / "b.ply", m, {})
    assert np.array_equal(read_mesh(tmp_path / "a.ply")[0].point_data["t"], m.point_data["t"])
    assert read_mesh(tmp_path / "b.ply")[0].point_data == {}


@settings(max_examples=25, deadline=None)
@given(perm=st.permutations(range(12)),
       jitter=hnp.arrays(np.float64, (12, 3), elements=st.floats(-0.3, 0.3, width=64)),
       scalar=hnp.arrays(np.float64, 12, elements=st.floats(allow_nan=True, allow_infinity=True)))
def test_ply_round_trip_property(tmp_path_factory, perm, jitter, scalar):
    g = grid_mesh()  # spacing 10 mm: jitter keeps every triangle non-degenerate
    perm = np.asarray(perm)
    inv = np.argsort(perm)
    m = Mesh(g.vertices[perm] + jitter, inv[g.faces], "h")
    p = tmp_path_factory.mktemp("rt") / "h.ply"
    write_mesh(p, m, {"s": scalar})
    back, rep = read_mesh(p)
    assert back.vertices.tobytes() == m.vertices.tobytes()
    assert np.array_equal(back.faces, m.faces)
    assert back.point_data["s"].tobytes() == scalar.tobytes()
    assert rep.warnings == []


def test_stl_write_read(tmp_path):
    m = grid_mesh()  # float32-representable coordinates, faces visit vertices in order
    p = tmp_path / "g.stl"
    write_mesh(p, m, comment="nominal")
    data = p.read_bytes()
    assert data.startswith(b"BOFR Inspect, units mm nominal") and len(data) == 84 + 50 * m.n_faces
    back, rep = read_mesh(p)
    assert np.array_equal(back.vertices[back.faces], m.vertices[m.faces])
    assert back.n_vertices == m.n_vertices


def test_off_write_read_exact(tmp_path):
    m = Mesh(grid_mesh().vertices * np.pi, grid_mesh().faces, "g")
    p = tmp_path / "g.off"
    write_mesh(p, m, comment="c")
    assert p.read_text().startswith("OFF\n# units: mm\n# c\n")
    back, _ = read_mesh(p)
    assert back.vertices.tobytes() == m.vertices.tobytes() and np.array_equal(back.faces, m.faces)


def test_write_refuses_unknown_extension_and_bad_point_data(tmp_path):
    m = grid_mesh()
    with pytest.raises(InputError, match=r"out\.xyz.*\.ply"):
        write_mesh(tmp_path / "out.xyz", m)
    p = tmp_path / "keep.ply"
    p.write_bytes(b"old")
    with pytest.raises(ValueError, match="shape"):
        write_mesh(p, m, {"bad": np.zeros(3)})
    with pytest.raises(ValueError, match="name"):
        write_mesh(p, m, {"has space": np.zeros(m.n_vertices)})
    assert p.read_bytes() == b"old"


# ================================================================ atomic writes
def leftovers(d):
    return sorted(f for f in os.listdir(d) if f.endswith(".tmp"))


def test_atomic_write_failure_keeps_old_file(tmp_path, monkeypatch):
    p = tmp_path / "r.ply"
    p.write_bytes(b"old content")

    def boom(*a):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", boom)  # after the data went to the temporary file
    with pytest.raises(InputError, match=r"r\.ply.*unchanged"):
        write_mesh(p, grid_mesh())
    assert p.read_bytes() == b"old content" and leftovers(tmp_path) == []


def test_atomic_write_interrupted_mid_write(tmp_path, monkeypatch):
    p = tmp_path / "r.json"
    p.write_text("{}")
    real_fdopen = os.fdopen

    class Flaky:
        def __init__(self, f):
            self.f, self.n = f, 0

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

        def write(self, b):
            self.n += 1
            if self.n > 1:
                raise KeyboardInterrupt  # not an OSError: must propagate unchanged
            return self.f.write(b)

    monkeypatch.setattr("bofr_core.files._CHUNK", 4)
    monkeypatch.setattr(os, "fdopen", lambda *a, **k: Flaky(real_fdopen(*a, **k)))
    with pytest.raises(KeyboardInterrupt):
        atomic_write_text(p, '{"a": 1}')
    assert p.read_text() == "{}" and leftovers(tmp_path) == []


def test_atomic_write_helpers(tmp_path):
    p = tmp_path / "x.txt"
    atomic_write_text(p, "é\n")
    atomic_write_bytes(tmp_path / "y.bin", b"\0\1")
    assert p.read_bytes() == "é\n".encode() and (tmp_path / "y.bin").read_bytes() == b"\0\1"
    with pytest.raises(InputError, match="missing_dir"):
        atomic_write_text(tmp_path / "missing_dir" / "x.txt", "x")


# ================================================================ bad inputs
def raises(path, *patterns):
    with pytest.raises(InputError) as exc:
        read_mesh(path)
    msg = str(exc.value)
    assert os.path.basename(str(path)) in msg, msg
    for pat in patterns:
        assert pat in msg, msg
    return msg


def test_missing_directory_unknown_extension(tmp_path):
    raises(tmp_path / "nope.stl", "not found")
    (tmp_path / "d.ply").mkdir()
    raises(tmp_path / "d.ply", "folder")
    raises(write(tmp_path, "part.step", "x"), "unknown mesh format", ".stl", ".vtp")


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root can read anything")
def test_unreadable(tmp_path):
    p = write(tmp_path, "locked.off", off_text())
    os.chmod(p, 0)
    raises(p, "cannot read")


def test_permission_error_is_input_error(tmp_path, monkeypatch):
    p = write(tmp_path, "denied.ply", "ply")

    def deny(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(os, "open", deny)  # only while read_mesh opens the file
    raises(p, "cannot read", "Permission denied")


def test_empty_and_point_cloud(tmp_path):
    raises(write(tmp_path, "e.off", "OFF\n0 0 0\n"), "no vertices")
    raises(write(tmp_path, "e.stl", "solid x\nendsolid x\n"), "no vertices")
    raises(write(tmp_path, "e.obj", ""), "no vertices")
    cloud = ply_binary(V, [])
    raises(write(tmp_path, "cloud.ply", cloud), "no faces: this is a point cloud of 6 points", "mesh it first")
    raises(write(tmp_path, "cloud.obj", "v 0 0 0\nv 1 0 0\n"), "point cloud of 2 points")


def test_nan_and_out_of_range(tmp_path):
    v = V.copy()
    v[2, 1] = np.nan
    v[4, 0] = np.inf
    raises(write(tmp_path, "nan.off", off_text(v)), "2 vertices", "NaN", "first: vertex 2")
    raises(write(tmp_path, "oob.off", off_text(faces=[[0, 1, 2], [0, 1, 9]])), "out of range",
           "face 1", "vertex 9")
    raises(write(tmp_path, "oob.ply", ply_binary(V, [[0, 1, -1]])), "out of range")
    raises(write(tmp_path, "zero.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n"), "line 4")


def test_truncated_binary_stl(tmp_path):
    data = stl_binary(grid_mesh().vertices[grid_mesh().faces])
    raises(write(tmp_path, "t.stl", data[:-7]), "announces 12 triangles", "truncated")
    raises(write(tmp_path, "s.stl", data[:50]), "too short")


def test_truncated_binary_ply(tmp_path):
    m = grid_mesh()
    data = ply_binary(m.vertices, m.faces.tolist())
    head = data.index(b"end_header\n") + len(b"end_header\n")
    raises(write(tmp_path, "tv.ply", data[:head + 12 * 5]), "truncated", "12 'vertex'", "after 5")
    raises(write(tmp_path, "tf.ply", data[:-3]), "truncated", "12 'face'")
    mixed = ply_binary(V, [*TRIS.tolist(), QUAD.tolist()])
    raises(write(tmp_path, "tm.ply", mixed[:-2]), "truncated", "'face'")
    raises(write(tmp_path, "nh.ply", data[:40]), "end_header")


def test_malformed_ascii(tmp_path):
    raises(write(tmp_path, "n.off", "OFF\n3 1 0\n0 0 0\n1 x 0\n0 1 0\n3 0 1 2\n"), "line 4")
    raises(write(tmp_path, "c.off", "OFF\n"), "counts")
    raises(write(tmp_path, "s.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n"), "truncated", "2 of the 3 vertices")
    raises(write(tmp_path, "f.off", "OFF\n3 2 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2"), "truncated",
           "1 of the 2 faces")
    raises(write(tmp_path, "v.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                 "property float y\nproperty float z\nend_header\n0 0 0\n1 0 0"), "truncated", "2 of the 3")
    raises(write(tmp_path, "n.obj", "v 0 0 0\nv 1 0 0\nv 0 1 oops\nf 1 2 3\n"), "line 3")
    raises(write(tmp_path, "n.stl", "solid a\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\n"
                 "vertex 1 0 zz\n"), "line 5")
    raises(write(tmp_path, "t.stl", "solid a\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\n"),
           "truncated")
    ply = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n" \
          "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
    raises(write(tmp_path, "a.ply", ply + "0 0 0\n1 0 0\n0 1 bad\n3 0 1 2\n"), "line 12")
    raises(write(tmp_path, "b.ply", ply + "0 0 0\n1 0 0\n0 1 0\n"), "0 of the 1 'face'")
    raises(write(tmp_path, "h.ply", ply.replace("float y", "flot y") + "0 0 0\n"), "line 5")


def test_corrupt_vtk_files(tmp_path):
    raises(write(tmp_path, "bad.vtp", "<VTKFile garbage"), "not a readable VTK XML file", "line 1")
    raises(write(tmp_path, "bad.vtk", "# vtk DataFile Version 3.0\nx\nASCII\nDATASET POLYDATA\n"
                 "POINTS 4 float\n0 0 0 1 0 0\n"), "byte 66", "ends after 6 of the 12 coordinates of the 4 POINTS")
    raises(write(tmp_path, "img.vtk", "# vtk DataFile Version 3.0\nx\nASCII\n"
                 "DATASET STRUCTURED_POINTS\n"), "STRUCTURED_POINTS")
    raises(write(tmp_path, "notvtk.vtk", "hello"), "not a legacy VTK")
    pv = pytest.importorskip("pyvista")
    g = grid_mesh(20, 20)
    pv.PolyData(g.vertices, faces=np.c_[np.full(g.n_faces, 3), g.faces].ravel()).save(
        tmp_path / "full.vtk", binary=True)
    data = (tmp_path / "full.vtk").read_bytes()
    raises(write(tmp_path, "cut.vtk", data[:len(data) // 2]), "POLYGONS connectivity", "truncated")


# ================================================================ repairs and warnings
def test_degenerate_duplicate_unreferenced(tmp_path):
    v = np.vstack([SQ, [[5, 0, 0], [99, 99, 0]]])  # 6: on edge 0-1 (collinear); 7: unused
    faces = [[0, 1, 2], [0, 2, 3], [0, 0, 1], [0, 6, 1], [2, 0, 1], [1, 4, 5], [1, 5, 2]]
    mesh, rep = read_mesh(write(tmp_path, "r.off", off_text(v, faces)))
    assert rep.degenerate_faces == 2 and rep.duplicate_faces == 1
    assert np.array_equal(mesh.faces, [[0, 1, 2], [0, 2, 3], [1, 4, 5], [1, 5, 2]])
    assert rep.unreferenced_vertices == 2 and mesh.n_vertices == 8  # kept, indices stable
    text = " | ".join(rep.warnings)
    assert "2 degenerate faces" in text and "1 duplicate faces" in text
    assert "2 vertices are not used" in text


def test_nonmanifold_edge(tmp_path):
    v = np.array([[0, 0, 0], [10, 0, 0], [5, 8, 0], [5, -8, 0], [5, 0, 8]], float)
    mesh, rep = read_mesh(write(tmp_path, "nm.off", off_text(v, [[0, 1, 2], [1, 0, 3], [0, 1, 4]])))
    assert rep.nonmanifold_edges == 1 and any("non-manifold" in w for w in rep.warnings)


def test_all_degenerate(tmp_path):
    raises(write(tmp_path, "flat.off", off_text(SQ, [[0, 1, 1], [0, 0, 0]])), "degenerate")


@pytest.mark.parametrize("scale,word", [(1e-3, "metres"), (1 / 25.4, "inches"), (1000.0, "micrometres")])
def test_size_warnings(tmp_path, scale, word):
    mesh, rep = read_mesh(write(tmp_path, "s.off", off_text(V * scale)))
    assert any(word in w and "millimetres" in w for w in rep.warnings), rep.warnings


def test_report_is_json_serialisable(tmp_path):
    mesh, rep = read_mesh(write(tmp_path, "part.off", off_text()))
    assert isinstance(rep, ValidationReport)
    d = json.loads(json.dumps(rep.to_dict()))
    assert d["path"].endswith("part.off") and d["polygons_triangulated"] == 1
    assert d["n_faces"] == 4 and isinstance(d["warnings"], list)


# ================================================================ VTK files: same as VTK's own readers
def _vtk_poly(dtype):
    """A polydata with polygons, a strip, a line, a vertex, point data of every kind and cell data."""
    from vtkmodules.util.numpy_support import numpy_to_vtk
    from vtkmodules.vtkCommonCore import vtkPoints
    from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData

    def cells(lists):
        ca = vtkCellArray()
        for ids in lists:
            ca.InsertNextCell(len(ids), ids)
        return ca

    v = np.random.default_rng(1).normal(size=(9, 3)) * 10
    pd = vtkPolyData()
    pts = vtkPoints()
    pts.SetData(numpy_to_vtk(v.astype(dtype), deep=True))
    pd.SetPoints(pts)
    pd.SetPolys(cells([[0, 1, 2], [2, 3, 4, 5], [5, 6, 7]]))
    pd.SetStrips(cells([[1, 2, 3, 4, 5]]))
    pd.SetLines(cells([[0, 8]]))
    pd.SetVerts(cells([[7]]))
    for name, a in (("s", np.arange(9.0)), ("vec", v * 2), ("two", np.ones((9, 2))),
                    ("ints", np.arange(9, dtype=np.int32)), ("u8", np.arange(9, dtype=np.uint8))):
        arr = numpy_to_vtk(a, deep=True)
        arr.SetName(name)
        pd.GetPointData().AddArray(arr)
    pd.GetPointData().SetActiveScalars("s")
    pd.GetPointData().SetActiveVectors("vec")
    c = numpy_to_vtk(np.arange(6.0), deep=True)
    c.SetName("per_cell")
    pd.GetCellData().AddArray(c)
    return pd


def _vtk_reference(path, reader):
    """What the former VTK-based reader made of ``path``: vertices, polygons + strips, point data."""
    from vtkmodules.util.numpy_support import vtk_to_numpy

    def _strips(counts, flat):  # the former reader's loop
        tris, s = [], 0
        for c in counts:
            ids = flat[s:s + c]
            tris += [(ids[i], ids[i + 1], ids[i + 2]) if i % 2 == 0 else (ids[i + 1], ids[i], ids[i + 2])
                     for i in range(c - 2)]
            s += c
        return np.full(len(tris), 3, dtype=np.int64), np.asarray(tris, dtype=np.int64).ravel()

    reader.SetFileName(str(path))
    reader.Update()
    ds = reader.GetOutput()

    def cl(ca):
        off = vtk_to_numpy(ca.GetOffsetsArray()).astype(np.int64)
        return np.diff(off), vtk_to_numpy(ca.GetConnectivityArray()).astype(np.int64)

    v = vtk_to_numpy(ds.GetPoints().GetData()).astype(np.float64).reshape(-1, 3)
    (pc, pf), (sc, sf) = cl(ds.GetPolys()), _strips(*cl(ds.GetStrips()))
    pd = {}
    for i in range(ds.GetPointData().GetNumberOfArrays()):
        arr = ds.GetPointData().GetArray(i)
        if arr is not None and arr.GetName() and arr.GetNumberOfComponents() in (1, 3):
            pd[arr.GetName()] = vtk_to_numpy(arr).astype(np.float64)
    return v, np.r_[pc, sc], np.r_[pf, sf], pd


def _same_as_vtk(path, reader, ours):
    v, counts, flat, pd = _vtk_reference(path, reader)
    raw = ours(path, path.read_bytes())
    assert raw.vertices.tobytes() == v.tobytes()
    assert np.array_equal(raw.counts, counts) and np.array_equal(raw.flat, flat)
    assert raw.ignored_cells == 2 and list(raw.point_data) == list(pd) == ["s", "vec", "ints", "u8"]
    for k in pd:
        assert raw.point_data[k].tobytes() == pd[k].tobytes()


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("version", [42, 51])
@pytest.mark.parametrize("binary", [False, True])
def test_legacy_vtk_reads_as_vtk_does(tmp_path, dtype, version, binary):
    from vtkmodules.vtkIOLegacy import vtkPolyDataReader, vtkPolyDataWriter

    from bofr_core.io._vtk import _read_vtk

    w = vtkPolyDataWriter()
    w.SetInputData(_vtk_poly(dtype))
    w.SetFileName(str(tmp_path / "p.vtk"))
    w.SetFileVersion(version)
    (w.SetFileTypeToBinary if binary else w.SetFileTypeToASCII)()
    w.Write()
    _same_as_vtk(tmp_path / "p.vtk", vtkPolyDataReader(), _read_vtk)


@pytest.mark.parametrize("mode", ["ascii", "binary", "raw", "base64"])
@pytest.mark.parametrize("compressor", ["None", "ZLib", "LZMA", "LZ4"])
@pytest.mark.parametrize("header,order", [("UInt32", "LittleEndian"), ("UInt64", "BigEndian")])
def test_vtp_reads_as_vtk_does(tmp_path, mode, compressor, header, order):
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader, vtkXMLPolyDataWriter

    from bofr_core.io._vtp import _read_vtp

    w = vtkXMLPolyDataWriter()
    w.SetInputData(_vtk_poly(np.float32 if order == "BigEndian" else np.float64))
    w.SetFileName(str(tmp_path / "p.vtp"))
    if mode in ("ascii", "binary"):
        (w.SetDataModeToAscii if mode == "ascii" else w.SetDataModeToBinary)()
    else:
        w.SetDataModeToAppended()
        w.SetEncodeAppendedData(mode == "base64")
    getattr(w, f"SetCompressorTypeTo{compressor}")()
    getattr(w, f"SetHeaderTypeTo{header}")()
    getattr(w, f"SetByteOrderTo{order}")()
    w.SetBlockSize(64)  # several compressed blocks per array
    w.Write()
    _same_as_vtk(tmp_path / "p.vtp", vtkXMLPolyDataReader(), _read_vtp)
