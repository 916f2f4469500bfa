"""STEP/IGES nominals (bofr_core.brep): files made here with gmsh's OCC API,
checked against exact geometry and against the mesh path on the same geometry."""
from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest

gmsh = pytest.importorskip("gmsh")

from bofr_core.brep import BrepFeatures, nominal_specs, quiet, read_brep  # noqa: E402
from bofr_core.errors import InputError  # noqa: E402
from bofr_core.measure import identify_defects  # noqa: E402

W, H, FILLET, T = 120.0, 80.0, 10.0, 2.0
HOLES = [((30.0, 40.0), 6.0), ((85.0, 30.0), 4.0)]
R_CYL, L_CYL, ANG = 400.0, 80.0, 0.3  # curved panel: cylinder radius, length along y, angle (rad)
CURVED_HOLES = [(-0.05, 25.0, 5.0), (0.07, 50.0, 4.0)]  # (angle from the crest, y, radius)
SHIFT = {0: (0.30, 0.0), 1: (0.0, -0.15)}  # manufactured hole shifts (mm) in (x, y) / (arc length, y)
EDGE_OFFSET = 0.2  # manufactured flat panel: right edge moved outward by this (mm)


# ------------------------------------------------------------------ geometry made with the kernel
class _Occ:
    """gmsh initialised for writing one model (never left initialised)."""

    def __enter__(self):
        gmsh.initialize(readConfigFiles=False, interruptible=False)
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("t")
        return gmsh.model.occ

    def __exit__(self, *exc):
        gmsh.finalize()


def _write(path: Path) -> Path:
    gmsh.model.occ.synchronize()
    with quiet():  # OpenCASCADE's writers print to fd 1
        gmsh.write(str(path))
    return path


def flat_face(occ, width=W, shifts=None):
    r = occ.addRectangle(0, 0, 0, width, H, roundedRadius=FILLET)
    disks = []
    for i, ((x, y), rad) in enumerate(HOLES):
        dx, dy = (shifts or {}).get(i, (0.0, 0.0))
        disks.append((2, occ.addDisk(x + dx, y + dy, 0, rad, rad)))
    out, _ = occ.cut([(2, r)], disks)
    return out


def make_flat(path: Path, width=W, shifts=None) -> Path:
    with _Occ() as occ:
        flat_face(occ, width, shifts)
        return _write(path)


def make_flat_solid(path: Path) -> Path:
    with _Occ() as occ:
        occ.extrude(flat_face(occ), 0, 0, T)
        return _write(path)


def _cyl_point(a, y, r=R_CYL):
    """Point at angle a from the crest (x = r sin a, z = r cos a - R_CYL)."""
    return np.array([r * np.sin(a), y, r * np.cos(a) - R_CYL])


def _radial_cutters(occ, shifts=None):
    tools = []
    for i, (a, y, rad) in enumerate(CURVED_HOLES):
        ds, dy = (shifts or {}).get(i, (0.0, 0.0))
        a2 = a + ds / R_CYL
        p0, p1 = _cyl_point(a2, y + dy, R_CYL - 20), _cyl_point(a2, y + dy, R_CYL + 20)
        tools.append((3, occ.addCylinder(*p0, *(p1 - p0), rad)))
    return tools


def make_curved(path: Path, shifts=None) -> Path:
    """A cylindrical surface patch with two holes drilled radially."""
    with _Occ() as occ:
        c = occ.addPoint(0, 0, -R_CYL)
        a = occ.addPoint(*_cyl_point(-ANG / 2, 0))
        b = occ.addPoint(*_cyl_point(ANG / 2, 0))
        arc = occ.addCircleArc(a, c, b)
        ext = occ.extrude([(1, arc)], 0, L_CYL, 0)
        face = [d for d in ext if d[0] == 2]
        occ.cut(face, _radial_cutters(occ, shifts))
        return _write(path)


def make_curved_solid(path: Path) -> Path:
    """A curved thin solid: the annular sector R..R+T extruded along y, two radial holes."""
    with _Occ() as occ:
        c = occ.addPoint(0, 0, -R_CYL)
        pts = [occ.addPoint(*_cyl_point(s * ANG / 2, 0, r)) for r in (R_CYL, R_CYL + T) for s in (-1, 1)]
        inner, outer = occ.addCircleArc(pts[0], c, pts[1]), occ.addCircleArc(pts[2], c, pts[3])
        loop = occ.addCurveLoop([inner, occ.addLine(pts[1], pts[3]), -outer, occ.addLine(pts[2], pts[0])])
        ext = occ.extrude([(2, occ.addPlaneSurface([loop]))], 0, L_CYL, 0)
        occ.cut([d for d in ext if d[0] == 3], _radial_cutters(occ))
        return _write(path)


