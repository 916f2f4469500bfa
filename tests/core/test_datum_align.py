"""Datum alignment (holes, 3-2-1, RPS) on the synthetic case A1, whose truth is known.

The "scan" is the case's manufactured part (its true geometry in the CAD
frame, noise removed) moved to a random pose: the pose the datums must
recover is known exactly, and so is what each datum feature's own defect does
to it (case A1: hole H1 has no shift, H2 is shifted 0.3 mm at 45 degrees; the
datum points on the contour avoid the contour zones and their ramps).
"""
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bofr_core.align import (
    AlignmentResult, align_datums, align_rigid, align_scan, apply_transform, parse_alignment, rotation_angle_deg,
)
from bofr_core.errors import InputError
from bofr_core.files import to_json
from bofr_core.geometry import plane_frame
from bofr_core.measure import measure_holes
from bofr_core.mesh import Mesh
from bofr_core.proximity import SurfaceQuery
from bofr_core.synthetic import make_case

# A1: 480 x 350 mm panel in z = 0; zones A (bottom, x ~ 125-292) and D (left, y ~ 136-272) avoided.
THREE_TWO_ONE = {"type": "3-2-1", "units": "mm",
                 "primary": {"points": [[60, 60, 0], [420, 60, 0], [240, 300, 0]]},
                 "secondary": {"points": [[60, 0, 0], [400, 0, 0]]},
                 "tertiary": {"point": [0, 60, 0]}}
RPS = {"type": "rps", "points": [
    {"name": "H", "hole": "H1", "directions": "xy"},
    {"name": "E", "point": [400, 0, 0], "directions": "y"},
    {"name": "Z1", "point": [60, 60, 0], "directions": "z"},
    {"name": "Z2", "point": [420, 60, 0], "directions": "z"},
    {"name": "Z3", "point": [240, 300, 0], "directions": "z"}]}


class Posed:
    """Case A1's noise-free manufactured part in a random pose, and its best fit."""

    def __init__(self) -> None:
        self.case = make_case("A1")
        self.cad = self.case.cad
        self.query = SurfaceQuery(self.cad)
        true, _ = self.case.noise_free()
        self.true = true.vertices
        self.R, self.t = Rotation.from_euler("xyz", [20, -35, 70], degrees=True).as_matrix(), np.array([50., -80, 30])
        self.scan = Mesh(self.true @ self.R.T + self.t, true.faces, "posed")
        self.best = align_rigid(self.scan, self.cad, cad_query=self.query)

    def error_mm(self, res: AlignmentResult) -> float:
        """Largest distance of the aligned vertices from their true positions."""
        return float(np.linalg.norm(res.apply(self.scan.vertices) - self.true, axis=1).max())

    def holes(self, res: AlignmentResult) -> dict:
        aligned = self.scan.copy(vertices=res.apply(self.scan.vertices))
        return {h.name: h for h in measure_holes(aligned, self.cad)}


@pytest.fixture(scope="module")
def posed() -> Posed:
    return Posed()


@pytest.fixture(scope="module")
def bent():
    """Case A1's free-state scan (5 mm sag, noise) in a random pose, with its best fit."""
    c = make_case("A1", pose=True)
    q = SurfaceQuery(c.cad)
    return c, q, align_rigid(c.scan, c.cad, cad_query=q)


def write(tmp_path, d, name="datums.json"):
    p = tmp_path / name
    p.write_text(json.dumps(d))
    return p


# ---------------------------------------------------------------------------- parsing
def test_parse_the_simple_forms():
    assert parse_alignment(None).method == "best-fit" and parse_alignment("best-fit").method == "best-fit"
    assert parse_alignment("none").method == "none"
    s = parse_alignment("holes:H1,H2")
    assert (s.method, s.holes, s.tilt, s.is_datum) == ("holes", ("H1", "H2"), "normal", True)
    s = parse_alignment("holes: h3 , H1 ,tilt=best-fit")
    assert (s.holes, s.tilt, s.text) == (("H3", "H1"), "best-fit", "holes: h3 , H1 ,tilt=best-fit")
    assert parse_alignment(s) is s


