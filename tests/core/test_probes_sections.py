"""Probes, cross-sections and their requests (bofr_core.measure.probes,
.sections, .annotations) on a flat CAD and a registered scan with a known bump."""
import json
from types import SimpleNamespace

import numpy as np
import pytest

from bofr_core.errors import InputError
from bofr_core.files import to_json
from bofr_core.measure import identify_defects
from bofr_core.measure.annotations import resolve, settings_entries
from bofr_core.measure.probes import nearest_text, normalise_probes, parse_probe, probe, probe_points
from bofr_core.measure.sections import chain_segments, normalise_sections, parse_section, plane_cut, section
from meshes import grid

AMP, X0, Y0, SIG = 0.3, 50.0, 30.0, 6.0


def bump(x, y):
    return AMP * np.exp(-((x - X0) ** 2 + (y - Y0) ** 2) / (2 * SIG**2))


@pytest.fixture(scope="module")
def insp():
    """A flat 100 x 60 mm CAD (vertices on x = 50) and a finer registered
    scan carrying a 0.3 mm bump at (50, 30); strain = x / 1000."""
    cad = grid(11, 7, 100.0, 60.0)
    reg = grid(41, 25, 100.0, 60.0, z=bump)
    strain = reg.vertices[:, 0] / 1000.0
    defects = identify_defects(reg, cad, tolerance=0.4, vertex_strain=strain)
    return SimpleNamespace(cad=cad, registered=reg, defects=defects, criteria=SimpleNamespace(vertex_strain=strain),
                           settings=SimpleNamespace(tolerance=0.4))


def test_probe_reads_the_deviation_strain_and_the_region_at_a_point(insp):
    p = probe(insp, [X0, Y0, 1.0], name="top")
    assert p["name"] == "top" and p["point"] == [X0, Y0, 1.0]
    assert np.allclose(p["snapped"], [X0, Y0, AMP], atol=1e-9)  # a scan vertex, straight below
    assert p["deviation"] == pytest.approx(AMP, abs=1e-9) and p["normal"] == [0.0, 0.0, 1.0]
    assert p["distance_to_scan"] == pytest.approx(1.0 - AMP)
    assert p["strain"] == pytest.approx(X0 / 1000.0)
    assert p["in_tolerance"] is False  # 0.3 > 0.4 / 2
    assert p["region"]["inside"] and p["region"]["name"] == "R0" and p["region"]["distance"] == 0.0
    assert p["hole"] is None and p["zone"]["kind"] == "auto" and p["zone"]["distance"] == pytest.approx(np.hypot(30.0, AMP))
    assert p["warning"] == "" and nearest_text(p) == "in R0; edge E1 at 30.0 mm".replace("E1", p["zone"]["name"])
    # between vertices: the strain is interpolated (exact for a linear field), the deviation exact
    q = probe_points([[51.3, 7.1, 0.0]], registered=insp.registered, cad=insp.cad, strain=insp.criteria.vertex_strain)
    assert q[0]["strain"] == pytest.approx(51.3 / 1000.0, rel=1e-9)
    assert q[0]["deviation"] == pytest.approx(q[0]["snapped"][2], abs=1e-12) and q[0]["region"] is None
    far = probe(insp, [10.0, 10.0, 40.0])
    assert "from the registered scan" in far["warning"] and not far["region"]["inside"]
    json.loads(to_json(p))


def test_probe_requests():
    assert parse_probe("240, 160,0") == {"name": "", "point": [240.0, 160.0, 0.0]}
    assert parse_probe("rib=1,2,3") == {"name": "rib", "point": [1.0, 2.0, 3.0]}
    got = normalise_probes(["1,2,3", {"name": "", "point": [4, 5, 6]}, (7, 8, 9), {"name": "k", "point": [0, 0, 0]}])
    assert [g["name"] for g in got] == ["P1", "P2", "P3", "k"] and got[2]["point"] == [7.0, 8.0, 9.0]
    for bad in ("1,2", "a,b,c", "1,2,nan"):
        with pytest.raises(InputError, match="--probe"):
            parse_probe(bad)
    with pytest.raises(InputError, match="point"):
        normalise_probes([{"name": "x"}])