def make_assembly(path: Path) -> Path:
    with _Occ() as occ:
        occ.addBox(0, 0, 0, 10, 10, 1)
        occ.addBox(20, 0, 0, 10, 10, 1)
        return _write(path)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("brep")
    f = {
        "flat_step": make_flat(d / "flat.step"),
        "flat_iges": make_flat(d / "flat.iges"),
        "flat_man": make_flat(d / "flat_man.step", width=W + EDGE_OFFSET, shifts=SHIFT),
        "curved": make_curved(d / "curved.stp"),
        "curved_man": make_curved(d / "curved_man.stp", shifts=SHIFT),
        "solid": make_flat_solid(d / "solid.step"),
        "curved_solid": make_curved_solid(d / "curved_solid.step"),
        "assembly": make_assembly(d / "assembly.step"),
    }
    text = f["flat_step"].read_text()
    assert "SI_UNIT(.MILLI.,.METRE.)" in text
    (d / "metre.step").write_text(text.replace("SI_UNIT(.MILLI.,.METRE.)", "SI_UNIT($,.METRE.)"))
    f["metre"] = d / "metre.step"
    (d / "nounit.step").write_text(text.replace("LENGTH_UNIT()", "").replace("SI_UNIT(.MILLI.,.METRE.)", ""))
    f["nounit"] = d / "nounit.step"
    itext = f["flat_iges"].read_text()
    assert "2,2HMM" in itext
    (d / "inch.iges").write_text(itext.replace("2,2HMM", "1,2HIN"))  # same length: the columns stay
    f["inch"] = d / "inch.iges"
    (d / "empty.step").write_bytes(b"")
    f["empty"] = d / "empty.step"
    (d / "garbage.step").write_text("ISO-10303-21;\nHEADER;\nthis is not STEP\n")
    f["garbage"] = d / "garbage.step"
    return f


@pytest.fixture(scope="module")
def flat(files):
    return read_brep(files["flat_step"])


@pytest.fixture(scope="module")
def curved(files):
    return read_brep(files["curved"])


# ------------------------------------------------------------------ tessellation and features
def test_flat_step_features_are_exact(flat):
    mesh, feats, info = flat
    assert info.body == "surface" and info.unit == "MM" and info.warnings == []
    assert info.chord_error_mm <= 0.005 and info.n_holes == 2 and info.n_edges == 8
    assert np.abs(mesh.vertices[:, 2]).max() < 1e-9
    got = sorted((tuple(np.round(h.center[:2], 9)), round(h.radius, 9)) for h in feats.holes)
    assert got == sorted(((x, y), r) for (x, y), r in HOLES)
    for h in feats.holes:
        assert h.kind == "circle" and abs(abs(h.axis[2]) - 1) < 1e-12 and h.fit_rms < 1e-9
        assert len(h.vertex_ids) >= 16 and np.allclose(np.linalg.norm(mesh.vertices[h.vertex_ids, :2] - h.center[:2],
                                                                     axis=1), h.radius, atol=1e-9)
    shapes = sorted(e.shape for e in feats.edges)
    assert shapes == ["arc"] * 4 + ["line"] * 4
    lengths = sorted(round(e.length, 9) for e in feats.edges)
    quarter = round(np.pi * FILLET / 2, 9)
    assert lengths == sorted([quarter] * 4 + [W - 2 * FILLET, W - 2 * FILLET, H - 2 * FILLET, H - 2 * FILLET])
    for e in feats.edges:
        if e.shape == "arc":
            assert e.radius == pytest.approx(FILLET, abs=1e-9)
    # every boundary vertex of the mesh is on exactly the features found
    ids = np.concatenate([e.vertex_ids for e in feats.edges] + [h.vertex_ids for h in feats.holes])
    assert set(ids.tolist()) == set(mesh.boundary_vertices.tolist())
    # the features round-trip through JSON
    again = BrepFeatures.from_dict(feats.to_dict())
    assert np.array_equal(again.holes[0].vertex_ids, feats.holes[0].vertex_ids)
    assert again.edges[1].shape == feats.edges[1].shape


def test_iges_gives_the_same_part(files, flat):
    mesh, feats, info = read_brep(files["flat_iges"])
    assert info.format == "iges" and info.unit == "MM"
    a = sorted(tuple(h.center) for h in feats.holes)
    b = sorted(tuple(h.center) for h in flat[1].holes)
    assert np.allclose(a, b, atol=1e-6)
    assert sorted(e.shape for e in feats.edges) == sorted(e.shape for e in flat[1].edges)