@pytest.mark.parametrize("text, match", [
    ("bestfit", "unknown alignment; use best-fit, none, holes:H1,H2"),
    ("holes:H1", "give two different holes"),
    ("holes:H1,H1", "give two different holes"),
    ("holes:H1,A", "'A' is not a hole name"),
    ("holes:H1,H2,tilt=up", "tilt must be one of normal, best-fit"),
    ("rps:", "no datum file given"),
    ("rps:/nonexistent/d.json", r"alignment file /nonexistent/d.json: cannot read it"),
])
def test_bad_settings_say_what_to_do(text, match):
    with pytest.raises(InputError, match=match):
        parse_alignment(text)


@pytest.mark.parametrize("content, match", [
    ("{not json", "not valid JSON"),
    ('{"units": "m", "points": [{"point": [0, 0, 0]}]}', 'units must be "mm"'),
    ('{"type": "3-2-1", "primary": {"points": [[0, 0, 0]]}, "secondary": {"points": [[1, 0, 0]]}}',
     "needs a 'tertiary' section"),
    ('{"type": "rps", "points": []}', "non-empty 'points' list"),
    ('{"type": "rps", "points": [{"point": [0, 0]}]}', r"datum RPS1: 'point' must be \[x, y, z\]"),
    ('{"type": "rps", "points": [{"point": [0, 0, 0], "kind": "pin"}]}', "kind must be one of surface"),
    ('{"type": "rps", "points": [{"point": [0, 0, 0], "directions": "up"}]}', "direction 'up' is not one of"),
    ('{"type": "rps", "points": [{"hole": "A"}]}', 'names its hole, e.g. "hole": "H1"'),
    ('{"type": "rps", "points": [{"name": "P", "point": [0, 0, 0]}, {"name": "P", "point": [1, 0, 0]}]}',
     "datum names repeat"),
    ('{"primary": {"region": {"center": [0, 0, 0], "radius": -1}}, "secondary": [], "tertiary": []}',
     "region radius must be > 0"),
    ('{"type": "2-1", "points": []}', 'type must be "3-2-1" or "rps"'),
])
def test_bad_datum_files_name_the_file_and_the_problem(tmp_path, content, match):
    p = tmp_path / "d.json"
    p.write_text(content)
    with pytest.raises(InputError, match=match) as e:
        parse_alignment(f"rps:{p}")
    assert str(p) in str(e.value)


def test_datum_files_parse_to_levels_kinds_and_directions(tmp_path):
    s = parse_alignment(f"rps:{write(tmp_path, THREE_TWO_ONE)}")
    assert s.method == "3-2-1" and [t.level for t in s.targets] == [0, 0, 0, 1, 1, 2]
    assert [t.kind for t in s.targets] == ["surface"] * 3 + ["edge"] * 3
    assert s.targets[0].directions == ("normal",) and s.targets[3].directions == ("contour",)
    r = parse_alignment(f"3-2-1:{write(tmp_path, RPS)}")  # the file, not the prefix, says what it is
    assert r.method == "rps" and {t.level for t in r.targets} == {0}
    assert r.targets[0].kind == "hole" and r.targets[0].directions == ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    assert r.targets[1].kind is None  # left to the geometry (on the contour: an edge point)
    v = parse_alignment(f"rps:{write(tmp_path, {'points': [{'point': [1, 2, 3], 'directions': [0, 0, 2]}]})}")
    assert v.targets[0].directions == ((0.0, 0.0, 1.0),)


# ---------------------------------------------------------------------------- holes
def test_holes_fix_h1_and_put_h2_on_the_datum_line(posed):
    res = align_datums(posed.scan, posed.cad, "holes:H1,H2", cad_query=posed.query, best_fit=posed.best)
    h = posed.holes(res)
    assert h["H1"].deviation < 1e-6 and abs(h["H1"].normal_offset) < 1e-6
    # H2's own 0.3 mm shift at 45 degrees: H2 is turned onto the H1 -> H2 line, so what remains
    # is the change of the H1-H2 distance.
    gap = h["H2"].nominal_center - h["H1"].nominal_center
    dist = np.linalg.norm(gap)
    shift = 0.3 * np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0])
    assert h["H2"].deviation == pytest.approx(np.linalg.norm(gap + shift) - dist, abs=1e-6)
    assert abs(np.cross(h["H2"].deviation_vector, gap)[2]) < 1e-6
    # ... which is the true pose turned about H1 by the angle the shift makes seen from H1.
    turn = rotation_angle_deg(res.rotation @ posed.R, np.eye(3))
    seen = np.arctan2(abs(np.cross(gap, shift)[2]) / dist, dist + gap @ shift / dist)
    assert turn == pytest.approx(np.degrees(seen), rel=1e-4)
    assert res.method == "holes" and res.spec == "holes:H1,H2"
    assert [d["name"] for d in res.datums] == ["H1", "H2"]
    assert res.residuals["H1"]["in_plane_mm"] < 1e-9
    assert res.residuals["H2"]["along_mm"] == pytest.approx(h["H2"].deviation, abs=1e-9)
    assert abs(res.residuals["H2"]["across_mm"]) < 1e-9 and res.residuals["max_mm"] < 1e-9
    assert np.array_equal(res.best_fit_transform, posed.best.transform)