def test_axis_section_through_mesh_vertices_follows_the_bump(insp):
    s = section(insp, "x=50")  # the plane holds a row of CAD and scan vertices
    assert s.name == "A-A" and s.plane.label == "x = 50"
    assert np.allclose(s.u_axis, [0, 1, 0]) and np.allclose(s.w_axis, [0, 0, 1]) and np.allclose(s.normal, [1, 0, 0])
    assert s.s[0] == 0.0 and s.s[-1] == pytest.approx(60.0) and s.s.size >= 200
    assert np.allclose(s.cad_points[:, 0], 50.0) and s.measured.all()
    y = s.cad_points[:, 1]
    # the scan between its vertices is linear: within the chord error of a 2.5 mm step
    assert np.allclose(s.deviation, bump(50.0, y), atol=0.01)
    assert np.allclose(s.scan_points[:, 2], s.deviation)
    ext = s.extremes()
    assert ext["max"]["deviation"] == pytest.approx(AMP, abs=1e-3) and ext["max"]["cad_point"][1] == pytest.approx(30, abs=1)
    assert ext["min"]["deviation"] == pytest.approx(bump(50.0, 0.0), abs=1e-3)
    assert 1.0 <= s.amplification() * AMP <= 0.08 * 60.0 * 1.0001
    d = json.loads(to_json(s.to_dict()))
    assert d["n_measured"] == d["n_samples"] == s.s.size and d["plane"] == {"name": "A-A", "axis": "x", "value": 50.0}
    assert len(d["samples"]["deviation"]) == s.s.size


def test_two_point_section_runs_between_the_points(insp):
    s = section(insp, "20,10,0:80,50,0")
    d = np.array([60.0, 40.0, 0.0])
    assert s.s[-1] == pytest.approx(np.linalg.norm(d), rel=1e-9)
    assert np.allclose(s.cad_points[0], [20, 10, 0]) and np.allclose(s.cad_points[-1], [80, 50, 0])
    assert np.allclose(s.u_axis, d / np.linalg.norm(d)) and np.allclose(s.w_axis, [0, 0, 1])
    assert np.allclose(s.deviation, bump(s.cad_points[:, 0], s.cad_points[:, 1]), atol=0.015)
    with pytest.raises(InputError, match="along the CAD normal"):
        section(insp, "20,10,0:20,10,5")


def test_a_plane_that_misses_the_part_gives_an_empty_section(insp):
    s = section(insp, {"name": "far", "axis": "y", "value": 500})
    assert s.name == "far" and s.s.size == 0 and s.extremes() == {"min": None, "max": None}
    assert s.to_dict()["n_samples"] == 0


def test_section_requests():
    assert parse_section("Y = 160").to_dict() == {"name": "", "axis": "y", "value": 160.0}
    p = parse_section("1,2,3:4,5,6")
    assert p.kind == "points" and p.p2 == (4.0, 5.0, 6.0)
    got = normalise_sections(["x=1", {"axis": 2, "value": 0}, {"name": "mine", "p1": [0, 0, 0], "p2": [1, 0, 0]}])
    assert [g.name for g in got] == ["A-A", "B-B", "mine"]
    for bad in ("w=3", "x=abc", "1,2,3:1,2,3", "1,2:3,4,5"):
        with pytest.raises(InputError, match="section"):
            parse_section(bad)


def test_plane_cut_chains_around_a_hole():
    g = grid(11, 11, 10.0, 10.0)
    c = g.vertices[g.faces].mean(axis=1)
    keep = ~((np.abs(c[:, 0] - 5) < 2) & (np.abs(c[:, 1] - 5) < 2))  # a square hole
    seg, faces, edges = plane_cut(g.vertices, g.faces[keep], np.array([0, 5.5, 0]), np.array([0.0, 1.0, 0.0]))
    chains = chain_segments(edges)
    assert len(chains) == 2 and sum(len(ch) for ch in chains) == len(seg)
    assert np.isclose(np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1).sum(), 6.0)


def test_annotations_resolve_the_requests(insp):
    entries = settings_entries({"preset": "surface"}, ["P=50,30,0"], ["x=50", "0,30,0:100,30,0"])
    assert entries["colour_scale"] == {"preset": "surface"} and entries["probes"][0]["name"] == "P"
    ns = SimpleNamespace(**vars(insp))
    ns.settings = SimpleNamespace(tolerance=0.4, **entries)
    a = resolve(ns)
    assert a.scale.preset == "surface" and a.scale.high >= np.percentile(np.abs(insp.defects.deviation), 98)
    assert [p["name"] for p in a.probes] == ["P"] and [s.name for s in a.sections] == ["A-A", "B-B"]
    d = json.loads(to_json(a.to_dict()))
    assert set(d) == {"colour_scale", "probes", "sections"} and d["sections"][1]["plane"]["p2"] == [100, 30, 0]
    plain = resolve(insp)  # settings without requests: the tolerance scale and nothing else
    assert plain.scale.preset == "tolerance" and plain.probes == [] and plain.sections == []