def test_curved_chordal_error_against_the_exact_cylinder(curved):
    mesh, feats, info = curved
    assert info.chord_error_mm <= 0.005
    v, f = mesh.vertices, mesh.faces
    axis_dist = lambda p: np.hypot(p[:, 0], p[:, 2] + R_CYL)  # noqa: E731
    assert np.abs(axis_dist(v) - R_CYL).max() < 1e-7  # vertices on the surface
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    for pts in ((a + b + c) / 3, (a + b) / 2, (b + c) / 2):  # facets inside the cylinder by at most 5 um
        assert (R_CYL - axis_dist(pts)).max() <= 0.005
    assert (R_CYL - axis_dist(pts)).max() > 0.0005  # not absurdly fine either
    # holes drilled radially: not circles on the skin, fitted in the tangent plane on exact edge points
    assert [h.kind for h in feats.holes] == ["fitted", "fitted"]
    for h in feats.holes:
        a0, y0, r0 = min(CURVED_HOLES, key=lambda t: abs(t[1] - h.center[1]))
        n = _cyl_point(a0, y0) - np.array([0, y0, -R_CYL])
        assert abs(h.axis @ n / np.linalg.norm(n)) == pytest.approx(1.0, abs=1e-9)
        assert h.radius == pytest.approx(r0, abs=2e-3)
        d = h.center - _cyl_point(a0, y0)  # in the plane of the edge points, as the mesh path puts it
        assert np.linalg.norm(d - (d @ h.axis) * h.axis) < 1e-3 and abs(d @ h.axis) < r0 ** 2 / (2 * R_CYL)


