"""Finding the part in a scan with clutter, and carrying what was left out into the outputs."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bofr_core.errors import InputError
from bofr_core.isolate import BEYOND, SEPARATE, Isolation, select_part, submesh, vertex_pieces
from bofr_core.mesh import Mesh
from bofr_core.proximity import SurfaceQuery
from bofr_core.synthetic import make_case

_CACHE: dict = {}
SMALL = 3000  # triangles the part is simplified to before it is aligned: keeps these tests quick


def case(name: str, pose: bool = False):
    key = (name, pose)
    if key not in _CACHE:
        _CACHE[key] = make_case(name, pose=pose)
    return _CACHE[key]


def test_pieces_and_submesh_keep_the_input_order():
    c = case("R2")
    labels, k = vertex_pieces(c.scan)
    assert k == 3 and np.bincount(labels)[0] == c.info["n_part"]
    keep = ~c.clutter_mask()
    part = submesh(c.scan, keep)
    r1 = case("R1").scan
    assert np.array_equal(part.vertices, r1.vertices) and np.array_equal(part.faces, r1.faces)
    assert submesh(r1, np.ones(r1.n_vertices, bool)) is r1


@pytest.mark.parametrize("name", ["R2", "R3"])
def test_clutter_is_found_exactly_and_the_part_aligned_as_without_it(name, monkeypatch):
    import bofr_core.align._tiebreak as tiebreak

    ties: list = []  # the meshes the boundary tie-break ran on
    full = tiebreak.break_tie

    def counted(al, mesh, *a, **k):
        ties.append(mesh.n_vertices)
        return full(al, mesh, *a, **k)

    monkeypatch.setattr(tiebreak, "break_tie", counted)
    c = case(name, pose=True)
    clean = case("R1", pose=True)
    q = SurfaceQuery(c.cad)
    sel = select_part(c.scan, c.cad, cad_query=q, max_scan_triangles=SMALL)
    ran_on = list(ties)
    iso = sel.isolation
    assert np.array_equal(iso.excluded, c.clutter_mask())
    if "touching" in c.clutter_vertex_ids:
        assert np.all(iso.reason[c.clutter_vertex_ids["touching"]] == BEYOND)
    assert np.all(iso.reason[c.clutter_vertex_ids.get("bars", c.clutter_vertex_ids.get("table"))] == SEPARATE)
    ref = select_part(clean.scan, clean.cad, cad_query=q, max_scan_triangles=SMALL)
    assert np.array_equal(sel.part.vertices, ref.part.vertices)
    if name == "R2":  # nothing cut: the part is the seed piece, aligned as the clean scan is
        assert np.array_equal(sel.alignment.transform, ref.alignment.transform)
    else:  # the tab cut: the seed's fit refined on the part, not aligned again (within the ICP's tolerance)
        moved = np.linalg.norm(sel.alignment.apply(ref.part.vertices) - ref.alignment.apply(ref.part.vertices), axis=1)
        assert moved.max() < 0.002
        # The tie-break ran once, on the candidates (tab included), and its verdict stands after the cut: there
        # it reuses the best fit's refinement of the runner-up; deferred to the part it cost 0.11 s more
        # (docs/isolate.md, "Measured").
        chosen = next(h for h in sel.alignment.hypotheses if h.get("chosen"))
        assert len(ran_on) == 1 and ran_on[0] > sel.aligned_mesh.n_vertices
        assert chosen.get("chosen_by") and chosen.get("refined_on_part")


def test_clean_scan_is_left_whole_and_its_ambiguous_pose_resolved():
    c = case("R1", pose=True)
    sel = select_part(c.scan, c.cad, max_scan_triangles=SMALL)
    assert sel.part is c.scan and sel.isolation.n_excluded == 0
    # occlusions make the best fit's score ambiguous on this near-symmetric outline; the boundaries are not
    assert not sel.alignment.ambiguous
    x = sel.alignment.apply(c.scan.vertices)
    assert np.abs(x[:, :2] - c.manufactured.vertices[:, :2]).max() < 3.0  # the 18 mm sag foreshortens ~2.5 mm


def test_a_rotated_pose_preferred_by_more_than_the_ambiguity_margin_is_still_checked_on_the_boundaries():
    # Held-out (benchmarks/held_out.py): the saddle S2 at seed 1 with 4 occlusions and uneven density; its
    # best fit prefers the pose turned 180 deg by 20 %, far above the 5 % ambiguity margin.
    from bofr_core.synthetic import ScanConditions

    c = make_case("S2", seed=1, conditions=ScanConditions(occlusions=4, uneven=True))
    sel = select_part(c.scan, c.cad, max_scan_triangles=SMALL)
    x = sel.alignment.apply(c.scan.vertices)
    assert np.abs(x[:, :2] - c.manufactured.vertices[:, :2]).max() < 3.0  # upside down: ~200 mm
    chosen = next(h for h in sel.alignment.hypotheses if h.get("chosen"))
    assert chosen.get("chosen_by") == "boundary tie-break"


def test_a_scan_that_is_mostly_clutter_is_refused():
    c = case("A1")
    # a table four times the part's size as a separate piece
    g = np.linspace(-600.0, 1100.0, 90)
    X, Y = np.meshgrid(g, g)
    table = np.c_[X.ravel(), Y.ravel(), np.full(X.size, -80.0)]
    n = len(g)
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    tf = np.vstack([np.c_[i, i + 1, i + n + 1], np.c_[i, i + n + 1, i + n]]) + c.scan.n_vertices
    scan = Mesh(np.vstack([c.scan.vertices, table]), np.vstack([c.scan.faces, tf]), "cluttered")
    with pytest.raises(InputError, match="are not the part.*crop the scan"):
        select_part(scan, c.cad, max_scan_triangles=SMALL)


def test_a_scan_that_does_not_overlap_the_cad_is_refused():
    c = case("A1")
    v = c.scan.vertices
    corner = (v[:, 0] < 90) & (v[:, 1] < 90)  # a corner piece: a tenth of the part
    with pytest.raises(InputError, match="does not overlap the CAD"):
        select_part(submesh(c.scan, corner), c.cad, max_scan_triangles=SMALL)


def test_isolation_record():
    iso = Isolation(np.array([0, 1, 0, 2, 0], np.int8), ({"piece": 1, "part": False, "why": "a stray patch"},),
                    {"outline_mm": 5.0})
    assert iso.n_excluded == 2 and list(iso.part_index) == [0, 2, 4]
    assert iso.counts() == {"separate piece": 1, "beyond the CAD outline": 1}
    assert np.array_equal(iso.expand(np.array([1.0, 2.0, 3.0]), fill=-1.0), [1, -1, 2, -1, 3])
    assert iso.far(np.array([0.1, 6.0, 4.9])) == 1
    d = iso.to_dict(np.array([0.1, 6.0, 4.9]))
    assert d["count"] == 2 and d["far_after_registration"] == 1
    assert "excluded 2 of 5" in iso.summary() and Isolation.none(3).summary() == ""


def test_inspection_leaves_the_clutter_out_and_keeps_it_in_registered_ply(tmp_path):
    from bofr_core.io import read_mesh
    from bofr_core.pipeline import InspectionSettings, inspect_meshes
    from bofr_core.session import load_inspection, write_outputs

    c = case("R2")
    insp = inspect_meshes(c.cad, c.scan, InspectionSettings(evals=2, workers=1, max_scan_triangles=SMALL))
    truth = c.clutter_mask()
    assert insp.scan.n_vertices == int((~truth).sum()) and insp.input_scan is c.scan
    assert len(insp.criteria.reg_to_cad) == insp.scan.n_vertices == len(insp.defects.deviation)
    assert insp.criteria.hausdorff < 30.0  # the bars are 10 mm off: they are in no criterion
    assert any("excluded 550 of 6232" in w for w in insp.warnings)
    paths = write_outputs(insp, tmp_path)
    reg, _ = read_mesh(paths["registered"])
    assert reg.n_vertices == c.scan.n_vertices and np.array_equal(reg.faces, c.scan.faces)
    assert np.array_equal(reg.point_data["excluded"].astype(bool), truth)
    assert np.isnan(reg.point_data["deviation"][truth]).all() and np.isfinite(reg.point_data["deviation"][~truth]).all()
    assert np.array_equal(reg.vertices[~truth], insp.registered.vertices)
    doc = json.loads(paths["result"].read_text())
    assert doc["excluded"]["count"] == int(truth.sum()) and doc["excluded"]["by_reason"] == {"separate piece": 550}
    assert doc["convergence"]["selected_converged"] is True
    back = load_inspection(tmp_path)
    assert np.array_equal(back.isolation.reason, insp.isolation.reason)
    assert np.array_equal(back.registered.vertices, insp.registered.vertices)