def test_hole_tilt_from_the_normal_or_from_the_best_fit(bent):
    case, q, best = bent
    for tilt in ("normal", "best-fit"):
        res = align_datums(case.scan, case.cad, f"holes:H1,H2,tilt={tilt}", cad_query=q, best_fit=best)
        aligned = case.scan.copy(vertices=res.apply(case.scan.vertices))
        h = {x.name: x for x in measure_holes(aligned, case.cad)}
        n = h["H1"].normal
        assert h["H1"].deviation < 1e-6  # the bend does not move H1 off its datum
        line = h["H2"].nominal_center - h["H1"].nominal_center
        off = h["H2"].measured_center - h["H1"].nominal_center
        assert abs(np.dot(np.cross(line, off), n)) / np.linalg.norm(line) < 1e-6  # H2 on the datum line
        near = np.linalg.norm(aligned.vertices - h["H1"].measured_center, axis=1) <= 2 * h["H1"].radius + 14
        tilt_deg = np.degrees(np.arccos(min(1.0, plane_frame(aligned.vertices[near], n)[3] @ n)))
        if tilt == "normal":
            assert abs(h["H1"].normal_offset) < 1e-6 and res.residuals["H1"]["tilt_deg"] < 1e-6
            assert tilt_deg < 0.05  # (this ring is not quite the one the datum used)
        else:  # the best fit's tilt and height kept: only a turn about the normal and a slide in the plane
            R = res.rotation @ best.rotation.T
            axis = Rotation.from_matrix(R).as_rotvec()
            assert np.linalg.norm(np.cross(axis, n)) < 1e-9
            bf = case.scan.copy(vertices=best.apply(case.scan.vertices))
            h0 = {x.name: x for x in measure_holes(bf, case.cad, match_radius=50.0)}
            assert h["H1"].normal_offset == pytest.approx(h0["H1"].normal_offset, abs=1e-9)
            assert tilt_deg > 0.5  # the sag's slope at H1, which the normal tilt would remove


def test_unknown_or_unseen_datum_holes(posed):
    with pytest.raises(InputError, match=r"the CAD has no hole H9 \(it has H1, H2, H3"):
        align_datums(posed.scan, posed.cad, "holes:H1,H9", cad_query=posed.query, best_fit=posed.best)
    # A scan whose holes are filled in cannot show them.
    with pytest.raises(InputError, match="datum hole H1 was not found on the scan"):
        align_datums(_capped(posed.cad), posed.cad, "holes:H1,H2", cad_query=posed.query)


def _capped(cad: Mesh) -> Mesh:
    """The CAD with every hole closed by a fan of triangles (no hole loops left)."""
    faces = [cad.faces]
    v = cad.vertices
    extra = []
    for loop in cad.boundary_loops[1:]:
        c = len(v) + len(extra)
        extra.append(v[loop].mean(axis=0))
        faces.append(np.c_[loop, np.roll(loop, -1), np.full(len(loop), c)])
    return Mesh(np.vstack([v, extra]), np.vstack(faces), "capped")


# ---------------------------------------------------------------------------- 3-2-1 and RPS
def test_three_two_one_recovers_the_true_pose(posed, tmp_path):
    res = align_datums(posed.scan, posed.cad, f"rps:{write(tmp_path, THREE_TWO_ONE)}", cad_query=posed.query,
                       best_fit=posed.best)
    assert posed.error_mm(res) < 1e-6
    assert posed.error_mm(posed.best) > 1e-3  # the best fit is not the datum pose
    r = res.residuals
    assert [lv["locked_dof"] for lv in r["levels"]] == [3, 2, 1] and r["free_dof"] == 0
    assert r["max_mm"] < 1e-6
    assert [d["level"] for d in res.datums] == ["primary"] * 3 + ["secondary"] * 2 + ["tertiary"]
    assert res.method == "3-2-1"