def test_no_terminal_output_and_gmsh_state_restored(files, capfd):
    read_brep(files["flat_iges"])  # OpenCASCADE prints on IGES import
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    assert not gmsh.isInitialized()
    # a caller's own gmsh session is left as it was
    gmsh.initialize(readConfigFiles=False, interruptible=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("mine")
        gmsh.option.setNumber("Mesh.MeshSizeMax", 7.5)
        read_brep(files["flat_step"])
        assert gmsh.isInitialized() and gmsh.model.getCurrent() == "mine"
        assert gmsh.option.getNumber("Mesh.MeshSizeMax") == 7.5
    finally:
        gmsh.finalize()


def test_threads_get_identical_meshes(files, flat):
    out = [None, None]

    def run(i):
        out[i] = read_brep(files["flat_step"])[0]

    ts = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    for t in ts:
        t.start()
    for t in ts:
        t.join(60)
    for m in out:
        assert np.array_equal(m.vertices, flat[0].vertices) and np.array_equal(m.faces, flat[0].faces)


# ------------------------------------------------------------------ thin solids
def test_flat_thin_solid_default_side_and_choice(files):
    mesh, feats, info = read_brep(files["solid"])
    assert info.body == "thin solid" and info.side == "+z" and info.thickness_mm == pytest.approx(T, abs=1e-6)
    assert np.allclose(mesh.vertices[:, 2], T) and "inspecting its skin '+z'" in info.warnings[0]
    assert mesh.face_normals()[:, 2].min() > 0.999  # out of the material
    assert len(feats.holes) == 2 and len(feats.edges) == 8
    mesh2, feats2, info2 = read_brep(files["solid"], side="-z")
    assert np.allclose(mesh2.vertices[:, 2], 0.0) and mesh2.face_normals()[:, 2].max() < -0.999
    assert info2.side_reason == "chosen by --cad-side"
    with pytest.raises(InputError, match="no convex side"):
        read_brep(files["solid"], side="outer")


def test_curved_thin_solid_outer_is_the_convex_skin(files):
    mesh, feats, info = read_brep(files["curved_solid"])
    r = np.hypot(mesh.vertices[:, 0], mesh.vertices[:, 2] + R_CYL)
    assert info.side == "outer" and np.allclose(r, R_CYL + T, atol=1e-6) and "convex" in info.side_reason
    assert info.thickness_mm == pytest.approx(T, abs=0.01)
    mesh2, _, _ = read_brep(files["curved_solid"], side="inner")
    assert np.allclose(np.hypot(mesh2.vertices[:, 0], mesh2.vertices[:, 2] + R_CYL), R_CYL, atol=1e-6)


# ------------------------------------------------------------------ units and errors
def test_units_converted_and_said(files):
    mesh, feats, info = read_brep(files["metre"], chord_tol=1.0)  # the part is 120 m long
    assert info.unit == "M" and info.unit_to_mm == 1000.0
    assert any("converted to mm" in w and "M" in w for w in info.warnings)
    assert sorted(h.radius for h in feats.holes) == pytest.approx([4000.0, 6000.0])
    mesh, feats, info = read_brep(files["inch"], chord_tol=0.1)
    assert info.unit == "IN" and sorted(h.radius for h in feats.holes) == pytest.approx([4 * 25.4, 6 * 25.4],
                                                                                         rel=1e-6)


@pytest.mark.parametrize("key, match", [
    ("assembly", "assembly of 2 solids"), ("empty", "empty"), ("garbage", "cannot read the file"),
    ("nounit", "no length unit"),
])
def test_errors_name_the_file_and_the_fix(files, key, match):
    with pytest.raises(InputError, match=match) as e:
        read_brep(files[key])
    assert files[key].name in str(e.value)


def test_bad_settings(files, tmp_path):
    with pytest.raises(InputError, match="surface model"):
        read_brep(files["flat_step"], side="+z")
    with pytest.raises(InputError, match="--cad-side"):
        read_brep(files["solid"], side="top")
    with pytest.raises(InputError, match="--cad-chord-tol"):
        read_brep(files["flat_step"], chord_tol=0.0)
    with pytest.raises(InputError, match="not found"):
        read_brep(tmp_path / "missing.step")


# ------------------------------------------------------------------ against the mesh path
def _both_paths(nominal, manufactured):
    cad, feats, _ = nominal
    reg = manufactured[0]
    holes, zones = nominal_specs(feats.to_dict())
    brep = identify_defects(reg, cad, nominal_holes=holes, nominal_zones=zones)
    mesh = identify_defects(reg, cad)
    return brep, mesh


def test_flat_panel_brep_and_mesh_paths_agree(files, flat):
    brep, mesh = _both_paths(flat, read_brep(files["flat_man"]))
    assert [h.source for h in brep.holes] == ["brep"] * 2 and [h.source for h in mesh.holes] == ["mesh"] * 2
    for hb, hm in zip(brep.holes, mesh.holes):
        assert hb.name == hm.name
        assert np.linalg.norm(hb.nominal_center - hm.nominal_center) < 0.002
        assert abs(hb.deviation - hm.deviation) < 0.002
    truth = {tuple(np.round(c, 6)): np.hypot(*SHIFT[i]) for i, (c, _) in enumerate(HOLES)}
    for h in brep.holes:
        assert h.deviation == pytest.approx(truth[tuple(np.round(h.nominal_center[:2], 6))], abs=1e-4)
    # one zone per B-rep edge, named and ordered like the mesh path's automatic zones
    zb = {z.name: z for z in brep.contours if z.kind == "auto"}
    zm = {z.name: z for z in mesh.contours if z.kind == "auto"}
    assert sorted(zb) == sorted(zm) and len(zb) == 8
    for name, z in zb.items():
        assert z.source == "brep" and z.shape == zm[name].shape
        assert abs(z.median - zm[name].median) < 0.005, name
    right = [z for z in zb.values() if z.shape == "line" and abs(z.start[0] - W) < 1e-6]
    assert len(right) == 1 and right[0].median == pytest.approx(EDGE_OFFSET, abs=1e-6)


def test_curved_panel_brep_and_mesh_paths_agree(files, curved):
    brep, mesh = _both_paths(curved, read_brep(files["curved_man"]))
    for hb, hm in zip(brep.holes, mesh.holes):
        assert np.linalg.norm(hb.nominal_center - hm.nominal_center) < 0.005
        assert abs(hb.deviation - hm.deviation) < 0.005
    got = sorted(round(h.deviation, 3) for h in brep.holes)
    assert got == pytest.approx(sorted(np.hypot(*s) for s in SHIFT.values()), abs=0.003)


# ------------------------------------------------------------------ through the pipeline and the CLI
def test_inspect_a_step_nominal_end_to_end(files, tmp_path):
    from bofr_core.cli import main
    from bofr_core.io import write_mesh
    from bofr_core.session import load_inspection

    scan = tmp_path / "scan.ply"
    write_mesh(scan, read_brep(files["flat_man"], max_edge=4.0)[0])
    out = tmp_path / "out"
    assert main(["inspect", str(files["flat_step"]), str(scan), "-o", str(out), "--evals", "1", "--workers", "1",
                 "--cad-chord-tol", "0.004", "--quiet"]) == 0
    d = json.loads((out / "result.json").read_text())
    assert d["settings"]["cad_chord_tol"] == 0.004 and d["inputs"]["cad"]["validation"]["chord_error_mm"] <= 0.004
    assert len(d["inputs"]["cad"]["features"]["holes"]) == 2
    assert {h["source"] for h in d["holes"]} == {"brep"} and {z["source"] for z in d["contours"]} == {"brep"}
    assert all(0.05 < h["deviation"] < 0.4 for h in d["holes"])  # the shifted holes (shared by the best fit)
    again = load_inspection(out)  # reopened: measured against the same B-rep features
    assert [h.source for h in again.defects.holes] == ["brep", "brep"]
    assert [h.deviation for h in again.defects.holes] == [h["deviation"] for h in d["holes"]]
    assert main(["inspect", str(files["flat_step"]), str(scan), "-o", str(tmp_path / "o2"), "--cad-side", "+z",
                 "--quiet"]) == 2  # a surface model has one skin already