def test_rps_on_a_hole_an_edge_and_three_surface_points(posed, tmp_path):
    res = align_datums(posed.scan, posed.cad, f"rps:{write(tmp_path, RPS)}", cad_query=posed.query,
                       best_fit=posed.best)
    assert posed.error_mm(res) < 1e-5
    assert res.residuals["levels"][0]["locked_dof"] == 6 and res.residuals["free_dof"] == 0
    assert [d["kind"] for d in res.datums] == ["hole", "edge", "surface", "surface", "surface"]


def test_a_primary_region_and_free_directions_keep_the_best_fit(posed, tmp_path):
    spec = {"primary": {"region": {"center": [240, 60, 0], "radius": 40}}, "secondary": [], "tertiary": []}
    res = align_datums(posed.scan, posed.cad, f"rps:{write(tmp_path, spec)}", cad_query=posed.query,
                       best_fit=posed.best)
    assert [lv["locked_dof"] for lv in res.residuals["levels"]] == [3, 0, 0] and res.residuals["free_dof"] == 3
    assert res.datums[0]["n_points"] >= 3 and res.residuals["max_mm"] < 1e-6
    # The region is flat: the correction is a tilt and a lift only, nothing in the plane.
    C = res.transform @ np.linalg.inv(posed.best.transform)
    assert abs(C[2, 0]) + abs(C[2, 1]) < 1e-3 and abs(C[0, 1]) < 1e-9 and np.hypot(C[0, 3], C[1, 3]) < 1e-6
    with pytest.raises(InputError, match="the region holds 0 CAD vertices"):
        far = {**spec, "primary": {"region": {"center": [-500, 0, 0], "radius": 1}}}
        align_datums(posed.scan, posed.cad, f"rps:{write(tmp_path, far, 'far.json')}", cad_query=posed.query,
                     best_fit=posed.best)


# ---------------------------------------------------------------------------- dispatch and records
def test_align_scan_dispatches_and_best_fit_is_unchanged(posed):
    assert align_scan(posed.scan, posed.cad, "none").method == "none"
    a = align_scan(posed.scan, posed.cad, None, cad_query=posed.query)
    assert np.array_equal(a.transform, posed.best.transform) and a.method == "best-fit"
    with pytest.raises(InputError, match="align_datums needs holes:"):
        align_datums(posed.scan, posed.cad, "best-fit")


def test_datum_result_round_trips_through_json(posed):
    res = align_datums(posed.scan, posed.cad, "holes:H1,H2", cad_query=posed.query, best_fit=posed.best)
    d = json.loads(to_json(res.to_dict()))
    assert d["method"] == "holes" and d["spec"] == "holes:H1,H2" and len(d["datums"]) == 2
    assert {"cad_point", "scan_point", "role"} <= set(d["datums"][0]) and "max_mm" in d["residuals"]
    back = AlignmentResult.from_dict(d)
    assert np.array_equal(back.transform, res.transform) and back.method == "holes"
    assert np.array_equal(back.best_fit_transform, res.best_fit_transform)
    assert back.to_dict() == d
    # result files from before datum alignment read as best fit (or none when skipped)
    old = {k: v for k, v in posed.best.to_dict().items() if k not in ("method", "spec", "datums", "residuals")}
    assert AlignmentResult.from_dict(old).method == "best-fit"
    assert AlignmentResult.from_dict({"transform": np.eye(4).tolist(), "hypotheses": [{"skipped": True}]}).method \
        == "none"
    assert np.allclose(apply_transform(res.transform, posed.scan.vertices[:3]), res.apply(posed.scan.vertices[:3]))


def test_the_inspection_settings_and_the_cli_carry_the_alignment():
    from bofr_core.cli import build_parser
    from bofr_core.pipeline import InspectionSettings

    s = InspectionSettings(alignment="holes:H1,H2")
    s.validate()
    assert InspectionSettings.from_dict(s.to_dict()).alignment == "holes:H1,H2"
    assert InspectionSettings().alignment == "best-fit"
    with pytest.raises(InputError, match="give two different holes"):
        InspectionSettings(alignment="holes:H1").validate()
    args = build_parser().parse_args(["inspect", "cad.ply", "scan.ply", "-o", "out", "--align", "rps:d.json"])
    assert args.align == "rps:d.json"
    assert build_parser().parse_args(["inspect", "cad.ply", "scan.ply", "-o", "out"]).align == "best-fit"
